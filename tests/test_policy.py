"""The KV-cached policy equals a full recompute of its window at every step."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from ntp_lite.checkpoint import save_checkpoint
from ntp_lite.config import config_hash
from ntp_lite.model import ModelConfig, ModelError, NTPTransformer
from ntp_lite.policy import CheckpointError, StudentPolicy
from ntp_lite.tokens import Normalizer, toy_gait_episodes
from ntp_lite.train import TrainConfig

LAYOUTS = [("concat", "aligned"), ("separate", "aligned"), ("separate", "nonaligned")]


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def normalizer():
    return Normalizer.from_episodes(toy_gait_episodes(2, 30))


def _model(layout="concat", alignment="aligned", seed=0):
    torch.manual_seed(seed)
    model = NTPTransformer(ModelConfig.tiny().replace(token_layout=layout, alignment=alignment))
    with torch.no_grad():  # non-trivial BatchNorm statistics
        model.bn_obs.running_mean.normal_()
        model.bn_act.running_var.uniform_(0.5, 2.0)
    return model.eval()


def _obs_stream(steps, n_envs, seed=0):
    ep = toy_gait_episodes(1, steps, seed=seed)[0].obs
    rng = np.random.default_rng(seed)
    return [ep[t][None].repeat(n_envs, 0) + rng.normal(0, 0.05, (n_envs, 49)).astype(np.float32)
            for t in range(steps)]


@pytest.mark.parametrize("layout,alignment", LAYOUTS)
@pytest.mark.parametrize("stride", [1, "half"])
def test_cached_steps_equal_full_recompute_at_every_step(normalizer, layout, alignment, stride):
    model = _model(layout, alignment)
    cap = model.cfg.context - (alignment == "nonaligned")
    stride = cap // 2 if stride == "half" else stride
    cached = StudentPolicy(model, normalizer, stride=stride, cache=True)
    full = StudentPolicy(model, normalizer, stride=stride, cache=False)
    n_envs, steps = 3, 3 * model.cfg.context + 5
    cached.reset(n_envs)
    full.reset(n_envs)
    since_reset = np.zeros(n_envs, int)
    worst = 0.0
    for t, obs in enumerate(_obs_stream(steps, n_envs)):
        if t == 13:  # a new episode in env 1 while the others carry on
            cached.reset_envs([False, True, False])
            full.reset_envs([False, True, False])
            since_reset[1] = 0
        a, b = cached.act(obs), full.act(obs)
        since_reset += 1
        worst = max(worst, float(np.abs(a - b).max()))
        assert np.abs(a - b).max() <= 1e-5, f"step {t}: cached and recomputed actions differ"
        assert a.shape == (n_envs, 20) and a.dtype == np.float32
        np.testing.assert_array_equal(cached.window_len, full.window_len)
        assert (cached.window_len <= np.minimum(since_reset, cap)).all()
        assert (cached.window_len >= np.minimum(since_reset, cap - stride + 1)).all()
        if stride == 1:
            np.testing.assert_array_equal(cached.window_len, np.minimum(since_reset, cap))
    assert worst <= 1e-5


def test_policy_action_is_the_model_output_on_its_own_history(normalizer):
    """Independent of the policy's bookkeeping: rebuild each window from the history kept here."""
    model = _model()
    K, m = model.cfg.context, model.cfg.obs_dim
    policy = StudentPolicy(model, normalizer)
    policy.reset(2)
    obs_hist, act_hist = [], []
    for t, obs in enumerate(_obs_stream(2 * K + 3, 2, seed=5)):
        a = policy.act(obs)
        obs_hist.append(normalizer.norm_obs(obs))
        w = min(t + 1, K)
        o = torch.from_numpy(np.stack(obs_hist[-w:], 1))
        prev = [normalizer.norm_action(x) for x in act_hist[-w:]] if t else []
        prev = ([np.zeros((2, 20), np.float32)] * (w - len(prev)) + prev)[-w:]
        has = torch.ones(2, w, dtype=torch.bool)
        if t < K:
            has[:, 0] = False  # the episode's first step has no previous action: [M]
        with torch.no_grad():
            pred, _ = model(o, torch.from_numpy(np.stack(prev, 1).astype(np.float32)), has)
        expect = normalizer.denorm_action(pred[:, -1, m:].numpy())
        np.testing.assert_allclose(a, expect, atol=1e-5, rtol=1e-5)
        act_hist.append(a)


