"""Tests for ntp_lite.dataset: the LeRobot v3.0 layout, validation, sharded/resumable generation, windows."""

from __future__ import annotations

import json
import pickle
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ntp_lite import dataset as D
from ntp_lite.dataset import ACTION_DIM, OBS_DIM, TASKS, DatasetError, Episode

REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------------------


def _episode(rng: np.random.Generator, task: str, T: int, meta: dict | None = None) -> Episode:
    obs = rng.standard_normal((T, OBS_DIM)).astype(np.float32)
    has = task == "teacher"
    action = (
        (rng.standard_normal((T, ACTION_DIM)) + 5.0).astype(np.float32)
        if has
        else np.zeros((T, ACTION_DIM), np.float32)
    )
    return Episode(obs, action, np.full(T, has), task, dict(meta or {}))


def _mixed_episodes(seed: int = 0) -> list[Episode]:
    rng = np.random.default_rng(seed)
    return [
        _episode(
            rng,
            "teacher",
            7,
            {
                "seed": 11,
                "origin": "teacher:alip",
                "fell": False,
                "command_schedule": [[0.0, 0.5, 0.0, 0.1]],
                "note": {"k": [1, 2.5]},
            },
        ),
        _episode(rng, "model_based", 5, {"seed": 12, "fell": True, "fall_time_s": 0.08, "split": "val"}),
        _episode(
            rng,
            "mocap",
            4,
            {
                "origin": "amass:KIT/3/walk",
                "retarget_cost": 0.25,
                "source_fps": 100.0,
                "limit_violations": 0,
                "licence": "CC-BY-4.0",
            },
        ),
        _episode(rng, "synthetic", 3, {"origin": "synthetic_gait"}),
        _episode(rng, "video", 6, {"origin": "phalp:abc/1", "split": "test"}),
        _episode(rng, "teacher", 2, {}),
    ]


def _fake_maker(
    T_range=(3, 8),
    fall_every: int | None = None,
    drop_every: int | None = None,
    bad_at_seed: int | None = None,
    calls: list | None = None,
):
    """A make_episode(seed) built only from the seed (so it is deterministic), for generate() tests."""

    def make(seed: int):
        if calls is not None:
            calls.append(seed)
        rng = np.random.default_rng(seed)
        T = int(rng.integers(*T_range))
        ep = _episode(rng, "teacher", T, {"seed": seed, "origin": "teacher:fake"})
        if bad_at_seed is not None and seed == bad_at_seed:
            return ep._replace(obs=ep.obs[:, :48])
        if drop_every and seed % drop_every == 0:
            return None
        if fall_every and seed % fall_every == 1:
            ep.meta.update(fell=True, fall_time_s=0.02 * (T - 1))
        else:
            ep.meta["fell"] = False
        return ep

    return make


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _expected_meta(ep: Episode, gen_hash: str) -> dict:
    meta = {k: None for k in D.EPISODE_META_FIELDS}
    meta.update(source=ep.task, kit_version=D.kit_version(), generator_config_hash=gen_hash, split="train")
    meta.update(ep.meta)
    return meta


CONFIG = {"name": "unit", "episodes": 8, "nested": {"dt": 0.02}}


# ------------------------------------------------------------------------------------------------------------
# layout constants
# ------------------------------------------------------------------------------------------------------------


def test_layout_constants_match_the_design():
    assert (D.OBS_DIM, D.ACTION_DIM, D.FPS) == (49, 20, 50)
    assert len(D.OBS_NAMES) == 49 and len(set(D.OBS_NAMES)) == 49
    assert len(D.ACTION_NAMES) == 20 and D.ACTION_NAMES[0] == "target_left_hip_roll"
    covered = np.zeros(49, int)
    for s in D.OBS_FIELDS.values():
        covered[s] += 1
    assert (covered == 1).all()
    assert D.OBS_NAMES[D.OBS_FIELDS["joint_pos"]][3] == "pos_left_knee"
    assert D.OBS_NAMES[D.OBS_FIELDS["joint_vel"]][-1] == "vel_right_elbow"
    assert D.OBS_NAMES[D.OBS_FIELDS["gravity"]] == ["proj_gravity_x", "proj_gravity_y", "proj_gravity_z"]
    assert D.JOINT_NAMES[4:6] == ("left_toe_pitch", "left_toe_roll")
    assert D.JOINT_NAMES[12:16] == (
        "left_shoulder_roll",
        "left_shoulder_pitch",
        "left_shoulder_yaw",
        "left_elbow",
    )
    assert TASKS == ("teacher", "model_based", "mocap", "synthetic", "video")
    # naming trap: only the two real features may start with observation/action; no '/' or _is_pad
    for name in D.FEATURES:
        assert "/" not in name and not name.endswith("_is_pad")
        if name.startswith(("observation", "action")):
            assert name in ("observation.state", "action")
    assert D.episode_seed(0, 1) != D.episode_seed(0, 2) != D.episode_seed(1, 1)
    assert D.episode_seed(7, 3) == D.episode_seed(7, 3) and 0 <= D.episode_seed(7, 3) < 2**63


