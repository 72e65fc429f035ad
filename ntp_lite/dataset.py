"""Trajectory datasets on disk in the LeRobot v3.0 layout, and sharded, resumable generation.

One format holds every source (teacher rollouts with actions; observation-only model-based, MoCap,
synthetic and video trajectories). It is written with numpy + pyarrow only and loads unchanged with
``lerobot`` >= 0.4 (``codebase_version`` "v3.0"); see ``data_cards/dataset_format.md`` for the card. Layout::

    <root>/meta/info.json                               schema, counts, the ntp block (config + hash)
    <root>/meta/stats.json                              normalisation stats (action: has_action frames only)
    <root>/meta/tasks.parquet                           task strings = source labels (pandas index "task")
    <root>/meta/episodes/chunk-000/file-000.parquet     one row per episode (+ ntp.* metadata columns)
    <root>/data/chunk-000/file-000.parquet              one row per frame, one row group per episode

A frame is ``observation.state`` float32[49] (:data:`OBS_FIELDS`), ``action`` float32[20] (PD joint-position
targets [rad]; zeros where absent), ``has_action`` bool and the LeRobot defaults ``timestamp`` [s],
``frame_index``, ``episode_index``, ``index`` (global, contiguous) and ``task_index`` (position in
:data:`TASKS`).

Generation (:func:`generate`) works in shards of ``shard_size`` episodes. Shard ``k`` is data file ``k`` plus
episode file ``k``, each written atomically, followed by a small manifest ``meta/ntp_shards/shard-KKKKK.json``
(extra files under ``meta/`` are ignored by LeRobot). A rerun skips complete shards; ``shard=(i, n)`` runs a
subset for cluster use and :func:`finalize` renumbers and writes the metadata once every shard is there.

Falls: ``make_episode(seed)`` returns an :class:`Episode` or ``None``. ``None`` drops the attempt (e.g. an IK
cost filter). An episode with ``meta["fell"] = True`` is counted as a fall and dropped, unless
``keep_falls=True``, in which case it is stored with ``ntp.fell = true``. Every attempt is recorded (seed,
status, length) in the shard manifest, so the counts survive resumes.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import re
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ntp_lite.config import NtpLiteError, atomic_write_bytes, atomic_write_text, config_hash, to_dict
from ntp_lite.layout import (  # noqa: F401  (re-exported)
    ACTION_DIM,
    ACTION_NAMES,
    ACTION_SOURCES,
    FPS,
    JOINT_NAMES,
    JOINT_ORDER_HASH,
    OBS_DIM,
    OBS_FIELDS,
    OBS_NAMES,
    TASKS,
)

# ----------------------------------------------------------------------------------------------------
# Layout constants
# ----------------------------------------------------------------------------------------------------

# the observation/action contract lives in ntp_lite.layout; these names are re-exported for dataset users
SPLITS: tuple[str, ...] = ("train", "val", "test")

CODEBASE_VERSION = "v3.0"
ROBOT_TYPE = "digit_like"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
WRITER_VERSION = 1
OBS_LAYOUT_VERSION = 1
TIMESTAMP_TOLERANCE_S = 1e-4
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
#: Quantiles use a strided subsample above this many frames (mean/std/min/max stay exact).
QUANTILE_MAX_FRAMES = 1_000_000

_RUN_FILE = "meta/ntp_run.json"
_SHARD_DIR = "meta/ntp_shards"
_PARQUET_MAGIC = b"PAR1"
_BYTES_PER_FRAME = (OBS_DIM + ACTION_DIM) * 4 + 1 + 4 + 4 * 8  # uncompressed estimate, for rolling files


def _features() -> dict[str, dict[str, Any]]:
    return {
        "observation.state": {"dtype": "float32", "shape": [OBS_DIM], "names": list(OBS_NAMES)},
        "action": {"dtype": "float32", "shape": [ACTION_DIM], "names": list(ACTION_NAMES)},
        "has_action": {"dtype": "bool", "shape": [1], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }


#: ``info.json["features"]`` exactly as written (and required on read).
FEATURES: dict[str, dict[str, Any]] = _features()

_DATA_SCHEMA = pa.schema(
    [
        ("observation.state", pa.list_(pa.float32(), OBS_DIM)),
        ("action", pa.list_(pa.float32(), ACTION_DIM)),
        ("has_action", pa.bool_()),
        ("timestamp", pa.float32()),
        ("frame_index", pa.int64()),
        ("episode_index", pa.int64()),
        ("index", pa.int64()),
        ("task_index", pa.int64()),
    ]
)

#: Per-episode metadata keys (``Episode.meta[key]``) stored as typed ``ntp.<key>`` columns of the episode
#: table. Every row carries every column (null where it does not apply). Other JSON-able meta keys go, as one
#: sorted JSON object, into the string column ``ntp.extra`` and come back as ordinary meta keys.
EPISODE_META_FIELDS: dict[str, pa.DataType] = {
    "source": pa.string(),  # = the task string (filled by the writer)
    "origin": pa.string(),  # provenance id, e.g. "teacher:alip", "amass:KIT/3/walk"
    "seed": pa.int64(),  # RNG seed that produced the episode
    "command_schedule": pa.string(),  # JSON: [[t_start_s, vx, vy, yaw_rate], ...] (any JSON value)
    "fell": pa.bool_(),  # the episode ended in (or was cut at) a fall
    "fall_time_s": pa.float64(),  # time of fall detection [s]
    "generator_config_hash": pa.string(),  # "sha256:<hex>" of the generating config (default: dataset config)
    "kit_version": pa.string(),  # ntp_lite version that wrote the episode (filled by the writer)
    "source_fps": pa.float64(),  # native rate before resampling [Hz]
    "retarget_cost": pa.float64(),  # normalised IK cost (human sources)
    "kp_err_mean_m": pa.float64(),  # mean keypoint error after scaling [m]
    "foot_skate_cm_per_step": pa.float64(),  # retargeted foot slip [cm/step]
    "penetration_max_m": pa.float64(),  # maximum sole penetration [m]
    "limit_violations": pa.int64(),  # bound violations after the solve
    "split": pa.string(),  # "train" / "val" / "test" (default "train")
    "licence": pa.string(),  # licence tag of the source data
}
_JSON_META = ("command_schedule",)
_EXTRA_COLUMN = "ntp.extra"

_EPISODE_SCHEMA = pa.schema(
    [
        ("episode_index", pa.int64()),
        ("tasks", pa.list_(pa.string())),
        ("length", pa.int64()),
        ("data/chunk_index", pa.int64()),
        ("data/file_index", pa.int64()),
        ("dataset_from_index", pa.int64()),
        ("dataset_to_index", pa.int64()),
        ("meta/episodes/chunk_index", pa.int64()),
        ("meta/episodes/file_index", pa.int64()),
    ]
    + [(f"ntp.{k}", t) for k, t in EPISODE_META_FIELDS.items()]
    + [(_EXTRA_COLUMN, pa.string())]
)


def _kit_version() -> str:
    from ntp_lite import __version__

    return __version__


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
    if key in _JSON_META:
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


# ----------------------------------------------------------------------------------------------------
# Writing parquet
# ----------------------------------------------------------------------------------------------------


def _file_loc(file_number: int) -> tuple[int, int]:
    return file_number // CHUNKS_SIZE, file_number % CHUNKS_SIZE


def data_path(root: str | Path, file_number: int) -> Path:
    c, f = _file_loc(file_number)
    return Path(root) / DATA_PATH.format(chunk_index=c, file_index=f)


def episodes_path(root: str | Path, file_number: int) -> Path:
    c, f = _file_loc(file_number)
    return Path(root) / EPISODES_PATH.format(chunk_index=c, file_index=f)


def _parquet_bytes(tables: Sequence[pa.Table], schema: pa.Schema) -> bytes:
    """One row group per table, fixed settings, so the same content gives the same bytes."""
    sink = pa.BufferOutputStream()
    with pq.ParquetWriter(
        sink, schema, compression="snappy", use_dictionary=False, write_statistics=True
    ) as writer:
        for t in tables:
            writer.write_table(t, row_group_size=max(t.num_rows, 1))
    return sink.getvalue().to_pybytes()


def _fixed_list(arr: np.ndarray, n: int) -> pa.FixedSizeListArray:
    return pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1), type=pa.float32()), n)


def _frame_table(ep: Episode, episode_index: int, first_index: int) -> pa.Table:
    T = ep.obs.shape[0]
    frame = np.arange(T, dtype=np.int64)
    cols = {
        "observation.state": _fixed_list(ep.obs, OBS_DIM),
        "action": _fixed_list(ep.action, ACTION_DIM),
        "has_action": pa.array(ep.has_action, type=pa.bool_()),
        "timestamp": pa.array((frame / float(FPS)).astype(np.float32), type=pa.float32()),
        "frame_index": pa.array(frame, type=pa.int64()),
        "episode_index": pa.array(np.full(T, episode_index, np.int64), type=pa.int64()),
        "index": pa.array(first_index + frame, type=pa.int64()),
        "task_index": pa.array(np.full(T, TASKS.index(ep.task), np.int64), type=pa.int64()),
    }
    return pa.Table.from_pydict(cols, schema=_DATA_SCHEMA)


def _meta_row(ep: Episode, default_gen_hash: str) -> dict[str, Any]:
    meta = dict(ep.meta)
    meta["source"] = ep.task
    meta.setdefault("kit_version", _kit_version())
    if meta.get("generator_config_hash") is None:
        meta["generator_config_hash"] = default_gen_hash
    if meta.get("split") is None:
        meta["split"] = "train"
    row: dict[str, Any] = {}
    for key in EPISODE_META_FIELDS:
        value = meta.pop(key, None)
        if key in _JSON_META and value is not None:
            value = json.dumps(value, sort_keys=True, separators=(",", ":"))
        row[f"ntp.{key}"] = value
    row[_EXTRA_COLUMN] = json.dumps(meta, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return row


def _write_part(
    root: Path,
    file_number: int,
    episodes: Sequence[Episode],
    episode_offset: int,
    frame_offset: int,
    default_gen_hash: str,
) -> tuple[int, int]:
    """Write data file + episode file ``file_number`` (atomically). Returns (episodes, frames)."""
    c, f = _file_loc(file_number)
    frames, rows = [], []
    index = frame_offset
    for j, ep in enumerate(episodes):
        T = ep.obs.shape[0]
        frames.append(_frame_table(ep, episode_offset + j, index))
        row = {
            "episode_index": episode_offset + j,
            "tasks": [ep.task],
            "length": T,
            "data/chunk_index": c,
            "data/file_index": f,
            "dataset_from_index": index,
            "dataset_to_index": index + T,
            "meta/episodes/chunk_index": c,
            "meta/episodes/file_index": f,
        }
        row.update(_meta_row(ep, default_gen_hash))
        rows.append(row)
        index += T
    ep_table = pa.Table.from_pylist(rows, schema=_EPISODE_SCHEMA)
    atomic_write_bytes(data_path(root, file_number), _parquet_bytes(frames, _DATA_SCHEMA))
    atomic_write_bytes(episodes_path(root, file_number), _parquet_bytes([ep_table], _EPISODE_SCHEMA))
    return len(episodes), index - frame_offset


def _tasks_bytes() -> bytes:
    """``tasks.parquet`` with pyarrow only: columns task_index, task + the pandas metadata that makes
    ``pandas.read_parquet`` restore ``task`` as the index (LeRobot depends on it)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        pandas_version = version("pandas")
    except PackageNotFoundError:  # pragma: no cover - pandas is a dependency
        pandas_version = "unknown"
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": pandas_version,
    }
    schema = pa.schema(
        [("task_index", pa.int64()), ("task", pa.string())],
        metadata={b"pandas": json.dumps(pandas_meta).encode()},
    )
    table = pa.table(
        {"task_index": pa.array(range(len(TASKS)), pa.int64()), "task": pa.array(TASKS, pa.string())},
        schema=schema,
    )
    return _parquet_bytes([table], schema)


