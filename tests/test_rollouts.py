"""Tests for ntp_lite.rollouts: episodes, the model-based variant, datasets (T9), resume, CLI, data cards."""

from __future__ import annotations

import dataclasses
import json
import pickle
import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from ntp_lite import cli
from ntp_lite.config import ConfigError, config_hash
from ntp_lite.dataset import ACTION_DIM, FPS, OBS_DIM, TASKS, data_path, episode_seed, open_dataset
from ntp_lite.rollouts import (
    CommandRange,
    EpisodeMaker,
    EpisodeResult,
    RolloutConfig,
    draw_episode,
    ou_noise,
    rollout,
    run_episode,
    velocity_metrics,
)
from ntp_lite.sim import DigitEnv

REPO = Path(__file__).resolve().parents[1]
CARDS = {"teacher": REPO / "data_cards" / "teacher_rollouts.md",
         "model_based": REPO / "data_cards" / "model_based_rollouts.md"}


def _card(source: str) -> dict:
    text = CARDS[source].read_text()
    m = re.match(r"^---\n(.*?)\n---\n", text, re.S)
    assert m, f"{CARDS[source]}: no YAML front matter"
    return yaml.safe_load(m.group(1))


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _tiny(source: str, **over) -> RolloutConfig:
    return dataclasses.replace(RolloutConfig.for_source(source, "tiny"), **over)


@pytest.fixture(scope="module")
def env():
    e = DigitEnv(_tiny("teacher").env)
    yield e
    e.close()


@pytest.fixture(scope="module")
def teacher_ds(tmp_path_factory):
    """The tiny teacher artifact, built twice with the card's seed: jobs=1 and jobs=2."""
    seed = _card("teacher")["seed"]
    root = tmp_path_factory.mktemp("teacher")
    m1 = rollout(_tiny("teacher"), root / "j1", seed=seed, jobs=1, progress=False)
    m2 = rollout(_tiny("teacher"), root / "j2", seed=seed, jobs=2, progress=False)
    return {"j1": root / "j1", "j2": root / "j2", "m1": m1, "m2": m2, "seed": seed}


@pytest.fixture(scope="module")
def model_based_ds(tmp_path_factory):
    seed = _card("model_based")["seed"]
    root = tmp_path_factory.mktemp("model_based") / "ds"
    metrics = rollout(_tiny("model_based"), root, seed=seed, progress=False)
    return {"root": root, "metrics": metrics, "seed": seed}


# ----------------------------------------------------------------------------------------------------
# episodes
def test_t10_logged_action_is_the_ctrl_written(env, monkeypatch):
    written = []
    step = env.step

    def recording_step(action):
        out = step(action)
        written.append(env.data.ctrl.copy())
        return out

    monkeypatch.setattr(env, "step", recording_step)
    res, frames = run_episode(env, _tiny("teacher"), seed=3)
    assert frames is None and not res.fell
    ep = res.episode
    T = len(written)
    assert ep.obs.shape == (T, OBS_DIM) and ep.action.shape == (T, ACTION_DIM) and T == 100
    np.testing.assert_array_equal(ep.action, np.asarray(written, np.float32))
    assert ep.has_action.all() and ep.task == "teacher" and ep.meta["origin"] == "teacher:alip"
    assert np.all(ep.action >= env.action_low.astype(np.float32))
    assert np.all(ep.action <= env.action_high.astype(np.float32))


def test_observation_is_spec_section_5(env):
    """o_t is sampled before a_t: frame 0 is the keyframe state; the command slot is the filtered command."""
    res, _ = run_episode(env, _tiny("teacher", fixed_command=(0.4, 0.0, 0.0)), seed=0)
    obs = res.episode.obs
    np.testing.assert_array_equal(obs[0], env.reset(seed=0)[0])
    np.testing.assert_allclose(obs[:, 0:3], res.command, atol=1e-6)
    np.testing.assert_allclose(obs[:, 6:9].mean(0), [0, 0, -1], atol=0.05)  # upright: gravity points down
    warm = int(0.5 / 0.02)
    assert np.all(obs[:warm, 0:3] == 0) and 0.0 < obs[-1, 0] <= 0.4  # zero in the warm-up, then low-passed