def test_from_checkpoint_round_trip_and_bad_input(tmp_path, normalizer):
    model = _model()
    cfg = TrainConfig.tiny()
    opt = torch.optim.AdamW(model.parameters())
    path = save_checkpoint(tmp_path, model, opt, normalizer, cfg, 0, config_hash(cfg))
    loaded = StudentPolicy.from_checkpoint(path)
    direct = StudentPolicy(model, normalizer)
    loaded.reset(2)
    direct.reset(2)
    for obs in _obs_stream(10, 2):
        np.testing.assert_array_equal(loaded.act(obs), direct.act(obs))
    with pytest.raises(ModelError, match=r"expected obs of shape \(2, 49\)"):
        loaded.act(np.zeros((2, 48), np.float32))
    with pytest.raises(ModelError, match="stride"):
        StudentPolicy(model, normalizer, stride=0)
    (tmp_path / "junk.safetensors").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.safetensors"):
        StudentPolicy.from_checkpoint(tmp_path / "junk.safetensors")
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        StudentPolicy.from_checkpoint(tmp_path / "missing.safetensors")


def test_policy_snapshots_the_weights_at_reset(normalizer):
    model = _model()
    policy = StudentPolicy(model, normalizer)
    stream = _obs_stream(4, 1)
    policy.reset(1)
    before = [policy.act(o) for o in stream]
    with torch.no_grad():
        model.head.bias.add_(1.0)  # e.g. more training after the policy was built
    policy.reset(1)
    after = [policy.act(o) for o in stream]
    assert not np.allclose(before[0], after[0])
    reference = StudentPolicy(model, normalizer, cache=False)
    reference.reset(1)
    for a, o in zip(after, stream, strict=True):
        np.testing.assert_allclose(a, reference.act(o), atol=1e-5, rtol=1e-5)


# ----------------------------------------------------------------------------------------------------
# the shipped default student
@pytest.fixture()
def shipped_here(tmp_path, monkeypatch):
    """Point the package's shipped-weights location at a temporary folder; the ship stage and those paths."""
    import ntp_lite.policy as pol
    import ntp_lite.ship as ship

    monkeypatch.setattr(pol, "PRETRAINED_WEIGHTS", tmp_path / "weights" / "student_default.safetensors")
    monkeypatch.setattr(pol, "PRETRAINED_RECORD", tmp_path / "weights" / "student_default.json")
    return SimpleNamespace(ship=ship.ship, ship_results=ship.ship_results, run_cli=ship.run_cli,
                           PRETRAINED_WEIGHTS=pol.PRETRAINED_WEIGHTS, PRETRAINED_RECORD=pol.PRETRAINED_RECORD)


def test_ship_then_pretrained_loads_the_same_policy(tmp_path, normalizer, shipped_here):
    import json

    model, cfg = _model(), TrainConfig.tiny()
    ckpt = save_checkpoint(tmp_path, model, torch.optim.AdamW(model.parameters()), normalizer, cfg, 7,
                           config_hash(cfg), extra={"data": [{"dataset": "teacher-x", "episodes": 2}]})
    ev = tmp_path / "eval.txt"
    ev.write_text('progress line\n{"tracking_error_mean": 0.3, "tracking_error_ci95": [0.2, 0.4], "falls": 0, '
                  '"episodes": 4}\n')
    out = shipped_here.ship(ckpt, ev)
    record = json.loads(shipped_here.PRETRAINED_RECORD.read_text())
    assert record["step"] == 7 and record["data"] == [{"dataset": "teacher-x", "episodes": 2}]
    assert record["measured"]["tracking_error_mean"] == 0.3 and out["bytes"] == record["bytes"]
    shipped, direct = StudentPolicy.pretrained(), StudentPolicy(model, normalizer)
    shipped.reset(1)
    direct.reset(1)
    for obs in _obs_stream(5, 1):
        np.testing.assert_array_equal(shipped.act(obs), direct.act(obs))


