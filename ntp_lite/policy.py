"""The trained transformer as a closed-loop policy, batched over many environments, with a KV cache.

Each control step the policy appends step ``t = (o_t, ā_t)`` (the real observation and its own previous action,
``[M]`` at an episode start), reads the predicted action ``a_t``, and discards the predicted observation
(paper §3, "Model inference").

The window and the cache. The model was trained on windows of at most K steps whose positions count from the
window start. Once a window is full and slides, every cached key/value changes (the positions shift and, in
layers above the first, the dropped step is no longer attended to), so a cache cannot simply be rolled. This
policy keeps the cache *exact*: its output at every step equals a full recompute of the window it holds
(``cache=False`` does that recompute, and the tests compare the two). While the window fills, each step appends
one step to the cache. When it is full, the window advances by ``stride`` steps: the kept ``K - stride`` steps
and the new one are recomputed in one pass into a fresh cache.

- ``stride=1`` (default) is the paper's sliding window: every action sees the last K steps; once full, each
  step costs one recompute of the window.
- ``stride=K//2`` sees between ``K/2 + 1`` and ``K`` steps (all lengths the model was trained on) and costs
  about two steps of compute per control step: faster, with a shorter average context.

For the nonaligned separate layout the action ``a_t`` is the model's output at the *next* observation token,
so the policy appends its own predicted ``ô_{t+1}`` for one extra pass and then forgets it; its window
therefore holds at most K - 1 real steps.

What a cached step does (at batch 1 the cost is per-operation overhead and weight reads, not arithmetic): the
z-scoring and the input BatchNorm are folded into one ``x * scale + shift``; each step's token embedding (which
does not depend on the window) is kept, so a recompute only adds positions; matrices are contiguous inference
copies (snapshotted at :meth:`StudentPolicy.reset`); the last layer runs past its keys and values for the last
token only; bookkeeping (window starts) lives on the host, so a step syncs only to return its actions.
Measured: ``python -m ntp_lite.benchmarks.policy`` (batch 1 and 35, one thread).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ntp_lite.checkpoint import CheckpointError, load_checkpoint
from ntp_lite.layout import mirror_action, mirror_obs
from ntp_lite.model import KVCache, ModelConfig, ModelError, NTPTransformer
from ntp_lite.tokens import Normalizer

#: the shipped default student: weights (with their config and normalisation inside) and what made and measured them
PRETRAINED_WEIGHTS = Path(__file__).resolve().parent / "weights" / "student_default.safetensors"
PRETRAINED_RECORD = PRETRAINED_WEIGHTS.with_suffix(".json")


class StudentPolicy:
    """``reset(n_envs)``, then ``act(obs (B, 49) float32) -> (B, 20) float32`` joint position targets [rad].

    The weights are snapshotted (contiguous inference copies) at every :meth:`reset`. At batch 1 a step is bound
    by per-operation overhead, and runs fastest with ``torch.set_num_threads(1)`` (the caller's choice).

    ``symmetric=True`` (opt-in; a DEPARTURE from the paper, which runs the model as it is): the policy runs the
    model on each episode and on its left-right mirror image (``ntp_lite.layout.mirror_obs``) as a second stream
    and executes the mean of the action and the mirrored mirror-stream action; both streams are fed that executed
    action (the mirror stream its mirror image), so the mirror stream's context is exactly the mirror of the real
    one. What the two streams disagree on cancels: a bias that breaks the symmetry (a sideways drift, a yaw-rate
    offset on a straight command). Twice the model compute. An equivariant policy cannot choose which foot steps
    first from a standing (symmetric) pose, and the mean of "left first" and "right first" falls (most protocol
    episodes of a mirror-trained student: research log, "Mirror symmetry"), so for the first K steps of an episode,
    until its window is full and the gait under way, it executes the model's own action and feeds the mirror stream
    its image.
    """

    def __init__(self, model: NTPTransformer, normalizer: Normalizer, device="cpu", stride: int = 1,
                 cache: bool = True, symmetric: bool = False):
        self.model = model.to(device).eval()
        self.cfg: ModelConfig = model.cfg
        self.normalizer = normalizer
        self.device = torch.device(device)
        self.speculative = self.cfg.alignment == "nonaligned"
        self.capacity = self.cfg.context - (1 if self.speculative else 0)  # real steps the window can hold
        if not 1 <= stride <= self.capacity:
            raise ModelError(f"policy stride: expected 1 <= stride <= {self.capacity}, got {stride}")
        self.stride, self.use_cache, self.symmetric = stride, cache, bool(symmetric)
        self._copies = 2 if self.symmetric else 1  # streams per env: itself (and its mirror image)
        f = lambda a: torch.as_tensor(a, device=self.device)  # noqa: E731
        self._o_mean, self._o_std = f(normalizer.obs_mean), f(normalizer.obs_std)
        self._a_mean, self._a_std = f(normalizer.act_mean), f(normalizer.act_std)
        self.n_envs = 0

    @classmethod
    def from_checkpoint(cls, path: str | Path, device="cpu", stride: int = 1, cache: bool = True,
                        symmetric: bool = False) -> StudentPolicy:
        model, normalizer, _ = load_checkpoint(path, device)
        return cls(model, normalizer, device=device, stride=stride, cache=cache, symmetric=symmetric)

    @classmethod
    def pretrained(cls, device="cpu", stride: int = 1, cache: bool = True, symmetric: bool = False) -> StudentPolicy:
        """The default student shipped inside the package (``data_cards/model_card.md``, "Shipped weights")."""
        return cls.from_checkpoint(pretrained_path(), device=device, stride=stride, cache=cache, symmetric=symmetric)


    # --- episode bookkeeping ----------------------------------------------------------------------------------
    @torch.inference_mode()
    def reset(self, n_envs: int) -> None:
        """Start ``n_envs`` fresh episodes."""
        self.n_envs = int(n_envs)
        cfg, B, dev, tps = self.cfg, self.n_envs * self._copies, self.device, self.cfg.tokens_per_step
        self.steps = np.zeros(self.n_envs, np.int64)  # steps since each env's episode started
        self.start = np.zeros(B, np.int64)  # first slot of each env's window (host-side bookkeeping)
        self.n_slots = 0  # slots filled (shared by all envs)
        self.last_action = torch.zeros(B, cfg.action_dim, device=dev)  # normalised a_{t-1}
        self.last_has = torch.zeros(B, dtype=torch.bool, device=dev)
        self._all_have = False
        self._ones = torch.ones(B, 1, dtype=torch.bool, device=dev)
        if self.use_cache:  # token embeddings (no positions) of the window's slots; they do not depend on it
            self.emb = torch.zeros(B, self.capacity * tps, cfg.d_model, device=dev)
            self.cache = KVCache.empty(self.model, B, self.capacity * tps + (1 if self.speculative else 0),
                                       device=dev)
            self._weights = self.model.inference_weights()
            # z-scoring and the input BatchNorm's running statistics folded into one x * scale + shift
            so, to = self.model.bn_obs.affine()
            self._o_scale = so / self._o_std
            self._o_shift = to - self._o_mean * self._o_scale
            self._a_scale, self._a_shift = self.model.bn_act.affine()
        else:  # the reference keeps the normalised inputs and recomputes the whole window with model.forward
            self.obs = torch.zeros(B, self.capacity, cfg.obs_dim, device=dev)
            self.prev_action = torch.zeros(B, self.capacity, cfg.action_dim, device=dev)
            self.prev_has = torch.zeros(B, self.capacity, dtype=torch.bool, device=dev)
            self.cache = None

    def reset_envs(self, mask) -> None:
        """Start new episodes in the envs where ``mask`` (B,) is true; the others carry on."""
        mask = np.asarray(mask, dtype=bool)
        self.steps = np.where(mask, 0, self.steps)
        mask = np.tile(mask, self._copies)  # the mirror streams start with their envs
        self.start = np.where(mask, self.n_slots, self.start)
        m = torch.as_tensor(mask, device=self.device)
        self.last_has = self.last_has & ~m
        self._all_have = self._all_have and not mask.any()
        self.last_action = torch.where(m[:, None], torch.zeros_like(self.last_action), self.last_action)

    def keep(self, mask) -> None:
        """Go on with only the envs where ``mask`` (n_envs,) is true (the others' episodes ended): later
        :meth:`act` calls take the kept envs' observations, in their order. Each kept env's window, cache and last
        action move with it."""
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (self.n_envs,):
            raise ModelError(f"policy.keep: expected a mask of shape ({self.n_envs},), got {mask.shape}")
        rows = np.tile(mask, self._copies)  # the mirror streams go with their envs
        r = torch.as_tensor(rows, device=self.device)
        self.n_envs = int(mask.sum())
        self.steps, self.start = self.steps[mask], self.start[rows]
        self.last_action, self.last_has, self._ones = self.last_action[r], self.last_has[r], self._ones[r]
        if self.cache is not None:
            self.emb = self.emb[r]
            self.cache.k, self.cache.v = [k[r] for k in self.cache.k], [v[r] for v in self.cache.v]
        else:
            self.obs, self.prev_action, self.prev_has = self.obs[r], self.prev_action[r], self.prev_has[r]

    @property
    def window_len(self) -> np.ndarray:
        """Steps each env's current window holds (after the last ``act``)."""
        return np.maximum(self.n_slots - self.start[:self.n_envs], 0)

    # --- stepping ---------------------------------------------------------------------------------------------
    @torch.inference_mode()
    def act(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        if self.n_envs == 0:
            self.reset(len(obs))
        if obs.shape != (self.n_envs, self.cfg.obs_dim):
            raise ModelError(f"policy.act: expected obs of shape ({self.n_envs}, {self.cfg.obs_dim}), "
                             f"got {obs.shape}")
        o = torch.from_numpy(obs).to(self.device)
        if self.symmetric:
            o = torch.cat([o, mirror_obs(o)])
        if self.n_slots == self.capacity:  # window full: advance by `stride` steps
            keep, s = self.capacity - self.stride, self.stride
            bufs = (self.emb,) if self.cache is not None else (self.obs, self.prev_action, self.prev_has)
            for buf in bufs:
                n = buf.shape[1] // self.capacity  # tokens (or 1 input) per slot
                buf[:, :keep * n] = buf[:, s * n:].clone()
            self.start = np.maximum(self.start - s, 0)
            self.n_slots = keep
            if self.cache is not None:
                self.cache.length = 0
        a = self._cached_action(o) if self.cache is not None else self._recompute_action(o)
        if not self._all_have:  # every env now has a previous action
            self.last_has, self._all_have = torch.ones_like(self.last_has), True
        action = torch.addcmul(self._a_mean, a, self._a_std)
        if self.symmetric:  # execute the mean of the two streams; each is fed the executed action (or its mirror)
            B = self.n_envs
            full = torch.as_tensor(self.steps >= self.capacity, device=self.device)[:, None]
            action = torch.where(full, 0.5 * (action[:B] + mirror_action(action[B:])), action[:B])
            self.feed(action)
        else:
            self.last_action = a
        self.steps += 1
        return action.cpu().numpy()

    def feed(self, action) -> None:
        """Make ``action`` ((n_envs, 20) joint targets [rad]) the previous action the next :meth:`act` sees, in
        place of the policy's own last output: the action that was executed (the symmetric policy's mean; its
        mirror stream gets the mirror image), or a recorded one (:func:`open_loop_errors`)."""
        a = torch.as_tensor(action, dtype=torch.float32, device=self.device)
        if a.shape != (self.n_envs, self.cfg.action_dim):
            raise ModelError(f"policy.feed: expected actions of shape ({self.n_envs}, {self.cfg.action_dim}), "
                             f"got {tuple(a.shape)}")
        if self.symmetric:
            a = torch.cat([a, mirror_action(a)])
        self.last_action = (a - self._a_mean) / self._a_std

    def _token_valid(self, n: int) -> torch.Tensor:
        """(B, n * tokens_per_step) bool: which tokens of the first ``n`` slots are real (not padding)."""
        slots = torch.arange(n, device=self.device)[None, :] >= torch.as_tensor(self.start, device=self.device)[:, None]
        return slots.repeat_interleave(self.cfg.tokens_per_step, dim=1)

    def _cached_action(self, obs: torch.Tensor) -> torch.Tensor:
        """Embed step t (raw obs (B, m)) into its slot, run the tokens not yet in the cache (one step, or the kept
        ones and the new one after a slide) and read a_t."""
        model, tps, m = self.model, self.cfg.tokens_per_step, self.cfg.obs_dim
        j = self.n_slots
        o = torch.addcmul(self._o_shift, obs, self._o_scale)[:, None]
        a = torch.addcmul(self._a_shift, self.last_action, self._a_scale)[:, None]
        x, _ = model.embed(o, a, None if self._all_have else self.last_has[:, None], self._ones, batchnormed=True)
        self.emb[:, j * tps:(j + 1) * tps] = x
        self.n_slots = j + 1
        lo, hi = self.cache.length, (j + 1) * tps  # tokens [lo, hi) are new to the cache
        T, padded = hi - lo, bool((self.start > 0).any())
        if padded:  # some env started its episode inside this window: per-env positions and masks
            token_valid = self._token_valid(j + 1)
            x = self.emb[:, lo:hi] + model.pos_emb(model.positions(token_valid)[:, lo:])
            attend, causal = model.attend_mask(token_valid, T), False
        else:  # every window starts at slot 0: positions lo..hi-1, causal (or, one new token, no) mask
            x = self.emb[:, lo:hi] + model.pos_emb.weight[lo:hi]
            attend = None if T == 1 or lo == 0 else model.attend_mask(self._ones.expand(-1, hi), T)
            causal = lo == 0 and T > 1
        # a window that is now full slides (and restarts its cache) next step: a recompute need not fill the cache
        keep = lo > 0 or self.speculative or self.n_slots < self.capacity
        pred = model.run_blocks(x, attend, self.cache if keep else None, causal=causal, last_only=True,
                                weights=self._weights)
        self.cache.length = hi
        if not self.speculative:
            return pred[:, -1, m:]
        # nonaligned: ô_{t+1} from the ā_t token, appended for one pass (not committed), predicts a_t
        x_hat = model.proj_obs(model.bn_obs(pred[:, -1:, :m], self._ones))
        attend = None  # one query over the cache: it sees everything but padding
        if padded:
            token_valid = torch.cat([token_valid, self._ones], dim=1)
            pos = model.pos_emb(model.positions(token_valid)[:, -1:])
            attend = model.attend_mask(token_valid, 1)
        else:
            pos = model.pos_emb.weight[hi:hi + 1]
        pred = model.run_blocks(x_hat + pos, attend, self.cache, last_only=True, weights=self._weights)
        return pred[:, -1, m:]

    def _recompute_action(self, obs: torch.Tensor) -> torch.Tensor:
        """The reference: a full forward pass over the window (no cache)."""
        o = (obs - self._o_mean) / self._o_std
        j = self.n_slots
        self.obs[:, j], self.prev_action[:, j], self.prev_has[:, j] = o, self.last_action, self.last_has
        n, m = j + 1, self.cfg.obs_dim
        self.n_slots = n
        obs, prev_action, prev_has = self.obs[:, :n], self.prev_action[:, :n], self.prev_has[:, :n]
        valid = torch.arange(n, device=self.device)[None, :] >= torch.as_tensor(self.start, device=self.device)[:, None]
        if not self.speculative:
            pred, _ = self.model(obs, prev_action, prev_has, valid)
            return pred[:, -1, m:]
        pred, _ = self.model(obs, prev_action, prev_has, valid)
        o_hat = pred[:, -1:, :m]  # the ā_t token's output: ô_{t+1}
        ones = torch.ones_like(valid[:, -1:])
        pred, _ = self.model(torch.cat([obs, o_hat], 1), torch.cat([prev_action, prev_action[:, -1:]], 1),
                             torch.cat([prev_has, ones], 1), torch.cat([valid, ones], 1))
        return pred[:, -2, m:]  # output of the appended observation token


def open_loop_errors(policy: StudentPolicy, obs: np.ndarray, actions: np.ndarray, feed: str = "own") -> np.ndarray:
    """(T,) RMS action error [rad] per step of a student replaying a recorded episode's observations.

    ``feed="own"``: the previous-action token is the student's own last action, as in closed loop, so its errors
    feed back into its inputs; ``feed="recorded"``: it is the recorded action (teacher forcing), as in training.
    The gap between the two curves is how much the student's errors compound through its action tokens alone
    (the states stay the recorded ones).
    """
    if feed not in ("own", "recorded"):
        raise ModelError(f"open_loop_errors: feed must be 'own' or 'recorded', got {feed!r}")
    obs, actions = np.asarray(obs, np.float32), np.asarray(actions, np.float32)
    policy.reset(1)
    err = np.empty(len(obs))
    for t in range(len(obs)):
        a = policy.act(obs[t:t + 1])[0]
        err[t] = float(np.sqrt(np.mean((a - actions[t]) ** 2)))
        if feed == "recorded":
            policy.feed(actions[t:t + 1])
    return err


# --- the shipped default student ---------------------------------------------------------------------------------


def pretrained_path() -> Path:
    """Path of the shipped default student's weights; a clear error when they are missing."""
    if not PRETRAINED_WEIGHTS.is_file():
        raise CheckpointError(f"{PRETRAINED_WEIGHTS}: the shipped default student is missing; regenerate it with "
                              "the `regenerate` command in data_cards/model_card.md (`make reproduce`, then "
                              "`python -m ntp_lite ship --results runs/default/results.json`)")
    return PRETRAINED_WEIGHTS
