"""Training throughput: the kit's transformer vs a plain PyTorch reference of the same size (SPEC §7).

Both train on the same random batches shaped like the kit's windows (B windows of K steps, 49 + 20 values),
with AdamW and the same width, depth, heads and MLP. The reference is ``nn.TransformerEncoder`` (pre-LayerNorm,
ReLU, causal mask) between a linear input and output projection, trained with a plain MSE. The two are timed in
alternating rounds (best round each) so a busy machine slows both alike. Prints a table and a JSON line; it
asserts nothing.

    .venv/bin/python bench/bench_train.py [--preset default] [--batch 64] [--steps 30] [--rounds 3] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import torch
import torch.nn as nn

from ntp_lite.config import for_preset
from ntp_lite.model import ModelConfig, NTPTransformer, flops_per_token, masked_mse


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


def _batches(cfg: ModelConfig, B: int, n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    K, m, a = cfg.context, cfg.obs_dim, cfg.action_dim
    out = []
    for _ in range(n):
        obs, act = torch.randn(B, K, m, generator=g), torch.randn(B, K, a, generator=g)
        has = torch.rand(B, K, generator=g) > 0.3
        tgt = torch.randn(B, K * cfg.tokens_per_step, m + a, generator=g)
        out.append((obs, act, has, tgt, torch.ones_like(tgt, dtype=torch.bool)))
    return out


def _time_kit(model, opt, batches) -> float:
    t0 = time.perf_counter()
    for obs, act, has, tgt, mask in batches:
        pred, _ = model(obs, act, has)
        loss = masked_mse(pred, tgt, mask)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
    return time.perf_counter() - t0


def _time_ref(model, opt, batches) -> float:
    t0 = time.perf_counter()
    for obs, act, has, tgt, _ in batches:
        pred = model(torch.cat([obs, act * has.unsqueeze(-1)], -1))
        loss = nn.functional.mse_loss(pred, tgt)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
    return time.perf_counter() - t0


def run(preset: str = "default", batch: int = 64, steps: int = 30, rounds: int = 3, threads: int = 0) -> dict:
    cfg = for_preset(ModelConfig, preset)
    torch.set_num_threads(threads or max(1, min(2, os.cpu_count() or 1)))
    torch.manual_seed(0)
    kit, ref = NTPTransformer(cfg).train(), Reference(cfg).train()
    opt_k = torch.optim.AdamW(kit.parameters(), lr=1e-4)
    opt_r = torch.optim.AdamW(ref.parameters(), lr=1e-4)
    data = _batches(cfg, batch, steps)
    _time_kit(kit, opt_k, data[:3])  # warm-up
    _time_ref(ref, opt_r, data[:3])
    t_kit, t_ref = [], []
    for _ in range(rounds):
        t_kit.append(_time_kit(kit, opt_k, data))
        t_ref.append(_time_ref(ref, opt_r, data))
    sps_kit, sps_ref = batch * steps / min(t_kit), batch * steps / min(t_ref)
    tokens_per_sample = cfg.n_positions
    flops = 3 * flops_per_token(cfg) * tokens_per_sample * sps_kit  # forward + backward ~ 3x forward
    return {"bench": "train", "preset": preset, "batch": batch, "steps": steps, "threads": torch.get_num_threads(),
            "params_kit": kit.num_parameters(), "params_reference": sum(p.numel() for p in ref.parameters()),
            "samples_per_second_kit": round(sps_kit, 1), "samples_per_second_reference": round(sps_ref, 1),
            "ratio_kit_over_reference": round(sps_kit / sps_ref, 3), "model_gflops_per_second": round(flops / 1e9, 2),
            "machine": platform.processor() or platform.machine(), "torch": torch.__version__}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default=None, choices=("tiny", "default", "paper"))
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=0)
    a = p.parse_args()
    r = run(a.preset, a.batch, a.steps, a.rounds, a.threads)
    print(f"training samples/s: kit {r['samples_per_second_kit']:.0f}, plain PyTorch reference "
          f"{r['samples_per_second_reference']:.0f} -> ratio {r['ratio_kit_over_reference']:.2f} "
          f"({r['params_kit']:,} vs {r['params_reference']:,} parameters, {r['threads']} threads, "
          f"~{r['model_gflops_per_second']:.1f} GFLOP/s)")
    print(json.dumps(r, sort_keys=True))


if __name__ == "__main__":
    main()