def test_ship_a_reproduce_run_from_its_results(tmp_path, normalizer, shipped_here):
    import json

    model, cfg = _model(), TrainConfig.tiny()
    ckpt = save_checkpoint(tmp_path, model, torch.optim.AdamW(model.parameters()), normalizer, cfg, 3,
                           config_hash(cfg))
    measured = {"tracking_error_mean": 0.4, "tracking_error_ci95": [0.3, 0.5], "falls": 1, "episodes": 4}
    results = tmp_path / "results.json"
    results.write_text(json.dumps({"train": {"checkpoint": "not/the/chosen.safetensors"},
                                   "select": {"checkpoint": str(ckpt)}, "evaluate_student": measured}))
    out = shipped_here.ship_results(results)
    assert out["measured"] == measured and shipped_here.PRETRAINED_WEIGHTS.read_bytes() == Path(ckpt).read_bytes()
    before = shipped_here.PRETRAINED_WEIGHTS.read_bytes()
    results.write_text(json.dumps({"select": {"checkpoint": str(ckpt)}}))  # stopped before its evaluation
    with pytest.raises(CheckpointError, match="results.json: field evaluate_student.tracking_error_mean"):
        shipped_here.ship_results(results)
    results.write_text("{not json")
    with pytest.raises(CheckpointError, match="results.json: not a readable"):
        shipped_here.ship_results(results)
    assert shipped_here.PRETRAINED_WEIGHTS.read_bytes() == before
    from argparse import Namespace

    from ntp_lite.config import ConfigError

    with pytest.raises(ConfigError, match="--evaluation: only with --checkpoint"):
        shipped_here.run_cli(Namespace(results=str(results), checkpoint=None, evaluation="e.json"))


def test_pretrained_missing_or_corrupt_is_a_clear_error(tmp_path, normalizer, shipped_here):
    with pytest.raises(CheckpointError, match="student_default.safetensors.*missing.*ntp_lite ship"):
        StudentPolicy.pretrained()
    shipped_here.PRETRAINED_WEIGHTS.parent.mkdir(parents=True)
    shipped_here.PRETRAINED_WEIGHTS.write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="student_default.safetensors: not a readable"):
        StudentPolicy.pretrained()


def test_ship_refuses_bad_input_and_keeps_what_was_shipped(tmp_path, normalizer, shipped_here):
    model, cfg = _model(), TrainConfig.tiny()
    good = save_checkpoint(tmp_path, model, torch.optim.AdamW(model.parameters()), normalizer, cfg, 1,
                           config_hash(cfg))
    shipped_here.ship(good)
    before = shipped_here.PRETRAINED_WEIGHTS.read_bytes()
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00" * 64)
    with pytest.raises(CheckpointError, match="bad.safetensors"):
        shipped_here.ship(bad)
    ev = tmp_path / "eval.txt"
    ev.write_text('{"falls": 0}\n')
    with pytest.raises(CheckpointError, match="eval.txt.*tracking_error_mean"):
        shipped_here.ship(good, ev)
    assert shipped_here.PRETRAINED_WEIGHTS.read_bytes() == before


