"""How a trajectory becomes tokens, targets and loss masks (paper §3; notebook 04).

A step ``t`` is the pair ``(o_t, ā_t)`` with ``ā_t = a_{t-1}``, the action sent *before* ``o_t`` was observed
(the paper's ``a_t``). Written this way, every target lies in the future of its input, and at run time the policy
knows all of step ``t`` (the real observation and its own last action) when it must produce ``a_t``.

What predicts what (``m`` = 49 observation values, ``n`` = 20 action values, ``[M]`` = learned mask token):

    concat, aligned (default)   token t = [o_t, ā_t]      ->  [o_{t+1}, a_t]      (= token t+1)
    separate, aligned           token 2t   = o_t          ->  o_{t+1}
                                token 2t+1 = ā_t          ->  a_t                  (= ā_{t+1})
    separate, nonaligned        token 2t   = o_t          ->  ā_t = a_{t-1}        (the next token, whatever it is)
                                token 2t+1 = ā_t          ->  o_{t+1}

Where an action is missing (an action-free episode, or the step before the episode began) the model sees
``[M]`` instead of ``ā_t``, and the loss mask removes that action from the targets. A window ending at step
``t`` holds steps ``t-K+1 .. t``; before the episode start it is left-padded (``valid`` False) and padding is
neither attended to nor scored. Windows end at every step that has a next observation (``t <= T-2``).
All values are z-scored with the training set's statistics (:class:`Normalizer`).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ntp_lite.config import NtpLiteError
from ntp_lite.dataset import Episode, compute_stats
from ntp_lite.layout import ACTION_DIM, DT, OBS_FIELDS, TASKS
from ntp_lite.model import ModelConfig, ModelError, masked_sq

STD_FLOOR = 1e-2  # a feature constant in the training data (e.g. a lateral command of 0) is not blown up


class TokenError(NtpLiteError, ValueError):
    """Episodes or statistics do not fit the token layout; the message names the episode/field."""


@dataclass(frozen=True)
class Normalizer:
    """Per-feature z-scoring of observations and actions, from the training set's statistics."""

    obs_mean: np.ndarray
    obs_std: np.ndarray
    act_mean: np.ndarray
    act_std: np.ndarray

    @classmethod
    def from_stats(cls, stats) -> Normalizer:
        """From ``meta/stats.json``-style statistics: ``{"observation.state": {"mean", "std"}, "action": {...}}``."""
        if isinstance(stats, Normalizer):
            return stats
        try:
            o, a = stats["observation.state"], stats["action"]
            arrs = [np.asarray(x, dtype=np.float64) for x in (o["mean"], o["std"], a["mean"], a["std"])]
        except (KeyError, TypeError) as e:
            raise TokenError(f"stats: expected 'observation.state' and 'action' entries with 'mean' and 'std' "
                             f"({e!r})") from None
        om, os_, am, as_ = arrs
        if om.shape != os_.shape or am.shape != as_.shape or om.ndim != 1 or am.ndim != 1:
            raise TokenError(f"stats: mean/std shapes disagree: obs {om.shape}/{os_.shape}, action "
                             f"{am.shape}/{as_.shape}")
        if not all(np.isfinite(x).all() for x in arrs):
            raise TokenError("stats: non-finite mean or std")
        f32 = np.float32
        return cls(om.astype(f32), np.maximum(os_, STD_FLOOR).astype(f32),
                   am.astype(f32), np.maximum(as_, STD_FLOOR).astype(f32))

    @classmethod
    def from_episodes(cls, episodes: Sequence) -> Normalizer:
        """Statistics of these episodes (actions only over frames that have them)."""
        if not episodes:
            raise TokenError("stats: no episodes to compute statistics from")
        has = np.concatenate([np.asarray(e.has_action, bool) for e in episodes])
        if not has.any():
            raise TokenError("stats: no episode has actions; action statistics need at least one complete episode")
        return cls.from_stats(compute_stats(np.concatenate([e.obs for e in episodes]),
                                            np.concatenate([e.action for e in episodes]), has))

    @property
    def obs_dim(self) -> int:
        return len(self.obs_mean)

    @property
    def action_dim(self) -> int:
        return len(self.act_mean)

    def to_json(self) -> str:
        return json.dumps({"observation.state": {"mean": self.obs_mean.tolist(), "std": self.obs_std.tolist()},
                           "action": {"mean": self.act_mean.tolist(), "std": self.act_std.tolist()}})

    @classmethod
    def from_json(cls, text: str) -> Normalizer:
        return cls.from_stats(json.loads(text))

    def norm_obs(self, x):
        return (x - self.obs_mean) / self.obs_std

    def norm_action(self, x):
        return (x - self.act_mean) / self.act_std

    def denorm_action(self, x):
        return x * self.act_std + self.act_mean


