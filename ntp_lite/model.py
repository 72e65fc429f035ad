"""The causal transformer that models sensorimotor trajectories by next-token prediction (paper §3).

One readable file in the spirit of nanoGPT. A step ``t`` of a trajectory is the pair ``(o_t, ā_t)``: the observation
and the action that was sent just *before* it (``ā_t = a_{t-1}``; paper eq. 4 writes it ``a_t``). When ``ā_t`` is
missing (action-free data, or the first step of an episode) the learned mask token ``[M] ∈ R^n`` takes its place.

    input  BatchNorm(o), BatchNorm(ā)  ->  [M] where ā is missing
    tokens concat:   one token per step   h0_t = W [o_t, ā_t] + p_t            (paper eqs. 4-5)
           separate: two tokens per step  h0_{2t} = W_o o_t + p_{2t},  h0_{2t+1} = W_a ā_t + p_{2t+1}
    blocks pre-LayerNorm, causal multi-head self-attention + ReLU MLP            (paper eqs. 6-8)
    output a linear projection to m + n values per token                         (paper eqs. 9-11)
           (or, opt-in, to m + n distributions over bins: ``ModelConfig.head = "binned"``)

Which output predicts what is the business of :mod:`ntp_lite.tokens`; the model just maps tokens to predictions,
and its loss is the masked mean squared error of paper eq. 3.

Padding: windows at an episode start are left-padded (``valid`` False). Padded tokens are never attended to, and
positions are counted from the first valid token, so a padded window gives exactly the outputs of the shorter,
unpadded one; this is what lets the policy's KV cache start every episode at position 0.

Speed: one function, :func:`block`, computes a block for training, for a full forward pass and for the policy's
cached steps (so there is one code path to test). At the policy's batch sizes the cost is per-operation overhead
and weight reads, not arithmetic: matrices are applied as ``x @ W`` with ``W`` laid out (in, out), which the policy
passes as contiguous copies (:meth:`NTPTransformer.inference_weights`, up to 2x faster on a few rows than the
transposed parameters), and ``last_only`` runs the last layer past its keys and values for the last token only.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from ntp_lite.config import ConfigError, NtpLiteError, Presets, param
from ntp_lite.layout import ACTION_DIM, OBS_DIM  # m, n

TOKEN_LAYOUTS = ("concat", "separate")
ALIGNMENTS = ("aligned", "nonaligned")
LOSSES = ("state_action", "action_only")
HEADS = ("regression", "binned")
#: the paper's three model sizes (§5, "Model size"): name -> (d_model, n_head, n_layer)
SIZES: dict[str, tuple[int, int, int]] = {"small": (144, 3, 4), "medium": (192, 4, 4), "large": (384, 12, 6)}
PAPER_PARAMS = {"small": "1M", "medium": "2M", "large": "8M"}


class ModelError(NtpLiteError, ValueError):
    """Model inputs do not fit the model (wrong dimensions, wrong checkpoint); the message says what and where."""


@dataclass(frozen=True)
class ModelConfig(Presets):
    """Architecture and modelling variant. Every field is part of the checkpoint."""

    obs_dim: int = param(OBS_DIM, ge=1, integer=True)  # m
    action_dim: int = param(ACTION_DIM, ge=1, integer=True)  # n
    # embedding width; with n_head sets the compute per token (~12 d^2 params per layer)
    d_model: int = param(192, ge=1, integer=True)
    n_layer: int = param(4, ge=1, integer=True)
    n_head: int = param(4, ge=1, integer=True)  # d_model must divide into heads
    # K: steps per window (16 in the paper; 32 and 48 in its context study)
    context: int = param(16, ge=1, integer=True)
    mlp_ratio: int = param(4, ge=1, integer=True)  # hidden width of the ReLU MLP, in units of d_model
    dropout: float = param(0.0, ge=0, lt=1)  # the paper's small models train well without it
    # "concat": one token per step (paper default); "separate": two, twice as long
    token_layout: str = param("concat", choices=TOKEN_LAYOUTS)
    # "aligned": predict the next token of the same modality; "nonaligned": next token
    alignment: str = param("aligned", choices=ALIGNMENTS)
    # "state_action" (paper) or "action_only" (behaviour cloning baseline)
    loss: str = param("state_action", choices=LOSSES)
    bn_momentum: float = param(0.1, gt=0, le=1)  # input BatchNorm running-statistics momentum
    # the output: "regression" (paper eqs. 9-11, squared error) or "binned", the alternative the paper names and does
    # not try: each predicted value a distribution over ``bins`` bins spread evenly over ±``bin_range`` (normalised
    # units: targets are z-scored), trained by cross-entropy against the target's two neighbouring bins ("two-hot",
    # so the expected value recovers the target exactly) and read out as that expected value
    head: str = param("regression", choices=HEADS, added=True)
    bins: int = param(51, ge=2, integer=True, added=True)
    bin_range: float = param(4.0, gt=0, added=True)

    def _cross_checks(self) -> None:
        if self.d_model % self.n_head:
            raise ConfigError(f"ModelConfig.d_model: {self.d_model} is not divisible by n_head={self.n_head}")
        if self.alignment == "nonaligned" and self.token_layout != "separate":
            raise ConfigError("ModelConfig.alignment: 'nonaligned' needs token_layout='separate' (with one "
                              "token per step the next token is always the same modality)")
        if self.alignment == "nonaligned" and self.context < 2:
            raise ConfigError(f"ModelConfig.context: nonaligned prediction needs context >= 2, got {self.context}")

    # presets ---------------------------------------------------------------------------------------------------
    @classmethod
    def default(cls) -> ModelConfig:
        """The paper's model (d 192, 4 layers, 4 heads, concatenated aligned tokens) with context 32, not 16.

        Departure from the paper's default, within its own context study (16 / 32 / 48, longer is better): on the
        kit's data a K = 16 student fell far more often than a K = 32 one (docs/research_log.md, "The student walks:
        the lever table"). ``paper()`` keeps 16."""
        return cls(context=32)

    @classmethod
    def tiny(cls) -> ModelConfig:
        """About 30 thousand parameters: for tests and notebooks under ``NTP_LITE_TINY=1``."""
        return cls(d_model=32, n_layer=2, n_head=2, context=8)

    @classmethod
    def sized(cls, size: str, **overrides) -> ModelConfig:
        """One of the paper's sizes, ``small`` / ``medium`` / ``large`` (paper: 1M / 2M / 8M parameters)."""
        if size not in SIZES:
            raise ConfigError(f"ModelConfig size: unknown size {size!r}; expected one of {tuple(SIZES)}")
        d, h, l = SIZES[size]
        return cls(**{"d_model": d, "n_head": h, "n_layer": l, **overrides})

    def replace(self, **changes) -> ModelConfig:
        return dataclasses.replace(self, **changes)

    # derived ---------------------------------------------------------------------------------------------------
    @property
    def tokens_per_step(self) -> int:
        return 1 if self.token_layout == "concat" else 2

    @property
    def n_positions(self) -> int:
        return self.context * self.tokens_per_step

    @property
    def token_dim(self) -> int:
        return self.obs_dim + self.action_dim

    @property
    def head_width(self) -> int:
        """Outputs per value: 1 (regression) or ``bins`` logits (binned)."""
        return self.bins if self.head == "binned" else 1