# ------------------------------------------------------------------------------------------------------------
# write -> open
# ------------------------------------------------------------------------------------------------------------


def test_write_open_round_trip_is_exact_and_follows_the_layout(tmp_path):
    eps = _mixed_episodes()
    root = D.write_dataset(tmp_path / "ds", eps, config=CONFIG)
    ds = D.open_dataset(root)
    assert len(ds) == len(eps) and ds.config == CONFIG
    gen_hash = "sha256:" + D.config_hash(CONFIG, length=64)
    for a, b in zip(eps, ds.episodes, strict=True):
        assert np.array_equal(a.obs, b.obs) and b.obs.dtype == np.float32
        assert np.array_equal(a.action, b.action) and b.action.dtype == np.float32
        assert np.array_equal(a.has_action, b.has_action) and b.has_action.dtype == np.bool_
        assert a.task == b.task
        assert b.meta == _expected_meta(a, gen_hash)

    info = json.loads((root / "meta/info.json").read_text())
    total = sum(len(e.obs) for e in eps)
    assert info["codebase_version"] == "v3.0" and info["fps"] == 50
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (
        len(eps),
        total,
        len(TASKS),
    )
    assert "total_chunks" not in info and "total_videos" not in info
    assert info["ntp"]["config_hash"] == D.config_hash(CONFIG) and info["ntp"]["config"] == CONFIG
    # checklist 1-4: declared features == columns; fixed-size float32 lists; index contiguous; timestamps
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert data.schema.names == list(info["features"])
    assert data.schema.field("observation.state").type.list_size == 49
    assert data.schema.field("action").type.value_type == pa.float32()
    assert data.column("index").to_pylist() == list(range(total))
    frame = np.concatenate([np.arange(len(e.obs)) for e in eps])
    assert np.array_equal(data.column("frame_index").to_numpy(), frame)
    assert np.abs(data.column("timestamp").to_numpy() - frame / 50).max() <= 1e-4
    assert pq.ParquetFile(root / "data/chunk-000/file-000.parquet").num_row_groups == len(eps)
    rows = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["dataset_from_index"] for r in rows] == list(np.cumsum([0] + [len(e.obs) for e in eps[:-1]]))
    assert rows[-1]["dataset_to_index"] == total and [r["tasks"] for r in rows] == [[e.task] for e in eps]
    # checklist 6: tasks.parquet restores the pandas index "task"
    import pandas as pd

    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    assert tasks.index.name == "task" and list(tasks.index) == list(TASKS)
    assert list(tasks["task_index"]) == list(range(len(TASKS))) and tasks.loc["mocap", "task_index"] == 2


def test_write_dataset_validates_everything_before_writing(tmp_path):
    good = _mixed_episodes()
    rng = np.random.default_rng(1)
    ep = good[0]
    bad_cases = {
        "obs": ep._replace(obs=ep.obs[:, :48]),
        "action": ep._replace(
            action=np.where(np.arange(7)[:, None] == 2, np.nan, ep.action).astype(np.float32)
        ),
        "has_action": ep._replace(has_action=ep.has_action.astype(np.int8)),
        "task": ep._replace(task="dance"),
        "meta.seed": ep._replace(meta={"seed": "eleven"}),
        "meta.fall_time_s": ep._replace(meta={"fall_time_s": float("nan")}),
    }
    obs_only = _episode(rng, "mocap", 4)
    bad_cases["action"] = obs_only._replace(
        action=np.ones((4, ACTION_DIM), np.float32)
    )  # non-zero w/o has_action
    bad_cases["has_action"] = obs_only._replace(has_action=np.ones(4, bool))  # mocap cannot carry actions
    for field, bad in bad_cases.items():
        root = tmp_path / f"bad_{field}"
        with pytest.raises(DatasetError) as err:
            D.write_dataset(root, good[:3] + [bad], config=CONFIG)
        assert err.value.field == field and str(root) in str(err.value), str(err.value)
        assert not root.exists()  # nothing written
    # an existing dataset is never overwritten silently
    root = D.write_dataset(tmp_path / "ds", good, config=CONFIG)
    before = _tree_bytes(root)
    with pytest.raises(DatasetError, match="already holds a dataset"):
        D.write_dataset(root, good[:2], config=CONFIG)
    assert _tree_bytes(root) == before
    D.write_dataset(root, good[:2], config=CONFIG, overwrite=True)
    assert len(D.open_dataset(root)) == 2


