"""Helpers for the notebooks only: showing videos and drawing diagrams. The library never imports this module."""

from __future__ import annotations

from ntp_lite.model import ModelConfig


def show_video(frames, fps: float = 50.0, **kwargs) -> None:
    """``mediapy.show_video`` in a notebook, using the ffmpeg binary that imageio-ffmpeg ships when none is on PATH."""
    import shutil

    import mediapy

    if not shutil.which("ffmpeg"):
        import imageio_ffmpeg

        mediapy.set_ffmpeg(imageio_ffmpeg.get_ffmpeg_exe())
    mediapy.show_video(frames, fps=fps, **kwargs)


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


def walk_gif(path, seconds: float = 4.0, command=(0.5, 0.0, 0.2), fps: float = 12.5, width: int = 240,
             height: int = 180):
    """The README's picture: the teacher (left) and the shipped student (right) on the same command, as a GIF.

    Regenerate with ``make media``. Returns the path.
    """
    from pathlib import Path

    import mediapy
    import numpy as np

    from ntp_lite.evaluate import StudentFactory, clip, teacher_factory
    from ntp_lite.policy import pretrained_path
    from ntp_lite.sim import EnvConfig

    env_cfg = EnvConfig(render_width=width, render_height=height)
    every = max(1, int(round(50 / fps)))
    views = [clip(f, command, seconds=seconds, env_cfg=env_cfg, every=every)[0]
             for f in (teacher_factory, StudentFactory(pretrained_path()))]
    n = min(len(v) for v in views)
    frames = [np.concatenate([v[i] for v in views], axis=1) for i in range(n)]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mediapy.write_video(path, frames, fps=50 / every, codec="gif")
    return path
