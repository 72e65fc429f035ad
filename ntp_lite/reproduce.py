"""``python -m ntp_lite reproduce --preset P``: every stage of the pipeline, end to end.

:func:`plan` is the main job as a recipe: a list of :class:`ntp_lite.pipeline.Step` (each stage's
``run(cfg, out, *, seed, jobs, …inputs)``, the function its CLI subcommand calls, with the preset's config), in
pipeline order; :func:`ntp_lite.pipeline.run` executes it and each stage names its output folder by
``config.stage_dir`` (a config hash, never ``jobs``). Each stage's metrics are written to ``<out>/results.json`` as
soon as it finishes, and ``<out>/results.md`` holds the results table (paper number beside the kit's) and the
scenario table."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from ntp_lite import pipeline
from ntp_lite.config import atomic_write_text, for_preset, preset_name
from ntp_lite.pipeline import Result, Step

SCENARIOS = ("yaw", "gait", "command", "push", "friction", "payload", "legs")  # beyond the protocol
# The student the main job trains, evaluates and can ship (``StudentPolicy.pretrained()``): the kit's recipe. Teacher
# data only; Gaussian noise (std 0.3, normalised) on the previous-action inputs while training; the cosine learning
# rate decayed to zero; and of the run's last weights (every 250 steps from step 3,000, and the final ones), the ones
# closed-loop selection chooses on 100 validation episodes inside the command-feedback loop (``ntp_lite.selection``).
# DEPARTURES from the paper, labelled: the input noise, the schedule's floor and the selection are kit levers, and the
# paper also trains on the action-free data (model-based and retargeted). The paper's own recipe, which falls here, is
# ``python -m ntp_lite study action_free``'s "the paper's recipe" row (docs/research_log.md has both measured).
STUDENT = (("teacher_rollouts",), {"action_input_noise": 0.3, "min_lr_ratio": 0.0, "keep_checkpoints": 4})
#: ``TrainConfig`` overrides of the two recipes notebook 05 trains: the kit's (``STUDENT``) and the paper's (all data)
RECIPES = {"kit": STUDENT[1], "paper": {}}


def plan(preset: str) -> list[Step]:
    """The main job's recipe: every stage with the preset's config, in pipeline order, as
    ``python -m ntp_lite STAGE --preset P --seed S --out DIR`` runs it (:mod:`ntp_lite.pipeline`)."""
    from ntp_lite import evaluate, robot, rollouts, selection, train  # the stages load torch / MuJoCo: when planned
    from ntp_lite.retarget import stage as retarget

    ecfg = for_preset(evaluate.EvalConfig, preset)
    rcfg = for_preset(retarget.RetargetRunConfig, preset)
    loop = evaluate.CommandFeedback()
    student = Result("select", "checkpoint")

    def evaluation(key, policy, scenario="protocol", **inputs):
        return Step(key, "evaluate", ecfg, {"policy": policy, "scenario": scenario, **inputs})

    data, overrides = STUDENT
    return [
        Step("robot", "robot", robot.RobotConfig.default()),
        # the teacher's episodes only: the model-based (observation-only) episodes are the paper's recipe's data,
        # which ``study action_free`` builds
        Step("teacher_rollouts", "rollout", rollouts.RolloutConfig.for_source("teacher", preset)),
        *(Step(f"retarget_{src}", "retarget", dataclasses.replace(rcfg, source=src))
          for src in ("synthetic", "deepmimic", "video")),
        evaluation("evaluate_teacher", "teacher"),
        Step("train", "train", for_preset(train.TrainConfig, preset).replace(**overrides),
             {"data": [Result(k, "dataset") for k in data]}),
        Step("select", "select", selection.in_the_loop(preset), {"checkpoints": [Result("train", "workdir")]}),
        evaluation("evaluate_student", student),
        # the same student inside the command-feedback loop (a departure, labelled in its row of the report)
        evaluation("evaluate_student_feedback", student, feedback=loop),
        *(evaluation(f"scenario_{sc}_{who}", "teacher" if who == "teacher" else student, sc)
          for sc in SCENARIOS for who in ("teacher", "student")),
    ]


def reproduce(preset: str | None, seed: int, out: str | Path) -> dict:
    preset = preset_name(preset)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    def done(key, results):  # each stage's metrics are on disk as soon as it finishes
        atomic_write_text(out / "results.json", json.dumps(results, indent=2, sort_keys=True, default=str) + "\n")
        print(f"[reproduce] {key}: {json.dumps(results[key], default=str)}", flush=True)

    results = pipeline.run(plan(preset), out, seed=seed, jobs=2, done=done)
    return {"preset": preset, "results": str(out / "results.json"), **write_report(out, results, preset)}


# (results key, metric, label, paper's number or target) — the rows of the results table
_ROWS = [
    ("robot", "mass_kg", "robot mass [kg]", "45 (real Digit)"),
    ("robot", "com_height_m", "nominal CoM height [m]", "—"),
    ("teacher_rollouts", "fall_rate", "teacher rollouts: fall rate", "— (RL policy)"),
    ("teacher_rollouts", "mean_velocity_error", "teacher rollouts: velocity error [m/s]", "—"),
    ("teacher_rollouts", "episodes_per_hour", "teacher rollouts: episodes / hour", "—"),
    ("retarget_synthetic", "mean_keypoint_error_cm_kept", "synthetic retarget: keypoint error [cm]", "—"),
    ("retarget_deepmimic", "mean_keypoint_error_cm_kept", "DeepMimic retarget: keypoint error [cm]", "—"),
    ("retarget_synthetic", "foot_slide_cm_per_step_kept", "synthetic retarget: stance-foot slide [cm/stance]",
     "≤ 1 (kit target)"),
    ("retarget_video", "foot_slide_cm_per_step_kept", "video retarget: stance-foot slide, kept clips [cm/stance]",
     "≤ 3 (kit target)"),
    ("retarget_video", "kept_fraction", "video stream: fraction kept by the cost filter", "low-cost subset"),
    ("train", "val_prediction_error", "student: prediction error on held-out teacher episodes", "—"),
    ("select", "step", "student: the training step whose weights selection chose (in the loop, 100 validation "
     "episodes)", "— (kit lever)"),
    ("select", "validation_falls", "student: falls of the chosen weights on the validation episodes", "—"),
    ("evaluate_teacher", "tracking_error_mean", "teacher tracking error [m]", "RL teacher: worse than student"),
    ("evaluate_teacher", "fall_rate", "teacher fall rate (protocol)", "—"),
    ("evaluate_student", "tracking_error_mean", "student tracking error [m] (kit recipe: teacher data, "
     "input-action noise 0.3, LR to zero, selection — departures)", "0.299 (align, concat)"),
    ("evaluate_student", "fall_rate", "student fall rate (protocol)", "—"),
    ("evaluate_student_feedback", "tracking_error_mean", "the same student with command feedback [m] (its command "
     "corrected by its measured path error — a departure)", "0.299 (no feedback)"),
    ("evaluate_student_feedback", "fall_rate", "the same student with command feedback: fall rate", "—"),
    ("evaluate_teacher", "speed_response_slope", "teacher speed response: slope of achieved on commanded v_x", "1"),
    ("evaluate_student", "speed_response_slope", "student speed response: slope of achieved on commanded v_x", "1"),
]


def write_report(out: Path, results: dict, preset: str) -> dict:
    """``results.md`` (paper vs kit, every number from this run) and figures under ``figures/``."""
    lines = [f"# ntp_lite results — preset `{preset}`", "",
             "Every kit number below was printed by this run (`results.json` has all metrics).", "",
             "| Quantity | Paper / target | Kit |", "|---|---|---|"]
    for key, metric, label, paper in _ROWS:
        if key in results and results[key].get(metric) is not None:
            v = results[key][metric]
            lines.append(f"| {label} | {paper} | {v:.4g} |" if isinstance(v, float) else f"| {label} | {paper} | {v} |")
    lines += _scenario_table(results)
    figures = []
    fig_dir = out / "figures"
    if "train" in results and Path(results["train"].get("log", "")).is_file():
        figures.append(_plot_training(Path(results["train"]["log"]), fig_dir / "training.png"))
    protocol = {k.removeprefix("evaluate_"): Path(v["errors"]) for k, v in results.items()
                if k.startswith("evaluate_") and v.get("errors")}
    if protocol:
        figures.append(_plot_tracking(protocol, fig_dir / "tracking_error.png"))
        figures.append(_plot_tracking_by_yaw(protocol, fig_dir / "tracking_by_yaw.png"))
    figures = [str(f) for f in figures if f is not None]
    lines += ["", *(f"![{Path(f).stem}]({Path(f).relative_to(out)})" for f in figures)]
    md = atomic_write_text(out / "results.md", "\n".join(lines) + "\n")
    return {"report": str(md), "figures": figures}


def _scenario_table(results: dict) -> list[str]:
    """One row per scenario cell: tracking error [m] (95 % CI) and falls, teacher beside student."""
    rows = []
    for sc in SCENARIOS:
        t, st = results.get(f"scenario_{sc}_teacher"), results.get(f"scenario_{sc}_student")
        if not t or not st:
            continue
        for a, b in zip(t["cells"], st["cells"], strict=True):
            rows.append(f"| {sc} | {a['cell']} | " + " | ".join(
                f"{c['tracking_error_mean']:.3f} [{c['tracking_error_ci95'][0]:.3f}, {c['tracking_error_ci95'][1]:.3f}]"
                f" · {c['falls']}/{c['episodes']} · vx {c['achieved_vx_mean']:+.2f}" for c in (a, b)) + " |")
    if not rows:
        return []
    return ["", "## Scenarios (`python -m ntp_lite evaluate --scenario …`)", "",
            "Tracking error [m] with its bootstrap 95 % CI · falls / episodes · achieved forward velocity [m/s].", "",
            "| Scenario | Cell | Teacher | Student |", "|---|---|---|---|", *rows]


def _plot_training(log_csv: Path, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    log = pd.read_csv(log_csv)
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.plot(log["step"], log["train_loss"], label="train loss")
    val = log.dropna(subset=["val_prediction_error"])
    ax.plot(val["step"], val["val_prediction_error"], "o-", label="val prediction error")
    ax.set(xlabel="step", ylabel="MSE (normalised)", yscale="log")
    ax.legend()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _plot_tracking(files: dict[str, Path], path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(5, 3))
    for name, f in files.items():
        d = np.load(f)
        ax.hist(d["errors"], bins=20, alpha=0.6, label=f"{name} (falls {int(d['fell'].sum())})")
    ax.set(xlabel="tracking error [m]", ylabel="episodes")
    ax.legend(fontsize=7)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _plot_tracking_by_yaw(files: dict[str, Path], path: Path, bins: int = 8):
    """Mean tracking error (± its standard error) by commanded yaw rate, one line per policy: the paper's view of
    how tracking varies across turning commands. Protocol episodes are binned on equal-width yaw-rate bins over the
    commands' range; a fallen episode counts with its error, as in the protocol's mean; empty bins are left out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    data = {name: np.load(f) for name, f in sorted(files.items(), key=lambda kv: kv[0] != "teacher")}
    yaw = np.concatenate([d["commands"][:, 2] for d in data.values()])
    edges = np.linspace(yaw.min(), yaw.max() + 1e-9, bins + 1)
    centres = (edges[:-1] + edges[1:]) / 2
    fig, ax = plt.subplots(figsize=(7.2, 3.6))
    for name, d in data.items():
        idx = np.digitize(d["commands"][:, 2], edges) - 1
        err = d["errors"]
        stats = [(c, err[idx == i].mean(), err[idx == i].std() / np.sqrt((idx == i).sum()))
                 for i, c in enumerate(centres) if (idx == i).any()]
        c, m, se = (np.array(v) for v in zip(*stats, strict=True))
        ax.errorbar(c, m, yerr=se, marker="o", capsize=3,
                    label=f"{name}: {err.mean():.3f} m, falls {int(d['fell'].sum())} / {len(err)}")
    ax.set(xlabel="commanded yaw rate [rad/s]", ylabel="tracking error [m]", ylim=(0, None))
    ax.legend(fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def add_cli_arguments(parser) -> None:
    pass


def run_cli(args) -> dict:
    return reproduce(args.preset, args.seed, args.out)