def test_open_loop_errors_feed_own_or_recorded_actions(normalizer):
    from ntp_lite.policy import open_loop_errors

    model = _model()
    ep = toy_gait_episodes(1, 40, seed=3)[0]
    policy = StudentPolicy(model, normalizer)
    own = open_loop_errors(policy, ep.obs, ep.action, "own")
    rec = open_loop_errors(policy, ep.obs, ep.action, "recorded")
    assert own.shape == rec.shape == (40,) and own[0] == rec[0]  # no previous action yet: the same first step
    assert not np.allclose(own[1:], rec[1:])  # then the contexts differ
    # "recorded" is teacher forcing: the model's output on the recorded history, step by step
    K, m = model.cfg.context, model.cfg.obs_dim
    for t in (1, 5, K + 3):
        w = min(t + 1, K)
        o = torch.from_numpy(normalizer.norm_obs(ep.obs[t + 1 - w:t + 1])[None])
        prev = np.concatenate([np.zeros((1, 20), np.float32), ep.action[:t]])[t + 1 - w:t + 1]
        has = torch.ones(1, w, dtype=torch.bool)
        if t + 1 - w == 0:
            has[:, 0] = False
        with torch.no_grad():
            pred, _ = model(o, torch.from_numpy(normalizer.norm_action(prev)[None].astype(np.float32)), has)
        a = normalizer.denorm_action(pred[0, -1, m:].numpy())
        assert rec[t] == pytest.approx(float(np.sqrt(np.mean((a - ep.action[t]) ** 2))), abs=1e-5)
    with pytest.raises(ModelError, match="feed"):
        open_loop_errors(policy, ep.obs, ep.action, "teacher")
    policy.reset(2)
    with pytest.raises(ModelError, match=r"policy.feed: expected actions of shape \(2, 20\)"):
        policy.feed(np.zeros((3, 20), np.float32))


@pytest.mark.parametrize("cache", [True, False])
def test_symmetric_policy_executes_the_mean_of_the_model_and_its_mirror_image(normalizer, cache):
    from ntp_lite.layout import mirror_action, mirror_obs

    model = _model()
    sym = StudentPolicy(model, normalizer, cache=cache, symmetric=True)
    real, mirror = (StudentPolicy(model, normalizer, cache=cache) for _ in range(2))  # the two streams, by hand
    for p in (sym, real, mirror):
        p.reset(2)
    K, differs = model.cfg.context, False
    for t, obs in enumerate(_obs_stream(K + 8, 2)):
        a, r, m = sym.act(obs), real.act(obs), mirror.act(mirror_obs(obs))
        want = r if t < K else 0.5 * (r + mirror_action(m))  # the model's own action until its window is full
        np.testing.assert_allclose(a, want, atol=1e-6)
        differs |= bool(t >= K and np.abs(a - r).max() > 1e-4)
        for p, executed in ((real, a), (mirror, mirror_action(a))):  # both streams are fed the executed action
            p.feed(executed)
        assert a.shape == (2, 20) and sym.window_len.shape == (2,)
    assert differs  # the tiny random model is far from symmetric: symmetrising changes its actions
    sym.reset_envs([True, False])
    assert sym.steps.tolist() == [0, K + 8]


@pytest.mark.parametrize("cache,symmetric", [(True, False), (False, False), (True, True)])
def test_keep_drops_ended_envs_and_the_others_carry_on_unchanged(normalizer, cache, symmetric):
    """After ``keep(mask)`` the policy acts for the kept envs only, each exactly as in the full batch (the
    evaluator drops fallen robots this way); across window slides and an episode restart."""
    model = _model()
    K = model.cfg.context
    full, kept = (StudentPolicy(model, normalizer, cache=cache, symmetric=symmetric) for _ in range(2))
    full.reset(6)
    kept.reset(6)
    mask = np.array([True, False, True, True, False, True])
    for t, obs in enumerate(_obs_stream(2 * K + 5, 6)):
        if t == 7:
            kept.keep(mask)
        if t == K + 3:  # a new episode in the kept envs' second one
            full.reset_envs([False, False, True, False, False, False])
            kept.reset_envs([False, True, False, False])
        a = full.act(obs)
        b = kept.act(obs[mask] if t >= 7 else obs)
        np.testing.assert_allclose(b, a[mask] if t >= 7 else a, atol=1e-6, err_msg=f"step {t}")
        np.testing.assert_array_equal(kept.window_len, full.window_len[mask] if t >= 7 else full.window_len)
    assert kept.steps.tolist() == full.steps[mask].tolist()
    with pytest.raises(ModelError, match="policy.keep"):
        kept.keep([True, False])
