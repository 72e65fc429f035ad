"""One row of the student lever table: teacher data -> training -> closed-loop protocol, end to end.

The table: docs/research_log.md, "The student walks: the lever table" (also docs/student_levers.csv); the rows
measured since 21 December 2026 are lines of docs/results/levers.jsonl (``--table`` prints them by lever and seed).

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
  ``python -m ntp_lite evaluate --policy teacher``;
* ``feedback``: ``CommandFeedback`` overrides (``{}`` for its defaults; ``envelope`` as ``CommandRange`` overrides,
  e.g. ``{"start_s": 0, "ramp_s": 0, "envelope": {"lo": [-9, -9, -9], "hi": [9, 9, 9], "yaw_limit_fast": 9}}`` for
  a loop closed from the first tick with no envelope): the student is evaluated inside the command
  feedback loop (``ntp_lite.evaluate.FeedbackPolicy``, departs from the paper); the training is the same as without;
* ``select``: ``SelectConfig`` overrides (``{}`` for its defaults: 100 validation episodes): the protocol evaluates
  the weights closed-loop checkpoint selection (``ntp_lite.selection``) chooses among the run's kept ones
  (``"train": {"keep_checkpoints": N}``) and its final ones, each candidate evaluated inside the row's loop when it
  has ``feedback``.

Data and checkpoints are cached under ``--out`` (a rerun resumes; the data is shared by every row with the same data
spec, each training config gets its own ``train-<hash>`` folder, ``eval-<hash>.npz`` and ``row-<hash>.json``), and the
last stdout line is the row as one JSON object.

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

from ntp_lite.config import ConfigError, atomic_write_text, config_hash, override
from ntp_lite.dagger import DaggerConfig
from ntp_lite.dagger import run as dagger_run
from ntp_lite.dataset import open_dataset
from ntp_lite.evaluate import CommandFeedback, EvalConfig, StudentFactory, evaluate
from ntp_lite.rollouts import RolloutConfig, rollout
from ntp_lite.selection import SelectConfig, select
from ntp_lite.train import TrainConfig, train


def configs(spec: dict) -> tuple[RolloutConfig, TrainConfig, EvalConfig, CommandFeedback | None]:
    """The row's data, training and evaluation configs and its loop: the default preset's with the spec's keys (the
    sub-dicts in :func:`ntp_lite.config.override`'s dialect)."""
    base = RolloutConfig.default()
    named = {"episodes": "episodes", "noise": "action_noise_levels", "warmups": "warmup_levels",
             "pushes": "push_probability", "perturbed_starts": "perturbed_start_fraction",
             "command_changes": "command_changes", "keep_before_fall": "keep_before_fall"}
    cfg = override(base, {"teacher": spec.get("teacher", {}), "commands": spec.get("commands", {}),
                          **{path: spec[key] for key, path in named.items() if key in spec}})
    tcfg = override(TrainConfig.default(), spec.get("train", {}))
    if "context" in spec:
        tcfg = override(tcfg, {"model.context": spec["context"]})
    ecfg = dataclasses.replace(EvalConfig.default(), episodes=spec.get("eval_episodes", 245))
    return cfg, tcfg, ecfg, feedback_of(spec)


def run(spec: dict, out: Path, jobs: int = 2) -> dict:
    t0 = time.perf_counter()
    cfg, tcfg, ecfg, feedback = configs(spec)
    if "select" in spec and not tcfg.keep_checkpoints:  # before any work
        raise ConfigError('spec "select": needs "train": {"keep_checkpoints": N} (N >= 1): the candidates')
    data = rollout(cfg, out / "data", seed=spec.get("seed", 0), jobs=jobs, progress=False)
    rounds = []
    # one folder per training config and DAgger spec, so rows that share data (e.g. training seeds) never overwrite
    # each other's checkpoints or evaluations
    run_id = config_hash(tcfg, spec.get("dagger"))
    if "dagger" in spec:
        dcfg = DaggerConfig(**spec["dagger"])
        dcfg = dataclasses.replace(dcfg, rollout=dataclasses.replace(dcfg.rollout, teacher=cfg.teacher))
        tr, rounds = dagger_run(tcfg, [open_dataset(out / "data")], out / f"dagger-{run_id}", dcfg, jobs=jobs)
    else:
        tr = train(tcfg, [open_dataset(out / "data")], out / f"train-{run_id}", progress=False)
    checkpoint, selected = tr.checkpoint, None
    if "select" in spec:
        scfg = dataclasses.replace(override(SelectConfig.default(), spec["select"]), feedback=feedback)
        selected = select([tr.workdir], scfg, out / "select", jobs=jobs)
        checkpoint = selected["checkpoint"]
        run_id += f"-select-{config_hash(scfg)}"
    if feedback is not None:
        run_id += f"-feedback-{config_hash(feedback)}"
    res = evaluate(StudentFactory(checkpoint, feedback=feedback), ecfg, seed=0, jobs=jobs)
    np.savez(out / f"eval-{run_id}.npz", commands=res.commands, errors=res.errors, fell=res.fell,
             fall_time=res.fall_time)
    alive = ~res.fell
    row = {"spec": spec, "data_falls": data["falls"], "data_kept": data["kept"],
            "val_prediction_error": tr.val_prediction_error, "checkpoint": checkpoint,
            **({} if selected is None else {"selection": {
                k: selected[k] for k in ("step", "validation_seed", "validation_episodes", "validation_falls",
                                         "validation_tracking_error", "candidates")}}),
            **res.summary(ecfg.bootstrap, 0),
            "tracking_error_survivors": float(res.errors[alive].mean()) if alive.any() else None,
            "dagger_rounds": rounds,
            "median_fall_time_s": float(np.nanmedian(res.fall_time)) if res.fell.any() else None,
            "wall_s": round(time.perf_counter() - t0, 1)}
    atomic_write_text(out / f"row-{run_id}.json", json.dumps(row, default=str) + "\n")
    return row


