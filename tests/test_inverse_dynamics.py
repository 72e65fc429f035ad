"""Inferred actions for observation-only episodes (``TrainConfig.action_free_actions = "inverse_dynamics"``, and
``"inverse_dynamics_inputs"``: as inputs only)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from ntp_lite.config import to_dict
from ntp_lite.dataset import Episode, write_dataset
from ntp_lite.inverse_dynamics import InverseDynamics
from ntp_lite.layout import ACTION_DIM, OBS_DIM
from ntp_lite.policy import load_checkpoint
from ntp_lite.tokens import toy_gait_episodes
from ntp_lite.train import TrainConfig, train


def _linear_episodes(n: int, T: int, seed: int, w: np.ndarray, with_actions: bool = True) -> list[Episode]:
    """Random observations whose action is a fixed linear map of (o_t, o_{t+1}) without the command field."""
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(n):
        obs = rng.normal(size=(T, OBS_DIM)).astype(np.float32)
        x = np.concatenate([obs[:-1, 3:], obs[1:, 3:]], 1)
        act = np.zeros((T, ACTION_DIM), np.float32)
        act[:-1] = x @ w
        has = np.arange(T) < T - 1
        if not with_actions:
            act[:], has = 0.0, np.zeros(T, bool)
        eps.append(Episode(obs=obs, action=act, has_action=has, task="teacher" if with_actions else "model_based",
                           meta={}))
    return eps


def test_a_linear_inverse_dynamics_is_recovered_and_labels_only_observation_only_episodes():
    w = np.random.default_rng(0).normal(scale=0.1, size=(2 * (OBS_DIM - 3), ACTION_DIM))
    f = InverseDynamics.fit(_linear_episodes(8, 200, 1, w))
    (truth,) = _linear_episodes(1, 50, 2, w)
    (bare,) = _linear_episodes(1, 50, 2, w, with_actions=False)
    labelled = f.label(bare)
    assert labelled.has_action[:-1].all() and not labelled.has_action[-1] and not labelled.action[-1].any()
    err = np.abs(labelled.action[:-1] - truth.action[:-1]).max()
    assert err < 0.05 * np.abs(truth.action).max(), err  # ridge shrinks a little, no more
    np.testing.assert_array_equal(labelled.obs, bare.obs)
    assert labelled.meta["actions"] == "inverse_dynamics"
    assert f.rms_error([truth]).max() < 0.05 * np.abs(truth.action).max()
    some = f.rms_error([truth], frames=lambda o: o[:, 0] > 0)  # the frames kept: those with command vx > 0
    assert some.shape == (ACTION_DIM,) and not np.allclose(some, f.rms_error([truth]))
    assert f.label(truth) is truth  # an episode with actions keeps its own
    with pytest.raises(ValueError, match="no episode has an action"):
        InverseDynamics.fit([bare])


def test_training_on_inferred_actions_differs_is_recorded_and_the_default_keeps_old_hashes(tmp_path: Path):
    eps = toy_gait_episodes(6, 60, seed=1) + toy_gait_episodes(3, 60, seed=2, with_actions=False)
    data = write_dataset(tmp_path / "toy", eps, config={"generator": "toy_gait_episodes"})
    cfg = TrainConfig.tiny().replace(steps=6)
    assert "action_free_actions" not in to_dict(cfg)  # a field added after the shipped runs: old hashes hold
    inferred = train(cfg.replace(action_free_actions="inverse_dynamics"), [data], tmp_path / "i", progress=False)
    masked = train(cfg, [data], tmp_path / "m", progress=False)
    # the weights themselves (the files differ by their recorded config alone): the inferred actions are trained on
    a, b = load_file(inferred.checkpoint), load_file(masked.checkpoint)
    assert any(not torch.equal(a[k], b[k]) for k in a if k.startswith(("blocks.", "head.")))
    _, _, meta = load_checkpoint(inferred.checkpoint)
    assert meta["train_config"]["action_free_actions"] == "inverse_dynamics"
    _, _, plain = load_checkpoint(masked.checkpoint)
    assert "action_free_actions" not in plain["train_config"]


@pytest.mark.parametrize("layout", [{}, {"token_layout": "separate"},
                                    {"token_layout": "separate", "alignment": "nonaligned"}])
def test_inferred_actions_as_inputs_only_are_inputs_and_never_targets(layout):
    from ntp_lite.inverse_dynamics import action_targets
    from ntp_lite.model import ModelConfig, ModelError
    from ntp_lite.tokens import EpisodeWindows, Normalizer

    complete, bare = toy_gait_episodes(6, 60, seed=1), toy_gait_episodes(3, 60, seed=2, with_actions=False)
    f = InverseDynamics.fit(complete)
    shown = [f.label(e, targets=False) for e in bare]
    assert action_targets(complete + shown) == [True] * 6 + [False] * 3
    assert action_targets([f.label(e) for e in bare]) == [True] * 3
    mcfg = dataclasses.replace(ModelConfig.tiny(), **layout)
    norm = Normalizer.from_episodes(complete + bare)
    eps = complete + shown
    win = EpisodeWindows(eps, mcfg, norm, action_targets(eps))
    as_targets = EpisodeWindows(eps, mcfg, norm)  # the same actions, all of them targets
    last = len(win) - 1  # a window of the last (labelled) episode
    b, t = win.batch([last]), as_targets.batch([last])
    assert b.prev_has[0, -1] and torch.equal(b.prev_action, t.prev_action)  # the inferred action where [M] was
    n = mcfg.action_dim
    assert not b.loss_mask[..., -n:].any() and t.loss_mask[..., -n:].any()  # never an action target
    assert torch.equal(b.loss_mask[..., :-n], t.loss_mask[..., :-n])  # its states are targets as before
    first = win.batch(np.arange(8))  # complete episodes: flags all True change nothing
    plain = as_targets.batch(np.arange(8))
    assert all(torch.equal(getattr(first, k), getattr(plain, k)) for k in ("prev_action", "targets", "loss_mask"))
    with pytest.raises(ModelError, match="action_targets: 2 flags for 9 episodes"):
        EpisodeWindows(eps, mcfg, norm, [True, False])


def test_training_on_inferred_inputs_only_keeps_the_masked_runs_statistics(tmp_path: Path):
    complete, bare = toy_gait_episodes(6, 60, seed=1), toy_gait_episodes(3, 60, seed=2, with_actions=False)
    data = write_dataset(tmp_path / "toy", complete + bare, config={"generator": "toy_gait_episodes"})
    cfg = TrainConfig.tiny().replace(steps=6)
    runs = {m: train(cfg.replace(action_free_actions=m), [data], tmp_path / m, progress=False)
            for m in ("inverse_dynamics_inputs", "inverse_dynamics", "mask")}
    w = {m: load_file(r.checkpoint) for m, r in runs.items()}
    inputs = w["inverse_dynamics_inputs"]
    for other in ("inverse_dynamics", "mask"):
        assert any(not torch.equal(inputs[k], w[other][k]) for k in inputs if k.startswith(("blocks.", "head.")))
    stats = {m: load_checkpoint(r.checkpoint)[1] for m, r in runs.items()}  # the normalisers
    np.testing.assert_array_equal(stats["inverse_dynamics_inputs"].act_std, stats["mask"].act_std)
    assert not np.array_equal(stats["inverse_dynamics"].act_std, stats["mask"].act_std)