def test_stats_are_over_has_action_frames_only_and_combine(tmp_path):
    eps = _mixed_episodes()
    root = D.write_dataset(tmp_path / "ds", eps, config=CONFIG)
    ds = D.open_dataset(root)
    stats = json.loads((root / "meta/stats.json").read_text())
    assert ds.stats == stats
    acts = np.concatenate([e.action[e.has_action] for e in eps])
    obs = np.concatenate([e.obs for e in eps])
    assert stats["action"]["count"] == [len(acts)] == [9]
    assert stats["observation.state"]["count"] == [len(obs)]
    np.testing.assert_allclose(stats["action"]["mean"], acts.astype(np.float64).mean(0), rtol=1e-12)
    np.testing.assert_allclose(stats["action"]["std"], acts.astype(np.float64).std(0), rtol=1e-12)
    assert min(stats["action"]["mean"]) > 3.0  # zero-filled frames would drag this towards 0
    np.testing.assert_allclose(stats["observation.state"]["q50"], np.quantile(obs.astype(np.float64), 0.5, 0))
    assert set(stats["action"]) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    # combined stats over two datasets == stats of one dataset holding both
    a = D.open_dataset(D.write_dataset(tmp_path / "a", eps[:3], config=CONFIG))
    b = D.open_dataset(D.write_dataset(tmp_path / "b", eps[3:], config=CONFIG))
    assert D.combined_stats([a, b]) == stats
    # no actions at all: the action entry is left out rather than written as NaN
    c = D.open_dataset(D.write_dataset(tmp_path / "c", eps[1:5], config=CONFIG))
    assert "action" not in c.stats and c.stats["observation.state"]["count"] == [18]


# ------------------------------------------------------------------------------------------------------------
# generate: determinism, resume, cluster shards, config guard
# ------------------------------------------------------------------------------------------------------------


def _gen(root, make, **kw):
    kw = {"seed": 3, "config": CONFIG, "shard_size": 3, "progress": False, **kw}
    return D.generate(root, make, 8, **kw)


def test_generate_is_byte_identical_for_jobs_1_and_2_and_counts_falls(tmp_path):
    make = _fake_maker(fall_every=3, drop_every=5)
    r1 = _gen(tmp_path / "j1", make, jobs=1)
    r2 = _gen(tmp_path / "j2", make, jobs=2)
    b1, b2 = _tree_bytes(tmp_path / "j1"), _tree_bytes(tmp_path / "j2")
    assert b1 == b2
    assert {
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-002.parquet",
    } <= set(b1)
    seeds = [D.episode_seed(3, i) for i in range(8)]
    n_drop = sum(s % 5 == 0 for s in seeds)
    n_fall = sum(s % 3 == 1 and s % 5 != 0 for s in seeds)
    assert n_fall > 0  # the fixture really exercises falls
    for r in (r1, r2):
        assert r.finalized and r.attempted == 8 and r.shards_done == [0, 1, 2] and r.shards_skipped == []
        assert (r.falls, r.dropped, r.episodes_written) == (n_fall, n_drop + n_fall, 8 - n_drop - n_fall)
        assert [rec["seed"] for rec in r.records] == seeds
    ds = D.open_dataset(tmp_path / "j1")
    assert len(ds) == r1.episodes_written and ds.num_frames == r1.frames_written
    assert all(e.meta["fell"] is False for e in ds.episodes)
    assert [e.meta["seed"] for e in ds.episodes] == [
        rec["seed"] for rec in r1.records if rec["status"] == "kept"
    ]
    assert ds.info["ntp"]["falls"] == n_fall and ds.info["ntp"]["seed"] == 3
    # a different seed gives different data
    _gen(tmp_path / "s4", make, seed=4)
    assert (
        _tree_bytes(tmp_path / "s4")["data/chunk-000/file-000.parquet"]
        != b1["data/chunk-000/file-000.parquet"]
    )
    # keep_falls stores the falls, flagged
    rk = _gen(tmp_path / "keep", make, keep_falls=True)
    kept = D.open_dataset(tmp_path / "keep")
    assert rk.falls == n_fall and len(kept) == 8 - n_drop
    assert sum(e.meta["fell"] for e in kept.episodes) == n_fall