def _json_bytes(obj: Any) -> str:
    return json.dumps(obj, indent=4, allow_nan=False) + "\n"


def _info(total_episodes: int, total_frames: int, ntp_block: dict[str, Any]) -> dict[str, Any]:
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": ROBOT_TYPE,
        "total_episodes": total_episodes,
        "total_frames": total_frames,
        "total_tasks": len(TASKS),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
        "fps": FPS,
        "splits": {"train": f"0:{total_episodes}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": _features(),
        "ntp": ntp_block,
    }


def _ntp_block(config: Any, **extra: Any) -> dict[str, Any]:
    return {
        "kit_version": _kit_version(),
        "writer_version": WRITER_VERSION,
        "obs_layout_version": OBS_LAYOUT_VERSION,
        "joint_order_hash": JOINT_ORDER_HASH,
        "obs_fields": {k: [s.start, s.stop] for k, s in OBS_FIELDS.items()},
        "tasks": list(TASKS),
        "config_hash": config_hash(config),
        "config": to_dict(config),
        **extra,
    }


def _full_hash(config: Any) -> str:
    return "sha256:" + config_hash(config, length=64)


def _write_metadata(root: Path, episodes: Sequence[Episode], ntp_block: dict[str, Any]) -> None:
    total_frames = int(sum(ep.obs.shape[0] for ep in episodes))
    atomic_write_bytes(root / "meta/tasks.parquet", _tasks_bytes())
    atomic_write_text(root / "meta/stats.json", _json_bytes(_episode_stats(episodes)))
    atomic_write_text(root / "meta/info.json", _json_bytes(_info(len(episodes), total_frames, ntp_block)))


