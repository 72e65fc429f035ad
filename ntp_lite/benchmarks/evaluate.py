"""Closed-loop evaluation throughput: episodes per hour for the teacher and the shipped student, vs raw physics.

The reference is a plain ``mj_step`` loop over the same number of physics steps (episodes × control steps ×
substeps) from the ``stand`` keyframe, measured in the same run, so ``over_raw_physics`` (evaluation wall time /
raw physics wall time) says what the env, the policy and the bookkeeping cost on top of MuJoCo. The student runs
twice, once with all episodes in one lockstep batch (one batched KV-cache policy call per tick) and once one
episode at a time, so ``batching_speedup`` is the gain of batching the policy. Everything runs in one process
(``--jobs`` spreads batches over processes in real evaluations).

    .venv/bin/python -m ntp_lite.benchmarks.evaluate [--episodes 8] [--seconds 4]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import mujoco
import torch

from ntp_lite.evaluate import EvalConfig, StudentFactory, evaluate, teacher_factory
from ntp_lite.policy import pretrained_path
from ntp_lite.robot import Indices, build_model
from ntp_lite.sim import EnvConfig


def _raw(steps: int) -> float:
    model = build_model()
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, Indices.of(model).key_stand)
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data)
    return time.perf_counter() - t0


def _timed(factory, cfg: EvalConfig) -> float:
    t0 = time.perf_counter()
    evaluate(factory, cfg, seed=0)
    return time.perf_counter() - t0


def run(episodes: int = 8, seconds: float = 4.0) -> dict:
    torch.set_num_threads(1)
    cfg = dataclasses.replace(EvalConfig.default(), episodes=episodes, seconds=seconds, batch=episodes)
    env_cfg = dataclasses.replace(EnvConfig.default(), episode_seconds=seconds)
    physics_steps = episodes * env_cfg.max_steps * env_cfg.substeps
    raw = _raw(physics_steps)
    student = StudentFactory(pretrained_path())
    walls = {"teacher": _timed(teacher_factory, cfg), "student_batched": _timed(student, cfg),
             "student_one_at_a_time": _timed(student, dataclasses.replace(cfg, batch=1))}
    hours = episodes * seconds / 3600.0  # simulated hours
    out = {"bench": "evaluate", "episodes": episodes, "episode_seconds": seconds, "physics_steps": physics_steps,
           "raw_physics_s": raw}
    for name, wall in walls.items():
        out[f"{name}_episodes_per_h"] = episodes / wall * 3600.0
        out[f"{name}_over_raw_physics"] = wall / raw
        out[f"{name}_x_realtime"] = hours * 3600.0 / wall
    out["batching_speedup"] = walls["student_one_at_a_time"] / walls["student_batched"]
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--seconds", type=float, default=4.0)
    a = p.parse_args(argv)
    r = run(a.episodes, a.seconds)
    for name in ("teacher", "student_batched", "student_one_at_a_time"):
        print(f"{name:24s} {r[f'{name}_episodes_per_h']:9,.0f} episodes/h of {a.seconds:g} s  "
              f"{r[f'{name}_over_raw_physics']:5.2f}x raw physics  {r[f'{name}_x_realtime']:5.1f}x real time")
    print(f"batching the student's policy: {r['batching_speedup']:.2f}x")
    print(json.dumps(r, sort_keys=True))
    return r


if __name__ == "__main__":
    main()
