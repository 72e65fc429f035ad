"""Teacher rollout throughput vs raw MuJoCo physics of the same steps.

Two figures, each next to its reference measured in the same run:

* **parallel** — ``ntp_lite.rollouts.rollout`` of ``episodes`` teacher episodes (default preset, 10 s each)
  with ``jobs`` joblib workers, end to end (teacher, env, dataset files), against raw ``mj_step`` of the same
  physics steps in the same number of workers. The raw loop replays the actions the rollout logged, open loop
  from the keyframe, so it integrates (nearly) the same states and contacts. The pool is warmed first.
* **one core** — one episode in this process through ``run_episode`` against raw ``mj_step`` of its steps.

The ratio rollout / raw is the cost of the Python teacher, the env and the writer on top of MuJoCo. On a
shared machine both sides of each ratio see the same load; the absolute rates do not travel, the ratios do.

    .venv/bin/python -m ntp_lite.benchmarks.rollout [--episodes 8] [--jobs 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import tempfile
import time

import mujoco
import numpy as np

from ntp_lite.config import add_common_flags
from ntp_lite.dataset import open_dataset
from ntp_lite.robot import Indices, build_model
from ntp_lite.rollouts import RolloutConfig, rollout, run_episode
from ntp_lite.sim import DigitEnv


def replay_physics(actions: list[np.ndarray], substeps: int) -> tuple[float, int]:
    """Raw ``mj_step`` of logged actions (each (T, 20)), from the keyframe: (wall seconds, physics steps)."""
    model = build_model()
    data = mujoco.MjData(model)
    key = Indices.of(model).key_stand
    t0 = time.perf_counter()
    n = 0
    for act in actions:
        mujoco.mj_resetDataKeyframe(model, data, key)
        for a in act:
            data.ctrl[:] = a
            for _ in range(substeps):
                mujoco.mj_step(model, data)
            n += substeps
    return time.perf_counter() - t0, n


def _warm(_: int) -> int:
    build_model()
    return os.getpid()


def run(episodes: int = 8, jobs: int = 2, seed: int = 0) -> dict:
    """Both measurements; returns the metrics dict (``main`` prints it as the JSON line)."""
    from joblib import Parallel, delayed

    # shard_size 1 so that every worker gets episodes
    cfg = dataclasses.replace(RolloutConfig.for_source("teacher", "default"), episodes=episodes, shard_size=1)
    substeps = cfg.env.substeps
    Parallel(n_jobs=jobs, backend="loky")(delayed(_warm)(i) for i in range(jobs))  # start the workers
    with tempfile.TemporaryDirectory(prefix="bench_rollout-") as tmp:
        t0 = time.perf_counter()
        metrics = rollout(cfg, tmp, seed=seed, jobs=jobs, progress=False)
        rollout_wall = time.perf_counter() - t0
        ds = open_dataset(tmp)
        actions = [ep.action.astype(np.float64) for ep in ds.episodes]
    control_steps = int(sum(len(a) for a in actions))
    # raw physics of the same steps, split over the same number of workers
    parts = [actions[i::jobs] for i in range(jobs)]
    t0 = time.perf_counter()
    raw = Parallel(n_jobs=jobs, backend="loky")(delayed(replay_physics)(p, substeps) for p in parts if p)
    raw_wall_pool = time.perf_counter() - t0
    raw_wall = max(w for w, _ in raw)  # the slowest worker, timed inside it (no dispatch cost)
    physics_steps = sum(n for _, n in raw)

    # one core, in this process: one episode of the same config, and raw physics of its steps
    env = DigitEnv(cfg.env)
    run_episode(env, cfg, seed + 1)  # warm-up (first-call costs)
    t0 = time.perf_counter()
    res, _ = run_episode(env, cfg, seed + 2)
    episode_wall = time.perf_counter() - t0
    env.close()
    one_raw, _ = replay_physics([res.episode.action.astype(np.float64)], substeps)

    kept_hours = control_steps * cfg.env.control_dt / 3600.0
    return {
        "bench": "rollout", "source": "teacher", "episodes": episodes, "jobs": jobs, "seed": seed,
        "episode_seconds": cfg.env.episode_seconds, "falls": metrics["falls"], "kept": metrics["kept"],
        "control_steps": control_steps, "physics_steps": int(physics_steps),
        "rollout_wall_s": rollout_wall, "episodes_per_hour": episodes / rollout_wall * 3600.0,
        "walking_hours_per_hour": kept_hours / (rollout_wall / 3600.0),
        "raw_physics_wall_s": raw_wall, "raw_physics_pool_wall_s": raw_wall_pool,
        "rollout_over_raw": rollout_wall / raw_wall,
        "one_core_episode_wall_s": episode_wall, "one_core_raw_physics_s": one_raw,
        "one_core_over_raw": episode_wall / one_raw, "one_core_steps": len(res.episode.obs),
        "cpu_count": os.cpu_count(), "load_avg_1min": os.getloadavg()[0],
        "mujoco": mujoco.__version__, "python": platform.python_version(), "machine": platform.machine(),
    }


def format_table(r: dict) -> str:
    what = f"rollout, {r['episodes']} x {r['episode_seconds']:g} s, jobs {r['jobs']}"
    lines = [f"{'measurement':44s} {'wall s':>8s} {'vs raw':>7s}",
             f"{what:44s} {r['rollout_wall_s']:8.2f} {r['rollout_over_raw']:7.2f}",
             f"{'raw mj_step of the same steps, same jobs':44s} {r['raw_physics_wall_s']:8.2f} {1.0:7.2f}",
             f"{'one episode on one core (run_episode)':44s} {r['one_core_episode_wall_s']:8.2f}"
             f" {r['one_core_over_raw']:7.2f}",
             f"{'raw mj_step of that episode':44s} {r['one_core_raw_physics_s']:8.2f} {1.0:7.2f}",
             f"teacher episodes/hour: {r['episodes_per_hour']:,.0f} "
             f"({r['walking_hours_per_hour']:.1f} h of walking per hour; falls {r['falls']}/{r['episodes']}; "
             f"load average {r['load_avg_1min']:.1f} on "
             f"{r['cpu_count']} cores)"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=8, help="teacher episodes of 10 s (default 8)")
    add_common_flags(p, seed=0, jobs=2)
    a = p.parse_args(argv)
    r = run(a.episodes, a.jobs, a.seed)
    print(format_table(r))
    print(json.dumps(r, sort_keys=True))
    return r


if __name__ == "__main__":
    main()
