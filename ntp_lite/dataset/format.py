"""The on-disk format: LeRobot v3.0 constants, paths, schema and feature descriptions."""

from __future__ import annotations

from typing import Any

import pyarrow as pa

from ntp_lite.layout import (
    ACTION_DIM,
    ACTION_NAMES,
    OBS_DIM,
    OBS_NAMES,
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

RUN_FILE = "meta/ntp_run.json"
SHARD_DIR = "meta/ntp_shards"
PARQUET_MAGIC = b"PAR1"
BYTES_PER_FRAME = (OBS_DIM + ACTION_DIM) * 4 + 1 + 4 + 4 * 8  # uncompressed estimate, for rolling files


def feature_spec() -> dict[str, dict[str, Any]]:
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
FEATURES: dict[str, dict[str, Any]] = feature_spec()

DATA_SCHEMA = pa.schema(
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
JSON_META = ("command_schedule",)
EXTRA_COLUMN = "ntp.extra"

EPISODE_SCHEMA = pa.schema(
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
    + [(EXTRA_COLUMN, pa.string())]
)


def kit_version() -> str:
    from ntp_lite import __version__

    return __version__


