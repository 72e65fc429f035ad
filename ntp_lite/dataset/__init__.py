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

# the package is split along its seams; this module re-exports its public API

from ntp_lite.config import config_hash  # noqa: F401
from ntp_lite.dataset.episode import (  # noqa: F401
    DatasetError,
    Episode,
    check_episode,
    episode_seed,
)
from ntp_lite.dataset.format import (  # noqa: F401
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_FILES_SIZE_IN_MB,
    DATA_PATH,
    EPISODE_META_FIELDS,
    EPISODES_PATH,
    FEATURES,
    OBS_LAYOUT_VERSION,
    QUANTILE_MAX_FRAMES,
    QUANTILES,
    ROBOT_TYPE,
    SPLITS,
    TIMESTAMP_TOLERANCE_S,
    VIDEO_FILES_SIZE_IN_MB,
    WRITER_VERSION,
    feature_spec,
    kit_version,
)
from ntp_lite.dataset.read import (  # noqa: F401
    open_dataset,
)
from ntp_lite.dataset.sharded import (  # noqa: F401
    GenerateResult,
    finalize,
    generate,
)
from ntp_lite.dataset.stats import (  # noqa: F401
    combined_stats,
    compute_stats,
)
from ntp_lite.dataset.trajectories import (  # noqa: F401
    TrajectoryDataset,
)
from ntp_lite.dataset.write import (  # noqa: F401
    data_path,
    episodes_path,
    write_dataset,
)
from ntp_lite.layout import (  # noqa: F401  (the contract, re-exported for dataset users)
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


def __getattr__(name: str):
    if name == "WindowDataset":  # built on first use (torch is imported only then)
        from ntp_lite.dataset.trajectories import window_dataset_class

        return window_dataset_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
