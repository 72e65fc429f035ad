"""Per-step policy latency: the KV-cached policy vs recomputing the window.

One thread, the default model (random weights: latency does not depend on them), steady state (the window has
been full for a while), at batch 1 (one robot) and batch 35 (the evaluator steps its 245 envs 35 at a time).
Three policies, all exact (each step equals a full recompute of its window, see ``ntp_lite.policy``):

- ``recompute``: ``StudentPolicy(cache=False)``, the reference: ``model.forward`` over the whole window;
- ``cache_stride1``: the paper's sliding window. Once the window is full every step must recompute it (a sliding
  window of learned positions changes every cached key), so it costs the same arithmetic as ``recompute``; it is
  faster only by how the policy runs it (contiguous inference weights, step embeddings kept, the last layer run
  for the last token only);
- ``cache_stride_half``: the window advances K/2 steps at a time: one step in K/2 recomputes K/2 + 1 steps, the
  others append one token to the cache.

Prints median, mean and p99 ms per step and each policy's speed-up over ``recompute`` (ratio of medians and of
means); it asserts nothing. Each policy's best of ``rounds`` alternating rounds is kept (a shared machine slows
all alike); the 1-minute load average is printed beside the numbers.

    .venv/bin/python -m ntp_lite.benchmarks.policy [--preset default] [--steps 400] [--batch 1 35] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import torch

from ntp_lite.config import add_common_flags, for_preset
from ntp_lite.model import ModelConfig, NTPTransformer
from ntp_lite.policy import StudentPolicy
from ntp_lite.tokens import Normalizer, toy_gait_episodes

NAMES = ("recompute", "cache_stride1", "cache_stride_half")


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


def run_batch(model: NTPTransformer, norm: Normalizer, batch: int, steps: int, rounds: int) -> dict:
    eps = toy_gait_episodes(2, 60)
    obs = np.stack([eps[0].obs] * batch, 1)  # (T, B, 49)
    K = model.cfg.context
    policies = {"recompute": StudentPolicy(model, norm, stride=1, cache=False),
                "cache_stride1": StudentPolicy(model, norm, stride=1),
                "cache_stride_half": StudentPolicy(model, norm, stride=max(1, K // 2))}
    best: dict[str, np.ndarray] = {}
    for _ in range(rounds):  # alternate, keep each policy's best round (a shared machine slows all alike)
        for name, pol in policies.items():
            ms = _latency(pol, obs, 2 * K, steps)
            if name not in best or np.median(ms) < np.median(best[name]):
                best[name] = ms
    r: dict = {}
    for name, ms in best.items():
        r[f"{name}_ms_median"] = round(float(np.median(ms)), 4)
        r[f"{name}_ms_mean"] = round(float(ms.mean()), 4)
        r[f"{name}_ms_p99"] = round(float(np.percentile(ms, 99)), 4)
    for name in NAMES[1:]:
        r[f"speedup_{name}_median"] = round(r["recompute_ms_median"] / r[f"{name}_ms_median"], 3)
        r[f"speedup_{name}_mean"] = round(r["recompute_ms_mean"] / r[f"{name}_ms_mean"], 3)
    return r


def run(preset: str | None = None, steps: int = 400, batches=(1, 35), threads: int = 1, rounds: int = 3) -> dict:
    torch.set_num_threads(threads)
    cfg = for_preset(ModelConfig, preset)
    torch.manual_seed(0)
    model = NTPTransformer(cfg).eval()
    norm = Normalizer.from_episodes(toy_gait_episodes(2, 60))
    r = {"bench": "policy", "preset": preset or "default", "threads": threads, "context": cfg.context,
         "stride_half": max(1, cfg.context // 2), "machine": platform.processor() or platform.machine(),
         "torch": torch.__version__, "load_average_1min_start": round(os.getloadavg()[0], 2)}
    for b in batches:
        r[f"batch{b}"] = run_batch(model, norm, b, steps, rounds)
    r["load_average_1min_end"] = round(os.getloadavg()[0], 2)
    return r


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_flags(p, preset=True)
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--batch", type=int, nargs="+", default=[1, 35])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=3)
    a = p.parse_args()
    r = run(a.preset, a.steps, a.batch, a.threads, a.rounds)
    for b in a.batch:
        rb = r[f"batch{b}"]
        for name in NAMES:
            extra = "" if name == "recompute" else (f"  ({rb[f'speedup_{name}_median']:.2f}x faster than recompute "
                                                    f"by median, {rb[f'speedup_{name}_mean']:.2f}x by mean)")
            print(f"batch {b:>3} {name:>18}: median {rb[f'{name}_ms_median']:.3f} ms, mean "
                  f"{rb[f'{name}_ms_mean']:.3f} ms, p99 {rb[f'{name}_ms_p99']:.3f} ms per step{extra}")
    print(f"({r['threads']} thread(s), load average {r['load_average_1min_start']} -> {r['load_average_1min_end']})")
    print(json.dumps(r, sort_keys=True))


if __name__ == "__main__":
    main()
