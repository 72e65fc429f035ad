"""The motion-source registry: every name ``retarget --source NAME`` accepts, and how it yields clips.

A source is one module under ``ntp_lite.motion`` that defines its loader and ends with one :func:`register` call;
its import in ``ntp_lite/motion/__init__.py`` is the one line that adds it. The retargeting stage knows sources
only through :class:`MotionSource`: the task its episodes carry, which cost filter keeps them, whether it reads one
user file, and how many distinct clips it has.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from ntp_lite.config import ConfigError
from ntp_lite.layout import TASKS
from ntp_lite.motion.clip import MotionClip


@dataclass(frozen=True)
class ClipRequest:
    """What a run asks a source for: episode ``seed``, clip length [s], the clip's position ``index`` in the run,
    for file sources the file and whether a pickle may be loaded, and for generated gaits (synthetic, video) the
    :class:`ntp_lite.motion.synthetic.GaitConfig` to draw them from (None: its defaults)."""

    seed: int
    seconds: float
    index: int = 0
    path: str | None = None
    trusted: bool = False
    gait: object | None = None


@dataclass(frozen=True)
class MotionSource:
    name: str
    task: str  # the dataset task string of its episodes (one of ``layout.TASKS``)
    # ``make(request) -> (clip, clean clip or None)``; the clean clip (noise-free keypoints) is returned by
    # emulated sources so the run can report the error against the truth
    make: Callable[[ClipRequest], tuple[MotionClip, MotionClip | None]]
    noisy: bool = False  # a video reconstruction: filtered by normalised cost, not only by keypoint error
    from_file: bool = False  # reads the user's file (``--path``): one clip per run
    clips: int | None = None  # number of distinct clips it has (None: one per seed, any number)


SOURCES: dict[str, MotionSource] = {}


def register(source: MotionSource) -> MotionSource:
    if source.name in SOURCES:
        raise ValueError(f"motion source {source.name!r} is registered twice")
    if source.task not in TASKS:
        raise ValueError(f"motion source {source.name!r}: task {source.task!r} is not one of {TASKS}")
    SOURCES[source.name] = source
    return source


def get_source(name: str) -> MotionSource:
    if name not in SOURCES:
        raise ConfigError(f"source: unknown motion source {name!r}; expected one of {tuple(SOURCES)}")
    return SOURCES[name]


def clip_for(name: str, request: ClipRequest) -> tuple[MotionClip, MotionClip | None]:
    """The clip ``name`` yields for ``request``: (clip, clean clip or None)."""
    src = get_source(name)
    if src.from_file and request.path is None:
        raise ConfigError(f"source {name!r} needs --path FILE")
    return src.make(request)