def _check_config(config: Any) -> Any:
    try:
        json.dumps(to_dict(config), allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as e:
        raise DatasetError(
            "<config>", "config", f"must be JSON-able (a dict or config dataclass): {e}"
        ) from None
    return config


def write_dataset(
    root: str | Path, episodes: Sequence[Episode], *, config: dict, overwrite: bool = False
) -> Path:
    """Write ``episodes`` as one dataset under ``root`` (same format as :func:`generate`) and return ``root``.

    Every episode is validated before anything is written. Data files roll over at ~100 MB (uncompressed
    estimate), never splitting an episode. ``root`` must not hold a dataset unless ``overwrite`` (which
    removes ``root/data`` and ``root/meta`` first).
    """
    root = Path(root)
    _check_config(config)
    checked = [check_episode(ep, f"{root} (episode {i})") for i, ep in enumerate(episodes)]
    if (root / "meta").exists() or (root / "data").exists():
        if not overwrite:
            raise DatasetError(
                root,
                "root",
                "already holds a dataset (meta/ or data/); pass overwrite=True or choose an empty folder",
            )
        shutil.rmtree(root / "data", ignore_errors=True)
        shutil.rmtree(root / "meta", ignore_errors=True)
    limit = DATA_FILES_SIZE_IN_MB * 1_000_000
    parts: list[list[Episode]] = []
    size = limit
    for ep in checked:
        nbytes = ep.obs.shape[0] * _BYTES_PER_FRAME
        if size + nbytes > limit and (not parts or parts[-1]):
            parts.append([])
            size = 0
        parts[-1].append(ep)
        size += nbytes
    gen_hash = _full_hash(config)
    e0 = f0 = 0
    for k, part in enumerate(parts):
        n, frames = _write_part(root, k, part, e0, f0, gen_hash)
        e0, f0 = e0 + n, f0 + frames
    _write_metadata(root, checked, _ntp_block(config, generator="write_dataset", seed=None))
    return root


# ----------------------------------------------------------------------------------------------------
# Reading and validating
# ----------------------------------------------------------------------------------------------------


def _read_parquet(path: Path, schema: pa.Schema) -> pa.Table:
    """Read a kit parquet file, refusing foreign/truncated files and any schema deviation (no casting)."""
    if not path.is_file():
        raise DatasetError(path, "<file>", "missing")
    with open(path, "rb") as fh:
        head = fh.read(4)
        fh.seek(0, io.SEEK_END)
        size = fh.tell()
        fh.seek(max(size - 4, 0))
        tail = fh.read(4)
    if head != _PARQUET_MAGIC:
        raise DatasetError(
            path, "<parquet magic>", f"not a parquet file (starts with {head!r}); a foreign file?"
        )
    if tail != _PARQUET_MAGIC or size < 12:
        raise DatasetError(path, "<parquet footer>", f"truncated parquet file ({size} bytes, no footer)")
    try:
        table = pq.ParquetFile(path).read()
    except (pa.ArrowException, OSError) as e:
        raise DatasetError(path, "<parquet>", f"unreadable parquet: {e}") from None
    got = {f.name: f.type for f in table.schema}
    for field in schema:
        if field.name not in got:
            raise DatasetError(path, field.name, f"missing column (expected {field.type})")
        t = got[field.name]
        ok = t == field.type
        if pa.types.is_fixed_size_list(field.type):
            ok = (
                pa.types.is_fixed_size_list(t)
                and t.list_size == field.type.list_size
                and t.value_type == field.type.value_type
            )
            if pa.types.is_fixed_size_list(t) and t.list_size != field.type.list_size:
                raise DatasetError(
                    path,
                    field.name,
                    f"wrong dimension: expected {field.type.list_size} elements per row, got {t.list_size}",
                )
        elif pa.types.is_list(field.type):
            ok = pa.types.is_list(t) and t.value_type == field.type.value_type
        if not ok:
            raise DatasetError(path, field.name, f"wrong type: expected {field.type}, got {t}")
    extra = [n for n in got if n not in schema.names]
    if extra:
        raise DatasetError(path, extra[0], f"undeclared column (LeRobot refuses the load); columns {extra}")
    return table


def _vector(table: pa.Table, name: str, n: int, path: Path) -> np.ndarray:
    col = table.column(name)
    if col.null_count:
        raise DatasetError(path, name, f"{col.null_count} null rows")
    parts = [c.flatten() for c in col.chunks]
    if any(p.null_count for p in parts):
        raise DatasetError(path, name, "null elements")
    flat = (
        np.concatenate([p.to_numpy(zero_copy_only=False) for p in parts])
        if parts
        else np.zeros(0, np.float32)
    )
    arr = flat.astype(np.float32, copy=False).reshape(-1, n)
    if not np.isfinite(arr).all():
        r, e = np.argwhere(~np.isfinite(arr))[0]
        raise DatasetError(path, name, f"non-finite value {arr[r, e]} at row {r}, element {e}")
    return arr


def _scalar(table: pa.Table, name: str, path: Path) -> np.ndarray:
    col = table.column(name)
    if col.null_count:
        raise DatasetError(path, name, f"{col.null_count} null rows")
    return col.to_numpy()


def _decode_meta(row: dict[str, Any], path: Path) -> dict[str, Any]:
    meta: dict[str, Any] = {}
    for key in EPISODE_META_FIELDS:
        value = row[f"ntp.{key}"]
        if key in _JSON_META and value is not None:
            try:
                value = json.loads(value)
            except ValueError as e:
                raise DatasetError(
                    path, f"ntp.{key}", f"episode {row['episode_index']}: bad JSON: {e}"
                ) from None
        meta[key] = value
    extra = row[_EXTRA_COLUMN]
    try:
        extra = json.loads(extra) if extra is not None else {}
    except ValueError as e:
        raise DatasetError(path, _EXTRA_COLUMN, f"episode {row['episode_index']}: bad JSON: {e}") from None
    if not isinstance(extra, dict):
        raise DatasetError(path, _EXTRA_COLUMN, f"episode {row['episode_index']}: expected a JSON object")
    meta.update(extra)
    return meta


def _read_episode_rows(path: Path, loc: tuple[int, int]) -> list[dict[str, Any]]:
    table = _read_parquet(path, _EPISODE_SCHEMA)
    for name in (
        "episode_index",
        "tasks",
        "length",
        "data/chunk_index",
        "data/file_index",
        "dataset_from_index",
        "dataset_to_index",
        "ntp.source",
    ):
        if table.column(name).null_count:
            raise DatasetError(path, name, "null values")
    rows = table.to_pylist()
    for r in rows:
        e = r["episode_index"]
        if len(r["tasks"]) != 1 or r["tasks"][0] not in TASKS:
            raise DatasetError(
                path, "tasks", f"episode {e}: unknown task {r['tasks']}; expected one of {TASKS}"
            )
        if r["ntp.source"] != r["tasks"][0]:
            raise DatasetError(
                path, "ntp.source", f"episode {e}: {r['ntp.source']!r} != task {r['tasks'][0]!r}"
            )
        if r["length"] < 1 or r["dataset_to_index"] - r["dataset_from_index"] != r["length"]:
            raise DatasetError(
                path,
                "length",
                f"episode {e}: length {r['length']} disagrees with "
                f"[{r['dataset_from_index']}, {r['dataset_to_index']})",
            )
        if (r["meta/episodes/chunk_index"], r["meta/episodes/file_index"]) != loc:
            raise DatasetError(path, "meta/episodes/file_index", f"episode {e}: row points to another file")
        if r["ntp.split"] is not None and r["ntp.split"] not in SPLITS:
            raise DatasetError(path, "ntp.split", f"episode {e}: {r['ntp.split']!r} not in {SPLITS}")
    return rows


def _read_data_file(path: Path, rows: Sequence[dict[str, Any]], ep_path: Path | str) -> list[Episode]:
    """Decode the frames of ``rows`` (episode-table rows, in order) from data file ``path``, checking every
    frame-level invariant against them."""
    table = _read_parquet(path, _DATA_SCHEMA)
    obs = _vector(table, "observation.state", OBS_DIM, path)
    action = _vector(table, "action", ACTION_DIM, path)
    has = _scalar(table, "has_action", path).astype(bool)
    cols = {
        n: _scalar(table, n, path)
        for n in ("timestamp", "frame_index", "episode_index", "index", "task_index")
    }
    n_rows = table.num_rows
    expected = sum(r["length"] for r in rows)
    if n_rows != expected:
        raise DatasetError(path, "index", f"{n_rows} frames but {ep_path} lists {expected} for this file")
    out, start = [], 0
    for r in rows:
        e, T = r["episode_index"], r["length"]
        sl = slice(start, start + T)
        if np.any(cols["episode_index"][sl] != e):
            raise DatasetError(path, "episode_index", f"rows {start}:{start + T} should all be episode {e}")
        if np.any(cols["frame_index"][sl] != np.arange(T)):
            raise DatasetError(path, "frame_index", f"episode {e}: expected 0..{T - 1} in order")
        if np.any(cols["index"][sl] != np.arange(r["dataset_from_index"], r["dataset_to_index"])):
            raise DatasetError(
                path,
                "index",
                f"episode {e}: expected {r['dataset_from_index']}..{r['dataset_to_index'] - 1}, contiguous",
            )
        ts_err = np.abs(cols["timestamp"][sl].astype(np.float64) - np.arange(T) / FPS)
        if ts_err.size and ts_err.max() > TIMESTAMP_TOLERANCE_S:
            raise DatasetError(
                path,
                "timestamp",
                f"episode {e}: differs from frame_index/{FPS} by "
                f"{ts_err.max():.2e} s (tolerance {TIMESTAMP_TOLERANCE_S})",
            )
        task = r["tasks"][0]
        if np.any(cols["task_index"][sl] != TASKS.index(task)):
            raise DatasetError(
                path,
                "task_index",
                f"episode {e}: expected {TASKS.index(task)} ({task!r}); "
                f"got {sorted(set(cols['task_index'][sl].tolist()))}",
            )
        h = has[sl]
        if h.any() and task not in ACTION_SOURCES:
            raise DatasetError(path, "has_action", f"episode {e}: task {task!r} cannot carry actions")
        a = action[sl]
        if np.any(a[~h] != 0.0):
            raise DatasetError(path, "action", f"episode {e}: non-zero action where has_action is false")
        out.append(Episode(obs[sl].copy(), a.copy(), h.copy(), task, _decode_meta(r, Path(ep_path))))
        start += T
    return out


_FILE_RE = re.compile(r"chunk-(\d{3})/file-(\d{3})\.parquet$")


def _list_files(root: Path, sub: str) -> dict[tuple[int, int], Path]:
    """``*/*.parquet`` under ``root/sub`` (what LeRobot globs), keyed by (chunk, file)."""
    out = {}
    for p in sorted((root / sub).glob("*/*.parquet")):
        m = _FILE_RE.search(p.relative_to(root / sub).as_posix())
        if not m:
            raise DatasetError(
                p,
                "<path>",
                f"name does not match {sub}/chunk-NNN/file-NNN.parquet (LeRobot would load it anyway)",
            )
        out[(int(m.group(1)), int(m.group(2)))] = p
    return out


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise DatasetError(
            path,
            "<file>",
            "missing"
            + (" (run ntp_lite.dataset.finalize after all shards)" if path.name == "info.json" else ""),
        )
    try:
        return json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise DatasetError(path, "<json>", f"not valid JSON: {e}") from None


def _check_info(info: Any, path: Path) -> None:
    if not isinstance(info, dict):
        raise DatasetError(path, "<json>", "expected a JSON object")
    for key in (
        "codebase_version",
        "fps",
        "features",
        "total_episodes",
        "total_frames",
        "total_tasks",
        "data_path",
        "ntp",
    ):
        if key not in info:
            raise DatasetError(path, key, "missing")
    if info["codebase_version"] != CODEBASE_VERSION:
        raise DatasetError(
            path, "codebase_version", f"expected {CODEBASE_VERSION!r}, got {info['codebase_version']!r}"
        )
    if info["fps"] != FPS:
        raise DatasetError(path, "fps", f"expected {FPS}, got {info['fps']!r}")
    if info["data_path"] != DATA_PATH:
        raise DatasetError(path, "data_path", f"expected {DATA_PATH!r}, got {info['data_path']!r}")
    feats, want = info["features"], _features()
    if not isinstance(feats, dict) or set(feats) != set(want):
        got = sorted(feats) if isinstance(feats, dict) else feats
        raise DatasetError(path, "features", f"expected keys {sorted(want)}, got {got}")
    for name, spec in want.items():
        for k, v in spec.items():
            if feats[name].get(k) != v:
                raise DatasetError(
                    path, f"features.{name}.{k}", f"expected {v!r}, got {feats[name].get(k)!r}"
                )
    if info["total_tasks"] != len(TASKS):
        raise DatasetError(path, "total_tasks", f"expected {len(TASKS)}, got {info['total_tasks']!r}")
    if not isinstance(info["ntp"], dict) or "config" not in info["ntp"]:
        raise DatasetError(path, "ntp.config", "missing (not written by ntp_lite?)")


def _check_tasks(path: Path) -> None:
    schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())])
    table = _read_parquet(path, schema)
    tasks = table.column("task").to_pylist()
    if tasks != list(TASKS):
        unknown = [t for t in tasks if t not in TASKS]
        what = f"unknown task(s) {unknown}" if unknown else f"tasks {tasks} out of order"
        raise DatasetError(path, "task", f"{what}; expected exactly {list(TASKS)}")
    if table.column("task_index").to_pylist() != list(range(len(TASKS))):
        raise DatasetError(path, "task_index", f"expected 0..{len(TASKS) - 1}")
    pandas_meta = json.loads((table.schema.metadata or {}).get(b"pandas", b"{}"))
    if pandas_meta.get("index_columns") != ["task"]:
        raise DatasetError(path, "task", "pandas index metadata missing: LeRobot would return integer tasks")


