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
* ``command_channel``: ``"effective"`` records the teacher's hidden state in the observations' command field
  (``RolloutConfig.command_channel``); the student is then evaluated beside a shadow teacher that supplies it;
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

A row is a recipe of pipeline steps (:func:`steps`; :mod:`ntp_lite.pipeline`): each stage caches its output under
``--out`` in its own folder (``datasets/``, ``train/``, ``select/``, ``eval/``: rows that share data or a training
reuse them, a rerun resumes), and the last stdout line is the row as one JSON object (its ``evaluation`` folder holds
the protocol's ``episodes.csv`` and ``errors.npz``).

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

from ntp_lite.config import ConfigError, add_common_flags, override
from ntp_lite.dagger import DaggerConfig
from ntp_lite.evaluate import CommandFeedback, EvalConfig
from ntp_lite.evaluate.metrics import SUMMARY_KEYS
from ntp_lite.rollouts import RolloutConfig
from ntp_lite.selection import SelectConfig
from ntp_lite.train import TrainConfig


def configs(spec: dict) -> tuple[RolloutConfig, TrainConfig, EvalConfig, CommandFeedback | None]:
    """The row's data, training and evaluation configs and its loop: the default preset's with the spec's keys (the
    sub-dicts in :func:`ntp_lite.config.override`'s dialect)."""
    base = RolloutConfig.default()
    named = {"episodes": "episodes", "noise": "action_noise_levels", "warmups": "warmup_levels",
             "pushes": "push_probability", "perturbed_starts": "perturbed_start_fraction",
             "command_changes": "command_changes", "keep_before_fall": "keep_before_fall",
             "command_channel": "command_channel"}
    cfg = override(base, {"teacher": spec.get("teacher", {}), "commands": spec.get("commands", {}),
                          **{path: spec[key] for key, path in named.items() if key in spec}})
    tcfg = override(TrainConfig.default(), spec.get("train", {}))
    if "context" in spec:
        tcfg = override(tcfg, {"model.context": spec["context"]})
    ecfg = dataclasses.replace(EvalConfig.default(), episodes=spec.get("eval_episodes", 245))
    return cfg, tcfg, ecfg, feedback_of(spec)


def steps(spec: dict) -> list:
    """The row as a recipe (:mod:`ntp_lite.pipeline`): the teacher's data at the spec's data seed, the training at its
    training seed (or DAgger over it), closed-loop selection when asked, and the protocol at seed 0 (the paired
    commands of ``evaluate --policy teacher``), inside the row's loop when it has one."""
    from ntp_lite.pipeline import Result, Step

    cfg, tcfg, ecfg, feedback = configs(spec)
    if "select" in spec and not tcfg.keep_checkpoints:
        raise ConfigError('spec "select": needs "train": {"keep_checkpoints": N} (N >= 1): the candidates')
    data = [Result("data", "dataset")]
    out = [Step("data", "rollout", cfg, {"progress": False}, seed=spec.get("seed", 0))]
    if "dagger" in spec:
        dcfg = DaggerConfig(**spec["dagger"])
        dcfg = dataclasses.replace(dcfg, rollout=dataclasses.replace(dcfg.rollout, teacher=cfg.teacher))
        out.append(Step("train", "dagger", tcfg, {"dagger": dcfg, "data": data, "progress": False}, seed=tcfg.seed))
    else:
        out.append(Step("train", "train", tcfg, {"data": data, "progress": False}, seed=tcfg.seed))
    student = Result("train", "checkpoint")
    if "select" in spec:
        scfg = dataclasses.replace(override(SelectConfig.default(), spec["select"]), feedback=feedback)
        out.append(Step("select", "select", scfg, {"checkpoints": [Result("train", "workdir")]}, seed=0))
        student = Result("select", "checkpoint")
    out.append(Step("protocol", "evaluate", ecfg, {"policy": student, "feedback": feedback}, seed=0))
    return out


def run(spec: dict, out: Path, jobs: int = 2) -> dict:
    """The row: :func:`steps` run under ``out`` (every stage cached in its folder), then its numbers."""
    import pandas as pd

    from ntp_lite import pipeline

    t0 = time.perf_counter()
    res = pipeline.run(steps(spec), out, jobs=jobs)
    tr, ev, selected = res["train"], res["protocol"], res.get("select")
    episodes = pd.read_csv(ev["table"])
    fell = episodes["fell"].astype(bool).to_numpy()
    metrics = {k: ev[k] for k in SUMMARY_KEYS}
    row = {"spec": spec, "data_falls": res["data"]["falls"], "data_kept": res["data"]["kept"],
           "val_prediction_error": tr["val_prediction_error"], "checkpoint": (selected or tr)["checkpoint"],
           **({} if selected is None else {"selection": {
               k: selected[k] for k in ("step", "validation_seed", "validation_episodes", "validation_falls",
                                        "validation_tracking_error", "candidates")}}),
           **metrics,
           "tracking_error_survivors": float(episodes["tracking_error"][~fell].mean()) if (~fell).any() else None,
           "dagger_rounds": tr.get("dagger_rounds", []),
           "median_fall_time_s": float(episodes["fall_time"][fell].median()) if fell.any() else None,
           "evaluation": str(Path(ev["table"]).parent),
           "wall_s": round(time.perf_counter() - t0, 1)}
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
    add_common_flags(p, jobs=2)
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