def feedback_of(spec: dict) -> CommandFeedback | None:
    """The row's command-feedback loop: ``spec["feedback"]`` as ``CommandFeedback`` overrides (``envelope`` a nested
    ``CommandRange``), or None without the key."""
    return None if "feedback" not in spec else override(CommandFeedback(), spec["feedback"])


def lever_of(spec: dict) -> tuple[str, int, int]:
    """(the lever: the spec without its seeds, as sorted JSON; data seed; training seed) of a row's spec."""
    lever = {k: v for k, v in spec.items() if k != "seed"}
    train_cfg = {k: v for k, v in lever.get("train", {}).items() if k != "seed"}
    lever = {k: v for k, v in lever.items() if k != "train"} | ({"train": train_cfg} if train_cfg else {})
    return json.dumps(lever, sort_keys=True), int(spec.get("seed", 0)), int(spec.get("train", {}).get("seed", 0))


def reliability_table(rows: list[dict], teacher_tracking: float) -> str:
    """Markdown: one line per lever with every (data seed, training seed) run's falls / tracking / ratio to the
    teacher on the same paired commands, and the min / median / max of falls and ratio over the runs."""
    groups: dict[str, list[tuple[int, int, dict]]] = {}
    for r in rows:
        lever, data_seed, train_seed = lever_of(r["spec"])
        groups.setdefault(lever, []).append((data_seed, train_seed, r))
    out = ["| Lever (spec without seeds) | Runs: data seed/training seed → falls of N, tracking [m], ratio, slope "
           "| Falls min / median / max | Ratio min / median / max |", "|---|---|---|---|"]
    for lever, runs in groups.items():
        runs.sort(key=lambda x: (x[0], x[1]))
        cells = [f"{d}/{t}: {r['falls']}/{r['episodes']}, {r['tracking_error_mean']:.3f}, "
                 f"{r['tracking_error_mean'] / teacher_tracking:.2f}×, "
                 + (f"{r['speed_response_slope']:.2f}" if r.get("speed_response_slope") is not None else "—")
                 for d, t, r in runs]
        falls = np.array([r["falls"] for *_, r in runs])
        ratio = np.array([r["tracking_error_mean"] for *_, r in runs]) / teacher_tracking
        out.append(f"| `{lever}` | {'; '.join(cells)} | {falls.min()} / {np.median(falls):g} / {falls.max()} | "
                   f"{ratio.min():.2f} / {np.median(ratio):.2f} / {ratio.max():.2f} |")
    return "\n".join(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--spec", default="{}", help="JSON spec of the row (see the module docstring)")
    p.add_argument("--out", help="the row's folder (data; checkpoints and evaluations per training config)")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--table", metavar="ROWS_JSONL", help="print the reliability table of the rows in this file "
                   "(one JSON row per line, as this script prints them; teacher tracking from --teacher-tracking)")
    p.add_argument("--teacher-tracking", type=float, default=None, metavar="M",
                   help="the teacher's protocol tracking error on the same commands [m], for the ratio")
    a = p.parse_args()
    if a.table:
        if a.teacher_tracking is None or not a.teacher_tracking > 0:
            p.error("--teacher-tracking: a positive tracking error [m] is needed with --table")
        rows = [json.loads(line) for line in Path(a.table).read_text().splitlines() if line.strip()]
        print(reliability_table([r for r in rows if "falls" in r and "spec" in r], a.teacher_tracking))
        return
    if not a.out:
        p.error("--out: required to run a row")
    print(json.dumps(run(json.loads(a.spec), Path(a.out), a.jobs), default=str))


if __name__ == "__main__":
    main()