def test_resume_redoes_only_the_missing_shard(tmp_path):
    calls: list[int] = []
    make = _fake_maker(fall_every=3, calls=calls)
    _gen(tmp_path / "ref", make)
    assert len(calls) == 8
    ref = _tree_bytes(tmp_path / "ref")
    # a deleted shard file: only that shard (attempts 3..5) is regenerated, bytes identical
    (tmp_path / "ref/data/chunk-000/file-001.parquet").unlink()
    calls.clear()
    r = _gen(tmp_path / "ref", make)
    assert calls == [D.episode_seed(3, i) for i in range(3, 6)]
    assert (r.shards_done, r.shards_skipped) == ([1], [0, 2])
    assert _tree_bytes(tmp_path / "ref") == ref
    # an interrupted run (make_episode crashes in shard 2): shards 0 and 1 survive; the rerun does shard 2
    boom_seed = D.episode_seed(3, 7)

    def crashing(seed):
        if seed == boom_seed:
            raise RuntimeError("simulated kill")
        return make(seed)

    with pytest.raises(RuntimeError, match="simulated kill"):
        _gen(tmp_path / "int", crashing)
    assert not (tmp_path / "int/meta/info.json").exists()
    assert not (tmp_path / "int/data/chunk-000/file-002.parquet").exists()
    with pytest.raises(DatasetError, match="info.json"):
        D.open_dataset(tmp_path / "int")
    calls.clear()
    r = _gen(tmp_path / "int", make)
    assert calls == [D.episode_seed(3, i) for i in range(6, 8)] and r.shards_done == [2]
    assert _tree_bytes(tmp_path / "int") == ref


def test_cluster_shards_then_finalize_equal_a_single_run(tmp_path):
    make = _fake_maker(fall_every=3, drop_every=5)
    _gen(tmp_path / "one", make)
    r1 = _gen(tmp_path / "two", make, shard=(1, 2))
    assert (r1.shards_done, r1.finalized) == ([1], False)
    with pytest.raises(DatasetError) as err:
        D.finalize(tmp_path / "two")
    assert err.value.field == "shard" and "shard-00000.json" in err.value.path
    r0 = _gen(tmp_path / "two", make, shard=(0, 2))
    assert r0.shards_done == [0, 2] and not r0.finalized
    fin = D.finalize(tmp_path / "two")
    assert fin.finalized and fin.attempted == 8
    assert _tree_bytes(tmp_path / "two") == _tree_bytes(tmp_path / "one")


def test_a_generator_started_during_another_ones_claim_joins_it(tmp_path, monkeypatch):
    # Two notebooks building one dataset at once: the second generator starts while the first is writing its run
    # file (the moment a half-claimed root could look like a foreign dataset); both finish with the same bytes.
    import ntp_lite.config as config_module

    make = _fake_maker(fall_every=3)
    _gen(tmp_path / "ref", make)
    real_replace, others = config_module.os.replace, []

    def replace(src, dst):
        if Path(dst).name == "ntp_run.json" and not others:
            others.append(None)
            others[0] = _gen(tmp_path / "ds", make)  # the other generator runs to the end in this window
        return real_replace(src, dst)

    monkeypatch.setattr(config_module.os, "replace", replace)
    first = _gen(tmp_path / "ds", make)
    assert others and others[0].shards_done == [0, 1, 2]
    assert first.finalized and first.shards_skipped == [0, 1, 2]  # it joined the run and redid nothing
    assert _tree_bytes(tmp_path / "ds") == _tree_bytes(tmp_path / "ref")
    assert not list((tmp_path / "ds").glob(".meta-claim-*"))  # no claim's staging folder is left
    (tmp_path / "plain").mkdir()  # meta/ has the mode any folder gets (not a private temporary folder's)
    assert (tmp_path / "ds" / "meta").stat().st_mode == (tmp_path / "plain").stat().st_mode