@dataclass
class Batch:
    """One batch of windows. B windows of K steps; L = K (concat) or 2K (separate) tokens."""

    obs: torch.Tensor  # (B, K, m) normalised o_t (0 on padding)
    prev_action: torch.Tensor  # (B, K, n) normalised ā_t = a_{t-1} (0 where missing; the model puts [M] there)
    prev_has: torch.Tensor  # (B, K) bool: ā_t is given (recorded or inferred), else [M]
    valid: torch.Tensor  # (B, K) bool: False = left padding before the episode start
    targets: torch.Tensor  # (B, L, m+n) what each token's output should be
    loss_mask: torch.Tensor  # (B, L, m+n) bool: which target elements are scored
    task_index: torch.Tensor  # (B,) long: source of each window
    weight: torch.Tensor  # (B,) float: each window's weight in the training loss (1 unless the run sets one)

    def to(self, device) -> Batch:
        return Batch(**{k: v.to(device) for k, v in self.__dict__.items()})

    def inputs(self) -> tuple:
        return self.obs, self.prev_action, self.prev_has, self.valid


def _check_episode(i: int, e, m: int, n: int) -> int:
    obs, act, has = np.asarray(e.obs), np.asarray(e.action), np.asarray(e.has_action)
    T = obs.shape[0] if obs.ndim == 2 else -1
    if obs.ndim != 2 or obs.shape[1] != m:
        raise TokenError(f"episode {i} ({getattr(e, 'task', '?')}): obs has shape {obs.shape}, expected (T, {m})")
    if act.shape != (T, n):
        raise TokenError(f"episode {i} ({getattr(e, 'task', '?')}): action has shape {act.shape}, "
                         f"expected ({T}, {n})")
    if has.shape != (T,):
        raise TokenError(f"episode {i}: has_action has shape {has.shape}, expected ({T},)")
    if not (np.isfinite(obs).all() and np.isfinite(act).all()):
        raise TokenError(f"episode {i} ({getattr(e, 'task', '?')}): non-finite obs or action values")
    return T