def test_walks_forward_at_half_a_metre_per_second(env):
    cfg = _tiny("teacher", fixed_command=(0.5, 0.0, 0.0), warmup=0.5,
                env=dataclasses.replace(_tiny("teacher").env, episode_seconds=4.0))
    res, _ = run_episode(env, cfg, seed=0)
    assert not res.fell and len(res.base_pos) == 200
    assert res.base_pos[-1, 0] - res.base_pos[0, 0] > 0.8
    assert abs(res.base_pos[-1, 1] - res.base_pos[0, 1]) < 0.3


def test_model_based_episode_has_no_actions_and_randomized_gait(env):
    cfg = _tiny("model_based")
    before, _ = run_episode(env, _tiny("teacher"), seed=11)
    res, _ = run_episode(env, cfg, seed=5)
    after, _ = run_episode(env, _tiny("teacher"), seed=11)
    ep = res.episode
    assert ep.task == "model_based" and ep.meta["origin"] == "model_based:randomized"
    assert not ep.has_action.any() and np.all(ep.action == 0) and ep.action.shape == (len(ep.obs), ACTION_DIM)
    r = ep.meta["randomization"]
    assert cfg.torso_height_range[0] <= r["teacher"]["torso_height"] <= cfg.torso_height_range[1]
    assert r["teacher"]["alip_height"] == pytest.approx(r["teacher"]["torso_height"] - 0.06)
    assert cfg.swing_apex_range[0] <= r["teacher"]["swing_apex"] <= cfg.swing_apex_range[1]
    assert cfg.floor_timeconst_range[0] <= r["floor_solref"][0] <= cfg.floor_timeconst_range[1]
    assert cfg.floor_dampratio_range[0] <= r["floor_solref"][1] <= cfg.floor_dampratio_range[1]
    # the floor it randomized is restored for the next teacher episode: same seed, same bytes
    np.testing.assert_array_equal(before.episode.obs, after.episode.obs)
    np.testing.assert_array_equal(before.episode.action, after.episode.action)


def test_falls_are_recorded_and_fallen_episodes_dropped(env, tmp_path):
    shove = _tiny("teacher", episodes=1, push_probability=1.0, push_force=(3000.0, 3000.0),
                  push_window=(0.6, 0.7))
    res, _ = run_episode(env, shove, seed=0)
    assert res.fell and 0.6 < res.fall_time < 2.0 and res.episode.meta["fell"] is True
    assert res.episode.meta["push"]["duration"] == shove.push_duration
    assert len(res.episode.obs) < 100  # ended at the fall
    m = rollout(shove, tmp_path / "ds", seed=0, progress=False)
    assert (m["episodes"], m["falls"], m["fall_rate"], m["kept"]) == (1, 1, 1.0, 0)
    assert len(open_dataset(tmp_path / "ds")) == 0
    man = json.loads((tmp_path / "ds" / "meta" / "ntp_shards" / "shard-00000.json").read_text())
    assert man["records"][0]["status"] == "fell"


def test_keep_before_fall_keeps_a_fallen_episode_up_to_its_last_seconds(env, tmp_path):
    """keep_before_fall = 0.3 s: the fallen episode is written, still counted as a fall, and holds exactly the
    frames recorded before 0.3 s ahead of its fall; a fall sooner after the start than that is dropped."""
    shove = _tiny("teacher", episodes=1, push_probability=1.0, push_force=(3000.0, 3000.0),
                  push_window=(0.6, 0.7), keep_before_fall=0.3)
    full, _ = run_episode(env, shove, seed=episode_seed(0, 0))  # the dataset's first attempt
    m = rollout(shove, tmp_path / "ds", seed=0, progress=False)
    assert (m["episodes"], m["falls"], m["kept"]) == (1, 1, 1)
    ep = open_dataset(tmp_path / "ds").episodes[0]
    n = int(np.ceil((full.fall_time - 0.3) / shove.env.control_dt - 1e-9))
    assert 0 < n < len(full.episode.obs) and len(ep.obs) == n and ep.meta["fell"] is True
    np.testing.assert_array_equal(ep.obs, full.episode.obs[:n])
    np.testing.assert_array_equal(ep.action, full.episode.action[:n])
    late = dataclasses.replace(shove, keep_before_fall=full.fall_time)  # nothing left before the cut
    m = rollout(late, tmp_path / "late", seed=0, progress=False)
    assert (m["kept"], m["falls"]) == (0, 0)  # recorded as dropped


