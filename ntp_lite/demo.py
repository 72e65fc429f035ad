"""``python -m ntp_lite demo``: the one-minute look — the teacher and the shipped student on one command.

Both walk from rest on the same command for a few seconds; the video shows them side by side (teacher left) and the
metrics give each one's tracking error on that episode (the protocol's metric, ``ntp_lite.evaluate.clip``), whether
it fell, and the distance it walked. Nothing is trained: the student is the package's shipped weights (or
``--policy CKPT``). ``make media`` writes the README's picture with it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ntp_lite.config import ConfigError, parse_floats

DEFAULT_COMMAND = (0.5, 0.0, 0.2)


def demo(video: str | Path, command=DEFAULT_COMMAND, *, seconds: float = 4.0, fps: float = 12.5, width: int = 360,
         height: int = 270, policy: str | Path = "pretrained") -> dict:
    """Write the side-by-side GIF to ``video`` and return {"video", "command", "teacher": …, "student": …}."""
    from ntp_lite.evaluate import clip, policy_factory, teacher_factory
    from ntp_lite.notebook import mediapy_module
    from ntp_lite.sim import EnvConfig

    if not (np.isfinite(seconds) and 0 < seconds <= 60):
        raise ConfigError(f"--seconds: {seconds!r}; expected (0, 60] s")
    if not (np.isfinite(fps) and 0 < fps <= 50):
        raise ConfigError(f"--fps: {fps!r}; expected (0, 50] frames per second (the control rate is 50 Hz)")
    env_cfg = EnvConfig(render_width=width, render_height=height)
    every = max(1, int(round(50 / fps)))
    student = policy_factory(policy)[0]  # checks the checkpoint before anything is simulated
    runs = {name: clip(f, command, seconds=seconds, env_cfg=env_cfg, every=every)
            for name, f in (("teacher", teacher_factory), ("student", student))}
    n = min(len(frames) for frames, _ in runs.values())
    names = {"teacher": "teacher", "student": "student" if policy != "pretrained" else "shipped student"}
    cmd = "command {:g} m/s, {:g} m/s, {:g} rad/s".format(*command)
    frames = [_labelled(np.concatenate([runs[k][0][i] for k in ("teacher", "student")], axis=1),
                        [(0, names["teacher"]), (width, names["student"]), (0, cmd)]) for i in range(n)]
    video = Path(video)
    video.parent.mkdir(parents=True, exist_ok=True)
    mediapy_module().write_video(video, frames, fps=50 / every, codec="gif")
    return {"video": str(video), "command": list(command), "seconds": seconds,
            **{k: {m: what[m] for m in ("tracking_error", "fell", "fall_time", "distance")}
               for k, (_, what) in runs.items()}}


def _labelled(frame: np.ndarray, labels: list[tuple[int, str]]) -> np.ndarray:
    """The frame with each (x, text) written at the top (names) or, for the last one, the bottom (the command)."""
    from PIL import Image, ImageDraw, ImageFont

    img = Image.fromarray(frame)
    draw = ImageDraw.Draw(img)
    font = ImageFont.load_default(size=max(10, frame.shape[0] // 16))
    for j, (x, text) in enumerate(labels):
        y = 4 if j < len(labels) - 1 else frame.shape[0] - font.size - 8
        draw.text((x + 6, y), text, fill=(255, 255, 255), font=font, stroke_width=2, stroke_fill=(0, 0, 0))
    return np.asarray(img)


def add_cli_arguments(parser) -> None:
    parser.add_argument("--command", default=",".join(f"{c:g}" for c in DEFAULT_COMMAND), metavar="VX,VY,WZ",
                        help="the command both walk on: vx [m/s], vy [m/s], yaw rate [rad/s] (default 0.5,0,0.2)")
    parser.add_argument("--seconds", type=float, default=4.0, help="episode length [s] (default 4)")
    parser.add_argument("--fps", type=float, default=12.5, help="video frame rate (default 12.5)")
    parser.add_argument("--policy", default="pretrained", help="the student: pretrained (default) or a checkpoint")
    parser.add_argument("--video", default=None, help="where the GIF goes (default OUT/demo/walk.gif)")


def run_cli(args) -> dict:
    command = parse_floats("--command", args.command, 3)
    video = args.video or Path(args.out) / "demo" / "walk.gif"
    return demo(video, command, seconds=args.seconds, fps=args.fps, policy=args.policy)