def _check_stats(stats: Any, path: Path) -> None:
    if not isinstance(stats, dict):
        raise DatasetError(path, "<json>", "expected a JSON object")
    for name, n in (("observation.state", OBS_DIM), ("action", ACTION_DIM)):
        if name not in stats:
            continue
        entry = stats[name]
        for key in ("min", "max", "mean", "std", *QUANTILES):
            v = entry.get(key) if isinstance(entry, dict) else None
            if not isinstance(v, list) or len(v) != n:
                raise DatasetError(path, f"{name}.{key}", f"expected a list of {n} numbers")
            if not all(isinstance(x, (int, float)) and math.isfinite(x) for x in v):
                raise DatasetError(path, f"{name}.{key}", "non-finite or non-numeric entries")
        c = entry.get("count")
        if not (isinstance(c, list) and len(c) == 1 and isinstance(c[0], int) and c[0] > 0):
            raise DatasetError(path, f"{name}.count", f"expected [positive int], got {c!r}")


def _load(root: Path) -> tuple[dict, dict | None, list[Episode]]:
    if not root.is_dir():
        raise DatasetError(root, "root", "no such folder")
    info_path = root / "meta/info.json"
    info = _read_json(info_path)
    _check_info(info, info_path)
    _check_tasks(root / "meta/tasks.parquet")
    ep_files = _list_files(root, "meta/episodes")
    rows: list[tuple[dict, Path]] = []
    for loc, p in ep_files.items():
        rows += [(r, p) for r in _read_episode_rows(p, loc)]
    frames = 0
    for i, (r, p) in enumerate(rows):
        if r["episode_index"] != i:
            raise DatasetError(
                p,
                "episode_index",
                f"expected {i} (contiguous across files in path order), got {r['episode_index']}",
            )
        if r["dataset_from_index"] != frames:
            raise DatasetError(
                p,
                "dataset_from_index",
                f"episode {i}: expected {frames}, got {r['dataset_from_index']} (ranges must tile)",
            )
        frames = r["dataset_to_index"]
    if info["total_episodes"] != len(rows):
        raise DatasetError(
            info_path,
            "total_episodes",
            f"says {info['total_episodes']}, the episode table has {len(rows)} rows",
        )
    if info["total_frames"] != frames:
        raise DatasetError(
            info_path, "total_frames", f"says {info['total_frames']}, the episodes cover {frames}"
        )
    data_files = _list_files(root, "data")
    by_file: dict[tuple[int, int], list[tuple[dict, Path]]] = {}
    for r, p in rows:
        by_file.setdefault((r["data/chunk_index"], r["data/file_index"]), []).append((r, p))
    for loc, group in by_file.items():
        if loc not in data_files:
            p = root / DATA_PATH.format(chunk_index=loc[0], file_index=loc[1])
            raise DatasetError(
                p, "<file>", f"missing, but {group[0][1]} lists episodes in it (data/file_index {loc[1]})"
            )
    orphans = sorted(set(data_files) - set(by_file))
    if orphans:
        raise DatasetError(
            data_files[orphans[0]], "episode_index", "no episode in the episode table points here"
        )
    order = sorted(by_file)
    if [r["episode_index"] for loc in order for r, _ in by_file[loc]] != list(range(len(rows))):
        raise DatasetError(data_files[order[0]], "episode_index", "episodes are not in data-file path order")
    episodes: list[Episode] = []
    for loc in order:
        group = by_file[loc]
        episodes += _read_data_file(data_files[loc], [r for r, _ in group], group[0][1])
    stats_path = root / "meta/stats.json"
    stats = None
    if stats_path.exists():
        stats = _read_json(stats_path)
        _check_stats(stats, stats_path)
    return info, stats, episodes