def test_command_sampling_respects_ranges_and_envelope():
    rng = np.random.default_rng(0)
    for source in ("teacher", "model_based"):
        cr = RolloutConfig.for_source(source, "default").commands
        c = np.array([cr.sample(rng) for _ in range(4000)])
        assert np.all(c[:, 1:] >= np.array(cr.lo)[1:]) and np.all(c[:, 1:] <= np.array(cr.hi)[1:])
        assert c[:, 0].max() <= cr.hi[0] and c[:, 0].min() >= min(cr.lo[0], cr.backward_lo)
        fast = np.abs(c[:, 0]) > cr.fast_speed
        assert fast.any() and np.all(np.abs(c[fast, 2]) <= cr.yaw_limit_fast)
        backward = np.mean(c[:, 0] < 0)
        if source == "teacher":
            assert backward == 0.0
        else:
            # the normal is clipped at vx >= 0, so only backward_fraction (0.3) of draws walk backward
            assert 0.26 < backward < 0.34


def test_velocity_metrics_measure_the_gap_to_the_command():
    cfg = RolloutConfig.for_source("teacher", "default")
    T = cfg.env.max_steps
    cmd = np.tile([0.5, 0.0, 0.0], (T, 1))

    def result(v):
        z = np.zeros((T, 3))
        return EpisodeResult(episode=None, base_pos=z, base_vel_heading=v, yaw=z[:, 0], command=cmd,
                             footholds=z[:, :2], stance=z[:, 0], fell=False, fall_time=None)

    exact = velocity_metrics(result(np.tile([0.5, 0.0], (T, 1))), cfg)
    assert exact["velocity_error"] == pytest.approx(0.0, abs=1e-12)
    assert exact["achieved_vx"] == pytest.approx(0.5)
    slow = velocity_metrics(result(np.tile([0.4, 0.0], (T, 1))), cfg)
    assert slow["velocity_error"] == pytest.approx(0.1) and slow["achieved_vx"] == pytest.approx(0.4)


def test_episode_maker_pickles_without_its_env():
    maker = EpisodeMaker(_tiny("teacher"))
    maker._env = object()  # stands in for a built env, which must not travel to workers
    clone = pickle.loads(pickle.dumps(maker))
    assert clone._env is None and clone.cfg == maker.cfg


# ----------------------------------------------------------------------------------------------------
# datasets
def test_t9_same_seed_same_bytes_for_one_and_two_jobs(teacher_ds):
    a, b = _files(teacher_ds["j1"]), _files(teacher_ds["j2"])
    assert a.keys() == b.keys() and "meta/info.json" in a
    assert [k for k in a if a[k] != b[k]] == []
    assert not [k for k in a if ".tmp-" in k]  # atomic writes leave no temporaries
    assert teacher_ds["m1"]["kept"] == 2 == teacher_ds["m2"]["kept"]