def test_rerun_with_a_different_config_is_refused(tmp_path):
    make = _fake_maker()
    _gen(tmp_path / "ds", make)
    before = _tree_bytes(tmp_path / "ds")
    with pytest.raises(DatasetError) as err:
        _gen(tmp_path / "ds", make, config={**CONFIG, "episodes": 9})
    assert err.value.field == "config_hash" and err.value.path.endswith("ntp_run.json")
    with pytest.raises(DatasetError) as err:
        _gen(tmp_path / "ds", make, seed=4)
    assert err.value.field == "seed"
    assert _tree_bytes(tmp_path / "ds") == before
    # generate() will not write into a folder holding another dataset
    D.write_dataset(tmp_path / "other", _mixed_episodes(), config=CONFIG)
    with pytest.raises(DatasetError, match="not made by generate"):
        _gen(tmp_path / "other", make)


def test_a_bad_generated_episode_names_its_shard_file_and_keeps_earlier_shards(tmp_path):
    root = tmp_path / "ds"
    make = _fake_maker(bad_at_seed=D.episode_seed(3, 4))
    with pytest.raises(DatasetError) as err:
        _gen(root, make)
    assert err.value.field == "obs" and err.value.path.startswith(
        str(root / "data/chunk-000/file-001.parquet")
    )
    assert (root / "data/chunk-000/file-000.parquet").is_file()
    assert not (root / "data/chunk-000/file-001.parquet").exists()
    assert pickle.loads(pickle.dumps(err.value)).field == "obs"  # crosses joblib workers intact


def test_all_episodes_dropped_gives_an_empty_but_valid_dataset(tmp_path):
    r = D.generate(tmp_path / "ds", lambda seed: None, 4, seed=0, config=CONFIG, shard_size=2, progress=False)
    assert (r.episodes_written, r.dropped, r.finalized) == (0, 4, True)
    ds = D.open_dataset(tmp_path / "ds")
    assert len(ds) == 0 and ds.stats == {} and len(ds.windows(4)) == 0


# ------------------------------------------------------------------------------------------------------------
# open: every kind of bad file names the file and the field
# ------------------------------------------------------------------------------------------------------------

DATA = "data/chunk-000/file-000.parquet"
EPIS = "meta/episodes/chunk-000/file-000.parquet"


def _rewrite(path: Path, fn) -> None:
    table = pq.read_table(path)
    pq.write_table(fn(table), path)


def _set_col(table: pa.Table, name: str, arr) -> pa.Table:
    return table.set_column(table.schema.get_field_index(name), name, arr)


def _fixed(values: np.ndarray, n: int, dtype=None):
    arr = pa.array(values.reshape(-1), type=dtype or pa.float32())
    return pa.FixedSizeListArray.from_arrays(arr, n)


