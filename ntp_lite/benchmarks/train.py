"""Training throughput: the kit's training step vs a plain PyTorch reference of the same size.

Kit: the real thing, :func:`ntp_lite.train.train_step` (masked loss, fused AdamW from
:func:`ntp_lite.train.make_optimizer`, gradient clipping) on batches its data pipeline builds every step
(``EpisodeWindows.batch`` on synthetic episodes: left-padded windows, [M] tokens, loss masks). Reference:
``nn.TransformerEncoder`` (pre-LayerNorm, ReLU, causal mask) between a linear input and output projection, with
the same width, depth, heads, MLP, batch, tokens per window, dtype (float32), threads, optimizer (the same
``make_optimizer``, same groups) and clipping, trained with a plain MSE on batches prebuilt once (so the kit also
pays for its data pipeline and the reference does not). The two alternate, round by round, so a busy machine
slows both alike; each reports its best round and the ratio of the per-round medians. Prints a table and a JSON
line; it asserts nothing.

    .venv/bin/python -m ntp_lite.benchmarks.train [--preset default] [--batch 64] [--steps 30] [--rounds 3] \\
        [--threads 0]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import numpy as np
import torch
import torch.nn as nn

from ntp_lite.config import add_common_flags, for_preset
from ntp_lite.model import ModelConfig, NTPTransformer, flops_per_token
from ntp_lite.tokens import EpisodeWindows, Normalizer, toy_gait_episodes
from ntp_lite.train import TrainConfig, make_optimizer, train_step


class Reference(nn.Module):
    """Same size as the kit's model, built from stock PyTorch modules."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.proj_in = nn.Linear(cfg.token_dim, d)
        self.pos = nn.Parameter(torch.zeros(1, cfg.n_positions, d))
        layer = nn.TransformerEncoderLayer(d, cfg.n_head, cfg.mlp_ratio * d, dropout=0.0, activation="relu",
                                           batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.n_layer, enable_nested_tensor=False)
        self.ln = nn.LayerNorm(d)
        self.head = nn.Linear(d, cfg.token_dim)

    def forward(self, x):  # (B, T, m+n)
        T = x.shape[1]
        mask = nn.Transformer.generate_square_subsequent_mask(T, device=x.device)
        h = self.encoder(self.proj_in(x) + self.pos[:, :T], mask=mask, is_causal=True)
        return self.head(self.ln(h))


def _windows(cfg: ModelConfig, seed: int = 0) -> EpisodeWindows:
    """Windows over synthetic episodes (complete and action-free), as the kit's training sees them."""
    eps = toy_gait_episodes(24, 200, seed=seed) + toy_gait_episodes(8, 200, seed=seed + 1, with_actions=False)
    return EpisodeWindows(eps, cfg, Normalizer.from_episodes(eps))


def _time_kit(model, opt, windows, tcfg, batch, steps, seed) -> float:
    t0 = time.perf_counter()
    for s in range(steps):  # the train loop's own data path: indices from (seed, step), one batch per step
        idx = np.random.default_rng([seed, s]).integers(0, len(windows), batch)
        train_step(model, opt, windows.batch(idx), tcfg)
    return time.perf_counter() - t0


def _time_ref(model, opt, batches) -> float:
    t0 = time.perf_counter()
    for x, tgt in batches:
        loss = nn.functional.mse_loss(model(x), tgt)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
    return time.perf_counter() - t0


def run(preset: str | None = None, batch: int = 64, steps: int = 30, rounds: int = 3, threads: int = 0) -> dict:
    cfg = for_preset(ModelConfig, preset)
    tcfg = TrainConfig.default().replace(model=cfg, lr=1e-4, grad_clip=1.0)
    torch.set_num_threads(threads or max(1, min(2, os.cpu_count() or 1)))
    torch.manual_seed(0)
    kit, ref = NTPTransformer(cfg).train(), Reference(cfg).train()
    opt_k, opt_r = make_optimizer(kit, tcfg), make_optimizer(ref, tcfg)
    windows = _windows(cfg)
    ref_batches = []
    for s in range(steps):  # the same windows, as plain tensors: [o, ā] per step and the concat targets
        b = windows.batch(np.random.default_rng([0, s]).integers(0, len(windows), batch))
        x = torch.cat([b.obs, b.prev_action * b.prev_has.unsqueeze(-1)], -1)
        ref_batches.append((x.repeat_interleave(cfg.tokens_per_step, dim=1), b.targets))  # same tokens
    _time_kit(kit, opt_k, windows, tcfg, batch, 3, 1)  # warm-up
    _time_ref(ref, opt_r, ref_batches[:3])
    t_kit, t_ref = [], []
    for _ in range(rounds):
        t_kit.append(_time_kit(kit, opt_k, windows, tcfg, batch, steps, 0))
        t_ref.append(_time_ref(ref, opt_r, ref_batches))
    sps_kit, sps_ref = batch * steps / min(t_kit), batch * steps / min(t_ref)
    ratio_median = statistics.median(r / k for k, r in zip(t_kit, t_ref, strict=True))
    flops = 3 * flops_per_token(cfg) * cfg.n_positions * sps_kit  # forward + backward ~ 3x forward
    return {"bench": "train", "preset": preset or "default", "batch": batch, "steps": steps, "rounds": rounds,
            "threads": torch.get_num_threads(), "params_kit": kit.num_parameters(),
            "params_reference": sum(p.numel() for p in ref.parameters()),
            "samples_per_second_kit": round(sps_kit, 1), "samples_per_second_reference": round(sps_ref, 1),
            "ratio_kit_over_reference": round(sps_kit / sps_ref, 3),
            "ratio_kit_over_reference_median_round": round(ratio_median, 3),
            "model_gflops_per_second": round(flops / 1e9, 2), "optimizer": type(opt_k).__name__ + " (fused)",
            "load_average_1min": round(os.getloadavg()[0], 2),
            "machine": platform.processor() or platform.machine(), "torch": torch.__version__}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_flags(p, preset=True)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: min(2, cores), as training uses)")
    a = p.parse_args()
    r = run(a.preset, a.batch, a.steps, a.rounds, a.threads)
    print(f"training samples/s: kit {r['samples_per_second_kit']:.0f}, plain PyTorch reference "
          f"{r['samples_per_second_reference']:.0f} -> ratio {r['ratio_kit_over_reference']:.2f} best rounds, "
          f"{r['ratio_kit_over_reference_median_round']:.2f} median round ({r['params_kit']:,} vs "
          f"{r['params_reference']:,} parameters, {r['threads']} threads, ~{r['model_gflops_per_second']:.1f} "
          f"GFLOP/s, load average {r['load_average_1min']})")
    print(json.dumps(r, sort_keys=True))


if __name__ == "__main__":
    main()