def test_resume_redoes_only_the_missing_shard(teacher_ds, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(teacher_ds["j1"], root)
    keep = data_path(root, 0)
    stamp = keep.stat().st_mtime_ns
    data_path(root, 1).unlink()
    m = rollout(_tiny("teacher"), root, seed=teacher_ds["seed"], jobs=1, progress=False)
    assert (m["shards_done"], m["shards_skipped"]) == (1, 1)
    assert keep.stat().st_mtime_ns == stamp  # shard 0 untouched
    assert _files(root) == _files(teacher_ds["j1"])


def test_cli_shards_then_finalize_gives_the_same_bytes(teacher_ds, tmp_path, capsys):
    base = ["rollout", "--preset", "tiny", "--source", "teacher", "--seed", str(teacher_ds["seed"]),
            "--out", str(tmp_path)]
    metrics = []
    for extra in (["--shard", "1/2"], ["--shard", "0/2"], []):
        assert cli.main(base + extra) == 0
        metrics.append(json.loads(capsys.readouterr().out.strip().splitlines()[-1]))
    assert [(m["shards_done"], m["shards_skipped"]) for m in metrics] == [(1, 0), (1, 0), (0, 2)]
    assert {"episodes", "falls", "fall_rate", "mean_velocity_error", "dataset"} <= metrics[-1].keys()
    root = Path(metrics[-1]["dataset"])
    assert root.parent == tmp_path / "datasets" and root.name.startswith("teacher-")
    assert _files(root) == _files(teacher_ds["j1"])


def test_cli_negative_command_walks_the_model_based_robot_backward(env, tmp_path, capsys):
    argv = ["rollout", "--preset", "tiny", "--source", "model_based", "--command=-0.5,0,0", "--seconds", "3",
            "--out", str(tmp_path)]
    assert cli.main(argv) == 0
    m = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (m["episodes"], m["falls"], m["kept"]) == (1, 0, 1)
    ds = open_dataset(m["dataset"])
    ep = ds[0]
    assert ep.meta["command_schedule"][-1][1:] == [-0.5, 0.0, 0.0]
    assert ep.meta["achieved_vx"] < -0.2 and not ep.has_action.any()
    # the same episode through the library: the config the CLI built, the seed of attempt 0
    cfg = _tiny("model_based", fixed_command=(-0.5, 0.0, 0.0),
                env=dataclasses.replace(_tiny("model_based").env, episode_seconds=3.0))
    assert ds.info["ntp"]["config_hash"] == config_hash(cfg)
    res, _ = run_episode(env, cfg, seed=episode_seed(0, 0))
    np.testing.assert_array_equal(res.episode.obs, ep.obs)
    x = res.base_pos[:, 0]
    assert len(x) == 150 and x[-1] < x[50] - 0.3 and x[-1] < x[100]


# ----------------------------------------------------------------------------------------------------
# bad input
def test_unknown_source_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="source.*'walker'"):
        RolloutConfig.for_source("walker")
    with pytest.raises(ConfigError, match="RolloutConfig.source"):
        RolloutConfig(source="walker")
    with pytest.raises(SystemExit):
        cli.main(["rollout", "--source", "walker", "--out", str(tmp_path)])


@pytest.mark.parametrize("flag, text, match", [
    ("--command", "0.5,0", "--command"), ("--command", "a,b,c", "--command"),
    ("--command", "1,2,3,4", "--command"),
    ("--command", "nan,0,0", "--command"),
    ("--shard", "1", "--shard"), ("--shard", "a/b", "--shard"), ("--shard", "2/2", "shard"),
])
def test_bad_command_and_shard_text_are_clear_errors(tmp_path, flag, text, match):
    with pytest.raises(ValueError, match=match):  # ConfigError is a ValueError
        cli.main(["rollout", "--preset", "tiny", f"{flag}={text}", "--out", str(tmp_path)])
    assert not (tmp_path / "datasets").exists() or not any((tmp_path / "datasets").rglob("*.parquet"))


@pytest.mark.parametrize("field, value", [("episodes", 0), ("push_probability", 1.5), ("warmup", 20.0),
                                          ("fixed_command", (0.5, 0.0)), ("keep_before_fall", -0.5)])
def test_bad_rollout_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=f"RolloutConfig.{field}"):
        _tiny("teacher", **{field: value})