def _corrupt_truncate(root):
    b = (root / DATA).read_bytes()
    (root / DATA).write_bytes(b[: len(b) // 2])


def _corrupt_csv(root):
    (root / DATA).write_text("a,b,c\n1,2,3\n")


def _corrupt_missing_column(root):
    _rewrite(root / DATA, lambda t: t.drop_columns(["has_action"]))


def _corrupt_extra_column(root):
    _rewrite(root / DATA, lambda t: t.append_column("action_mask", pa.array(np.zeros(t.num_rows, bool))))


def _corrupt_dims(root):
    def fn(t):
        obs = np.stack(t.column("observation.state").to_pylist()).astype(np.float32)[:, :48]
        return _set_col(t, "observation.state", _fixed(obs, 48))

    _rewrite(root / DATA, fn)


def _corrupt_dtype(root):
    def fn(t):
        act = np.stack(t.column("action").to_pylist()).astype(np.float64)
        return _set_col(t, "action", _fixed(act, 20, pa.float64()))

    _rewrite(root / DATA, fn)


def _corrupt_nan(root):
    def fn(t):
        obs = np.stack(t.column("observation.state").to_pylist()).astype(np.float32)
        obs[3, 10] = np.inf
        return _set_col(t, "observation.state", _fixed(obs, 49))

    _rewrite(root / DATA, fn)


def _corrupt_has_action(root):  # episode 2 (mocap, rows 12..15) claims actions
    def fn(t):
        has = t.column("has_action").to_numpy(zero_copy_only=False).copy()
        has[12:16] = True
        return _set_col(t, "has_action", pa.array(has))

    _rewrite(root / DATA, fn)


def _corrupt_action_fill(root):  # episode 1 (model_based) has non-zero actions but has_action false
    def fn(t):
        act = np.stack(t.column("action").to_pylist()).astype(np.float32)
        act[8] = 1.0
        return _set_col(t, "action", _fixed(act, 20))

    _rewrite(root / DATA, fn)


def _corrupt_unknown_task_table(root):
    def fn(t):
        return _set_col(t, "task", pa.array(["teacher", "model_based", "dance", "synthetic", "video"]))

    _rewrite(root / "meta/tasks.parquet", fn)


def _corrupt_unknown_task_episode(root):
    def fn(t):
        tasks = t.column("tasks").to_pylist()
        tasks[2] = ["dance"]
        return _set_col(t, "tasks", pa.array(tasks, pa.list_(pa.string())))

    _rewrite(root / EPIS, fn)


def _corrupt_task_index(root):
    def fn(t):
        ti = t.column("task_index").to_numpy().copy()
        ti[0] = 9
        return _set_col(t, "task_index", pa.array(ti))

    _rewrite(root / DATA, fn)


def _corrupt_info_features(root):
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.state"]["shape"] = [48]
    (root / "meta/info.json").write_text(json.dumps(info))


def _corrupt_missing_file(root):
    (root / DATA).unlink()


def _corrupt_index_gap(root):
    _rewrite(root / DATA, lambda t: _set_col(t, "index", pa.array(np.arange(t.num_rows) + 1)))


BAD_FILES = {
    "truncated": (_corrupt_truncate, DATA, "<parquet footer>"),
    "foreign_csv": (_corrupt_csv, DATA, "<parquet magic>"),
    "missing_column": (_corrupt_missing_column, DATA, "has_action"),
    "undeclared_column": (_corrupt_extra_column, DATA, "action_mask"),
    "wrong_dims": (_corrupt_dims, DATA, "observation.state"),
    "wrong_dtype": (_corrupt_dtype, DATA, "action"),
    "non_finite": (_corrupt_nan, DATA, "observation.state"),
    "has_action_on_mocap": (_corrupt_has_action, DATA, "has_action"),
    "action_without_has_action": (_corrupt_action_fill, DATA, "action"),
    "unknown_task_in_tasks": (_corrupt_unknown_task_table, "meta/tasks.parquet", "task"),
    "unknown_task_in_episodes": (_corrupt_unknown_task_episode, EPIS, "tasks"),
    "task_index_out_of_range": (_corrupt_task_index, DATA, "task_index"),
    "info_features": (_corrupt_info_features, "meta/info.json", "features.observation.state.shape"),
    "missing_data_file": (_corrupt_missing_file, DATA, "<file>"),
    "index_gap": (_corrupt_index_gap, DATA, "index"),
}


@pytest.fixture(scope="module")
def good_dataset(tmp_path_factory):
    return D.write_dataset(tmp_path_factory.mktemp("good") / "ds", _mixed_episodes(), config=CONFIG)


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_open_rejects_bad_files_naming_file_and_field(case, good_dataset, tmp_path):
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(good_dataset, root)
    corrupt, rel, field = BAD_FILES[case]
    corrupt(root)
    before = _tree_bytes(root)
    with pytest.raises(DatasetError) as err:
        D.open_dataset(root)
    assert err.value.field == field, str(err.value)
    assert err.value.path == str(root / rel), str(err.value)
    assert rel.split("/")[-1] in str(err.value) and repr(field) in str(err.value)
    assert _tree_bytes(root) == before  # opening never touches the files


# ------------------------------------------------------------------------------------------------------------
# windows
# ------------------------------------------------------------------------------------------------------------


def test_windows_left_pad_episode_starts_and_carry_masks(tmp_path):
    import torch

    eps = _mixed_episodes()
    ds = D.open_dataset(D.write_dataset(tmp_path / "ds", eps, config=CONFIG))
    K = 4
    w = ds.windows(K)
    assert isinstance(w, torch.utils.data.Dataset)
    assert len(w) == sum(len(e.obs) for e in eps)  # one window per end step
    j = 0
    for e_i, ep in enumerate(eps):
        T = len(ep.obs)
        for t in range(T):
            item = w[j]
            assert item["obs"].shape == (K, 49) and item["obs"].dtype == torch.float32
            assert item["action"].shape == (K, 20) and item["has_action"].dtype == torch.bool
            assert item["task_index"].dtype == torch.long and int(item["task_index"]) == TASKS.index(ep.task)
            assert (w.window_episode[j], w.window_step[j]) == (e_i, t)
            n_valid = min(t + 1, K)
            assert item["valid"].tolist() == [False] * (K - n_valid) + [True] * n_valid
            lo = t + 1 - n_valid
            assert torch.equal(item["obs"][K - n_valid :], torch.from_numpy(ep.obs[lo : t + 1]))
            assert torch.equal(item["action"][K - n_valid :], torch.from_numpy(ep.action[lo : t + 1]))
            assert item["has_action"][K - n_valid :].tolist() == ep.has_action[lo : t + 1].tolist()
            # the pad is zeros and never borrows the previous episode's frames
            assert not item["obs"][: K - n_valid].any() and not item["has_action"][: K - n_valid].any()
            j += 1
    # has_action masks: teacher windows have actions where valid, obs-only windows never do
    batch = next(iter(torch.utils.data.DataLoader(w, batch_size=len(w))))
    assert batch["obs"].shape == (len(w), K, 49)
    assert torch.equal(batch["has_action"], batch["valid"] & (batch["task_index"] == 0)[:, None])
    # episode subsets
    sub = ds.windows(2, episodes=[1, 4])
    assert len(sub) == len(eps[1].obs) + len(eps[4].obs) and set(sub.window_episode.tolist()) == {1, 4}
    assert ds.indices(task="teacher") == [0, 5] and ds.indices(split="val") == [1]
    with pytest.raises(ValueError, match="K"):
        ds.windows(0)
    # picklable (DataLoader workers under spawn) and the class is importable by name
    again = pickle.loads(pickle.dumps(sub))
    assert type(again) is D.WindowDataset and torch.equal(again[3]["obs"], sub[3]["obs"])


# ------------------------------------------------------------------------------------------------------------
# data card and optional LeRobot round trip
# ------------------------------------------------------------------------------------------------------------


def test_data_card_matches_the_writer(tmp_path):
    import yaml

    text = (REPO / "data_cards/dataset_format.md").read_text()
    m = re.match(r"^---\n(.*?)\n---\n", text, re.S)
    assert m, "data card needs YAML front matter"
    card = yaml.safe_load(m.group(1))
    assert card["fps"] == D.FPS and card["codebase_version"] == D.CODEBASE_VERSION
    assert card["tasks"] == list(TASKS)
    assert card["joint_order"] == list(D.JOINT_NAMES)
    root = D.write_dataset(tmp_path / "ds", _mixed_episodes(), config=CONFIG)
    info = json.loads((root / "meta/info.json").read_text())
    assert set(card["features"]) == set(info["features"])
    for name, spec in card["features"].items():
        assert (
            spec["dtype"] == info["features"][name]["dtype"]
            and spec["shape"] == info["features"][name]["shape"]
        )
    for name, spec in card["observation_fields"].items():
        s = D.OBS_FIELDS[name]
        assert [s.start, s.stop] == spec["slice"] and spec["unit"]
    assert set(card["observation_fields"]) == set(D.OBS_FIELDS)
    assert set(card["episode_metadata"]) == {f"ntp.{k}" for k in D.EPISODE_META_FIELDS} | {"ntp.extra"}


def test_loads_with_lerobot_if_installed(tmp_path, monkeypatch):
    pytest.importorskip("lerobot")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = D.write_dataset(tmp_path / "ds", _mixed_episodes(), config=CONFIG)
    lr = LeRobotDataset("local/ntp", root=root, delta_timestamps={"observation.state": [-0.04, -0.02, 0.0]})
    item = lr[0]
    assert isinstance(item["task"], str) and item["task"] == "teacher"
    assert item["observation.state"].shape == (3, 49) and item["observation.state_is_pad"].shape == (3,)
    assert lr.meta.episodes[2]["ntp.origin"] == "amass:KIT/3/walk"