# ---------------------------------------------------------------------------------------------------------------
class MaskedBatchNorm(nn.Module):
    """BatchNorm over the feature axis that takes its batch statistics from selected rows only.

    Padding and missing actions must not move the statistics, so ``mask`` picks the rows that are real data.
    Under ``torch.distributed`` the sums are all-reduced (a synchronised BatchNorm), so a data-parallel run
    normalises exactly as one process with the whole batch would.
    """

    def __init__(self, n: int, momentum: float = 0.1, eps: float = 1e-5):
        super().__init__()
        self.momentum, self.eps = momentum, eps
        self.weight = nn.Parameter(torch.ones(n))
        self.bias = nn.Parameter(torch.zeros(n))
        self.register_buffer("running_mean", torch.zeros(n))
        self.register_buffer("running_var", torch.ones(n))

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:  # x (..., n), mask (...) bool
        if self.training:
            w = mask.to(x.dtype).unsqueeze(-1)
            sums = torch.cat([(x * w).flatten(0, -2).sum(0), (x * x * w).flatten(0, -2).sum(0), w.sum().view(1)])
            if torch.distributed.is_available() and torch.distributed.is_initialized():
                sums = sums.detach().clone()  # inputs are data (no gradient flows into the statistics)
                torch.distributed.all_reduce(sums)
            n = x.shape[-1]
            count = float(sums[-1].item())
            if count >= 2:
                mean = sums[:n] / count
                var = (sums[n:2 * n] / count - mean * mean).clamp_min(0.0)
                with torch.no_grad():
                    unbiased = var * (count / (count - 1))
                    self.running_mean.lerp_(mean.detach(), self.momentum)
                    self.running_var.lerp_(unbiased.detach(), self.momentum)
                return (x - mean) * torch.rsqrt(var + self.eps) * self.weight + self.bias
        # running statistics: one fused op (x - mean) / sqrt(var + eps) * weight + bias
        return F.batch_norm(x.reshape(-1, x.shape[-1]), self.running_mean, self.running_var, self.weight,
                            self.bias, False, 0.0, self.eps).view(x.shape)

    def affine(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The running-statistics transform as ``x * scale + shift`` (detached): what eval mode computes."""
        scale = (self.weight * torch.rsqrt(self.running_var + self.eps)).detach()
        return scale, (self.bias - self.running_mean * scale).detach()


class CausalSelfAttention(nn.Module):
    """Multi-head self-attention with one fused QKV projection (its parameters; the maths is in :func:`block`)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model)


