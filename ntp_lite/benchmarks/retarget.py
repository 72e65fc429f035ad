"""Retargeting throughput on one core: frames/s of the full pipeline (scaling + per-frame IK + trajectory
optimisation), next to the per-frame IK alone (the reference measured in the same run). Forward-walking synthetic
clips; the machine's load shows up directly in these numbers, so compare runs made back to back.

    .venv/bin/python -m ntp_lite.benchmarks.retarget [--seconds 10] [--clips 2]
"""

from __future__ import annotations

import argparse
import json
import time

from ntp_lite import motion as M
from ntp_lite import retarget as R


def run(seconds: float = 10.0, clips: int = 2) -> dict:
    rt = R.Retargeter()  # single-threaded BLAS by default (RetargetConfig.single_thread_blas)
    frames = t_ik = t_all = 0.0
    for seed in range(clips):
        clip = M.synthesize_gait(M.GaitConfig(duration_s=seconds), seed=seed, kind="forward")
        t0 = time.perf_counter()
        tg = R.scale_targets(clip)
        Q = rt.per_frame_ik(tg)
        t1 = time.perf_counter()
        V = rt.finite_difference_velocities(Q)
        Q, V, _ = rt.optimize(Q, V, tg)
        t2 = time.perf_counter()
        frames += tg.n_frames
        t_ik += t1 - t0
        t_all += t2 - t0
    return {"bench": "retarget", "frames": int(frames), "frames_per_second": frames / t_all,
            "ik_only_frames_per_second": frames / t_ik, "full_over_ik_only": t_all / t_ik,
            "optimisation_share": 1 - t_ik / t_all}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--clips", type=int, default=2)
    a = ap.parse_args()
    print(json.dumps(run(a.seconds, a.clips)))


if __name__ == "__main__":
    main()