def open_dataset(root: str | Path) -> TrajectoryDataset:
    """Open and fully validate the dataset under ``root`` (eager; kit datasets are small).

    Raises :class:`DatasetError` naming the file and field for: missing/truncated/foreign parquet, a missing
    or undeclared column, wrong dimensions or dtypes, NaN/inf, a bad ``has_action``, an unknown task, broken
    indexing, or metadata that disagrees with the tables.
    """
    root = Path(root)
    info, stats, episodes = _load(root)
    if stats is None:
        stats = _episode_stats(episodes)
    return TrajectoryDataset(root, info, stats, episodes)


# ----------------------------------------------------------------------------------------------------
# Statistics
# ----------------------------------------------------------------------------------------------------


def _array_stats(x: np.ndarray) -> dict[str, list]:
    x64 = x.astype(np.float64)
    n = x64.shape[0]
    q = x64 if n <= QUANTILE_MAX_FRAMES else x64[:: math.ceil(n / QUANTILE_MAX_FRAMES)]
    out = {
        "min": x64.min(0).tolist(),
        "max": x64.max(0).tolist(),
        "mean": x64.mean(0).tolist(),
        "std": x64.std(0).tolist(),  # population std (ddof=0), as LeRobot
        "count": [int(n)],
    }
    s = np.sort(q, axis=0)  # one sort for all quantiles; numpy's default "linear" interpolation
    for key, p in QUANTILES.items():
        pos = p * (len(s) - 1)
        lo, hi = math.floor(pos), math.ceil(pos)
        out[key] = (s[lo] + (s[hi] - s[lo]) * (pos - lo)).tolist()
    return out


def compute_stats(obs: np.ndarray, action: np.ndarray, has_action: np.ndarray) -> dict[str, dict[str, list]]:
    """``stats.json`` content: obs (N, 49) over all frames; action (N, 20) over ``has_action`` frames only.

    An entry with no frames is left out (NaN is never written).
    """
    stats = {}
    if len(obs):
        stats["observation.state"] = _array_stats(np.asarray(obs))
    has = np.asarray(has_action, dtype=bool)
    if has.any():
        stats["action"] = _array_stats(np.asarray(action)[has])
    return stats


def _episode_stats(episodes: Sequence[Episode]) -> dict[str, dict[str, list]]:
    if not episodes:
        return {}
    return compute_stats(
        np.concatenate([e.obs for e in episodes]),
        np.concatenate([e.action for e in episodes]),
        np.concatenate([e.has_action for e in episodes]),
    )


def combined_stats(datasets: Sequence[TrajectoryDataset]) -> dict[str, dict[str, list]]:
    """Normalisation stats over several datasets' frames pooled (obs: all frames; action: has_action ones).

    Same format as ``meta/stats.json``. Quantiles are recomputed from the pooled frames, not averaged.
    """
    return _episode_stats([ep for ds in datasets for ep in ds.episodes])


# ----------------------------------------------------------------------------------------------------
# The dataset object and fixed-length windows
# ----------------------------------------------------------------------------------------------------


class TrajectoryDataset:
    """An opened, validated dataset: ``episodes`` (list of :class:`Episode`), ``info``, ``stats``, ``config``
    (the generating config stored in ``info.json["ntp"]``)."""

    def __init__(self, root: Path, info: dict, stats: dict, episodes: list[Episode]):
        self.root = Path(root)
        self.info = info
        self.stats = stats
        self.config: dict = info["ntp"]["config"]
        self.episodes = episodes

    def __len__(self) -> int:
        return len(self.episodes)

    def __getitem__(self, i: int) -> Episode:
        return self.episodes[i]

    def __repr__(self) -> str:
        return (
            f"TrajectoryDataset({str(self.root)!r}, episodes={len(self)}, frames={self.num_frames}, "
            f"tasks={self.task_counts()})"
        )

    @property
    def num_frames(self) -> int:
        return int(sum(e.obs.shape[0] for e in self.episodes))

    def task_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for e in self.episodes:
            counts[e.task] = counts.get(e.task, 0) + 1
        return counts

    def indices(self, *, task: str | None = None, split: str | None = None) -> list[int]:
        """Episode indices with the given task and/or ``meta["split"]``."""
        return [
            i
            for i, e in enumerate(self.episodes)
            if (task is None or e.task == task) and (split is None or e.meta.get("split") == split)
        ]

    def arrays(self, episodes: Sequence[int] | None = None) -> dict[str, np.ndarray]:
        """Frames of the selected episodes concatenated: obs (N, 49), action (N, 20), has_action (N,),
        episode_index (N,), task_index (N,)."""
        sel = [self.episodes[i] for i in (range(len(self)) if episodes is None else episodes)]
        idx = list(range(len(self))) if episodes is None else list(episodes)
        if not sel:
            return {
                "obs": np.zeros((0, OBS_DIM), np.float32),
                "action": np.zeros((0, ACTION_DIM), np.float32),
                "has_action": np.zeros(0, bool),
                "episode_index": np.zeros(0, np.int64),
                "task_index": np.zeros(0, np.int64),
            }
        return {
            "obs": np.concatenate([e.obs for e in sel]),
            "action": np.concatenate([e.action for e in sel]),
            "has_action": np.concatenate([e.has_action for e in sel]),
            "episode_index": np.concatenate(
                [np.full(len(e.obs), i, np.int64) for i, e in zip(idx, sel, strict=True)]
            ),
            "task_index": np.concatenate([np.full(len(e.obs), TASKS.index(e.task), np.int64) for e in sel]),
        }

    def windows(self, K: int, *, episodes: Sequence[int] | None = None):
        """A ``torch.utils.data.Dataset`` of K-step windows, one per end step t of every selected episode.

        Item: obs (K, 49) f32, action (K, 20) f32, has_action (K,) bool, valid (K,) bool, task_index () long.
        A window ending at t < K-1 is left-padded with zeros (valid and has_action False there).
        """
        return _window_dataset_class()(self, K, episodes=episodes)


def _make_window_dataset_class():
    import torch

    class WindowDataset(torch.utils.data.Dataset):
        """Fixed-length windows over episodes; see :meth:`TrajectoryDataset.windows`.

        ``window_task_index`` (num_windows,) and ``window_episode`` / ``window_step`` tell where each window
        ends (e.g. for per-source sampling weights). Items are views into shared tensors: do not modify them
        in place (DataLoader batches are fresh copies).
        """

        def __init__(self, dataset: TrajectoryDataset, K: int, *, episodes: Sequence[int] | None = None):
            if isinstance(K, bool) or not isinstance(K, (int, np.integer)) or K < 1:
                raise ValueError(f"K: expected a positive int window length, got {K!r}")
            self.K = K = int(K)
            idx = list(range(len(dataset))) if episodes is None else [int(i) for i in episodes]
            for i in idx:
                if not 0 <= i < len(dataset):
                    raise IndexError(f"episodes: index {i} out of range for {len(dataset)} episodes")
            # Each episode is stored after K-1 zero rows, so every window is one contiguous slice.
            obs, act, has, valid, starts, ends_ep, ends_t, tasks = [], [], [], [], [], [], [], []
            offset = 0
            for i in idx:
                ep = dataset.episodes[i]
                T = ep.obs.shape[0]
                obs += [np.zeros((K - 1, OBS_DIM), np.float32), ep.obs]
                act += [np.zeros((K - 1, ACTION_DIM), np.float32), ep.action]
                has += [np.zeros(K - 1, bool), ep.has_action]
                valid += [np.zeros(K - 1, bool), np.ones(T, bool)]
                starts.append(offset + np.arange(T))  # slice [start, start + K) ends at step t
                ends_ep.append(np.full(T, i, np.int64))
                ends_t.append(np.arange(T, dtype=np.int64))
                tasks.append(np.full(T, TASKS.index(ep.task), np.int64))
                offset += K - 1 + T

            def cat(xs, shape, dtype):
                return np.concatenate(xs) if xs else np.zeros(shape, dtype)

            self._obs = torch.from_numpy(cat(obs, (0, OBS_DIM), np.float32))
            self._action = torch.from_numpy(cat(act, (0, ACTION_DIM), np.float32))
            self._has = torch.from_numpy(cat(has, (0,), bool))
            self._valid = torch.from_numpy(cat(valid, (0,), bool))
            self._start = cat(starts, (0,), np.int64)
            self.window_episode = cat(ends_ep, (0,), np.int64)
            self.window_step = cat(ends_t, (0,), np.int64)
            self.window_task_index = cat(tasks, (0,), np.int64)
            self._task = torch.from_numpy(self.window_task_index)

        def __len__(self) -> int:
            return len(self._start)

        def __getitem__(self, j: int) -> dict[str, Any]:
            if not -len(self) <= j < len(self):
                raise IndexError(f"window {j} out of range for {len(self)} windows")
            s = int(self._start[j])
            sl = slice(s, s + self.K)
            return {
                "obs": self._obs[sl],
                "action": self._action[sl],
                "has_action": self._has[sl],
                "valid": self._valid[sl],
                "task_index": self._task[j],
            }

    WindowDataset.__module__ = __name__
    WindowDataset.__qualname__ = "WindowDataset"
    return WindowDataset


def _window_dataset_class():
    # WindowDataset subclasses torch's Dataset; it is built on first use so importing this module stays cheap
    # (rollout workers never need torch). Cached as a module global, so pickling it by name works.
    cls = globals().get("WindowDataset")
    if cls is None:
        cls = globals()["WindowDataset"] = _make_window_dataset_class()
    return cls


def __getattr__(name: str):
    if name == "WindowDataset":
        return _window_dataset_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ----------------------------------------------------------------------------------------------------
# Sharded, resumable generation
# ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class GenerateResult:
    """What :func:`generate` (or :func:`finalize`) did, over the shards the call covered.

    ``records`` has one dict per attempted episode: ``i`` (attempt number), ``seed``, ``status`` ("kept",
    "fell" = dropped as a fall, "dropped" = make_episode returned None), ``fell`` and ``length`` (0 if not
    kept).
    """

    root: Path
    episodes_written: int
    frames_written: int
    dropped: int
    falls: int
    shards_done: list[int]
    shards_skipped: list[int]
    finalized: bool
    records: list[dict]

    @property
    def attempted(self) -> int:
        return len(self.records)

    @property
    def fall_rate(self) -> float:
        return self.falls / self.attempted if self.attempted else 0.0


def _shard_manifest_path(root: Path, k: int) -> Path:
    return root / _SHARD_DIR / f"shard-{k:05d}.json"


def _shard_complete(root: Path, k: int, run_hash: str) -> dict | None:
    """The manifest of shard ``k`` if the shard is complete (manifest + readable files with the right row
    counts), else None."""
    mpath = _shard_manifest_path(root, k)
    if not mpath.is_file():
        return None
    try:
        man = json.loads(mpath.read_text())
    except (ValueError, UnicodeDecodeError):
        return None
    if man.get("run_hash") != run_hash:
        return None
    if man["episodes"] == 0:
        return man
    try:
        n_frames = pq.read_metadata(data_path(root, k)).num_rows
        n_eps = pq.read_metadata(episodes_path(root, k)).num_rows
    except (OSError, pa.ArrowException):
        return None
    return man if (n_frames, n_eps) == (man["frames"], man["episodes"]) else None


def _run_shard(
    root: Path,
    k: int,
    first: int,
    stop: int,
    make_episode: Callable[[int], Episode | None],
    seed: int,
    keep_falls: bool,
    run_hash: str,
    gen_hash: str,
    offsets: tuple[int, int] | None,
) -> dict:
    where = data_path(root, k)
    kept: list[Episode] = []
    records = []
    for i in range(first, stop):
        s = episode_seed(seed, i)
        ep = make_episode(s)
        if ep is None:
            records.append({"i": i, "seed": s, "status": "dropped", "fell": None, "length": 0})
            continue
        ep = check_episode(ep, f"{where} (attempt {i}, seed {s})")
        fell = ep.meta.get("fell")
        if fell and not keep_falls:
            records.append({"i": i, "seed": s, "status": "fell", "fell": True, "length": 0})
            continue
        records.append({"i": i, "seed": s, "status": "kept", "fell": fell, "length": int(ep.obs.shape[0])})
        kept.append(ep)
    e0, f0 = offsets if offsets is not None else (0, 0)
    frames = 0
    if kept:
        _, frames = _write_part(root, k, kept, e0, f0, gen_hash)
    else:  # an empty shard has no parquet files (LeRobot globs every parquet file)
        data_path(root, k).unlink(missing_ok=True)
        episodes_path(root, k).unlink(missing_ok=True)
    man = {
        "shard": k,
        "first": first,
        "stop": stop,
        "run_hash": run_hash,
        "episodes": len(kept),
        "frames": frames,
        "episode_offset": e0,
        "frame_offset": f0,
        "records": records,
    }
    atomic_write_text(_shard_manifest_path(root, k), _json_bytes(man))
    return man


def _run_spec(config: Any, seed: int, n_episodes: int, shard_size: int, keep_falls: bool) -> dict:
    spec = {
        "config_hash": config_hash(config),
        "seed": seed,
        "n_episodes": n_episodes,
        "shard_size": shard_size,
        "keep_falls": keep_falls,
        "writer_version": WRITER_VERSION,
    }
    spec["run_hash"] = config_hash(spec, length=16)
    spec["config"] = to_dict(config)
    return spec


def _claim_root(root: Path, spec: dict) -> None:
    run_path = root / _RUN_FILE
    if run_path.exists():
        old = _read_json(run_path)
        for key in ("config_hash", "seed", "n_episodes", "shard_size", "keep_falls", "writer_version"):
            if old.get(key) != spec[key]:
                raise DatasetError(
                    run_path,
                    key,
                    f"this folder holds a run with {key}={old.get(key)!r}; "
                    f"refusing to mix in {key}={spec[key]!r} (use another root)",
                )
        return
    if (root / "meta").exists() or (root / "data").exists():
        raise DatasetError(root, "root", "holds a dataset not made by generate(); use an empty folder")
    atomic_write_text(run_path, _json_bytes(spec))


def _check_int(name: str, value: Any, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise ValueError(f"{name}: expected an int >= {lo}, got {value!r}")
    return int(value)


def generate(
    root: str | Path,
    make_episode: Callable[[int], Episode | None],
    n_episodes: int,
    *,
    seed: int,
    config: dict,
    shard_size: int = 50,
    jobs: int = 1,
    shard: tuple[int, int] | None = None,
    keep_falls: bool = False,
    progress: bool = True,
) -> GenerateResult:
    """Generate ``n_episodes`` attempts into a dataset under ``root``, in resumable shards.

    Attempt ``i`` calls ``make_episode(episode_seed(seed, i))``, which returns an :class:`Episode` or ``None``
    (drop). Episodes with ``meta["fell"]`` true are counted as falls and dropped unless ``keep_falls``.
    Attempts ``[k * shard_size, (k + 1) * shard_size)`` form shard ``k`` (data file ``k`` + episode file
    ``k``, written atomically, then a manifest). Complete shards are skipped, so a rerun redoes only missing
    ones. ``shard=(i, n)`` runs only shards with ``k % n == i``; then run :func:`finalize` once all are done
    (a full run finalizes itself). ``jobs > 1`` runs shards in parallel (joblib/loky; ``make_episode`` must be
    picklable). Same seed + config give byte-identical files whatever ``jobs`` or ``shard`` were.

    ``config`` (dict or config dataclass) is stored with its hash in ``info.json["ntp"]``; a rerun into the
    same root with a different config hash (or seed, n_episodes, shard_size, keep_falls) raises
    :class:`DatasetError`.
    """
    root = Path(root)
    n_episodes = _check_int("n_episodes", n_episodes, 0)
    seed = _check_int("seed", seed, 0)
    shard_size = _check_int("shard_size", shard_size, 1)
    if jobs != -1:
        jobs = _check_int("jobs", jobs, 1)
    if shard is not None:
        if (
            not isinstance(shard, (tuple, list))
            or len(shard) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in shard)
            or not 0 <= shard[0] < shard[1]
        ):
            raise ValueError(f"shard: expected (i, n) with 0 <= i < n, got {shard!r}")
    _check_config(config)
    spec = _run_spec(config, seed, n_episodes, shard_size, bool(keep_falls))
    _claim_root(root, spec)
    run_hash, gen_hash = spec["run_hash"], _full_hash(config)
    n_shards = math.ceil(n_episodes / shard_size)
    mine = [k for k in range(n_shards) if shard is None or k % shard[1] == shard[0]]
    manifests: dict[int, dict] = {}
    for k in range(n_shards):
        m = _shard_complete(root, k, run_hash)
        if m is not None:
            manifests[k] = m
    todo = [k for k in mine if k not in manifests]
    skipped = [k for k in mine if k in manifests]

    def bounds(k):
        return k * shard_size, min((k + 1) * shard_size, n_episodes)

    from tqdm import tqdm

    total = sum(bounds(k)[1] - bounds(k)[0] for k in todo)
    with tqdm(total=total, desc=f"generate {root.name}", unit="ep", disable=not progress) as bar:
        if jobs == 1:
            for k in todo:
                # Offsets are known when every earlier shard is complete; otherwise finalize fixes them.
                prev = [manifests.get(j) for j in range(k)]
                offsets = None
                if all(p is not None for p in prev):
                    offsets = (sum(p["episodes"] for p in prev), sum(p["frames"] for p in prev))
                manifests[k] = _run_shard(
                    root, k, *bounds(k), make_episode, seed, bool(keep_falls), run_hash, gen_hash, offsets
                )
                bar.update(bounds(k)[1] - bounds(k)[0])
        elif todo:
            from joblib import Parallel, delayed

            tasks = (
                delayed(_run_shard)(
                    root, k, *bounds(k), make_episode, seed, bool(keep_falls), run_hash, gen_hash, None
                )
                for k in todo
            )
            for man in Parallel(n_jobs=jobs, backend="loky", return_as="generator_unordered")(tasks):
                manifests[man["shard"]] = man
                bar.update(man["stop"] - man["first"])
    finalized = shard is None
    if finalized:  # every shard is complete now; a partial (cluster) run leaves this to finalize()
        _finalize(root, spec, manifests, n_shards)
    covered = [manifests[k] for k in mine]
    return _result(root, covered, todo, skipped, finalized)


def _result(
    root: Path, covered: list[dict], done: list[int], skipped: list[int], finalized: bool
) -> GenerateResult:
    records = [r for m in covered for r in m["records"]]
    return GenerateResult(
        root=root,
        episodes_written=sum(m["episodes"] for m in covered),
        frames_written=sum(m["frames"] for m in covered),
        dropped=sum(r["status"] != "kept" for r in records),
        falls=sum(bool(r["fell"]) for r in records),
        shards_done=list(done),
        shards_skipped=list(skipped),
        finalized=finalized,
        records=records,
    )


def _finalize(root: Path, spec: dict, manifests: dict[int, dict], n_shards: int) -> None:
    episodes: list[Episode] = []
    e0 = f0 = 0
    for k in range(n_shards):
        man = manifests[k]
        stale = (man["episode_offset"], man["frame_offset"]) != (e0, f0)
        if man["episodes"]:
            ep_file, d_file = episodes_path(root, k), data_path(root, k)
            rows = _read_episode_rows(ep_file, _file_loc(k))
            part = _read_data_file(d_file, rows, ep_file)
            if stale:  # written before the earlier shards' sizes were known: renumber through the same writer
                _write_part(root, k, part, e0, f0, _full_hash(spec["config"]))
            episodes += part
        if stale:
            man = {**man, "episode_offset": e0, "frame_offset": f0}
            atomic_write_text(_shard_manifest_path(root, k), _json_bytes(man))
            manifests[k] = man
        e0 += man["episodes"]
        f0 += man["frames"]
    records = [r for k in range(n_shards) for r in manifests[k]["records"]]
    block = _ntp_block(
        spec["config"],
        generator="generate",
        seed=spec["seed"],
        n_attempted=spec["n_episodes"],
        shard_size=spec["shard_size"],
        keep_falls=spec["keep_falls"],
        falls=sum(bool(r["fell"]) for r in records),
        dropped=sum(r["status"] != "kept" for r in records),
    )
    _write_metadata(root, episodes, block)


def finalize(root: str | Path) -> GenerateResult:
    """Renumber shards (global ``episode_index``/``index``) and write ``info.json``, ``stats.json`` and
    ``tasks.parquet`` once every shard of the run under ``root`` is complete (after ``shard=(i, n)`` runs)."""
    root = Path(root)
    spec = _read_json(root / _RUN_FILE)
    n_shards = math.ceil(spec["n_episodes"] / spec["shard_size"])
    manifests = {}
    for k in range(n_shards):
        m = _shard_complete(root, k, spec["run_hash"])
        if m is None:
            raise DatasetError(
                _shard_manifest_path(root, k),
                "shard",
                f"shard {k} of {n_shards} is missing or "
                "incomplete; rerun generate with the same arguments (it redoes only missing shards)",
            )
        manifests[k] = m
    _finalize(root, spec, manifests, n_shards)
    return _result(root, [manifests[k] for k in range(n_shards)], [], list(range(n_shards)), True)
