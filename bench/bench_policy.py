"""Per-step policy latency at batch 1: the KV cache vs recomputing the window (SPEC §7).

One thread, the default model (random weights: latency does not depend on them), steady state (the window has
been full for a while). Three policies, all exact (each step equals a full recompute of its window, see
``ntp_lite.policy``): ``recompute`` (no cache, sliding window), ``cache stride 1`` (the paper's sliding window:
the cache only helps while the window fills, so at steady state it recomputes too) and ``cache stride K/2``
(window advances K/2 steps at a time: about two steps of compute per control step). Prints median and mean ms
per step and the ratios to recompute; it asserts nothing.

    .venv/bin/python bench/bench_policy.py [--preset default] [--steps 400] [--batch 1] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import torch

from ntp_lite.config import for_preset
from ntp_lite.model import ModelConfig, NTPTransformer
from ntp_lite.policy import StudentPolicy
from ntp_lite.tokens import Normalizer, toy_gait_episodes


def _latency(policy: StudentPolicy, obs: np.ndarray, warm: int, steps: int) -> np.ndarray:
    policy.reset(obs.shape[1])
    for t in range(warm):
        policy.act(obs[t % len(obs)])
    out = np.empty(steps)
    for t in range(steps):
        t0 = time.perf_counter()
        policy.act(obs[t % len(obs)])
        out[t] = time.perf_counter() - t0
    return out * 1e3


def run(preset: str | None = "default", steps: int = 400, batch: int = 1, threads: int = 1, rounds: int = 3) -> dict:
    torch.set_num_threads(threads)
    cfg = for_preset(ModelConfig, preset)
    torch.manual_seed(0)
    model = NTPTransformer(cfg).eval()
    eps = toy_gait_episodes(2, 60)
    norm = Normalizer.from_episodes(eps)
    obs = np.stack([eps[0].obs] * batch, 1)  # (T, B, 49)
    K = cfg.context
    policies = {"recompute": StudentPolicy(model, norm, stride=1, cache=False),
                "cache_stride1": StudentPolicy(model, norm, stride=1),
                "cache_stride_half": StudentPolicy(model, norm, stride=max(1, K // 2))}
    best: dict[str, np.ndarray] = {}
    for _ in range(rounds):  # alternate, keep each policy's best round (a shared machine slows all alike)
        for name, pol in policies.items():
            ms = _latency(pol, obs, 2 * K, steps)
            if name not in best or np.median(ms) < np.median(best[name]):
                best[name] = ms
    r = {"bench": "policy", "preset": preset or "default", "batch": batch, "threads": threads, "context": K,
         "stride_half": max(1, K // 2), "machine": platform.processor() or platform.machine(),
         "torch": torch.__version__}
    for name, ms in best.items():
        r[f"{name}_ms_median"] = round(float(np.median(ms)), 4)
        r[f"{name}_ms_mean"] = round(float(ms.mean()), 4)
        r[f"{name}_ms_p99"] = round(float(np.percentile(ms, 99)), 4)
    for name in ("cache_stride1", "cache_stride_half"):
        r[f"speedup_{name}_mean"] = round(r["recompute_ms_mean"] / r[f"{name}_ms_mean"], 3)
    return r


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default=None, choices=("tiny", "default", "paper"))
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=3)
    a = p.parse_args()
    r = run(a.preset, a.steps, a.batch, a.threads, a.rounds)
    for name in ("recompute", "cache_stride1", "cache_stride_half"):
        extra = "" if name == "recompute" else f"  ({r[f'speedup_{name}_mean']:.2f}x faster than recompute, mean)"
        print(f"{name:>18}: median {r[f'{name}_ms_median']:.3f} ms, mean {r[f'{name}_ms_mean']:.3f} ms, "
              f"p99 {r[f'{name}_ms_p99']:.3f} ms per step{extra}")
    print(json.dumps(r, sort_keys=True))


if __name__ == "__main__":
    main()
