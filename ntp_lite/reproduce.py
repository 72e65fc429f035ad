"""``python -m ntp_lite reproduce --preset P``: every built stage of the pipeline, end to end.

Stages run through the same ``run_cli`` functions as the individual subcommands (one way to do each thing), in
pipeline order. Each stage's metrics are written to ``<out>/results.json`` as soon as it finishes, and
``<out>/results.md`` holds the results table (paper number beside the kit's). A stage whose module is not built yet
stops the run with a message naming every missing stage; nothing is invented in its place.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from ntp_lite.cli import StageNotBuilt, build_parser, load_stage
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
    ]


def missing_stages(plan) -> list[str]:
    missing = []
    for _, stage, _ in plan:
        try:
            load_stage(stage)
        except StageNotBuilt:
            if stage not in missing:
                missing.append(stage)
    return missing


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
    plan = _plan(preset, seed, out)
    missing = missing_stages(plan)
    results: dict = {}
    parser = build_parser()
    for key, stage, argv in plan:
        if stage in missing:
            break
        t0 = time.perf_counter()
        args = parser.parse_args([stage, *_fill(argv, results)])
        results[key] = {**load_stage(stage).run_cli(args), "wall_s": round(time.perf_counter() - t0, 1)}
        atomic_write_text(out / "results.json", json.dumps(results, indent=2, sort_keys=True, default=str) + "\n")
        print(f"[reproduce] {key}: {json.dumps(results[key], default=str)}", flush=True)
    report = {"preset": preset, "results": str(out / "results.json")}
    if missing:
        msg = f"stopped: stages not built yet: {', '.join(missing)}"
        print(f"[reproduce] {msg}", flush=True)
        report["not_built"] = missing
    return report


def add_cli_arguments(parser) -> None:
    pass


def run_cli(args) -> dict:
    report = reproduce(args.preset, args.seed, args.out)
    if report.get("not_built"):
        import sys

        print(json.dumps(report, sort_keys=True))
        sys.exit(3)
    return report
