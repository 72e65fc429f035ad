"""How much joint-level error the teacher survives: falls under OU noise on its targets, per teacher setting.

Each episode is an ordinary teacher rollout of the default preset (``ntp_lite.rollouts.run_episode``, random
command, 10 s) with one noise level σ on every executed target and one warm-up, for ``TeacherConfig()`` with any
override: ``--set hurry_after_steps=0 --set integrator_step_limit=0.15`` gives the default preset's data teacher,
i.e. the numbers ``python -m ntp_lite rollout --action-noise σ --warmup W`` reports.
The basin table (docs/research_log.md, "What we changed: swing-foot feedback and step-time adaptation"; also
docs/teacher_basin.csv) comes from it, each row one invocation of this script.
``--protocol N`` instead runs that teacher on the paper's protocol with N episodes (``ntp_lite.evaluate``, seed 0,
the commands every student is compared on) and prints its tracking error: what a teacher setting costs
in tracking, which the data's teacher passes on to the student.

    .venv/bin/python -m ntp_lite.benchmarks.teacher_basin --sigma 0.03 --episodes 60 [--warmup 1.0] \\
        [--set swing_feedback=0]
    .venv/bin/python -m ntp_lite.benchmarks.teacher_basin --protocol 100 --set hurry_after_steps=0 \\
        --set integrator_step_limit=0.15
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
from multiprocessing import Pool

import numpy as np

from ntp_lite.config import add_common_flags, override, parse_set
from ntp_lite.evaluate import EvalConfig, TeacherPolicy, evaluate
from ntp_lite.rollouts import RolloutConfig, run_episode
from ntp_lite.sim import DigitEnv
from ntp_lite.teacher import TeacherConfig


def _episode(args):
    cfg, seed = args
    env = DigitEnv(cfg.env)
    try:
        res, _ = run_episode(env, cfg, seed)
    finally:
        env.close()
    return bool(res.fell), res.fall_time, res.episode.meta.get("velocity_error")


def basin(sigma: float, episodes: int, warmup: float = 1.0, seed: int = 0, jobs: int = 2, **teacher) -> dict:
    base = RolloutConfig.default()
    cfg = dataclasses.replace(base, teacher=override(TeacherConfig(), teacher, where="--set "), warmup=warmup,
                              warmup_levels=(), action_noise_levels=(sigma,))
    with Pool(jobs) as pool:
        rows = pool.map(_episode, [(cfg, seed + i) for i in range(episodes)])
    fell = np.array([r[0] for r in rows])
    survival = [r[1] if r[0] else cfg.env.episode_seconds for r in rows]
    err = [r[2] for r in rows if not r[0] and r[2] is not None]
    return {"sigma": sigma, "warmup": warmup, "teacher": teacher, "episodes": episodes, "falls": int(fell.sum()),
            "fall_rate": float(fell.mean()), "mean_survival_s": float(np.mean(survival)),
            "velocity_error_kept": float(np.mean(err)) if err else None}


def protocol(episodes: int, jobs: int = 2, **teacher) -> dict:
    cfg = dataclasses.replace(EvalConfig.default(), episodes=episodes)
    teacher_cfg = override(TeacherConfig(), teacher, where="--set ")
    res = evaluate(functools.partial(TeacherPolicy, teacher_cfg), cfg, seed=0, jobs=jobs)
    return {"protocol_episodes": episodes, "teacher": teacher, **res.summary(cfg.bootstrap, 0)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sigma", type=float, default=None, help="OU noise std on all 20 targets [rad]")
    p.add_argument("--protocol", type=int, default=None, metavar="N",
                   help="instead: the teacher's tracking error on the protocol with N episodes")
    p.add_argument("--episodes", type=int, default=60)
    p.add_argument("--warmup", type=float, default=1.0, help="zero-command warm-up [s]; 0 = walk from t = 0")
    add_common_flags(p, seed=0, seed_help="episode i uses seed + i", jobs=2)
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="TeacherConfig override, e.g. swing_feedback=0 (repeatable)")
    a = p.parse_args()
    over = parse_set(a.set)
    if (a.sigma is None) == (a.protocol is None):
        p.error("give one of --sigma and --protocol")
    if a.protocol is not None:
        print(json.dumps(protocol(a.protocol, a.jobs, **over)))
    else:
        print(json.dumps(basin(a.sigma, a.episodes, a.warmup, a.seed, a.jobs, **over)))


if __name__ == "__main__":
    main()
