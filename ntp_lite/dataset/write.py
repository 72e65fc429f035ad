"""Writing episodes as LeRobot v3.0 parquet files plus the kit's metadata (``write_dataset``)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ntp_lite.config import atomic_write_bytes, atomic_write_text, config_hash, to_dict
from ntp_lite.dataset.episode import DatasetError, Episode, check_episode
from ntp_lite.dataset.format import (
    BYTES_PER_FRAME,
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_FILES_SIZE_IN_MB,
    DATA_PATH,
    DATA_SCHEMA,
    EPISODE_META_FIELDS,
    EPISODE_SCHEMA,
    EPISODES_PATH,
    EXTRA_COLUMN,
    JSON_META,
    OBS_LAYOUT_VERSION,
    ROBOT_TYPE,
    VIDEO_FILES_SIZE_IN_MB,
    WRITER_VERSION,
    feature_spec,
    kit_version,
)
from ntp_lite.dataset.stats import episode_stats
from ntp_lite.layout import (
    ACTION_DIM,
    FPS,
    JOINT_ORDER_HASH,
    OBS_DIM,
    OBS_FIELDS,
    TASKS,
)

# ----------------------------------------------------------------------------------------------------
# Writing parquet
# ----------------------------------------------------------------------------------------------------


def file_loc(file_number: int) -> tuple[int, int]:
    return file_number // CHUNKS_SIZE, file_number % CHUNKS_SIZE


def data_path(root: str | Path, file_number: int) -> Path:
    c, f = file_loc(file_number)
    return Path(root) / DATA_PATH.format(chunk_index=c, file_index=f)


def episodes_path(root: str | Path, file_number: int) -> Path:
    c, f = file_loc(file_number)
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
    return pa.Table.from_pydict(cols, schema=DATA_SCHEMA)


def _meta_row(ep: Episode, default_gen_hash: str) -> dict[str, Any]:
    meta = dict(ep.meta)
    meta["source"] = ep.task
    meta.setdefault("kit_version", kit_version())
    if meta.get("generator_config_hash") is None:
        meta["generator_config_hash"] = default_gen_hash
    if meta.get("split") is None:
        meta["split"] = "train"
    row: dict[str, Any] = {}
    for key in EPISODE_META_FIELDS:
        value = meta.pop(key, None)
        if key in JSON_META and value is not None:
            value = json.dumps(value, sort_keys=True, separators=(",", ":"))
        row[f"ntp.{key}"] = value
    row[EXTRA_COLUMN] = json.dumps(meta, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return row


def write_part(
    root: Path,
    file_number: int,
    episodes: Sequence[Episode],
    episode_offset: int,
    frame_offset: int,
    default_gen_hash: str,
) -> tuple[int, int]:
    """Write data file + episode file ``file_number`` (atomically). Returns (episodes, frames)."""
    c, f = file_loc(file_number)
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
    ep_table = pa.Table.from_pylist(rows, schema=EPISODE_SCHEMA)
    atomic_write_bytes(data_path(root, file_number), _parquet_bytes(frames, DATA_SCHEMA))
    atomic_write_bytes(episodes_path(root, file_number), _parquet_bytes([ep_table], EPISODE_SCHEMA))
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


def json_bytes(obj: Any) -> str:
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
        "features": feature_spec(),
        "ntp": ntp_block,
    }


def ntp_meta_block(config: Any, **extra: Any) -> dict[str, Any]:
    return {
        "kit_version": kit_version(),
        "writer_version": WRITER_VERSION,
        "obs_layout_version": OBS_LAYOUT_VERSION,
        "joint_order_hash": JOINT_ORDER_HASH,
        "obs_fields": {k: [s.start, s.stop] for k, s in OBS_FIELDS.items()},
        "tasks": list(TASKS),
        "config_hash": config_hash(config),
        "config": to_dict(config),
        **extra,
    }


def full_hash(config: Any) -> str:
    return "sha256:" + config_hash(config, length=64)


def write_metadata(root: Path, episodes: Sequence[Episode], ntp_block: dict[str, Any]) -> None:
    total_frames = int(sum(ep.obs.shape[0] for ep in episodes))
    atomic_write_bytes(root / "meta/tasks.parquet", _tasks_bytes())
    atomic_write_text(root / "meta/stats.json", json_bytes(episode_stats(episodes)))
    atomic_write_text(root / "meta/info.json", json_bytes(_info(len(episodes), total_frames, ntp_block)))


def check_config(config: Any) -> Any:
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
    check_config(config)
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
        nbytes = ep.obs.shape[0] * BYTES_PER_FRAME
        if size + nbytes > limit and (not parts or parts[-1]):
            parts.append([])
            size = 0
        parts[-1].append(ep)
        size += nbytes
    gen_hash = full_hash(config)
    e0 = f0 = 0
    for k, part in enumerate(parts):
        n, frames = write_part(root, k, part, e0, f0, gen_hash)
        e0, f0 = e0 + n, f0 + frames
    write_metadata(root, checked, ntp_meta_block(config, generator="write_dataset", seed=None))
    return root


