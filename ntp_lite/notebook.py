"""Helpers for the notebooks only: the artifacts they pass along, videos and diagrams. The library never imports
this module.

**The story** (:func:`story_data`): notebook 02 writes teacher and model-based rollouts under
``runs/<preset>/02_teacher/``, notebook 03 retargeted clips under ``runs/<preset>/03_retargeting/``, and notebooks 04
and 05 tokenise and train on exactly those datasets. Each is the stage's own ``run(cfg, out, seed=…)`` with the
configs of :func:`story_configs`; stages resume, so a later notebook finds the earlier one's data for free, and a
notebook run alone builds what it needs.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from ntp_lite.model import ModelConfig

#: Size of the story's datasets per preset: (teacher episodes, model-based episodes, retargeted clips, clip [s])
STORY_SIZES = {"tiny": (2, 1, 2, 2.0), "default": (24, 12, 8, 10.0), "paper": (24, 12, 8, 10.0)}


def runs_root() -> Path:
    """``runs/`` at the repository root when working inside a checkout (from its root or its ``notebooks/``),
    else ``./runs``."""
    here = Path.cwd().resolve()
    for d in (here, *here.parents):
        if (d / "notebooks").is_dir() and (d / "ntp_lite").is_dir():
            return d / "runs"
    return here / "runs"


def story_dir(preset: str, notebook: str) -> Path:
    """Where notebook ``notebook`` (e.g. ``"02_teacher"``) writes its artifacts: ``runs/<preset>/<notebook>``."""
    return runs_root() / preset / notebook


def story_configs(preset: str | None = None) -> dict:
    """The configs of the story's datasets: ``teacher`` and ``model_based`` (``RolloutConfig``), ``retarget``
    (``RetargetRunConfig``, synthetic gaits), sized by :data:`STORY_SIZES`."""
    from ntp_lite.config import for_preset, preset_name
    from ntp_lite.retarget import RetargetRunConfig
    from ntp_lite.rollouts import RolloutConfig

    preset = preset_name(preset)
    n_teacher, n_model_based, clips, seconds = STORY_SIZES[preset]
    return {"teacher": dataclasses.replace(RolloutConfig.for_source("teacher", preset), episodes=n_teacher),
            "model_based": dataclasses.replace(RolloutConfig.for_source("model_based", preset),
                                               episodes=n_model_based),
            "retarget": dataclasses.replace(for_preset(RetargetRunConfig, preset), source="synthetic", clips=clips,
                                            clip_seconds=seconds)}


def story_data(preset: str | None = None, seed: int = 0, jobs: int = 1) -> dict[str, Path]:
    """The story's datasets ``{"teacher", "model_based", "retarget"}`` -> folder, built where missing (notebooks
    02 and 03 build them; 04 and 05 read them): three :mod:`ntp_lite.pipeline` steps."""
    from ntp_lite import pipeline
    from ntp_lite.config import preset_name

    preset = preset_name(preset)
    cfgs = story_configs(preset)
    steps = [*(pipeline.Step(src, "rollout", cfgs[src], {"progress": False}, out=story_dir(preset, "02_teacher"))
               for src in ("teacher", "model_based")),
             pipeline.Step("retarget", "retarget", cfgs["retarget"], out=story_dir(preset, "03_retargeting"))]
    return {k: Path(v["dataset"]) for k, v in pipeline.run(steps, runs_root(), seed=seed, jobs=jobs).items()}


def main_job_dataset(preset: str | None = None, source: str = "teacher", seed: int = 0) -> Path | None:
    """The ``source`` rollout dataset (``teacher`` or ``model_based``) that ``make reproduce`` (``python -m ntp_lite
    reproduce --preset P --seed S --out runs/<P>``) wrote, or None where that run has not finished it. Notebooks
    train on it in place of the story's smaller dataset: the main job's data is what the shipped student saw."""
    from ntp_lite.config import preset_name, stage_dir
    from ntp_lite.dataset import DatasetError, open_dataset
    from ntp_lite.rollouts import RolloutConfig

    preset = preset_name(preset)
    cfg = RolloutConfig.for_source(source, preset)
    folder = stage_dir(runs_root() / preset, "rollout", cfg.source, cfg, seed)
    try:
        open_dataset(folder)
    except (DatasetError, FileNotFoundError):
        return None
    return folder


def mediapy_module():
    """``mediapy``, set to the ffmpeg binary that imageio-ffmpeg ships when none is on PATH (outside ``make``)."""
    import shutil

    import mediapy

    if not shutil.which("ffmpeg"):
        import imageio_ffmpeg

        mediapy.set_ffmpeg(imageio_ffmpeg.get_ffmpeg_exe())
    return mediapy


def show_video(frames, fps: float = 50.0, **kwargs) -> None:
    """``mediapy.show_video`` in a notebook (:func:`mediapy_module`'s ffmpeg)."""
    mediapy_module().show_video(frames, fps=fps, **kwargs)


def token_diagram(cfg: ModelConfig, steps: int = 3, ax=None):
    """Draw which token's output predicts what for ``cfg``'s layout (notebook 04). Returns the axes."""
    import matplotlib.pyplot as plt

    ax = ax or plt.subplots(figsize=(2.2 * steps * cfg.tokens_per_step, 2.4))[1]
    if cfg.token_layout == "concat":
        inputs = [f"[o{t}, ā{t}]" for t in range(steps)]
        outputs = [f"[o{t + 1}, a{t}]" for t in range(steps)]
    else:
        inputs = [s for t in range(steps) for s in (f"o{t}", f"ā{t}")]
        outputs = ([s for t in range(steps) for s in (f"o{t + 1}", f"a{t}")] if cfg.alignment == "aligned"
                   else [s for t in range(steps) for s in (f"ā{t} = a{t - 1}", f"o{t + 1}")])
    for i, (a, b) in enumerate(zip(inputs, outputs, strict=True)):
        colour = "tab:blue" if a.startswith(("o", "[")) else "tab:orange"
        ax.annotate("", xy=(i, 1.75), xytext=(i, 0.25), arrowprops={"arrowstyle": "->", "color": "grey"})
        ax.text(i, 0, a, ha="center", va="center", bbox={"boxstyle": "round", "fc": colour, "alpha": 0.3})
        ax.text(i, 1, f"h{i}", ha="center", va="center", fontsize=9, color="grey")
        ax.text(i, 2, b, ha="center", va="center", bbox={"boxstyle": "round", "fc": "white", "ec": colour})
    ax.text(-0.9, 0, "input", ha="right", va="center")
    ax.text(-0.9, 2, "target", ha="right", va="center")
    ax.set_xlim(-1.8, len(inputs) - 0.4)
    ax.set_ylim(-0.5, 2.5)
    ax.set_title(f"{cfg.token_layout}, {cfg.alignment}: ā_t = a_(t-1); [M] replaces ā_t where it is missing")
    ax.axis("off")
    return ax


#: the paper's three scaling axes (notebook 07): the row-name prefix of each and its x-axis label
SCALING_PANELS = {"data": ("data ×", "teacher episodes (× the preset's)"), "context": ("context ", "context K [steps]"),
                  "model": ("model ", "parameters")}


def scaling_figure(rows: list[dict], title: str):
    """The scaling study's rows as the paper's three panels (notebook 07): each training seed a dot with its 95 % CI,
    the mean over seeds a line; rows without a tracking error are left out. Returns the figure."""
    import matplotlib.pyplot as plt
    import numpy as np

    from ntp_lite import studies

    rows = [r for r in rows if r.get("protocol_tracking_error_mean") is not None]
    defined = {row.name: row for row in studies.rows("scaling")}  # a shipped row may carry another study's config
    x_of = {"data": lambda r: defined[r["row"]].data_scale, "context": lambda r: defined[r["row"]].model["context"],
            "model": lambda r: r["n_params"]}
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2), sharey=True)
    for ax, (name, (prefix, xlabel)) in zip(axes, SCALING_PANELS.items(), strict=True):
        pts = [r for r in rows if r["row"].startswith(prefix)]
        for r in pts:
            err, (lo, hi) = r["protocol_tracking_error_mean"], r["protocol_tracking_error_ci95"]
            ax.errorbar([x_of[name](r)], [err], yerr=[[err - lo], [hi - err]], fmt="k.", capsize=2, alpha=0.6)
        xs = sorted({x_of[name](r) for r in pts})
        means = [np.mean([r["protocol_tracking_error_mean"] for r in pts if x_of[name](r) == x]) for x in xs]
        ax.plot(xs, means, "-o", ms=4, label="mean over training seeds")
        ax.set(xlabel=xlabel, title=name, xscale="linear" if name == "context" else "log")
    axes[0].set(ylabel="protocol tracking error [m]")
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig
