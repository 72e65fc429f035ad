"""The in-memory episode, its checks and its seeds; the error every dataset problem raises."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa

from ntp_lite.config import NtpLiteError
from ntp_lite.dataset.format import EPISODE_META_FIELDS, JSON_META, SPLITS
from ntp_lite.layout import (
    ACTION_DIM,
    ACTION_SOURCES,
    OBS_DIM,
    TASKS,
)

# ----------------------------------------------------------------------------------------------------
# Errors and the in-memory episode
# ----------------------------------------------------------------------------------------------------


class DatasetError(NtpLiteError, ValueError):
    """A dataset file or an episode is malformed. ``path`` and ``field`` say where; the message says what."""

    def __init__(self, path: str | Path, field: str, message: str):
        self.path, self.field, self.detail = str(path), field, message
        super().__init__(f"{path}: field {field!r}: {message}")

    def __reduce__(self):  # picklable across joblib workers
        return (DatasetError, (self.path, self.field, self.detail))


class Episode(NamedTuple):
    """One trajectory at :data:`FPS` Hz.

    obs (T, 49) float32 (:data:`OBS_FIELDS`); action (T, 20) float32 joint-position targets [rad], zeros where
    ``has_action`` is False (never NaN); has_action (T,) bool; task: one of :data:`TASKS`; meta: JSON-able
    dict (keys of :data:`EPISODE_META_FIELDS` become typed ``ntp.*`` columns, other keys go to ``ntp.extra``).
    """

    obs: np.ndarray
    action: np.ndarray
    has_action: np.ndarray
    task: str
    meta: dict


def episode_seed(seed: int, i: int) -> int:
    """The seed of episode ``i`` of a run seeded with ``seed``.

    63 bits drawn from ``numpy.random.SeedSequence(seed, spawn_key=(i,))``: independent streams per episode.
    """
    state = np.random.SeedSequence(int(seed), spawn_key=(int(i),)).generate_state(1, np.uint64)[0]
    return int(state >> np.uint64(1))


def _as_float32(x: Any, name: str, shape_tail: int, where: str) -> np.ndarray:
    arr = np.asarray(x)
    if arr.dtype.kind not in "fiu" or arr.dtype.kind == "b":
        raise DatasetError(where, name, f"expected a float32 array, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != shape_tail or arr.shape[0] < 1:
        raise DatasetError(where, name, f"expected shape (T, {shape_tail}) with T >= 1, got {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise DatasetError(
            where, name, f"non-finite value {arr[tuple(bad)]} at step {bad[0]}, element {bad[1]}"
        )
    return arr


def _check_meta_value(key: str, value: Any, where: str) -> Any:
    if value is None:
        return None
    kind = EPISODE_META_FIELDS[key]
    field = f"meta.{key}"
    if key in JSON_META:
        try:
            json.dumps(value, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise DatasetError(where, field, f"not JSON-able: {e}") from None
        return value
    if kind == pa.string():
        if not isinstance(value, str):
            raise DatasetError(where, field, f"expected a string, got {type(value).__name__} {value!r}")
        if key == "split" and value not in SPLITS:
            raise DatasetError(where, field, f"expected one of {SPLITS}, got {value!r}")
        return value
    if kind == pa.bool_():
        if not isinstance(value, (bool, np.bool_)):
            raise DatasetError(where, field, f"expected a bool, got {type(value).__name__} {value!r}")
        return bool(value)
    if kind == pa.int64():
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            raise DatasetError(where, field, f"expected an int, got {type(value).__name__} {value!r}")
        if not -(2**63) <= int(value) < 2**63:
            raise DatasetError(where, field, f"{value} does not fit int64")
        return int(value)
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise DatasetError(where, field, f"expected a number, got {type(value).__name__} {value!r}")
    if not math.isfinite(float(value)):
        raise DatasetError(where, field, f"expected a finite number or None, got {value!r}")
    return float(value)


def check_episode(ep: Episode, where: str = "<episode>") -> Episode:
    """Validate one episode and return it normalised (contiguous float32/bool arrays, checked meta).

    Raises :class:`DatasetError` naming ``where`` (the file it is bound for) and the field.
    """
    if not isinstance(ep, Episode):
        raise DatasetError(where, "episode", f"expected an ntp_lite.dataset.Episode, got {type(ep).__name__}")
    if not isinstance(ep.task, str) or ep.task not in TASKS:
        raise DatasetError(where, "task", f"unknown task {ep.task!r}; expected one of {TASKS}")
    obs = _as_float32(ep.obs, "obs", OBS_DIM, where)
    action = _as_float32(ep.action, "action", ACTION_DIM, where)
    has = np.asarray(ep.has_action)
    if has.dtype != np.bool_:
        raise DatasetError(where, "has_action", f"expected a bool array, got dtype {has.dtype}")
    T = obs.shape[0]
    if has.shape != (T,) or action.shape[0] != T:
        raise DatasetError(
            where,
            "has_action" if has.shape != (T,) else "action",
            f"lengths disagree: obs {obs.shape}, action {action.shape}, has_action {has.shape}",
        )
    if has.any() and ep.task not in ACTION_SOURCES:
        raise DatasetError(
            where, "has_action", f"task {ep.task!r} cannot carry actions (only {ACTION_SOURCES})"
        )
    if np.any(action[~has] != 0.0):
        t = int(np.argwhere(np.any(action != 0.0, axis=1) & ~has)[0][0])
        raise DatasetError(where, "action", f"must be zero where has_action is False (step {t} is not)")
    if not isinstance(ep.meta, dict):
        raise DatasetError(where, "meta", f"expected a dict, got {type(ep.meta).__name__}")
    meta: dict[str, Any] = {}
    for key, value in ep.meta.items():
        if not isinstance(key, str) or "/" in key or key == "extra":
            raise DatasetError(
                where, f"meta.{key}", "meta keys must be strings without '/' (and not 'extra')"
            )
        if key in EPISODE_META_FIELDS:
            meta[key] = _check_meta_value(key, value, where)
        else:
            try:
                json.dumps(value, allow_nan=False)
            except (TypeError, ValueError) as e:
                raise DatasetError(where, f"meta.{key}", f"not JSON-able: {e}") from None
            meta[key] = value
    if meta.get("source") not in (None, ep.task):
        raise DatasetError(where, "meta.source", f"{meta['source']!r} disagrees with task {ep.task!r}")
    return Episode(obs, action, np.ascontiguousarray(has), ep.task, meta)


