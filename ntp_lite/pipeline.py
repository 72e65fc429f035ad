"""One driver for the pipeline's stages: the main job (``reproduce``), every study row and the notebooks' story data
are lists of :class:`Step` that :func:`run` executes.

A recipe is data, not code: each step names a stage, its config and its inputs, and an input may be a
:class:`Result` (a field of an earlier step's result, e.g. the dataset folder a rollout wrote or the checkpoint a
training wrote). :func:`run` calls each stage's ``run(cfg, out, *, seed, jobs, **inputs)`` in order — the function
its CLI subcommand calls — and every stage caches its output under ``config.stage_dir`` (a config hash, never
``jobs``), so running a recipe again reuses every stage that is done. A step prints as its stage, config and inputs,
and hashes with them (:func:`ntp_lite.config.config_hash`).
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ntp_lite.config import STAGES, ConfigError


@dataclass(frozen=True)
class Result:
    """An input read from an earlier step's result: ``results[key][name]`` (e.g. ``Result("train", "checkpoint")``)."""

    key: str
    name: str


@dataclass(frozen=True)
class Step:
    """One stage call: the ``STAGES[stage]`` function ``(cfg, out, seed=seed, jobs=jobs, **inputs)``, its result kept
    as ``key``.

    ``inputs``: the stage's keyword inputs; a :class:`Result`, or a list of them, is replaced by the earlier result
    it names. ``seed``: None = the run's seed (a training row's own training seed is set here). ``out``: None = the
    run's output folder."""

    key: str
    stage: str
    cfg: Any
    inputs: Mapping[str, Any] = field(default_factory=dict)
    seed: int | None = None
    out: str | Path | None = None

    def __post_init__(self):
        if self.stage not in STAGES:
            raise ConfigError(f"Step.stage: {self.stage!r} (step {self.key!r}); expected one of {tuple(STAGES)}")


def _resolve(value: Any, results: Mapping[str, dict]) -> Any:
    if isinstance(value, Result):
        return results[value.key][value.name]
    if isinstance(value, (list, tuple)):
        return [_resolve(v, results) for v in value]
    return value


def check(steps: Sequence[Step]) -> None:
    """Raise :class:`ConfigError` for a recipe that cannot run: a key used twice, or an input naming a step that
    comes later (or none) — before any stage runs, so nothing is written."""
    seen: set[str] = set()
    for st in steps:
        if st.key in seen:
            raise ConfigError(f"Step.key: {st.key!r} is used twice")
        values = [x for v in st.inputs.values() for x in (v if isinstance(v, (list, tuple)) else [v])]
        for ref in (x for x in values if isinstance(x, Result)):
            if ref.key not in seen:
                raise ConfigError(f"Step {st.key!r}: input Result({ref.key!r}, {ref.name!r}) names a step that "
                                  f"has not run before it")
        seen.add(st.key)


def run(steps: Sequence[Step], out: str | Path, *, seed: int = 0, jobs: int = 1,
        done: Callable[[str, dict], None] | None = None) -> dict[str, dict]:
    """Run ``steps`` in order -> ``{key: the stage's result, plus "wall_s"}``. ``done(key, results)`` is called
    after each step (the main job writes its ``results.json`` there, so a stopped run keeps what it finished)."""
    check(steps)
    results: dict[str, dict] = {}
    for st in steps:
        stage = STAGES[st.stage]
        stage_run = getattr(importlib.import_module(stage.module), stage.function)  # torch / MuJoCo: loaded when run
        inputs = {k: _resolve(v, results) for k, v in st.inputs.items()}
        t0 = time.perf_counter()
        res = stage_run(st.cfg, Path(st.out if st.out is not None else out), seed=seed if st.seed is None else st.seed,
                        jobs=jobs, **inputs)
        results[st.key] = {**res, "wall_s": round(time.perf_counter() - t0, 1)}
        if done is not None:
            done(st.key, results)
    return results


__all__ = ["Result", "Step", "check", "run"]  # the stage table itself: ntp_lite.config.STAGES
