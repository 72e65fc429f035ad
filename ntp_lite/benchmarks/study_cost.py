"""What each study row costs against the baseline row: its training step and its policy step, timed in one run.

A study row's wall time is its training (``TrainConfig.steps`` optimizer steps of its model) plus its evaluations
(the selection's validation episodes and the protocol, where the robot's physics costs the same for every row and
the policy's step does not). Absolute times on a shared 2-core machine move with its load; ratios measured in the
same run do not. So for every distinct (model, training) config among the rows of the ``ablations``, ``scaling``
and ``action_free`` studies, this times (a) ``train_step`` on batches the kit's data pipeline builds (the row's
batch size, its context, its token layout and head; two threads, as training runs) and (b) the KV-cached policy's
step at the evaluator's batch (35 envs, one thread, as each evaluation worker runs), every config once a round (the
order reversed every other round), and prints each one's ratio to the baseline: its best timing over the rounds
against the baseline's best (a shared machine only ever slows a timing down). A row's training-time estimate is
its training ratio times the baseline's training time on the same machine (``samples_per_second`` in a run's
``metrics.json``). Rows that share the baseline's model and batch (staged training, the data scales, the
action-free rows) train at its speed per step by construction and are listed as such, not timed (with their steps
where those differ: ``Row.steps_scale``); a row whose model differs only in its loss (action-only) is timed. It
asserts nothing.

    .venv/bin/python -m ntp_lite.benchmarks.study_cost [--steps 6] [--act-steps 60] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import torch

from ntp_lite import studies
from ntp_lite.model import NTPTransformer
from ntp_lite.policy import StudentPolicy
from ntp_lite.tokens import EpisodeWindows, Normalizer, toy_gait_episodes
from ntp_lite.train import make_optimizer, train_step

STUDIES = ("ablations", "scaling", "action_free")
EVAL_BATCH = 35  # envs the evaluator steps together in one worker


def timed_configs(preset: str) -> tuple[dict, list[str]]:
    """{row name: its TrainConfig} for the rows whose model or batch differs from the baseline's, the baseline
    first; the others (same model and batch) are listed under ``same_as_baseline``."""
    base = studies.train_config(studies.BASELINE, preset)
    out, same = {"baseline": base}, []
    for study in STUDIES:
        for row in studies.rows(study):
            cfg = studies.train_config(row, preset)
            if (cfg.model, cfg.batch_size) == (base.model, base.batch_size):
                more = (f" ({cfg.steps} steps: {cfg.steps / base.steps:.2f}× the baseline's)"
                        if cfg.steps != base.steps else "")
                same.append(f"{study}: {row.name}{more}")
            elif row.name not in out:
                out[row.name] = cfg
    return out, same


def _train_seconds(model, opt, windows, cfg, steps: int, seed: int) -> float:
    t0 = time.perf_counter()
    for s in range(steps):
        idx = np.random.default_rng([seed, s]).integers(0, len(windows), cfg.batch_size)
        train_step(model, opt, windows.batch(idx), cfg)
    return (time.perf_counter() - t0) / steps


def _act_seconds(policy: StudentPolicy, obs: np.ndarray, steps: int) -> float:
    policy.reset(obs.shape[1])
    for t in range(2 * policy.cfg.context):  # the window full, as in an episode's steady state
        policy.act(obs[t % len(obs)])
    t0 = time.perf_counter()
    for t in range(steps):
        policy.act(obs[t % len(obs)])
    return (time.perf_counter() - t0) / steps


def run(preset: str = "default", steps: int = 6, act_steps: int = 60, rounds: int = 3) -> dict:
    cfgs, same = timed_configs(preset)
    eps = toy_gait_episodes(24, 200, seed=0) + toy_gait_episodes(8, 200, seed=1, with_actions=False)
    norm = Normalizer.from_episodes(eps)
    obs = np.stack([toy_gait_episodes(1, 120, seed=2)[0].obs] * EVAL_BATCH, 1)  # (T, B, 49)
    built = {}
    for name, cfg in cfgs.items():
        torch.manual_seed(0)
        model = NTPTransformer(cfg.model)
        built[name] = (cfg, model.train(), make_optimizer(model, cfg), EpisodeWindows(eps, cfg.model, norm),
                       StudentPolicy(NTPTransformer(cfg.model).eval(), norm))

    def train_time(name):
        cfg, model, opt, windows, _ = built[name]
        _train_seconds(model, opt, windows, cfg, 1, 1)  # one untimed step: caches warm for this model
        return _train_seconds(model, opt, windows, cfg, steps, 0)

    def act_time(name):
        return _act_seconds(built[name][4], obs, act_steps)

    train_t = {n: [] for n in built}
    act_t = {n: [] for n in built}
    for k in range(rounds):  # every config once a round, the order reversed every other round
        order = list(built) if k % 2 == 0 else list(built)[::-1]
        torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))  # as training runs
        for n in order:
            train_t[n].append(train_time(n))
        torch.set_num_threads(1)  # as each evaluation worker runs
        for n in order:
            act_t[n].append(act_time(n))
    # the best of each config's ``rounds`` timings (a machine shared with other jobs only ever slows one down)
    best_train, best_act = min(train_t["baseline"]), min(act_t["baseline"])
    rows = {}
    for name in built:
        cfg = built[name][0]
        rows[name] = {"params": built[name][1].num_parameters(), "context": cfg.model.context,
                      "tokens_per_step": cfg.model.tokens_per_step, "batch_size": cfg.batch_size,
                      "train_ratio": round(min(train_t[name]) / best_train, 3),
                      "act_ratio": round(min(act_t[name]) / best_act, 3)}
    return {"bench": "study_cost", "preset": preset, "steps": steps, "act_steps": act_steps, "rounds": rounds,
            "eval_batch": EVAL_BATCH, "baseline_train_ms_per_step": round(1e3 * best_train, 1),
            "baseline_act_ms_per_step": round(1e3 * best_act, 2), "rows": rows, "same_as_baseline": same,
            "load_average_1min": round(os.getloadavg()[0], 2), "machine": platform.processor() or platform.machine(),
            "torch": torch.__version__}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="default", choices=("tiny", "default", "paper"))
    p.add_argument("--steps", type=int, default=6, help="training steps per timing")
    p.add_argument("--act-steps", type=int, default=60, help="policy steps per timing")
    p.add_argument("--rounds", type=int, default=3)
    a = p.parse_args()
    r = run(a.preset, a.steps, a.act_steps, a.rounds)
    print(f"baseline: {r['baseline_train_ms_per_step']} ms per training step, "
          f"{r['baseline_act_ms_per_step']} ms per policy step at {r['eval_batch']} envs "
          f"(load average {r['load_average_1min']})")
    for name, x in r["rows"].items():
        print(f"{name:>24}: {x['params']:>10,} parameters, training step {x['train_ratio']:.2f}x the baseline's, "
              f"policy step {x['act_ratio']:.2f}x")
    print("at the baseline's speed by construction: " + "; ".join(r["same_as_baseline"]))
    print(json.dumps(r, sort_keys=True))


if __name__ == "__main__":
    main()
