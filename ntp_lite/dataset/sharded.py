"""Sharded, resumable generation (``generate``, ``finalize``): the runner rollouts and retargeting share."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ntp_lite.config import atomic_write_text, config_hash, to_dict
from ntp_lite.dataset.episode import DatasetError, Episode, check_episode, episode_seed
from ntp_lite.dataset.format import RUN_FILE, SHARD_DIR, WRITER_VERSION
from ntp_lite.dataset.read import read_data_file, read_episode_rows, read_json
from ntp_lite.dataset.write import (
    check_config,
    data_path,
    episodes_path,
    file_loc,
    full_hash,
    json_bytes,
    ntp_meta_block,
    write_metadata,
    write_part,
)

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
    return root / SHARD_DIR / f"shard-{k:05d}.json"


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
        _, frames = write_part(root, k, kept, e0, f0, gen_hash)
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
    atomic_write_text(_shard_manifest_path(root, k), json_bytes(man))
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
    """Take ``root`` for the run ``spec``, or check that the run already there is the same one.

    A fresh root is claimed by renaming a ``meta`` folder that already holds the run file into place: a rename
    is atomic and fails where ``meta`` exists, so two generators started together on one root (two notebooks
    building the same dataset) never see a ``meta`` without its run file, and the later one joins the run."""
    run_path = root / RUN_FILE
    if not run_path.exists() and not (root / "meta").exists() and not (root / "data").exists():
        # a name of this claim's own (not tempfile's: its folders are private, and meta/ must keep the umask's mode)
        staging = root / f".meta-claim-{os.getpid()}-{uuid.uuid4().hex}"
        staging.mkdir(parents=True)
        try:
            atomic_write_text(staging / Path(RUN_FILE).name, json_bytes(spec))
            staging.rename(root / Path(RUN_FILE).parent)
            return
        except OSError:  # another generator claimed it first (its run is checked below); any other failure raises
            if not (root / "meta").exists():
                raise
        finally:
            shutil.rmtree(staging, ignore_errors=True)  # gone after a rename; left by a failed or interrupted claim
    if run_path.exists():
        old = read_json(run_path)
        for key in ("config_hash", "seed", "n_episodes", "shard_size", "keep_falls", "writer_version"):
            if old.get(key) != spec[key]:
                raise DatasetError(
                    run_path,
                    key,
                    f"this folder holds a run with {key}={old.get(key)!r}; "
                    f"refusing to mix in {key}={spec[key]!r} (use another root)",
                )
        return
    raise DatasetError(root, "root", "holds a dataset not made by generate(); use an empty folder")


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
    _check_shard(shard)
    check_config(config)
    spec = _run_spec(config, seed, n_episodes, shard_size, bool(keep_falls))
    _claim_root(root, spec)
    run_hash, gen_hash = spec["run_hash"], full_hash(config)
    n_shards = math.ceil(n_episodes / shard_size)
    mine = [k for k in range(n_shards) if shard is None or k % shard[1] == shard[0]]
    manifests: dict[int, dict] = {}
    for k in range(n_shards):
        m = _shard_complete(root, k, run_hash)
        if m is not None:
            manifests[k] = m
    todo = [k for k in mine if k not in manifests]
    skipped = [k for k in mine if k in manifests]

    work = (make_episode, seed, bool(keep_falls), run_hash, gen_hash)
    _run_shards(root, todo, manifests, shard_size, n_episodes, work, jobs, progress)
    finalized = shard is None
    if finalized:  # every shard is complete now; a partial (cluster) run leaves this to finalize()
        _finalize(root, spec, manifests, n_shards)
    covered = [manifests[k] for k in mine]
    return _result(root, covered, todo, skipped, finalized)


def _check_shard(shard) -> None:
    if shard is not None and (
        not isinstance(shard, (tuple, list))
        or len(shard) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in shard)
        or not 0 <= shard[0] < shard[1]
    ):
        raise ValueError(f"shard: expected (i, n) with 0 <= i < n, got {shard!r}")


def _run_shards(root: Path, todo: list[int], manifests: dict[int, dict], shard_size: int, n_episodes: int,
                work: tuple, jobs: int, progress: bool) -> None:
    """Run the shards ``todo`` (``work`` = make_episode, seed, keep_falls, run hash, generator hash), adding each
    one's manifest to ``manifests``: in order in this process, or ``jobs`` at a time in worker processes."""
    from tqdm import tqdm

    def bounds(k):
        return k * shard_size, min((k + 1) * shard_size, n_episodes)

    total = sum(bounds(k)[1] - bounds(k)[0] for k in todo)
    with tqdm(total=total, desc=f"generate {root.name}", unit="ep", disable=not progress) as bar:
        if jobs == 1:
            for k in todo:
                # Offsets are known when every earlier shard is complete; otherwise finalize fixes them.
                prev = [manifests.get(j) for j in range(k)]
                offsets = None
                if all(p is not None for p in prev):
                    offsets = (sum(p["episodes"] for p in prev), sum(p["frames"] for p in prev))
                manifests[k] = _run_shard(root, k, *bounds(k), *work, offsets)
                bar.update(bounds(k)[1] - bounds(k)[0])
        elif todo:
            from joblib import Parallel, delayed

            tasks = (delayed(_run_shard)(root, k, *bounds(k), *work, None) for k in todo)
            for man in Parallel(n_jobs=jobs, backend="loky", return_as="generator_unordered")(tasks):
                manifests[man["shard"]] = man
                bar.update(man["stop"] - man["first"])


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
            rows = read_episode_rows(ep_file, file_loc(k))
            part = read_data_file(d_file, rows, ep_file)
            if stale:  # written before the earlier shards' sizes were known: renumber through the same writer
                write_part(root, k, part, e0, f0, full_hash(spec["config"]))
            episodes += part
        if stale:
            man = {**man, "episode_offset": e0, "frame_offset": f0}
            atomic_write_text(_shard_manifest_path(root, k), json_bytes(man))
            manifests[k] = man
        e0 += man["episodes"]
        f0 += man["frames"]
    records = [r for k in range(n_shards) for r in manifests[k]["records"]]
    block = ntp_meta_block(
        spec["config"],
        generator="generate",
        seed=spec["seed"],
        n_attempted=spec["n_episodes"],
        shard_size=spec["shard_size"],
        keep_falls=spec["keep_falls"],
        falls=sum(bool(r["fell"]) for r in records),
        dropped=sum(r["status"] != "kept" for r in records),
    )
    write_metadata(root, episodes, block)


def finalize(root: str | Path) -> GenerateResult:
    """Renumber shards (global ``episode_index``/``index``) and write ``info.json``, ``stats.json`` and
    ``tasks.parquet`` once every shard of the run under ``root`` is complete (after ``shard=(i, n)`` runs)."""
    root = Path(root)
    spec = read_json(root / RUN_FILE)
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