class EpisodeWindows:
    """Every training window over a list of episodes, normalised once, batched by index.

    ``len(w)`` windows; ``w.batch(idx)`` builds a :class:`Batch` for window indices ``idx`` with pure array
    indexing (no Python loop over windows)."""

    def __init__(self, episodes: Sequence, cfg: ModelConfig, normalizer: Normalizer,
                 action_targets: Sequence[bool] | None = None, observation_only_weight: float = 1.0):
        """``action_targets`` (per episode; None: all True): False keeps an episode's actions as previous-action
        inputs but out of the loss (inferred actions shown, never imitated). ``observation_only_weight``: the
        training-loss weight of the windows of episodes with no action target (1 for the others)."""
        m, n = cfg.obs_dim, cfg.action_dim
        if normalizer.obs_dim != m or normalizer.action_dim != n:
            raise ModelError(f"statistics: dims ({normalizer.obs_dim}, {normalizer.action_dim}) do not match the "
                             f"model's observation/action dims ({m}, {n})")
        lengths = [_check_episode(i, e, m, n) for i, e in enumerate(episodes)]
        self.cfg, self.normalizer = cfg, normalizer
        if episodes:
            self.obs = normalizer.norm_obs(np.concatenate([e.obs for e in episodes]).astype(np.float32))
            has = np.concatenate([np.asarray(e.has_action, bool) for e in episodes])
            act = normalizer.norm_action(np.concatenate([e.action for e in episodes]).astype(np.float32))
        else:
            self.obs, has, act = np.zeros((0, m), np.float32), np.zeros(0, bool), np.zeros((0, n), np.float32)
        self.action = np.where(has[:, None], act, 0.0).astype(np.float32)
        self.has = has  # per step: an action is there (a previous-action input, real or inferred)
        # per step: that action is a loss target (not an inputs-only label)
        if action_targets is None:
            self.target = has
        else:
            if len(action_targets) != len(episodes):
                raise ModelError(f"action_targets: {len(action_targets)} flags for {len(episodes)} episodes")
            self.target = has & np.repeat(np.asarray(action_targets, bool), lengths)
        self.local = np.concatenate([np.arange(T) for T in lengths]) if lengths else np.zeros(0, np.int64)
        task_of = {t: i for i, t in enumerate(TASKS)}
        per_episode = [np.full(T, task_of.get(str(e.task), -1)) for T, e in zip(lengths, episodes, strict=True)]
        self.task = np.concatenate(per_episode) if lengths else np.zeros(0, np.int64)
        self.episode_lengths = lengths
        # per step: the weight of its episode's windows in the loss (an episode with an action target weighs 1)
        ends = np.cumsum(lengths, dtype=np.int64)
        weights = [1.0 if self.target[b - T:b].any() else observation_only_weight
                   for T, b in zip(lengths, ends, strict=True)]
        self.weight = np.repeat(np.asarray(weights, np.float32), lengths)
        # a window may end at any step with a next observation: local index <= T - 2
        last = np.concatenate([np.arange(T) == T - 1 for T in lengths]) if lengths else np.zeros(0, bool)
        self.ends = np.flatnonzero(~last)

    def __len__(self) -> int:
        return len(self.ends)

    def batch(self, idx, predict_obs: bool = True, predict_actions: bool = True) -> Batch:
        """Windows ``idx`` (B,) as a Batch. ``predict_obs/predict_actions`` False drop that modality from the
        loss mask (staged pre-training uses ``predict_actions=False``; the loss variant is applied on top)."""
        cfg = self.cfg
        K, m, n = cfg.context, cfg.obs_dim, cfg.action_dim
        g = self.ends[np.asarray(idx)]
        s = g[:, None] + np.arange(K)[None, :] - (K - 1)  # (B, K) global step index of each slot
        local = self.local[g][:, None] + np.arange(K)[None, :] - (K - 1)
        valid = local >= 0
        sc = np.where(valid, s, 0)
        prev_ok = valid & (local >= 1)
        sp = np.where(prev_ok, s - 1, 0)
        obs = np.where(valid[..., None], self.obs[sc], 0.0)
        prev_has = prev_ok & self.has[sp]
        prev_action = np.where(prev_has[..., None], self.action[sp], 0.0)
        next_obs = np.where(valid[..., None], self.obs[np.where(valid, s + 1, 0)], 0.0)  # o_{t+1}
        act = np.where(valid[..., None], self.action[sc], 0.0)  # a_t
        has_now = valid & self.target[sc]  # a_t is a loss target
        want_o = predict_obs and cfg.loss == "state_action"
        B = len(g)
        if cfg.token_layout == "concat":
            targets = np.concatenate([next_obs, act], axis=-1)
            mask = np.concatenate([np.repeat((valid & want_o)[..., None], m, -1),
                                   np.repeat((has_now & predict_actions)[..., None], n, -1)], axis=-1)
        else:
            t_o = np.zeros((B, K, m + n), np.float32)  # output of the o_t token
            t_a = np.zeros((B, K, m + n), np.float32)  # output of the ā_t token
            m_o = np.zeros((B, K, m + n), bool)
            m_a = np.zeros((B, K, m + n), bool)
            if cfg.alignment == "aligned":
                t_o[..., :m], m_o[..., :m] = next_obs, (valid & want_o)[..., None]
                t_a[..., m:], m_a[..., m:] = act, (has_now & predict_actions)[..., None]
            else:
                t_o[..., m:], m_o[..., m:] = prev_action, (prev_has & self.target[sp] & predict_actions)[..., None]
                t_a[..., :m], m_a[..., :m] = next_obs, (valid & want_o)[..., None]
            targets = np.stack([t_o, t_a], axis=2).reshape(B, 2 * K, m + n)
            mask = np.stack([m_o, m_a], axis=2).reshape(B, 2 * K, m + n)
        f = torch.from_numpy
        return Batch(obs=f(obs.astype(np.float32)), prev_action=f(prev_action.astype(np.float32)),
                     prev_has=f(prev_has), valid=f(valid), targets=f(targets.astype(np.float32)),
                     loss_mask=f(mask), task_index=f(self.task[g].astype(np.int64)), weight=f(self.weight[g]))