# ----------------------------------------------------------------------------------------------------
# data cards: the tiny artifact against each card's front matter
def _check_card_against_code(source: str, card: dict) -> None:
    assert card["source"] == card["task"] == source and TASKS[card["task_index"]] == source
    assert card["generator"] == "ntp_lite.rollouts.rollout" and card["licence"] == "MIT"
    assert card["fps"] == FPS and card["dt_s"] == pytest.approx(1.0 / FPS)
    assert card["shapes"] == {"observation.state": [OBS_DIM], "action": [ACTION_DIM]}
    assert card["measured"] == "see README results table"
    assert "measured: see README results table" in CARDS[source].read_text().split("---", 2)[2]
    for preset, size in card["sizes"].items():
        cfg = RolloutConfig.for_source(source, preset)
        assert size == {"episodes": cfg.episodes, "episode_seconds": cfg.env.episode_seconds,
                        "warmup_seconds": cfg.warmup, "frames_per_episode": cfg.env.max_steps,
                        "shard_size": cfg.shard_size}, (source, preset)
        assert card["start_warmups_s"][preset] == list(cfg.warmup_levels), (source, preset)
        assert card["action_noise"]["sigma_levels_rad"][preset] == list(cfg.action_noise_levels), (source, preset)
        assert card["config_hash"][preset] == config_hash(cfg), (
            f"{CARDS[source].name}: config_hash.{preset} is stale; the code's is {config_hash(cfg)}")
        for field in ("hurry_after_steps", "integrator_step_limit"):  # the data teacher's settings per preset
            assert card[f"teacher_{field}"][preset] == getattr(cfg.teacher, field), (source, preset, field)
    cfg = RolloutConfig.for_source(source, "default")
    assert card["episode_seconds"] == cfg.env.episode_seconds and card["warmup_seconds"] == cfg.warmup
    assert card["physics_dt_s"] == cfg.env.robot.timestep and card["dt_s"] == cfg.env.control_dt
    assert card["command_filter_tau_s"] == cfg.env.command_tau
    assert card["action_noise"]["tau_s"] == cfg.action_noise_tau
    for preset in card["sizes"]:
        c = RolloutConfig.for_source(source, preset)
        if card["pushes"] == "none":
            assert c.push_probability == 0, (source, preset)
        else:
            assert card["pushes"]["probability"][preset] == c.push_probability, (source, preset)
            assert card["pushes"]["force_n"] == list(c.push_force) and card["pushes"]["window_s"] == list(c.push_window)
            assert card["pushes"]["duration_s"] == c.push_duration
        if card.get("perturbed_starts", "none") == "none":
            assert c.perturbed_start_fraction == 0, (source, preset)
        else:
            assert card["perturbed_starts"]["fraction"][preset] == c.perturbed_start_fraction, (source, preset)
            assert card["perturbed_starts"]["sigma_rad"] == c.start_perturbation
    cr, rng_ = cfg.commands, card["command_ranges"]
    assert list(cr.mean) == card["command_mean"] and list(cr.std) == card["command_std"]
    for i, axis in enumerate(("vx", "vy", "yaw_rate")):
        assert rng_[axis] == [cr.lo[i], cr.hi[i]], axis
    assert rng_["yaw_rate_at_speed"] == {"above_abs_vx": cr.fast_speed,
                                         "yaw_rate": [-cr.yaw_limit_fast, cr.yaw_limit_fast]}
    assert rng_["backward_fraction"] == cr.backward_fraction
    pins = dict(line.split("==") for line in (REPO / "environment" / "requirements.txt").read_text().split()
                if "==" in line)
    for lib, version in card["library_versions"].items():
        assert pins[lib] == str(version), lib


def _check_card_against_artifact(card: dict, root: Path, seed: int) -> None:
    ds = open_dataset(root)
    info = ds.info
    tiny = card["sizes"]["tiny"]
    ntp = info["ntp"]
    assert info["fps"] == card["fps"] and ntp["seed"] == card["seed"] == seed
    assert ntp["config_hash"] == card["config_hash"]["tiny"]
    assert ntp["n_attempted"] == tiny["episodes"] and len(ds) == tiny["episodes"] - ntp["falls"]
    for name, shape in card["shapes"].items():
        assert info["features"][name]["shape"] == shape
    cr = ntp["config"]["commands"]
    for i, axis in enumerate(("vx", "vy", "yaw_rate")):
        assert [cr["lo"][i], cr["hi"][i]] == card["command_ranges"][axis]
    for ep in ds.episodes:
        assert ep.task == card["task"] and ep.meta["origin"] == card["origin"]
        assert len(ep.obs) == tiny["frames_per_episode"]
        assert bool(ep.has_action.all()) == bool(ep.has_action.any()) == card["has_action"]
        if not card["has_action"]:
            assert np.all(ep.action == 0)
        assert ep.meta["command_schedule"][1][0] == pytest.approx(tiny["warmup_seconds"])
    frames = pq.read_table(data_path(root, 0))
    assert set(frames.column("task_index").to_pylist()) == {card["task_index"]}


def test_teacher_card_matches_code_and_tiny_artifact(teacher_ds):
    card = _card("teacher")
    _check_card_against_code("teacher", card)
    assert card["paper_command_ranges"] == {"vx": [0.0, 1.0], "vy": [-0.5, 0.5], "yaw_rate": [-0.5, 0.5]}
    _check_card_against_artifact(card, teacher_ds["j1"], teacher_ds["seed"])


