"""The ``retarget`` stage: sources, the cost filter, obs-only episodes, the sharded run and its CLI."""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ntp_lite.config import (
    ConfigError,
    Presets,
    add_set_flag,
    atomic_write_text,
    cli_config,
    for_preset,
    param,
    stage_dir,
    to_dict,
)
from ntp_lite.layout import ACTION_DIM
from ntp_lite.motion import SOURCES, ClipRequest, GaitConfig, MotionClip, MotionError, clip_for, get_source
from ntp_lite.retarget.observe import observations
from ntp_lite.retarget.solver import RetargetConfig, Retargeter
from ntp_lite.retarget.targets import RetargetError, scale_targets


# ---------------------------------------------------------------------------------------------------------------
# Sources, filter, dataset
@dataclass(frozen=True)
class RetargetRunConfig(Presets):
    """What ``retarget`` produces: source, clip count and length, sub-configs (the worker count is an argument of
    :func:`run`, not part of what is produced)."""

    source: str = "synthetic"
    clips: int = param(24, ge=1, integer=True)
    clip_seconds: float = param(10.0, ge=1, le=120, unit="s")
    shard_size: int = param(8, ge=1, integer=True)
    retarget: RetargetConfig = dataclasses.field(default_factory=RetargetConfig)
    # the distribution generated gaits (synthetic, video) are drawn from (GaitConfig's defaults: human walking
    # 0.3-1.6 m/s and running 2.2-3.0 m/s, faster than the robot's teacher walks)
    gait: GaitConfig = dataclasses.field(default_factory=GaitConfig.default, metadata={"added": True})

    def _cross_checks(self):
        if self.source not in SOURCES:  # the registry fills at import, so the check is not declared
            raise ConfigError(
                f"RetargetRunConfig.source: unknown source {self.source!r}; expected one of {tuple(SOURCES)}"
            )
        if not isinstance(self.gait, GaitConfig):
            raise ConfigError(f"RetargetRunConfig.gait: expected a GaitConfig, got {type(self.gait).__name__}")

    @classmethod
    def tiny(cls) -> RetargetRunConfig:
        return cls(clips=2, clip_seconds=2.0, shard_size=2)

    @classmethod
    def paper(cls) -> RetargetRunConfig:
        return cls(clips=200, retarget=RetargetConfig.paper())


def keep_clip(metrics: dict, source: str, cfg: RetargetConfig) -> bool:
    """The paper's filter by optimisation cost. MoCap / synthetic: mean keypoint error <= cap and no
    bound violations. Video: normalised cost <= ``video_max_cost`` and error <= ``video_max_error_m``."""
    err = metrics["mean_keypoint_error_cm"] / 100
    if not np.isfinite(err):
        return False
    if get_source(source).noisy:
        return (
            metrics["cost_normalised"] <= cfg.video_max_cost
            and err <= cfg.video_max_error_m
            and metrics["limit_violations"] == 0
        )
    return err <= cfg.mocap_max_error_m and metrics["limit_violations"] == 0


