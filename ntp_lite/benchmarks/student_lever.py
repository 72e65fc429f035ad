"""One row of the README's student lever table: teacher data -> training -> closed-loop protocol, end to end.

A row is a JSON spec; every field is optional (defaults: the default preset):

* ``teacher``: ``TeacherConfig`` overrides for the data, e.g. ``{"swing_feedback": 0, "step_hurry": 0}``;
* ``episodes``, ``noise`` (per-episode σ levels [rad]), ``warmups`` (per-episode warm-ups [s]), ``seed``;
* ``pushes`` (share of episodes with one 60 N push), ``perturbed_starts`` (share starting from a perturbed pose);
* ``commands``: ``CommandRange`` overrides of the teacher's command distribution, e.g. ``{"std": [0.4, 0.1, 0.4]}``;
* ``command_changes``: extra command draws per episode at random times (piecewise-constant commands);
* ``keep_before_fall``: keep each fallen episode up to this many seconds before its fall instead of dropping it;
* ``train``: ``TrainConfig`` overrides, e.g. ``{"steps": 8000, "action_input_noise": 0.3}``;
* ``context``: the model's context K;
* ``dagger``: ``{"rounds": N, "episodes": M}`` adds N DAgger rounds (``ntp_lite.dagger``, departs from the paper)
  whose shadow teacher is the data's teacher;
* ``eval_episodes``: protocol episodes (default 245), seed 0, the same paired commands as
  ``python -m ntp_lite evaluate --policy teacher``.

Data and checkpoints are cached under ``--out`` (a rerun resumes), and the last stdout line is one JSON object.

    .venv/bin/python -m ntp_lite.benchmarks.student_lever --out runs/levers/noise03 \\
        --spec '{"episodes": 600, "noise": [0, 0.01, 0.02, 0.03], "warmups": [0, 1]}'
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from ntp_lite.dagger import DaggerConfig
from ntp_lite.dagger import run as dagger_run
from ntp_lite.dataset import open_dataset
from ntp_lite.evaluate import EvalConfig, StudentFactory, evaluate
from ntp_lite.rollouts import RolloutConfig, rollout
from ntp_lite.train import TrainConfig, train


def run(spec: dict, out: Path, jobs: int = 2) -> dict:
    t0 = time.perf_counter()
    base = RolloutConfig.default()
    cfg = dataclasses.replace(
        base, teacher=dataclasses.replace(base.teacher, **spec.get("teacher", {})),
        episodes=spec.get("episodes", base.episodes),
        commands=dataclasses.replace(base.commands, **{k: tuple(v) for k, v in spec.get("commands", {}).items()}),
        action_noise_levels=tuple(spec.get("noise", base.action_noise_levels)),
        warmup_levels=tuple(spec.get("warmups", base.warmup_levels)),
        push_probability=spec.get("pushes", base.push_probability),
        perturbed_start_fraction=spec.get("perturbed_starts", base.perturbed_start_fraction),
        command_changes=spec.get("command_changes", base.command_changes),
        keep_before_fall=spec.get("keep_before_fall", base.keep_before_fall))
    data = rollout(cfg, out / "data", seed=spec.get("seed", 0), jobs=jobs, progress=False)
    tcfg = TrainConfig.default().replace(**spec.get("train", {}))
    if "context" in spec:
        tcfg = tcfg.replace(model=tcfg.model.replace(context=spec["context"]))
    rounds = []
    if "dagger" in spec:
        dcfg = DaggerConfig(**spec["dagger"])
        dcfg = dataclasses.replace(dcfg, rollout=dataclasses.replace(dcfg.rollout, teacher=cfg.teacher))
        tr, rounds = dagger_run(tcfg, [open_dataset(out / "data")], out / "dagger", dcfg, jobs=jobs)
    else:
        tr = train(tcfg, [open_dataset(out / "data")], out / "train", progress=False)
    ecfg = dataclasses.replace(EvalConfig.default(), episodes=spec.get("eval_episodes", 245))
    res = evaluate(StudentFactory(tr.checkpoint), ecfg, seed=0, jobs=jobs)
    np.savez(out / "eval.npz", commands=res.commands, errors=res.errors, fell=res.fell, fall_time=res.fall_time)
    alive = ~res.fell
    return {"spec": spec, "data_falls": data["falls"], "data_kept": data["kept"],
            "val_prediction_error": tr.val_prediction_error, "checkpoint": tr.checkpoint,
            **res.summary(ecfg.bootstrap, 0),
            "tracking_error_survivors": float(res.errors[alive].mean()) if alive.any() else None,
            "dagger_rounds": rounds,
            "median_fall_time_s": float(np.nanmedian(res.fall_time)) if res.fell.any() else None,
            "wall_s": round(time.perf_counter() - t0, 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--spec", default="{}", help="JSON spec of the row (see the module docstring)")
    p.add_argument("--out", required=True)
    p.add_argument("--jobs", type=int, default=2)
    a = p.parse_args()
    print(json.dumps(run(json.loads(a.spec), Path(a.out), a.jobs), default=str))


if __name__ == "__main__":
    main()
