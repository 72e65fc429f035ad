"""Training: overfitting, resume, determinism, staged training, validation split, errors, CLI, torchrun."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from ntp_lite import cli
from ntp_lite.analysis import heldout_error
from ntp_lite.checkpoint import CheckpointError, load_train_state, save_checkpoint
from ntp_lite.config import ConfigError
from ntp_lite.dataset import open_dataset, write_dataset
from ntp_lite.model import ModelConfig, NTPTransformer, masked_mse
from ntp_lite.policy import load_checkpoint
from ntp_lite.tokens import EpisodeWindows, Normalizer, toy_gait_episodes
from ntp_lite.train import (
    Process,
    RunData,
    TrainConfig,
    TrainError,
    learning_rate,
    run,
    split_episodes,
    stage_bounds,
    step_batch,
    train,
    validation_error,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data") / "toy"
    eps = toy_gait_episodes(6, 60, seed=1) + toy_gait_episodes(3, 60, seed=2, with_actions=False)
    return write_dataset(root, eps, config={"generator": "toy_gait_episodes"})


def _log(workdir) -> list[dict]:
    with open(Path(workdir) / "log.csv") as f:
        return list(csv.DictReader(f))


def test_tiny_model_overfits_two_episodes(tmp_path):
    root = write_dataset(tmp_path / "two", toy_gait_episodes(2, 40, seed=9), config={"generator": "toy"})
    cfg = TrainConfig.tiny().replace(steps=300, batch_size=32, lr=3e-3, warmup_steps=20, val_fraction=0.0,
                                     weight_decay=0.0, log_interval=1, eval_interval=300, ckpt_interval=300)
    r = train(cfg, [root], tmp_path / "run", progress=False)
    first = float(_log(tmp_path / "run")[0]["train_loss"])
    model, norm, _ = load_checkpoint(r.checkpoint)
    windows = EpisodeWindows(open_dataset(root).episodes, model.cfg, norm)
    err = validation_error(model, windows, np.arange(len(windows)), "cpu")  # every window, eval mode
    mse = err["val_state_error"] + err["val_action_error"]
    print(f"overfit two episodes: first-step loss {first:.4f}, final batch loss {r.train_loss:.5f}, "
          f"state+action MSE over all windows {mse:.5f}")
    assert mse < 0.01 and mse < first / 100, (first, err)


def test_resumed_run_ends_with_the_same_weights(tmp_path, data):
    cfg = TrainConfig.tiny().replace(steps=40, ckpt_interval=15, eval_interval=20)
    full = train(cfg, [data], tmp_path / "full", progress=False)
    part = train(cfg, [data], tmp_path / "split", stop_after=22, progress=False)
    assert part.steps == 22 and not part.complete
    assert load_checkpoint(part.checkpoint)[2]["step"] == 22
    rest = train(cfg, [data], tmp_path / "split", resume=True, progress=False)
    assert rest.steps == 40 and rest.complete
    a, b = load_file(full.checkpoint), load_file(rest.checkpoint)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert rest.val_prediction_error == full.val_prediction_error
    split_log = {r["step"]: r["train_loss"] for r in _log(tmp_path / "split")}  # + a row at the stop (22)
    assert {r["step"]: r["train_loss"] for r in _log(tmp_path / "full")}.items() <= split_log.items()


def test_same_seed_same_bytes_other_seed_other_weights(tmp_path, data):
    cfg = TrainConfig.tiny().replace(steps=12)
    a = train(cfg, [data], tmp_path / "a", progress=False)
    b = train(cfg, [data], tmp_path / "b", progress=False)
    c = train(cfg.replace(seed=1), [data], tmp_path / "c", progress=False)
    assert Path(a.checkpoint).read_bytes() == Path(b.checkpoint).read_bytes()
    assert Path(a.checkpoint).read_bytes() != Path(c.checkpoint).read_bytes()
    again = train(cfg, [data], tmp_path / "a", progress=False)  # a finished run of the same config is reused
    assert again.reused and again.checkpoint == a.checkpoint
    moved = shutil.move(tmp_path / "a", tmp_path / "moved")  # a finished run copied or moved elsewhere
    found = train(cfg, [data], moved, progress=False)
    assert found.reused and found.checkpoint == str(moved / "model.safetensors") and Path(found.checkpoint).is_file()
    assert found.workdir == str(moved) and Path(found.log).is_file()


def test_kept_checkpoints_are_the_weights_at_their_steps_and_leave_training_unchanged(tmp_path, data):
    cfg = TrainConfig.tiny().replace(steps=40, ckpt_interval=10, eval_interval=20)
    kept = cfg.replace(keep_checkpoints=2)
    assert kept.kept_steps() == [20, 30] and cfg.kept_steps() == []
    # more asked than the run has: all of them (4 of 3 once gave the last one only)
    assert kept.replace(keep_checkpoints=9).kept_steps() == kept.replace(keep_checkpoints=4).kept_steps() \
        == [10, 20, 30]
    plain, r = train(cfg, [data], tmp_path / "plain", progress=False), train(kept, [data], tmp_path / "kept",
                                                                             progress=False)
    assert Path(plain.checkpoint).read_bytes() != Path(r.checkpoint).read_bytes()  # the config (metadata) differs
    assert load_file(plain.checkpoint).keys() == load_file(r.checkpoint).keys()
    for k, v in load_file(plain.checkpoint).items():  # ... the optimisation does not
        assert torch.equal(v, load_file(r.checkpoint)[k]), k
    assert r.kept == tuple(str(tmp_path / "kept" / f"model_step{s}.safetensors") for s in (20, 30))
    at20 = train(kept, [data], tmp_path / "at20", stop_after=20, progress=False)
    assert Path(r.kept[0]).read_bytes() == Path(at20.checkpoint).read_bytes()
    assert load_checkpoint(r.kept[1])[2]["step"] == 30
    assert train(kept, [data], tmp_path / "kept", progress=False).kept == r.kept  # a reused run reports them too


def test_run_folder_depends_on_the_data_not_on_where_it_lies(tmp_path, data):
    cfg = TrainConfig.tiny().replace(steps=2, eval_interval=2, ckpt_interval=2, log_interval=2, warmup_steps=0)
    copy = shutil.copytree(data, tmp_path / "elsewhere" / "renamed")
    eps = toy_gait_episodes(6, 60, seed=3) + toy_gait_episodes(3, 60, seed=4, with_actions=False)
    other = write_dataset(tmp_path / "other", eps, config={"generator": "toy_gait_episodes"})
    a, b, c = (Path(run(cfg, tmp_path / "out", data=[d], progress=False)["checkpoint"]).parent
               for d in (data, copy, other))
    assert a == b  # same data in another folder: the same run, reused
    assert open_dataset(other).num_frames == open_dataset(data).num_frames
    assert a != c  # same generating config and size, other content: another run


def test_action_input_noise_changes_training_reproducibly_and_is_recorded(tmp_path, data):
    cfg = TrainConfig.tiny().replace(steps=12, action_input_noise=0.5)
    a = train(cfg, [data], tmp_path / "a", progress=False)
    b = train(cfg, [data], tmp_path / "b", progress=False)
    clean = train(cfg.replace(action_input_noise=0.0), [data], tmp_path / "c", progress=False)
    assert Path(a.checkpoint).read_bytes() == Path(b.checkpoint).read_bytes()
    assert Path(a.checkpoint).read_bytes() != Path(clean.checkpoint).read_bytes()
    _, _, meta = load_checkpoint(a.checkpoint)
    assert meta["train_config"]["action_input_noise"] == 0.5
    ds = open_dataset(data)
    assert meta["data"] == [{"dataset": "toy", "episodes": 9, "frames": 540, "seed": ds.info["ntp"].get("seed"),
                             "generator_config_hash": ds.info["ntp"]["config_hash"]}]
    with pytest.raises(ConfigError, match="TrainConfig.action_input_noise"):
        cfg.replace(action_input_noise=-1.0)


def test_mirror_augment_adds_each_training_episodes_mirror_image(tmp_path, data):
    from ntp_lite.train import mirror_episode

    ep = open_dataset(data).episodes[0]
    twice = mirror_episode(mirror_episode(ep))
    np.testing.assert_array_equal(twice.obs, ep.obs)
    np.testing.assert_array_equal(twice.action, ep.action)
    cfg = TrainConfig.tiny().replace(steps=6)
    a = train(cfg.replace(mirror_augment=True), [data], tmp_path / "m", progress=False)
    plain = train(cfg, [data], tmp_path / "p", progress=False)
    assert Path(a.checkpoint).read_bytes() != Path(plain.checkpoint).read_bytes()
    _, _, meta = load_checkpoint(a.checkpoint)
    assert meta["train_config"]["mirror_augment"] is True


def test_staged_training_pretrains_on_observations_then_fine_tunes(tmp_path, data):
    cfg = TrainConfig.tiny().replace(steps=20, staged=True, pretrain_fraction=0.5, log_interval=5)
    assert stage_bounds(cfg) == [("pretrain", 0, 10), ("finetune", 10, 20)]
    assert learning_rate(cfg, 10) == pytest.approx(cfg.lr / cfg.warmup_steps)  # warm-up restarts at fine-tuning
    r = train(cfg, [data], tmp_path / "staged", progress=False)
    stages = [row["stage"] for row in _log(tmp_path / "staged")]
    assert stages == ["pretrain", "pretrain", "finetune", "finetune"]
    assert np.isfinite(r.val_prediction_error)
    # pre-training batches hold no action target; fine-tuning batches hold complete windows only (all with targets)
    eps = open_dataset(data).episodes
    rd = _run_data([e for e in eps if e.has_action.any()], [e for e in eps if not e.has_action.any()], cfg, 0.0)
    m, proc = cfg.model.obs_dim, Process(torch.device("cpu"))
    assert not step_batch(cfg, rd, 3, proc).loss_mask[..., m:].any()
    assert step_batch(cfg, rd, 13, proc).loss_mask[..., m:].any(dim=(1, 2)).all()


def _run_data(complete, other, cfg, share):
    """The windows ``train`` builds for a staged run: every episode's, and the fine-tuning stage's."""
    norm = Normalizer.from_episodes(complete + other)
    every = EpisodeWindows(complete + other, cfg.model, norm)
    ft = EpisodeWindows(complete + (other if share else []), cfg.model, norm,
                        [True] * len(complete) + [False] * (len(other) if share else 0))
    return RunData(windows=every, finetune=ft, finetune_complete=len(EpisodeWindows(complete, cfg.model, norm)),
                   val=every, val_idx=np.arange(1), normalizer=norm, train_episodes=len(complete) + len(other),
                   val_episodes=0, val_source="", summary=[])


def test_fine_tuning_share_draws_that_many_observation_only_windows(tmp_path, data):
    eps = open_dataset(data).episodes
    complete = [e for e in eps if e.has_action.any()]
    other = [e for e in eps if not e.has_action.any()]
    cfg = TrainConfig.tiny().replace(steps=20, staged=True, batch_size=16, finetune_observation_share=0.25)
    rd = _run_data(complete, other, cfg, cfg.finetune_observation_share)
    m = cfg.model.obs_dim
    for step in (15, 19):  # fine-tuning steps: 4 of the 16 windows are observation-only (no action target)
        b = step_batch(cfg, rd, step, Process(torch.device("cpu")))
        no_action = ~b.loss_mask[..., m:].any(dim=(1, 2))
        assert no_action.tolist() == [False] * 12 + [True] * 4
        assert b.loss_mask[..., :m].any(dim=(1, 2)).all()  # every window trains the state prediction
    r = train(cfg, [data], tmp_path / "share", progress=False)
    plain = train(cfg.replace(finetune_observation_share=0.0), [data], tmp_path / "plain", progress=False)
    assert Path(r.checkpoint).read_bytes() != Path(plain.checkpoint).read_bytes()
    _, _, meta = load_checkpoint(r.checkpoint)
    assert meta["train_config"]["finetune_observation_share"] == 0.25
    with pytest.raises(ConfigError, match="finetune_observation_share.*staged"):
        TrainConfig.tiny().replace(finetune_observation_share=0.25)
    for bad in ({"finetune_observation_share": 0.01}, {"finetune_observation_share": 0.99},  # 0 or 16 of 16
                {"action_free_actions": "inverse_dynamics"}, {"model": cfg.model.replace(loss="action_only")}):
        with pytest.raises(ConfigError, match="finetune_observation_share"):
            cfg.replace(**bad)
    # share 0: the fine-tuning batch is the plain draw over the complete windows (runs made before the share)
    plain_cfg = cfg.replace(finetune_observation_share=0.0)
    rd0 = _run_data(complete, other, plain_cfg, 0.0)
    idx = np.random.default_rng([plain_cfg.seed, 15]).integers(0, len(rd0.finetune), plain_cfg.batch_size)
    torch.testing.assert_close(step_batch(plain_cfg, rd0, 15, Process(torch.device("cpu"))).obs,
                               rd0.finetune.batch(idx).obs)
    only_complete = write_dataset(tmp_path / "complete", toy_gait_episodes(4, 60, seed=3), config={"g": "toy"})
    with pytest.raises(TrainError, match="finetune_observation_share.*no training episode is observation-only"):
        train(cfg, [only_complete], tmp_path / "none", progress=False)
    assert not (tmp_path / "none").exists()


def test_learning_rate_warms_up_then_decays():
    cfg = TrainConfig.tiny().replace(steps=100, warmup_steps=10, lr=1e-3, min_lr_ratio=0.1)
    lrs = [learning_rate(cfg, s) for s in range(100)]
    assert lrs[9] == pytest.approx(1e-3) and lrs[0] == pytest.approx(1e-4)
    assert all(a >= b for a, b in zip(lrs[9:-1], lrs[10:], strict=True)) and lrs[-1] >= 1e-4 * 0.999


def test_validation_holds_out_whole_teacher_episodes(data):
    ds = open_dataset(data)
    train_eps, val_eps, source = split_episodes([ds], TrainConfig.tiny().replace(val_fraction=0.34))
    assert source == "teacher" and len(val_eps) == 2 and len(train_eps) == 7
    assert all(e.task == "teacher" for e in val_eps)
    held = {id(e) for e in val_eps}
    assert not any(id(e) in held for e in train_eps)


def test_episodes_marked_val_are_the_validation_set(tmp_path):
    eps = toy_gait_episodes(4, 30)
    eps[2] = eps[2]._replace(meta={**eps[2].meta, "split": "val"})
    ds = open_dataset(write_dataset(tmp_path / "marked", eps, config={"generator": "toy"}))
    _, val_eps, source = split_episodes([ds], TrainConfig.tiny())
    assert source == "teacher (split=val)" and len(val_eps) == 1
    np.testing.assert_array_equal(val_eps[0].obs, eps[2].obs)


def test_mismatched_dimensions_and_unknown_variants_are_clear_errors(tmp_path, data):
    cfg = TrainConfig.tiny().replace(model=ModelConfig.tiny().replace(obs_dim=48))
    with pytest.raises(TrainError, match=r"toy: episode 0: field 'observation.state' has 49 values.*expects 48"):
        train(cfg, [data], tmp_path / "bad", progress=False)
    model = NTPTransformer(cfg.model)
    norm = Normalizer.from_stats({"observation.state": {"mean": [0.0] * 48, "std": [1.0] * 48},
                                  "action": {"mean": [0.0] * 20, "std": [1.0] * 20}})
    ckpt = save_checkpoint(tmp_path / "ckpt48", model, torch.optim.AdamW(model.parameters()), norm, cfg, 0, "x")
    with pytest.raises(TrainError, match=r"observation.state.*expects 48.*ckpt48"):
        heldout_error(ckpt, [data])
    with pytest.raises(ConfigError, match="token_layout: expected one of .*got 'interleaved'"):
        cli.main(["train", "--data", str(data), "--layout", "interleaved", "--out", str(tmp_path)])
    with pytest.raises(ConfigError, match="size"):
        cli.main(["train", "--data", str(data), "--size", "huge", "--out", str(tmp_path)])
    with pytest.raises(ConfigError, match="device"):
        TrainConfig(device="tpu")


def test_a_train_state_reloads_into_its_own_run_and_no_other(tmp_path):
    """``load_train_state`` restores the weights and the AdamW moments ``save_checkpoint`` wrote, and refuses a
    state of another run, naming the file and the field."""
    cfg = TrainConfig.tiny()
    torch.manual_seed(0)
    model = NTPTransformer(cfg.model)
    opt = torch.optim.AdamW(model.parameters())
    sum(p.sum() for p in model.parameters()).backward()
    opt.step()
    norm = Normalizer.from_stats({"observation.state": {"mean": [0.0] * 49, "std": [1.0] * 49},
                                  "action": {"mean": [0.0] * 20, "std": [1.0] * 20}})
    save_checkpoint(tmp_path, model, opt, norm, cfg, 5, "run-a")
    fresh = NTPTransformer(cfg.model)
    fresh_opt = torch.optim.AdamW(fresh.parameters())
    assert load_train_state(tmp_path / "none", fresh, fresh_opt, "run-a") == 0  # nothing to resume
    assert load_train_state(tmp_path, fresh, fresh_opt, "run-a") == 5
    for a, b in zip(model.parameters(), fresh.parameters(), strict=True):
        assert torch.equal(a, b)
    saved, loaded = opt.state_dict()["state"], fresh_opt.state_dict()["state"]
    assert saved.keys() == loaded.keys() and all(torch.equal(saved[i]["exp_avg"], loaded[i]["exp_avg"]) for i in saved)
    with pytest.raises(CheckpointError, match=r"train_state.safetensors: field 'config_hash' is 'run-a'"):
        load_train_state(tmp_path, fresh, fresh_opt, "run-b")


def test_cli_prints_the_metrics_json_last(tmp_path, data, capsys):
    assert cli.main(["train", "--data", str(data), "--preset", "tiny", "--steps", "8", "--seed", "3",
                     "--out", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("steps", "train_loss", "val_prediction_error", "samples_per_second", "checkpoint"):
        assert key in out, key
    assert out["steps"] == 8 and Path(out["checkpoint"]).is_file() and out["samples_per_second"] > 0
    assert cli.main(["train", "--data", str(data), "--preset", "tiny", "--keep-checkpoints", "1", "--out",
                     str(tmp_path)]) == 0  # 60 steps, checkpoints every 30: step 30 kept
    kept = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["kept"]
    assert [Path(k).name for k in kept] == ["model_step30.safetensors"] and Path(kept[0]).is_file()


def test_torchrun_two_cpu_processes_match_one(tmp_path, data, capsys):
    args = ["-m", "ntp_lite", "train", "--data", str(data), "--preset", "tiny", "--steps", "10", "--seed", "0"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                          *args, "--out", str(tmp_path / "two")], env=env, cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    # a rank's own error comes first in stderr, torchrun's summary of it last: keep both
    assert two.returncode == 0, f"{two.stderr[:3000]}\n[...]\n{two.stderr[-1500:]}"
    assert cli.main([*args[2:], "--out", str(tmp_path / "one")]) == 0  # the same command, in this process
    r1 = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    r2 = json.loads(two.stdout.strip().splitlines()[-1])
    a, b = load_file(r1["checkpoint"]), load_file(r2["checkpoint"])
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-5, rtol=1e-4, msg=k)
    assert r2["train_loss"] == pytest.approx(r1["train_loss"], rel=1e-4)
    assert r2["val_prediction_error"] == pytest.approx(r1["val_prediction_error"], rel=1e-4)


def test_train_step_minimises_the_masked_loss_with_decay_on_matrices_only(data):
    from ntp_lite.train import make_optimizer, train_step

    cfg = TrainConfig.tiny()
    torch.manual_seed(0)
    model = NTPTransformer(cfg.model).train()
    opt = make_optimizer(model, cfg)
    decay, no_decay = opt.param_groups
    assert decay["weight_decay"] == cfg.weight_decay and no_decay["weight_decay"] == 0.0
    assert all(p.dim() >= 2 for p in decay["params"]) and all(p.dim() < 2 for p in no_decay["params"])
    eps = open_dataset(data).episodes
    windows = EpisodeWindows(eps, cfg.model, Normalizer.from_episodes(eps))
    b = windows.batch(np.arange(0, len(windows), 7))
    before = masked_mse(model(*b.inputs())[0], b.targets, b.loss_mask).item()
    loss = train_step(model, opt, b, cfg)
    assert loss.item() == pytest.approx(before, rel=1e-5)  # the step reports the loss it minimised
    for _ in range(20):
        train_step(model, opt, b, cfg)
    assert masked_mse(model(*b.inputs())[0], b.targets, b.loss_mask).item() < before


def test_statistics_from_complete_takes_the_normaliser_from_the_complete_episodes_alone(tmp_path, data):
    from ntp_lite.train import split_episodes

    cfg = TrainConfig.tiny().replace(steps=2, statistics_from="complete")
    train_eps = split_episodes([open_dataset(data)], cfg)[0]
    complete = [e for e in train_eps if e.has_action.any()]
    assert 0 < len(complete) < len(train_eps)  # the fixture mixes both kinds
    got = load_checkpoint(train(cfg, [data], tmp_path / "c", progress=False).checkpoint)[1]
    want = Normalizer.from_episodes(complete)
    assert np.array_equal(got.obs_mean, want.obs_mean) and np.array_equal(got.obs_std, want.obs_std)
    assert np.array_equal(got.act_mean, want.act_mean)
    every = load_checkpoint(train(cfg.replace(statistics_from="all"), [data], tmp_path / "a",
                                  progress=False).checkpoint)[1]
    assert not np.array_equal(every.obs_mean, got.obs_mean)  # the observation-only episodes moved them
    assert np.array_equal(every.act_mean, got.act_mean)  # the actions' are the complete episodes' either way
    with pytest.raises(ConfigError, match="statistics_from"):
        cfg.replace(statistics_from="teacher")


def test_observation_only_use_statistics_puts_them_in_the_normaliser_and_no_window_in_a_batch(tmp_path, data):
    from ntp_lite.train import split_episodes

    cfg = TrainConfig.tiny().replace(steps=2, observation_only_use="statistics")
    train_eps = split_episodes([open_dataset(data)], cfg)[0]
    complete = [e for e in train_eps if e.has_action.any()]
    r = train(cfg, [data], tmp_path / "s", progress=False)
    assert r.train_episodes == len(complete) < len(train_eps)  # the batches are drawn from the complete ones
    got = load_checkpoint(r.checkpoint)[1]
    want = Normalizer.from_episodes(train_eps)  # every training episode's observations
    assert np.array_equal(got.obs_mean, want.obs_mean) and np.array_equal(got.obs_std, want.obs_std)
    plain = train(cfg.replace(observation_only_use="train"), [data], tmp_path / "p", progress=False)
    assert plain.train_episodes == len(train_eps)
    a, b = load_file(r.checkpoint), load_file(plain.checkpoint)
    assert any(not torch.equal(a[k], b[k]) for k in a)
    for bad in ({"statistics_from": "complete"}, {"observation_only_weight": 0.0}, {"staged": True},
                {"action_free_actions": "inverse_dynamics"}):
        with pytest.raises(ConfigError, match=f"observation_only_use: 'statistics' .*{next(iter(bad))}"):
            cfg.replace(**bad)


def test_observation_only_weight_scales_the_action_free_windows_in_the_loss(tmp_path, data):
    from ntp_lite.train import make_optimizer, train_step

    eps = open_dataset(data).episodes
    complete = [e for e in eps if e.has_action.any()]
    other = [e for e in eps if not e.has_action.any()]
    norm = Normalizer.from_episodes(eps)
    base = TrainConfig.tiny()

    def loss_of(cfg, batch):  # the loss train_step reports (and minimises) for a fresh model of seed 0, no dropout
        torch.manual_seed(0)
        model = NTPTransformer(cfg.model).eval()
        return train_step(model, make_optimizer(model, cfg), batch, cfg).item()

    for w in (0.0, 0.25):
        cfg = base.replace(observation_only_weight=w)
        windows = EpisodeWindows(complete + other, cfg.model, norm, observation_only_weight=w)
        idx = np.arange(0, len(windows), 5)
        b = windows.batch(idx)
        obs_only = ~b.loss_mask[..., cfg.model.obs_dim:].any(dim=(1, 2))
        assert obs_only.any() and not obs_only.all() and (b.weight == torch.where(obs_only, w, 1.0)).all()
        torch.manual_seed(0)
        pred = NTPTransformer(cfg.model).eval()(*b.inputs())[0]
        sq = torch.where(b.loss_mask, pred - b.targets, 0).pow(2) * b.weight[:, None, None]
        weighted = (sq.sum() / (b.loss_mask * b.weight[:, None, None]).sum()).item()
        assert loss_of(cfg, b) == pytest.approx(weighted, rel=1e-5)
        assert weighted != pytest.approx(masked_mse(pred, b.targets, b.loss_mask).item(), rel=1e-3)
        if w == 0:  # the complete windows alone decide the loss
            assert loss_of(cfg, b) == pytest.approx(loss_of(base, windows.batch(idx[~obs_only.numpy()])), rel=1e-5)
    # a run records it and trains other weights; the default leaves the config (and every run folder) as it was
    r = train(base.replace(steps=6, observation_only_weight=0.25), [data], tmp_path / "w", progress=False)
    _, _, meta = load_checkpoint(r.checkpoint)
    assert meta["train_config"]["observation_only_weight"] == 0.25
    plain = train(base.replace(steps=6), [data], tmp_path / "plain", progress=False)
    weighted, unweighted = load_file(r.checkpoint), load_file(plain.checkpoint)
    assert any(not torch.equal(weighted[k], unweighted[k]) for k in weighted)  # the weight reached the training
    assert "observation_only_weight" not in json.loads((Path(plain.checkpoint).parent / "config.json").read_text())[
        "train"]
    # staged with a fine-tuning share: the weight reaches that training too
    staged = base.replace(steps=6, staged=True, finetune_observation_share=0.25)
    runs = [load_file(train(staged.replace(observation_only_weight=w), [data], tmp_path / f"staged{w}",
                            progress=False).checkpoint) for w in (1.0, 0.5)]
    assert any(not torch.equal(runs[0][k], runs[1][k]) for k in runs[0])
    for bad in (-0.1, 1.5):
        with pytest.raises(ConfigError, match="observation_only_weight"):
            base.replace(observation_only_weight=bad)
    for bad in ({"action_free_actions": "inverse_dynamics"}, {"model": base.model.replace(loss="action_only")}):
        with pytest.raises(ConfigError, match="observation_only_weight"):
            base.replace(observation_only_weight=0.5, **bad)