def test_model_based_card_matches_code_and_tiny_artifact(model_based_ds):
    card = _card("model_based")
    _check_card_against_code("model_based", card)
    cfg = RolloutConfig.for_source("model_based", "default")
    assert cfg.randomize and card["command_ranges"]["backward_vx"] == [cfg.commands.backward_lo, 0.0]
    r = card["randomization"]
    assert r["torso_height_m"] == list(cfg.torso_height_range)
    assert r["swing_apex_m"] == list(cfg.swing_apex_range)
    assert r["floor_solref_timeconst_s"] == list(cfg.floor_timeconst_range)
    assert r["floor_solref_dampratio"] == list(cfg.floor_dampratio_range)
    assert model_based_ds["metrics"]["kept"] == 1
    _check_card_against_artifact(card, model_based_ds["root"], model_based_ds["seed"])
    ep = open_dataset(model_based_ds["root"])[0]
    drawn = ep.meta["randomization"]["teacher"]
    assert r["torso_height_m"][0] <= drawn["torso_height"] <= r["torso_height_m"][1]


def test_model_based_episodes_walk_with_the_data_teacher():
    # the observation-only episodes show the controller whose actions the complete episodes carry, per preset
    for p in ("tiny", "default", "paper"):
        assert RolloutConfig.for_source("model_based", p).teacher == RolloutConfig.for_source("teacher", p).teacher, p


def test_command_range_defaults_are_the_teacher_card():
    assert CommandRange() == RolloutConfig.for_source("teacher", "default").commands


# ----------------------------------------------------------------------------------------------------
# recovery data: action noise and start states
def test_ou_noise_has_its_sigma_and_correlation_time_and_is_seeded():
    spec = {"sigma": 0.05, "tau": 0.1, "seed": [3, 1]}
    x = ou_noise(spec, 20_000, 0.02, dim=4)
    assert x.std() == pytest.approx(0.05, rel=0.08)
    lag1 = np.mean([np.corrcoef(x[:-1, j], x[1:, j])[0, 1] for j in range(4)])
    assert lag1 == pytest.approx(np.exp(-0.02 / 0.1), abs=0.02)
    np.testing.assert_array_equal(x, ou_noise(spec, 20_000, 0.02, dim=4))
    assert not ou_noise(None, 5, 0.02).any()


def test_noisy_episode_executes_noise_but_records_the_clean_target(env, monkeypatch):
    executed = []
    step = env.step

    def recording_step(action):
        executed.append(np.asarray(action, float).copy())
        return step(action)

    monkeypatch.setattr(env, "step", recording_step)
    cfg = _tiny("teacher", action_noise_levels=(0.05,))
    res, _ = run_episode(env, cfg, seed=3)
    ep = res.episode
    assert ep.meta["action_noise"] == {"sigma": 0.05, "tau": 0.1, "seed": [3, 1]}
    noise = ou_noise(ep.meta["action_noise"], cfg.env.max_steps, cfg.env.control_dt)[: len(executed)]
    clean = np.asarray(executed) - noise  # what the teacher asked for
    np.testing.assert_allclose(ep.action, np.clip(clean, env.action_low, env.action_high).astype(np.float32),
                               atol=1e-6)
    assert np.abs(np.asarray(executed) - ep.action).max() > 0.02  # the noise did reach the servos


def test_noise_and_warmup_are_drawn_per_episode_from_the_mix():
    cfg = _tiny("teacher", action_noise_levels=(0.0, 0.03), warmup_levels=(0.0, 0.5))
    draws = [draw_episode(cfg, s) for s in range(40)]
    sig = {d.get("action_noise", {}).get("sigma", 0.0) for d in draws}
    warm = {d["schedule"][1][0] for d in draws}
    assert sig == {0.0, 0.03} and warm == {0.0, 0.5}
    # the clean draws (commands, pushes) do not depend on the noise mix
    plain = _tiny("teacher")
    assert [d["schedule"][1][1:] for d in draws] == [draw_episode(plain, s)["schedule"][1][1:] for s in range(40)]