class Block(nn.Module):
    """Pre-LayerNorm transformer block (paper eqs. 6-8): parameters only; :func:`block` computes it."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.ln_1 = nn.LayerNorm(cfg.d_model)
        self.attn = CausalSelfAttention(cfg)
        self.ln_2 = nn.LayerNorm(cfg.d_model)
        self.mlp = nn.Sequential(nn.Linear(cfg.d_model, cfg.mlp_ratio * cfg.d_model), nn.ReLU(),
                                 nn.Linear(cfg.mlp_ratio * cfg.d_model, cfg.d_model))

    def weights(self, frozen: bool = False) -> tuple:
        """(ln_1 w, b, W_qkv, b, W_proj, b, ln_2 w, b, W_fc, b, W_out, b) with matrices laid out (in, out).

        ``frozen=False``: transposed views of the parameters (gradients flow). ``frozen=True``: detached contiguous
        copies (a snapshot), which small matrix products run up to twice as fast on (what the policy uses)."""
        out = []
        for mod in (self.ln_1, self.attn.qkv, self.attn.proj, self.ln_2, self.mlp[0], self.mlp[2]):
            w, b = (mod.weight.t() if isinstance(mod, nn.Linear) else mod.weight), mod.bias
            if frozen:
                w, b = w.detach().clone(memory_format=torch.contiguous_format), b.detach().clone()
            out += [w, b]
        return tuple(out)


def block(h: torch.Tensor, w: tuple, B: int, T: int, n_head: int, attend: torch.Tensor | None = None,
          causal: bool = False, kv: tuple | None = None, last_only: bool = False, dropout: float = 0.0
          ) -> torch.Tensor:
    """One pre-LayerNorm block on the residual stream ``h`` (B*T, d), rows ordered (batch, token).

    Attention: ``attend`` (B, 1, T, S) bool (True = may attend), or ``causal`` (T == S, no padding), or neither
    (every query sees every key: one new token over a cache). With ``kv = (k_cache, v_cache, start)`` the T new
    keys/values are written into the caches (B, H, capacity, hd) at ``start`` and the queries attend over
    ``cache[:start+T]``. ``last_only``: only each stream's last token goes on past the attention's keys and
    values (B rows out): what a policy reads, at a fraction of the cost.
    """
    ln1w, ln1b, wqkv, bqkv, wproj, bproj, ln2w, ln2b, w1, b1, w2, b2 = w
    d = h.shape[1]
    a = F.layer_norm(h, (d,), ln1w, ln1b)
    q, k, v = torch.addmm(bqkv, a, wqkv).view(B, T, 3, n_head, d // n_head).permute(2, 0, 3, 1, 4).unbind(0)
    if kv is not None:
        k_cache, v_cache, start = kv
        k_cache.narrow(2, start, T).copy_(k)
        v_cache.narrow(2, start, T).copy_(v)
        k, v = k_cache.narrow(2, 0, start + T), v_cache.narrow(2, 0, start + T)
    if last_only and T > 1:
        q, h = q[:, :, -1:], h.view(B, T, d)[:, -1]
        attend = None if attend is None else attend[:, :, -1:]
        causal, T = False, 1  # the last query sees every key that is not masked
    y = F.scaled_dot_product_attention(q, k, v, attn_mask=attend, dropout_p=dropout, is_causal=causal)
    y = torch.addmm(bproj, y.transpose(1, 2).reshape(B * T, d), wproj)
    h = h + (F.dropout(y, dropout) if dropout else y)
    a = F.layer_norm(h, (d,), ln2w, ln2b)
    y = torch.addmm(b2, torch.relu_(torch.addmm(b1, a, w1)), w2)
    return h + (F.dropout(y, dropout) if dropout else y)


class NTPTransformer(nn.Module):
    """Causal transformer over trajectory tokens. ``forward(obs, prev_action, prev_has, valid) -> pred``."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        m, n, d = cfg.obs_dim, cfg.action_dim, cfg.d_model
        self.bn_obs = MaskedBatchNorm(m, cfg.bn_momentum)
        self.bn_act = MaskedBatchNorm(n, cfg.bn_momentum)
        self.mask_token = nn.Parameter(torch.randn(n))  # [M]: a random vector, learned end to end (paper §3)
        if cfg.token_layout == "concat":
            self.proj_in = nn.Linear(m + n, d)  # W in R^{d x (m+n)} (paper eq. 5)
        else:
            self.proj_obs = nn.Linear(m, d)
            self.proj_act = nn.Linear(n, d)
        self.pos_emb = nn.Embedding(cfg.n_positions, d)
        self.blocks = nn.ModuleList([Block(cfg) for _ in range(cfg.n_layer)])
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, (m + n) * cfg.head_width)  # W_hat in R^{(m+n) x d} (paper eq. 9)
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, std=0.02)
            nn.init.zeros_(module.bias)
        elif isinstance(module, nn.Embedding):
            nn.init.normal_(module.weight, std=0.02)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # --- building blocks shared by training (forward) and the policy's cached inference ----------------------
    def check_inputs(self, obs: torch.Tensor, prev_action: torch.Tensor) -> None:
        m, n = self.cfg.obs_dim, self.cfg.action_dim
        if obs.shape[-1] != m or prev_action.shape[-1] != n:
            raise ModelError(f"model inputs: expected observation dim {m} and action dim {n}, got "
                             f"{obs.shape[-1]} and {prev_action.shape[-1]}")
        if obs.shape[-2] > self.cfg.context:
            raise ModelError(f"model inputs: window of {obs.shape[-2]} steps exceeds context {self.cfg.context}")

    def embed(self, obs, prev_action, prev_has, valid, batchnormed: bool = False):
        """Step inputs -> token embeddings without positions, and per-token validity.

        obs (B, T, m), prev_action (B, T, n) normalised, prev_has (B, T) bool (None: every ā is real), valid
        (B, T) bool -> x (B, L, d), token_valid (B, L) with L = T (concat) or 2T (separate, order o_0, ā_0, o_1,
        ā_1, ...). ``batchnormed``: the inputs already went through the input BatchNorm (eval mode: its
        :meth:`MaskedBatchNorm.affine`), as the policy does in one step with its z-scoring."""
        if not batchnormed:
            o = self.bn_obs(obs, valid)
            a = self.bn_act(prev_action, valid if prev_has is None else prev_has & valid)
        else:
            o, a = obs, prev_action
        if prev_has is not None:
            a = torch.where(prev_has.unsqueeze(-1), a, self.mask_token.to(a.dtype))  # [M] where ā is missing
        if self.cfg.token_layout == "concat":
            return self.proj_in(torch.cat([o, a], dim=-1)), valid
        B, T, _ = obs.shape
        x = torch.stack([self.proj_obs(o), self.proj_act(a)], dim=2).reshape(B, 2 * T, -1)
        return x, valid.repeat_interleave(2, dim=1)

    @staticmethod
    def positions(token_valid: torch.Tensor) -> torch.Tensor:
        """Position of each token counted from the first valid one (B, L) long; padding gets 0."""
        return (torch.cumsum(token_valid.long(), dim=1) - 1).clamp_min(0)

    @staticmethod
    def attend_mask(token_valid: torch.Tensor, n_new: int | None = None) -> torch.Tensor:
        """(B, 1, T_new, S) bool: causal, never to padding, and always to itself (so no row is empty)."""
        S = token_valid.shape[1]
        T = S if n_new is None else n_new
        q_idx = torch.arange(S - T, S, device=token_valid.device).view(T, 1)
        k_idx = torch.arange(S, device=token_valid.device).view(1, S)
        causal = k_idx <= q_idx  # (T, S)
        return ((causal & token_valid[:, None, :]) | (k_idx == q_idx)).unsqueeze(1)

    def inference_weights(self) -> tuple:
        """Detached, contiguous copies of the weights :meth:`run_blocks` needs (per block, then ln_f and head).

        A snapshot: taken again after the weights change (the policy takes one at every ``reset``)."""
        return (tuple(b.weights(frozen=True) for b in self.blocks), self.ln_f.weight.detach().clone(),
                self.ln_f.bias.detach().clone(), self.head.weight.detach().t().contiguous(),
                self.head.bias.detach().clone())

    def run_blocks(self, x: torch.Tensor, attend: torch.Tensor | None = None, cache: KVCache | None = None, *,
                   causal: bool = False, last_only: bool = False, weights: tuple | None = None,
                   logits: bool = False) -> torch.Tensor:
        """Tokens with positions x (B, T, d) -> predictions (B, T, m+n), or (B, 1, m+n) with ``last_only``.

        ``attend``/``causal``: see :func:`block`. ``cache``: append the T tokens' keys/values at
        ``cache.length`` (the caller advances the length). ``weights``: :meth:`inference_weights` (else the
        parameters themselves, for training). ``logits``: a binned head's raw outputs (B, T, m+n, bins) instead of
        its expected values (a regression head has none: its outputs are the predictions)."""
        B, T, d = x.shape
        if weights is None:
            weights = (tuple(b.weights() for b in self.blocks), self.ln_f.weight, self.ln_f.bias,
                       self.head.weight.t(), self.head.bias)
        blocks, lnw, lnb, head_w, head_b = weights
        p = self.cfg.dropout if self.training else 0.0
        h = x.reshape(B * T, d)
        if p:
            h = F.dropout(h, p)
        last = len(blocks) - 1
        for i, w in enumerate(blocks):
            kv = None if cache is None else (cache.k[i], cache.v[i], cache.length)
            h = block(h, w, B, T, self.cfg.n_head, attend, causal, kv, last_only and i == last, p)
        T = 1 if last_only else T
        out = torch.addmm(head_b, F.layer_norm(h, (d,), lnw, lnb), head_w).view(B, T, -1)
        if self.cfg.head == "regression":
            return out
        out = out.view(B, T, self.cfg.token_dim, self.cfg.bins)
        return out if logits else self.expected(out)

    def expected(self, logits: torch.Tensor) -> torch.Tensor:
        """A binned head's prediction: the expected bin centre under ``logits`` (..., bins) -> (...)."""
        return torch.softmax(logits, dim=-1) @ self.bin_centres().to(logits.dtype)

    def bin_centres(self) -> torch.Tensor:
        """The binned head's bin centres (bins,), evenly over ±``bin_range`` (normalised units)."""
        r = self.cfg.bin_range
        return torch.linspace(-r, r, self.cfg.bins, device=self.head.weight.device)

    def loss_terms(self, obs, prev_action, prev_has, valid, targets, loss_mask) -> torch.Tensor:
        """The per-element training loss: the squared error (regression; :func:`masked_sq`) or the cross-entropy
        against the two-hot target (binned; :func:`masked_two_hot_ce`), zero where not masked."""
        if self.cfg.head == "regression":
            pred, _ = self(obs, prev_action, prev_has, valid)
            return masked_sq(pred, targets, loss_mask)
        logits, _ = self(obs, prev_action, prev_has, valid, logits=True)
        return masked_two_hot_ce(logits, targets, loss_mask, self.cfg.bin_range)

    def forward(self, obs, prev_action, prev_has, valid=None, targets=None, loss_mask=None, logits: bool = False):
        """obs (B, T, m), prev_action (B, T, n), prev_has (B, T) bool, valid (B, T) bool (None = all valid)
        -> pred (B, L, m+n), and the masked MSE against ``targets`` (B, L, m+n) when given (else None).
        ``logits``: a binned head's raw outputs (B, L, m+n, bins) in place of pred (see :meth:`run_blocks`)."""
        self.check_inputs(obs, prev_action)
        if valid is None:  # no padding: plain causal attention, positions 0..L-1
            valid = torch.ones(obs.shape[:2], dtype=torch.bool, device=obs.device)
            x, token_valid = self.embed(obs, prev_action, prev_has, valid)
            pred = self.run_blocks(x + self.pos_emb.weight[:x.shape[1]], causal=True, logits=logits)
        else:
            x, token_valid = self.embed(obs, prev_action, prev_has, valid)
            x = x + self.pos_emb(self.positions(token_valid))
            pred = self.run_blocks(x, self.attend_mask(token_valid), logits=logits)
        loss = None if targets is None or logits else masked_mse(pred, targets, loss_mask)
        return pred, loss


