"""Windows, tokens, targets and loss masks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ntp_lite.model import ModelConfig, ModelError
from ntp_lite.tokens import EpisodeWindows, Normalizer, TokenError, split_prediction, toy_gait_episodes

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def episodes():
    return toy_gait_episodes(2, 30, seed=3) + toy_gait_episodes(1, 20, seed=4, with_actions=False)


def _windows(episodes, **changes):
    cfg = ModelConfig.tiny().replace(**changes)
    norm = Normalizer.from_episodes(episodes)
    return cfg, norm, EpisodeWindows(episodes, cfg, norm)


def test_one_window_per_step_with_a_next_observation(episodes):
    _, _, w = _windows(episodes)
    assert len(w) == sum(len(e.obs) - 1 for e in episodes)


def test_window_at_episode_start_is_left_padded_and_masked(episodes):
    cfg, norm, w = _windows(episodes)
    K, m = cfg.context, cfg.obs_dim
    b = w.batch(np.array([0, 2]))  # windows ending at steps 0 and 2 of episode 0
    e = episodes[0]
    assert b.valid[0].tolist() == [False] * (K - 1) + [True]
    assert b.valid[1].tolist() == [False] * (K - 3) + [True] * 3
    # the first step of an episode has no previous action: the model will see [M]
    assert not b.prev_has[1, K - 3] and bool(b.prev_has[1, K - 2]) and bool(b.prev_has[1, K - 1])
    torch.testing.assert_close(b.prev_action[1, K - 1], torch.from_numpy(norm.norm_action(e.action[1])))
    torch.testing.assert_close(b.obs[1, K - 1], torch.from_numpy(norm.norm_obs(e.obs[2])))
    # aligned concat targets: [o_{t+1}, a_t]
    torch.testing.assert_close(b.targets[1, K - 1, :m], torch.from_numpy(norm.norm_obs(e.obs[3])))
    torch.testing.assert_close(b.targets[1, K - 1, m:], torch.from_numpy(norm.norm_action(e.action[2])))
    assert not b.loss_mask[~b.valid].any(), "padding is scored"
    assert (b.obs[~b.valid] == 0).all()


def test_windows_never_cross_episodes(episodes):
    cfg, _, w = _windows(episodes)
    first_of_ep1 = len(episodes[0].obs) - 1  # window index of step 0 of episode 1
    b = w.batch(np.array([first_of_ep1]))
    assert b.valid[0].sum() == 1 and not b.prev_has[0].any()


def test_action_free_episodes_see_mask_tokens_and_score_no_actions(episodes):
    cfg, _, w = _windows(episodes)
    m = cfg.obs_dim
    idx = np.flatnonzero(w.task[w.ends] == 2)  # mocap
    b = w.batch(idx)
    assert not b.prev_has.any()
    assert not b.loss_mask[..., m:].any()
    assert b.loss_mask[..., :m][b.valid].all()


@pytest.mark.parametrize("layout,alignment", [("separate", "aligned"), ("separate", "nonaligned")])
def test_separate_tokens_targets(episodes, layout, alignment):
    cfg, norm, w = _windows(episodes, token_layout=layout, alignment=alignment)
    K, m = cfg.context, cfg.obs_dim
    cb = _windows(episodes)[2].batch(np.arange(40))
    b = w.batch(np.arange(40))
    assert b.targets.shape == (40, 2 * K, m + cfg.action_dim)
    if alignment == "aligned":  # o_t -> o_{t+1}; ā_t -> a_t: the concat targets, split over two tokens
        torch.testing.assert_close(b.targets[:, 0::2, :m], cb.targets[..., :m])
        torch.testing.assert_close(b.targets[:, 1::2, m:], cb.targets[..., m:])
        assert torch.equal(b.loss_mask[:, 0::2, :m], cb.loss_mask[..., :m])
        assert torch.equal(b.loss_mask[:, 1::2, m:], cb.loss_mask[..., m:])
        assert not b.loss_mask[:, 0::2, m:].any() and not b.loss_mask[:, 1::2, :m].any()
    else:  # next token: o_t -> ā_t (= a_{t-1}); ā_t -> o_{t+1}
        torch.testing.assert_close(b.targets[:, 0::2, m:], b.prev_action)
        assert torch.equal(b.loss_mask[:, 0::2, m:].all(-1), b.prev_has)
        torch.testing.assert_close(b.targets[:, 1::2, :m], cb.targets[..., :m])


def test_action_only_loss_drops_the_state_targets(episodes):
    cfg, _, w = _windows(episodes, loss="action_only")
    b = w.batch(np.arange(20))
    assert not b.loss_mask[..., :cfg.obs_dim].any() and b.loss_mask[..., cfg.obs_dim:].any()
    b = _windows(episodes)[2].batch(np.arange(20), predict_actions=False)  # staged pre-training
    assert b.loss_mask[..., :cfg.obs_dim].any() and not b.loss_mask[..., cfg.obs_dim:].any()


def test_split_prediction_inverts_the_layout(episodes):
    for layout, alignment in [("concat", "aligned"), ("separate", "aligned"), ("separate", "nonaligned")]:
        cfg, _, w = _windows(episodes, token_layout=layout, alignment=alignment)
        b = w.batch(np.arange(10))
        next_obs, act = split_prediction(b.targets, cfg)
        torch.testing.assert_close(next_obs, _windows(episodes)[2].batch(np.arange(10)).targets[..., :cfg.obs_dim])
        if alignment == "nonaligned":
            torch.testing.assert_close(act, b.prev_action)


def test_normalizer_uses_action_frames_only_and_round_trips(episodes):
    norm = Normalizer.from_episodes(episodes)
    acts = np.concatenate([e.action for e in episodes if e.has_action.all()])
    np.testing.assert_allclose(norm.act_mean, acts.mean(0), rtol=1e-5, atol=1e-6)
    back = Normalizer.from_json(norm.to_json())
    for k in ("obs_mean", "obs_std", "act_mean", "act_std"):
        np.testing.assert_array_equal(getattr(back, k), getattr(norm, k))
    assert (norm.obs_std >= 1e-2).all()  # constant features (gravity x, lateral command) are floored


def test_bad_shapes_and_stats_are_clear_errors(episodes):
    cfg = ModelConfig.tiny()
    norm = Normalizer.from_episodes(episodes)
    bad = episodes[0]._replace(obs=episodes[0].obs[:, :48])
    with pytest.raises(TokenError, match=r"episode 1 .*obs has shape \(30, 48\)"):
        EpisodeWindows([episodes[1], bad], cfg, norm)
    with pytest.raises(ModelError, match="do not match"):
        EpisodeWindows(episodes, cfg.replace(obs_dim=48), norm)
    with pytest.raises(TokenError, match="observation.state"):
        Normalizer.from_stats({"action": {"mean": [0.0], "std": [1.0]}})
    with pytest.raises(TokenError, match="no episode has actions"):
        Normalizer.from_episodes(episodes[2:])