def split_prediction(pred: torch.Tensor, cfg: ModelConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-step predictions out of the token outputs ``pred`` (B, L, m+n).

    Returns ``(next_obs (B, K, m), action (B, K, n))``: for each step t the predicted ``o_{t+1}`` and the
    predicted action. For aligned layouts ``action[:, t]`` is ``a_t``; for the nonaligned one it is ``a_{t-1}``
    (what the ``o_t`` token predicts)."""
    m = cfg.obs_dim
    if cfg.token_layout == "concat":
        return pred[..., :m], pred[..., m:]
    if cfg.alignment == "aligned":
        return pred[:, 0::2, :m], pred[:, 1::2, m:]
    return pred[:, 1::2, :m], pred[:, 0::2, m:]


def prediction_errors(pred: torch.Tensor, batch: Batch, cfg: ModelConfig,
                      scale: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Sums for the paper's prediction error: squared errors and counts per modality over the loss mask.
    ``scale`` (m+n,): multiplies each feature's squared error (a change of units)."""
    m = cfg.obs_dim
    sq = masked_sq(pred, batch.targets, batch.loss_mask)
    if scale is not None:
        sq = sq * scale
    mask = batch.loss_mask
    return {"state_sq": sq[..., :m].sum(), "state_n": mask[..., :m].sum(),
            "action_sq": sq[..., m:].sum(), "action_n": mask[..., m:].sum()}


def toy_gait_episodes(n: int, T: int = 120, seed: int = 0, with_actions: bool = True,
                      task: str | None = None) -> list[Episode]:
    """Tiny synthetic "gait" episodes with the kit's shapes, for tests and notebooks (no simulator needed).

    Each episode walks a phase ``phi_t = phi_0 + omega t`` (omega set by the commanded speed). Joint positions are
    sinusoids of the phase, joint velocities their derivatives, and the action is the joint position a quarter
    step ahead plus a command-dependent offset: a function of the observation history a model can learn.
    ``with_actions=False`` gives action-free episodes (task ``mocap``, action zeros, ``has_action`` False)."""
    rng = np.random.default_rng(seed)
    task = task or ("teacher" if with_actions else "mocap")
    amp = rng.uniform(0.1, 0.5, ACTION_DIM)
    offset = rng.uniform(-np.pi, np.pi, ACTION_DIM)
    episodes = []
    dt = DT
    for i in range(n):
        vx, yaw = rng.uniform(0.35, 0.7), rng.uniform(-0.4, 0.4)
        omega = 2 * np.pi * (1.2 + vx)  # [rad/s] gait phase rate grows with speed
        phi = rng.uniform(0, 2 * np.pi) + omega * dt * np.arange(T + 1)
        q = amp * vx * np.sin(phi[:, None] + offset)  # (T+1, 20)
        qd = amp * vx * omega * np.cos(phi[:, None] + offset)
        obs = np.zeros((T, 49), np.float32)
        obs[:, 0], obs[:, 2] = vx, yaw
        obs[:, 3:6] = 0.05 * np.stack([np.sin(phi[:T]), np.cos(phi[:T]), np.full(T, yaw)], 1)
        obs[:, 8] = -1.0
        obs[:, OBS_FIELDS["joint_pos"]], obs[:, OBS_FIELDS["joint_vel"]] = q[:T], qd[:T]
        obs += rng.normal(0, 1e-3, obs.shape).astype(np.float32)
        ahead = amp * vx * np.sin(phi[:T, None] + omega * dt / 4 + offset) + 0.1 * yaw
        action = ahead.astype(np.float32) if with_actions else np.zeros((T, ACTION_DIM), np.float32)
        episodes.append(Episode(obs, action, np.full(T, with_actions), task, {"seed": int(seed * 1000 + i)}))
    return episodes