def make_episode_from(
    rt: Retargeter, clip: MotionClip, source: str, seed: int, clean: MotionClip | None = None
):
    """Retarget ``clip`` and return (Episode or None if filtered out, per-clip record)."""
    from ntp_lite.dataset import Episode

    t0 = time.perf_counter()
    try:
        res = rt.retarget(clip)
    except (RetargetError, MotionError) as e:
        return None, {"seed": int(seed), "origin": clip.origin, "kept": False, "error": str(e)}
    secs = time.perf_counter() - t0
    met = res.metrics
    if clean is not None:  # the video stream: robot vs the clean (noise-free) scaled targets
        try:
            tc = scale_targets(clean, rt.cfg.fps)
            n = min(len(tc.points), len(res.points))
            # root-relative (hip midpoint): the emulated camera shifts and scales the whole trajectory
            a = res.points[:n] - 0.5 * (res.points[:n, 0:1] + res.points[:n, 1:2])
            b = tc.points[:n] - 0.5 * (tc.points[:n, 0:1] + tc.points[:n, 1:2])
            e = np.linalg.norm(a - b, axis=2)
            met["clean_keypoint_error_cm"] = float(100 * e[tc.point_valid[:n]].mean())
        except RetargetError:
            pass
    kept = keep_clip(met, source, rt.cfg)
    rec = {
        "seed": int(seed),
        "origin": clip.origin,
        "kept": bool(kept),
        "seconds": secs,
        "kind": clip.meta.get("kind"),
        **{k: v for k, v in met.items() if k != "cost_history"},
    }
    if not kept:
        return None, rec
    obs = observations(rt, res.q, res.qd)
    T = len(obs)
    meta = {
        "origin": clip.origin,
        "seed": int(seed),
        "source_fps": float(clip.fps),
        "retarget_cost": met["cost_normalised"],
        "kp_err_mean_m": met["mean_keypoint_error_cm"] / 100,
        "foot_skate_cm_per_step": met["foot_slide_cm_per_step"],
        "penetration_max_m": met["penetration_max_cm"] / 100,
        "limit_violations": met["limit_violations"],
        "licence": str(clip.meta.get("licence", "unknown")),
        "fell": False,
        "command_schedule": clip.meta.get("command_schedule"),
        "retarget_metrics": {k: (round(v, 6) if isinstance(v, float) else v) for k, v in met.items()},
    }
    ep = Episode(
        obs=obs,
        action=np.zeros((T, ACTION_DIM), np.float32),
        has_action=np.zeros(T, bool),
        task=get_source(source).task,
        meta=meta,
    )
    return ep, rec


class _ClipJob:
    """Picklable ``make_episode(seed)`` for ``ntp_lite.dataset.generate``; logs every clip (kept or not)."""

    def __init__(
        self, run_cfg: RetargetRunConfig, log_dir: Path, path: str | None, trusted: bool, base_seed: int | None = None
    ):
        self.run_cfg, self.log_dir, self.path, self.trusted = run_cfg, Path(log_dir), path, trusted
        self.base_seed = base_seed
        self._rt = None

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k != "_rt"} | {"_rt": None}

    def __call__(self, seed: int):
        if self._rt is None:
            self._rt = Retargeter(self.run_cfg.retarget)
        index = 0  # the clip's position in the run (sources with a fixed set of clips take them in order)
        if self.base_seed is not None:
            from ntp_lite.dataset import episode_seed

            order = [episode_seed(self.base_seed, i) for i in range(self.run_cfg.clips)]
            index = order.index(int(seed)) if int(seed) in order else 0
        request = ClipRequest(int(seed) % (2**31), self.run_cfg.clip_seconds, index, self.path, self.trusted,
                              self.run_cfg.gait)
        clip, clean = clip_for(self.run_cfg.source, request)
        ep, rec = make_episode_from(self._rt, clip, self.run_cfg.source, seed, clean)
        atomic_write_text(self.log_dir / f"clip-{seed}.json", json.dumps(rec, sort_keys=True) + "\n")
        return ep


def run(
    cfg: RetargetRunConfig,
    out: str | Path,
    *,
    seed: int = 0,
    jobs: int = 1,
    path: str | None = None,
    trusted: bool = False,
    progress: bool = False,
) -> dict:
    """The ``retarget`` stage: ``cfg.clips`` clips of ``cfg.source`` retargeted into an obs-only dataset
    under ``out/retarget/<source>-<hash of cfg, seed, path>``; returns the metrics dict of the CLI plus
    per-source statistics. File sources retarget the one file. Any ``jobs`` writes the same bytes."""
    from ntp_lite.dataset import generate

    src = get_source(cfg.source)
    n = 1 if src.from_file else cfg.clips
    if src.clips is not None:  # a fixed set of distinct clips (DeepMimic: walk, run), independent of the seed
        n = min(n, src.clips)
    root = stage_dir(out, "retarget", cfg.source, cfg, {"seed": seed, "path": str(path)})
    log_dir = root / "meta" / "ntp_retarget"
    job = _ClipJob(dataclasses.replace(cfg, clips=n), log_dir, path, trusted, seed)
    t0 = time.perf_counter()
    res = generate(
        root,
        job,
        n,
        seed=seed,
        config={"retarget_run": to_dict(cfg), "path": str(path)},
        shard_size=cfg.shard_size,
        jobs=jobs,
        progress=progress,
    )
    wall = time.perf_counter() - t0
    recs = [json.loads(p.read_text()) for p in sorted(log_dir.glob("clip-*.json"))]
    wanted = {int(r["seed"]) for r in res.records}
    recs = [r for r in recs if int(r["seed"]) in wanted] if wanted else recs
    return {**summarize(recs, root, wall), "shards_done": len(res.shards_done),
            "shards_skipped": len(res.shards_skipped)}