def test_noisy_rollout_same_seed_same_bytes(tmp_path):
    cfg = _tiny("teacher", action_noise_levels=(0.04,), warmup=0.0)
    rollout(cfg, tmp_path / "a", seed=5, progress=False)
    rollout(cfg, tmp_path / "b", seed=5, progress=False)
    assert _files(tmp_path / "a") == _files(tmp_path / "b")
    ds = open_dataset(tmp_path / "a")
    assert ds.info["ntp"]["config"]["action_noise_levels"] == [0.04]
    assert all(ep.meta["action_noise"]["sigma"] == 0.04 and ep.meta["command_schedule"][1][0] == 0.0
               for ep in ds.episodes)


def test_cli_action_noise_and_warmup_reach_the_episodes(tmp_path, capsys):
    cli.main(["rollout", "--preset", "tiny", "--action-noise", "0.03", "--warmup", "0", "--episodes", "1",
              "--out", str(tmp_path)])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    ds = open_dataset(out["dataset"])
    ep = ds.episodes[0]
    assert ep.meta["action_noise"]["sigma"] == 0.03 and ep.meta["command_schedule"][1][0] == 0.0


@pytest.mark.parametrize("flag, value", [("--action-noise", "-0.01"), ("--action-noise", "nan"),
                                         ("--action-noise", "inf"), ("--warmup", "-1"), ("--warmup", "30"),
                                         ("--warmup", "nan")])
def test_bad_noise_and_warmup_flags_are_one_clear_line(tmp_path, flag, value):
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-m", "ntp_lite", "rollout", "--preset", "tiny", f"{flag}={value}",
                          "--out", str(tmp_path)], capture_output=True, text=True)
    assert out.returncode == 2
    assert flag in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "datasets").exists()


@pytest.mark.parametrize("field, value, named", [("action_noise_levels", (-0.1,), "action_noise_levels"),
                                                 ("action_noise_levels", (), "action_noise_levels"),
                                                 ("action_noise_tau", 0.0, "action_noise_tau"),
                                                 ("warmup_levels", (0.0, 99.0), "warmup")])
def test_bad_noise_config_names_the_field(field, value, named):
    with pytest.raises(ConfigError, match=f"RolloutConfig.{named}"):
        _tiny("teacher", **{field: value})


# ----------------------------------------------------------------------------------------------------
# perturbed starts
def test_perturbed_start_sets_the_pose_and_is_recorded(env):
    cfg = _tiny("teacher", perturbed_start_fraction=1.0, start_perturbation=0.03)
    draws = draw_episode(cfg, 4)
    off = np.asarray(draws["joint_offset"])
    assert off.shape == (ACTION_DIM,) and 0.005 < off.std() < 0.08
    obs, _ = env.reset(options={"joint_offset": off})
    plain, _ = env.reset()
    np.testing.assert_allclose(obs[9:29] - plain[9:29], np.clip(plain[9:29] + off, env.action_low, env.action_high)
                               - plain[9:29], atol=1e-5)
    res, _ = run_episode(env, cfg, 4)
    assert res.episode.meta["joint_offset"] == draws["joint_offset"]
    # the other draws do not depend on the perturbation
    assert draw_episode(_tiny("teacher"), 4)["schedule"] == draws["schedule"]
    assert "joint_offset" not in draw_episode(_tiny("teacher"), 4)


def test_bad_joint_offset_is_a_clear_error(env):
    with pytest.raises(ValueError, match="joint_offset"):
        env.reset(options={"joint_offset": np.zeros(3)})
    with pytest.raises(ConfigError, match="start_perturbation"):
        _tiny("teacher", start_perturbation=-0.1)
    with pytest.raises(ConfigError, match="perturbed_start_fraction"):
        _tiny("teacher", perturbed_start_fraction=2.0)


def test_a_student_drives_while_the_teacher_labels(env):
    """DAgger's episodes: the student's targets reach the servos, the teacher's are recorded."""

    class Frozen:  # a "student" that holds the standing pose
        def reset(self, n):
            self.q = None

        def act(self, obs):
            if self.q is None:
                self.q = obs[:, 9:29].copy()
            return self.q

    executed = []
    step = env.step

    def recording_step(action):
        executed.append(np.asarray(action, float).copy())
        return step(action)

    env.step = recording_step
    try:
        res, _ = run_episode(env, _tiny("teacher", fixed_command=(0.5, 0.0, 0.0), warmup=0.0), 1, student=Frozen())
    finally:
        del env.step
    executed = np.asarray(executed)
    assert np.ptp(executed, axis=0).max() < 1e-6  # the student held still ...
    assert np.ptp(res.episode.action, axis=0).max() > 0.1  # ... while the teacher's labels kept walking
    assert abs(res.base_pos[-1, 0] - res.base_pos[0, 0]) < 0.1  # and the robot stayed where it stood


