"""``python -m ntp_lite reproduce --preset P``: every stage of the pipeline, end to end.

Stages run through the same ``run_cli`` functions as the individual subcommands (one way to do each thing), in
pipeline order. Each stage's metrics are written to ``<out>/results.json`` as soon as it finishes, and
``<out>/results.md`` holds the results table (paper number beside the kit's) and the scenario table.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from ntp_lite.cli import build_parser, load_stage
from ntp_lite.config import atomic_write_text, preset_name


def _plan(preset: str, seed: int, out: Path) -> list[tuple[str, str, list[str]]]:
    """(key, stage, argv) in pipeline order; ``{…}`` placeholders are filled from earlier results."""
    common = ["--preset", preset, "--seed", str(seed), "--out", str(out)]
    return [
        ("robot", "robot", common),
        ("teacher_rollouts", "rollout", ["--source", "teacher", "--jobs", "2", *common]),
        ("model_based_rollouts", "rollout", ["--source", "model_based", "--jobs", "2", *common]),
        ("retarget_synthetic", "retarget", ["--source", "synthetic", *common]),
        ("retarget_deepmimic", "retarget", ["--source", "deepmimic", *common]),
        ("retarget_video", "retarget", ["--source", "video", *common]),
        ("train", "train", ["--data", "{teacher_rollouts.dataset}", "{model_based_rollouts.dataset}",
                            "{retarget_synthetic.dataset}", "{retarget_deepmimic.dataset}",
                            "{retarget_video.dataset}", *common]),
        ("evaluate_teacher", "evaluate", ["--policy", "teacher", "--jobs", "2", *common]),
        ("evaluate_student", "evaluate", ["--policy", "{train.checkpoint}", "--jobs", "2", *common]),
        *((f"scenario_{sc}_{who}", "evaluate", ["--policy", policy, "--scenario", sc, "--jobs", "2", *common])
          for sc in SCENARIOS for who, policy in (("teacher", "teacher"), ("student", "{train.checkpoint}"))),
    ]


SCENARIOS = ("yaw", "gait", "command", "push", "friction", "payload", "legs")  # beyond the protocol


def _fill(argv: list[str], results: dict) -> list[str]:
    out = []
    for a in argv:
        if a.startswith("{") and a.endswith("}"):
            key, field = a[1:-1].split(".")
            out.append(str(results[key][field]))
        else:
            out.append(a)
    return out


def reproduce(preset: str | None, seed: int, out: str | Path) -> dict:
    preset = preset_name(preset)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {}
    parser = build_parser()
    for key, stage, argv in _plan(preset, seed, out):
        t0 = time.perf_counter()
        args = parser.parse_args([stage, *_fill(argv, results)])
        results[key] = {**load_stage(stage).run_cli(args), "wall_s": round(time.perf_counter() - t0, 1)}
        atomic_write_text(out / "results.json", json.dumps(results, indent=2, sort_keys=True, default=str) + "\n")
        print(f"[reproduce] {key}: {json.dumps(results[key], default=str)}", flush=True)
    return {"preset": preset, "results": str(out / "results.json"), **write_report(out, results, preset)}


# (results key, metric, label, paper's number or target) — the rows of the results table
_ROWS = [
    ("robot", "mass_kg", "robot mass [kg]", "45 (real Digit)"),
    ("robot", "com_height_m", "nominal CoM height [m]", "—"),
    ("teacher_rollouts", "fall_rate", "teacher rollouts: fall rate", "— (RL policy)"),
    ("teacher_rollouts", "mean_velocity_error", "teacher rollouts: velocity error [m/s]", "—"),
    ("teacher_rollouts", "episodes_per_hour", "teacher rollouts: episodes / hour", "—"),
    ("model_based_rollouts", "fall_rate", "model-based rollouts: fall rate", "—"),
    ("retarget_synthetic", "mean_keypoint_error_cm_kept", "synthetic retarget: keypoint error [cm]", "—"),
    ("retarget_deepmimic", "mean_keypoint_error_cm_kept", "DeepMimic retarget: keypoint error [cm]", "—"),
    ("retarget_video", "kept_fraction", "video stream: fraction kept by the cost filter", "low-cost subset"),
    ("train", "val_prediction_error", "prediction error on held-out teacher episodes", "—"),
    ("evaluate_teacher", "tracking_error_mean", "teacher tracking error [m]", "RL teacher: worse than student"),
    ("evaluate_teacher", "fall_rate", "teacher fall rate (protocol)", "—"),
    ("evaluate_student", "tracking_error_mean", "student tracking error [m]", "0.299 (align, concat)"),
    ("evaluate_student", "fall_rate", "student fall rate (protocol)", "—"),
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
    if any(k.startswith("evaluate_") for k in results):
        figures.append(_plot_tracking(out / "eval", fig_dir / "tracking_error.png"))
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


def _plot_tracking(eval_dir: Path, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    files = sorted(eval_dir.glob("*.npz"))
    if not files:
        return None
    fig, ax = plt.subplots(figsize=(5, 3))
    for f in files:
        d = np.load(f)
        ax.hist(d["errors"], bins=20, alpha=0.6, label=f"{f.stem} (falls {int(d['fell'].sum())})")
    ax.set(xlabel="tracking error [m]", ylabel="episodes")
    ax.legend(fontsize=7)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def add_cli_arguments(parser) -> None:
    pass


def run_cli(args) -> dict:
    return reproduce(args.preset, args.seed, args.out)