def summarize(recs: list[dict], root: Path | str, wall_s: float | None = None) -> dict:
    """CLI metrics from per-clip records: counts, errors before / after the filter, violations, throughput."""
    ok = [r for r in recs if "mean_keypoint_error_cm" in r]
    kept = [r for r in ok if r["kept"]]

    def mean(rs, k):
        v = [r[k] for r in rs if k in r and r[k] is not None and np.isfinite(r[k])]
        return float(np.mean(v)) if v else None

    frames = sum(r["frames"] for r in ok)
    secs = sum(r["seconds"] for r in ok)
    out = {
        "clips": len(recs),
        "kept": len(kept),
        "kept_fraction": len(kept) / max(len(recs), 1),
        "mean_keypoint_error_cm": mean(ok, "mean_keypoint_error_cm"),
        "mean_keypoint_error_cm_kept": mean(kept, "mean_keypoint_error_cm"),
        "legs_keypoint_error_cm": mean(ok, "legs_keypoint_error_cm"),
        "arms_keypoint_error_cm": mean(ok, "arms_keypoint_error_cm"),
        "limit_violations": int(sum(r["limit_violations"] for r in ok)),
        "integration_residual_max": max((r["integration_residual_max"] for r in ok), default=None),
        "foot_slide_cm_per_step": mean(ok, "foot_slide_cm_per_step"),
        "foot_slide_cm_per_step_kept": mean(kept, "foot_slide_cm_per_step"),
        "foot_slide_cm_per_step_kept_max": max((r["foot_slide_cm_per_step"] for r in kept), default=None),
        "source_foot_slide_cm_per_step": mean(ok, "source_foot_slide_cm_per_step"),
        "penetration_max_cm": max((r["penetration_max_cm"] for r in ok), default=None),
        "penetration_max_cm_kept": max((r["penetration_max_cm"] for r in kept), default=None),
        "penetration_mean_cm": mean(ok, "penetration_mean_cm"),
        "cost_normalised_mean": mean(ok, "cost_normalised"),
        "frames_per_second": frames / secs if secs > 0 else None,
        "failed": len(recs) - len(ok),
        "dataset": str(root),
    }
    if any("clean_keypoint_error_cm" in r for r in ok):
        out["clean_keypoint_error_cm"] = mean(ok, "clean_keypoint_error_cm")
        out["clean_keypoint_error_cm_kept"] = mean(kept, "clean_keypoint_error_cm")
    if wall_s is not None:
        out["wall_seconds"] = wall_s
    return out


# ---------------------------------------------------------------------------------------------------------------
def add_cli_arguments(parser) -> None:
    parser.add_argument(
        "--source", choices=tuple(SOURCES), default="synthetic", help="motion source (default synthetic)"
    )
    parser.add_argument("--path", default=None, help="input file for bvh / amass / phalp")
    parser.add_argument("--clips", type=int, default=None, help="number of clips (default: the preset's)")
    parser.add_argument(
        "--clip-seconds", type=float, default=None, help="clip length [s] (default: the preset's)"
    )
    parser.add_argument(
        "--trust-pickle",
        action="store_true",
        help="allow loading pickle-based inputs (PHALP .pkl): only for files you trust",
    )
    add_set_flag(parser)


#: the named flags that set a field of RetargetRunConfig (argparse dest -> field path)
CONFIG_FLAGS = {"source": "source", "clips": "clips", "clip_seconds": "clip_seconds"}


def config_from_args(args) -> RetargetRunConfig:
    return cli_config(for_preset(RetargetRunConfig, args.preset), args, CONFIG_FLAGS)


def run_cli(args) -> dict:
    return run(config_from_args(args), args.out, seed=args.seed, jobs=args.jobs, path=args.path,
               trusted=args.trust_pickle)
