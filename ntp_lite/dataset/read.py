"""Reading and validating a dataset folder (``open_dataset``): every problem names the file and the field."""

from __future__ import annotations

import io
import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ntp_lite.dataset.episode import DatasetError, Episode
from ntp_lite.dataset.format import (
    CODEBASE_VERSION,
    DATA_PATH,
    DATA_SCHEMA,
    EPISODE_META_FIELDS,
    EPISODE_SCHEMA,
    EXTRA_COLUMN,
    JSON_META,
    PARQUET_MAGIC,
    QUANTILES,
    SPLITS,
    TIMESTAMP_TOLERANCE_S,
    feature_spec,
)
from ntp_lite.dataset.stats import episode_stats
from ntp_lite.dataset.trajectories import TrajectoryDataset
from ntp_lite.layout import (
    ACTION_DIM,
    ACTION_SOURCES,
    FPS,
    OBS_DIM,
    TASKS,
)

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
    if head != PARQUET_MAGIC:
        raise DatasetError(
            path, "<parquet magic>", f"not a parquet file (starts with {head!r}); a foreign file?"
        )
    if tail != PARQUET_MAGIC or size < 12:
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
        if key in JSON_META and value is not None:
            try:
                value = json.loads(value)
            except ValueError as e:
                raise DatasetError(
                    path, f"ntp.{key}", f"episode {row['episode_index']}: bad JSON: {e}"
                ) from None
        meta[key] = value
    extra = row[EXTRA_COLUMN]
    try:
        extra = json.loads(extra) if extra is not None else {}
    except ValueError as e:
        raise DatasetError(path, EXTRA_COLUMN, f"episode {row['episode_index']}: bad JSON: {e}") from None
    if not isinstance(extra, dict):
        raise DatasetError(path, EXTRA_COLUMN, f"episode {row['episode_index']}: expected a JSON object")
    meta.update(extra)
    return meta


def read_episode_rows(path: Path, loc: tuple[int, int]) -> list[dict[str, Any]]:
    table = _read_parquet(path, EPISODE_SCHEMA)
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


def read_data_file(path: Path, rows: Sequence[dict[str, Any]], ep_path: Path | str) -> list[Episode]:
    """Decode the frames of ``rows`` (episode-table rows, in order) from data file ``path``, checking every
    frame-level invariant against them."""
    table = _read_parquet(path, DATA_SCHEMA)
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


def read_json(path: Path) -> Any:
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
    feats, want = info["features"], feature_spec()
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
    info = read_json(info_path)
    _check_info(info, info_path)
    _check_tasks(root / "meta/tasks.parquet")
    ep_files = _list_files(root, "meta/episodes")
    rows: list[tuple[dict, Path]] = []
    for loc, p in ep_files.items():
        rows += [(r, p) for r in read_episode_rows(p, loc)]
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
        episodes += read_data_file(data_files[loc], [r for r, _ in group], group[0][1])
    stats_path = root / "meta/stats.json"
    stats = None
    if stats_path.exists():
        stats = read_json(stats_path)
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
        stats = episode_stats(episodes)
    return TrajectoryDataset(root, info, stats, episodes)


