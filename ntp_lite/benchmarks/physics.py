"""Physics throughput of the Digit-like model standing: raw ``mj_step`` vs ``DigitEnv.step``.

Both loops run on one core from the ``stand`` keyframe with the keyframe targets held, so they integrate the
same model through the same states (8 foot contacts). The env figure counts physics steps (control steps ×
substeps), and the ratio env / raw says how much the Python env costs on top of MuJoCo.
Rates per second of process CPU time are printed too: on a busy shared machine they are the steadier figure.

    .venv/bin/python -m ntp_lite.benchmarks.physics [--steps 20000] [--control-steps 1000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import mujoco
import numpy as np

from ntp_lite.robot import Indices, build_model
from ntp_lite.sim import DigitEnv


def raw_physics(model: mujoco.MjModel, steps: int) -> tuple[float, float]:
    """Physics steps per second (wall clock, process CPU time) of a plain ``mj_step`` loop at the keyframe."""
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, Indices.of(model).key_stand)
    for _ in range(200):  # settle onto the floor
        mujoco.mj_step(model, data)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        mujoco.mj_step(model, data)
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    if not np.all(np.isfinite(data.qpos)) or data.qpos[2] < 0.9:
        raise RuntimeError(f"raw physics did not stay standing (base z {data.qpos[2]:.3f} m)")
    return steps / elapsed, steps / cpu


def env_steps(env: DigitEnv, control_steps: int) -> tuple[float, float]:
    """Physics steps per second through ``env.step`` (control steps/s × substeps), holding the keyframe."""
    env.reset(seed=0)
    target = env.model.key_ctrl[env.idx.key_stand].astype(np.float32)
    for _ in range(10):
        env.step(target)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(control_steps):
        _, _, term, _, _ = env.step(target)
        if term:
            raise RuntimeError("the env terminated while standing")
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = control_steps * env.config.substeps
    return n / elapsed, n / cpu


def run(steps: int = 20000, control_steps: int = 1000, repeats: int = 3) -> dict:
    """Best of ``repeats`` for each loop; returns the metrics dict (``main`` prints it as the JSON line)."""
    model = build_model()
    env = DigitEnv(model=model)
    raw, raw_cpu = np.max([raw_physics(model, steps) for _ in range(repeats)], axis=0)
    through_env, env_cpu = np.max([env_steps(env, control_steps) for _ in range(repeats)], axis=0)
    env.close()
    return {
        "bench": "physics", "nv": int(model.nv), "timestep_s": float(model.opt.timestep),
        "raw_steps_per_s": float(raw), "raw_steps_per_cpu_s": float(raw_cpu),
        "raw_x_realtime": float(raw * model.opt.timestep),
        "env_physics_steps_per_s": float(through_env), "env_physics_steps_per_cpu_s": float(env_cpu),
        "env_control_steps_per_s": float(through_env / env.config.substeps),
        "env_over_raw": float(through_env / raw), "env_over_raw_cpu": float(env_cpu / raw_cpu),
        "steps": steps, "control_steps": control_steps, "repeats": repeats,
        "mujoco": mujoco.__version__, "python": platform.python_version(), "machine": platform.machine(),
    }


def format_table(r: dict) -> str:
    rows = [("raw mj_step loop", r["raw_steps_per_s"], r["raw_steps_per_cpu_s"], 1.0),
            ("DigitEnv.step (x substeps)", r["env_physics_steps_per_s"], r["env_physics_steps_per_cpu_s"],
             r["env_over_raw"])]
    lines = [f"{'loop':28s} {'physics steps/s':>16s} {'per CPU-s':>10s} {'vs raw':>7s}"]
    lines += [f"{name:28s} {sps:16,.0f} {cps:10,.0f} {ratio:7.2f}" for name, sps, cps, ratio in rows]
    lines.append(f"(env control steps/s: {r['env_control_steps_per_s']:,.0f}; "
                 f"raw physics = {r['raw_x_realtime']:.1f}x real time)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20000, help="raw physics steps per repeat")
    p.add_argument("--control-steps", type=int, default=1000, help="env control steps per repeat")
    p.add_argument("--repeats", type=int, default=3, help="repeats; the best is reported")
    a = p.parse_args(argv)
    r = run(a.steps, a.control_steps, a.repeats)
    print(format_table(r))
    print(json.dumps(r, sort_keys=True))
    return r


if __name__ == "__main__":
    main()