def test_notebooks_find_the_main_jobs_teacher_dataset_only_once_it_is_written(tmp_path, monkeypatch):
    """Notebook 05 trains on ``make reproduce``'s teacher dataset where that run wrote it (same config, same seed,
    ``runs/<preset>``), and falls back to its own smaller story data otherwise."""
    from ntp_lite.notebook import main_job_dataset
    from ntp_lite.rollouts import run as rollout_stage

    monkeypatch.chdir(tmp_path)  # outside a checkout: runs/ under the working directory
    assert main_job_dataset("tiny", "teacher", 0) is None
    cfg = RolloutConfig.for_source("teacher", "tiny")
    written = rollout_stage(cfg, tmp_path / "runs" / "tiny", seed=0, progress=False)["dataset"]
    assert main_job_dataset("tiny", "teacher", 0) == Path(written)
    assert main_job_dataset("tiny", "teacher", 1) is None  # another seed: another dataset


def test_effective_command_channel_shows_the_teachers_hidden_state(tmp_path):
    """command_channel="effective": the same episode (physics and labels bit for bit), its observations' command
    field + the teacher's integrator / velocity_gain (vx) and heading error / step period (yaw rate); a student
    trained on it is evaluated beside a shadow teacher that supplies the same, read from its checkpoint."""
    from ntp_lite.config import override
    from ntp_lite.evaluate import EvalConfig, StudentFactory, TeacherStatePolicy, evaluate
    from ntp_lite.layout import OBS_FIELDS
    from ntp_lite.train import TrainConfig, train

    cfg = override(RolloutConfig.tiny(), {"env.episode_seconds": 2.0, "action_noise_levels": (0.02,),
                                          "fixed_command": (0.6, 0.05, 0.3), "episodes": 2})
    eff_cfg = override(cfg, {"command_channel": "effective"})
    assert config_hash(override(cfg, {"command_channel": "command"})) == config_hash(cfg)  # an added field
    env = DigitEnv(cfg.env)
    plain, _ = run_episode(env, cfg, 3)
    eff, _ = run_episode(env, eff_cfg, 3)
    np.testing.assert_array_equal(plain.base_pos, eff.base_pos)
    np.testing.assert_array_equal(plain.episode.action, eff.episode.action)
    cmd = OBS_FIELDS["command"]
    d = eff.episode.obs[:, cmd].astype(float) - plain.episode.obs[:, cmd]
    rest = np.ones(eff.episode.obs.shape[1], bool)
    rest[cmd] = False
    np.testing.assert_array_equal(eff.episode.obs[:, rest], plain.episode.obs[:, rest])
    assert np.all(d[:, 1] == 0) and np.abs(d[:, 0]).max() > 1e-3 and np.abs(d[:, 2]).max() > 1e-3
    # a student trained on it walks beside the data's teacher
    rollout(eff_cfg, tmp_path / "data", seed=0, progress=False)
    ckpt = train(TrainConfig.tiny(), [open_dataset(tmp_path / "data")], tmp_path / "run").checkpoint
    policy = StudentFactory(ckpt)()
    assert isinstance(policy, TeacherStatePolicy) and policy.config == cfg.teacher  # the data's teacher
    res = evaluate(StudentFactory(ckpt), EvalConfig.tiny(), seed=0)
    assert len(res.errors) == EvalConfig.tiny().episodes and np.isfinite(res.errors).all()
    from ntp_lite import dagger

    with pytest.raises(ConfigError, match="data.*cannot seed DAgger"):
        dagger.run(TrainConfig.tiny(), [tmp_path / "data"], tmp_path / "dagger")
    assert not (tmp_path / "dagger").exists()
    with pytest.raises(ConfigError, match="command_channel"):
        override(cfg, {"command_channel": "hidden"})