@dataclass
class KVCache:
    """Keys and values of every layer for a batch of streams: k[i], v[i] are (B, H, capacity, hd)."""

    k: list
    v: list
    length: int = 0

    @classmethod
    def empty(cls, model: NTPTransformer, batch: int, capacity: int, device=None, dtype=torch.float32) -> KVCache:
        cfg = model.cfg
        shape = (batch, cfg.n_head, capacity, cfg.d_model // cfg.n_head)
        return cls([torch.zeros(shape, device=device, dtype=dtype) for _ in range(cfg.n_layer)],
                   [torch.zeros(shape, device=device, dtype=dtype) for _ in range(cfg.n_layer)], 0)


def masked_sq(pred: torch.Tensor, targets: torch.Tensor, loss_mask: torch.Tensor) -> torch.Tensor:
    """(pred - target)^2 where the mask is true, exactly 0 elsewhere: the kit's one masked loss term (training,
    validation and :func:`masked_mse` sum it). Masked elements contribute zero loss and zero gradient: they are
    selected away, not weighted by 0, so a NaN or a huge value there cannot leak in."""
    zero = torch.zeros((), dtype=pred.dtype, device=pred.device)
    return torch.where(loss_mask.bool(), pred - targets, zero).pow(2)


def masked_two_hot_ce(logits: torch.Tensor, targets: torch.Tensor, loss_mask: torch.Tensor,
                      bin_range: float) -> torch.Tensor:
    """Cross-entropy of ``logits`` (..., bins) against the two-hot encoding of ``targets`` (...), clipped to
    ±``bin_range``: the target's weight split between its two neighbouring bins in proportion to its distance to
    each, so the expected bin centre is the target. Zero where the mask is false (selected away, as
    :func:`masked_sq`)."""
    bins = logits.shape[-1]
    mask = loss_mask.bool()
    u = (torch.where(mask, targets, 0.0).clamp(-bin_range, bin_range) + bin_range) / (2 * bin_range) * (bins - 1)
    lo = u.floor().clamp(max=bins - 2)
    w_hi = (u - lo).unsqueeze(-1)
    logp = torch.log_softmax(logits, dim=-1)
    lo = lo.long().unsqueeze(-1)
    ce = -((1 - w_hi) * logp.gather(-1, lo) + w_hi * logp.gather(-1, lo + 1)).squeeze(-1)
    return torch.where(mask, ce, torch.zeros((), dtype=ce.dtype, device=ce.device))


def masked_mse(pred: torch.Tensor, targets: torch.Tensor, loss_mask: torch.Tensor | None) -> torch.Tensor:
    """Paper eq. 3 with masking: mean of (pred - target)^2 over the elements whose mask is 1 (:func:`masked_sq`)."""
    if loss_mask is None:
        return F.mse_loss(pred, targets)
    return masked_sq(pred, targets, loss_mask).sum() / loss_mask.bool().sum().clamp_min(1)


def parameter_count(cfg: ModelConfig) -> int:
    return NTPTransformer(cfg).num_parameters()


def size_table() -> list[dict]:
    """The paper's three sizes with this kit's parameter counts (for the model card and notebook 05)."""
    rows = []
    for name, (d, h, l) in SIZES.items():
        cfg = ModelConfig.sized(name)
        rows.append({"size": name, "d_model": d, "n_head": h, "n_layer": l, "params": parameter_count(cfg),
                     "paper_params": PAPER_PARAMS[name]})
    return rows


def flops_per_token(cfg: ModelConfig) -> float:
    """Approximate forward FLOPs per token (2 per multiply-add): matmuls plus attention over the full context."""
    d, L = cfg.d_model, cfg.n_layer
    per_layer = 2 * (3 * d * d + d * d + 2 * cfg.mlp_ratio * d * d) + 2 * 2 * cfg.n_positions * d
    return float(L * per_layer + 2 * d * (cfg.token_dim + cfg.token_dim * cfg.head_width))


if __name__ == "__main__":  # python -m ntp_lite.model: the size presets and their parameter counts
    for row in size_table():
        print(f"{row['size']:>6}: d {row['d_model']:>3}, heads {row['n_head']:>2}, layers {row['n_layer']}: "
              f"{row['params'] / 1e6:.2f}M parameters (paper: {row['paper_params']})")
    print(f"  tiny: {parameter_count(ModelConfig.tiny()):,} parameters")
    print(f"default: {parameter_count(ModelConfig.default()):,} parameters")
