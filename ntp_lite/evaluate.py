"""Closed-loop evaluation: the paper's tracking-error protocol, for the teacher or a trained student.

Protocol (paper §Experiments, SPEC §1): each episode starts at rest (the ``stand`` keyframe) with one constant
command — heading velocity U[0.35, 0.70] m/s, yaw rate U[-0.4, 0.4] rad/s, lateral 0 — for 10 s. The desired
planar trajectory x*(t) integrates the command from the start pose (heading ψ*(t) = ψ0 + ω·t). The tracking error
of an episode is (1/T)·Σ_t ‖x(t) - x*(t)‖ over the planar base position. A fallen robot stays where it fell, so a
fall keeps accumulating error. We report the mean over N = 245 episodes, a bootstrap 95% CI and the fall rate.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from ntp_lite.config import ConfigError, for_preset
from ntp_lite.robot import build_model
from ntp_lite.sim import DigitEnv, EnvConfig, yaw_of
from ntp_lite.teacher import Teacher, TeacherConfig


@dataclass(frozen=True)
class EvalConfig:
    episodes: int = 245
    seconds: float = 10.0
    heading_velocity: tuple[float, float] = (0.35, 0.70)  # [m/s]
    yaw_rate: tuple[float, float] = (-0.4, 0.4)  # [rad/s]
    lateral: float = 0.0
    bootstrap: int = 2000
    batch: int = 35  # envs stepped together (one batched policy call per tick)

    def __post_init__(self):
        if self.episodes < 1:
            raise ConfigError(f"EvalConfig.episodes: {self.episodes!r}; expected >= 1")
        if self.seconds <= 0:
            raise ConfigError(f"EvalConfig.seconds: {self.seconds!r}; expected > 0")
        if self.batch < 1:
            raise ConfigError(f"EvalConfig.batch: {self.batch!r}; expected >= 1")

    @classmethod
    def default(cls) -> EvalConfig:
        return cls()

    @classmethod
    def tiny(cls) -> EvalConfig:
        return cls(episodes=4, seconds=2.0, bootstrap=200, batch=2)

    @classmethod
    def paper(cls) -> EvalConfig:
        return cls()


class BatchPolicy(Protocol):
    def reset(self, envs: list[DigitEnv]) -> None: ...

    def act(self, envs: list[DigitEnv], obs: np.ndarray) -> np.ndarray: ...


class TeacherPolicy:
    """The teacher as a batch policy (one controller per env; privileged state from each env)."""

    def __init__(self, config: TeacherConfig | None = None):
        self.config = config or TeacherConfig.default()

    def reset(self, envs):
        self.teachers = [Teacher(e.model, self.config) for e in envs]
        for t, e in zip(self.teachers, envs, strict=True):
            t.reset(e.data)

    def act(self, envs, obs):
        return np.stack([t.act(e.data, e.command)[0] for t, e in zip(self.teachers, envs, strict=True)])


class StudentBatchPolicy:
    """Adapter for ``ntp_lite.policy.StudentPolicy`` (observation in, 20 targets out, batched)."""

    def __init__(self, student):
        self.student = student

    def reset(self, envs):
        self.student.reset(len(envs))

    def act(self, envs, obs):
        return self.student.act(np.asarray(obs, np.float32))


def sample_commands(cfg: EvalConfig, seed: int) -> np.ndarray:
    """(N, 3) constant commands (vx, vy, yaw rate) of the protocol."""
    rng = np.random.default_rng(seed)
    n = cfg.episodes
    return np.stack([rng.uniform(*cfg.heading_velocity, n), np.full(n, cfg.lateral), rng.uniform(*cfg.yaw_rate, n)],
                    axis=1)


def reference_path(command, steps: int, dt: float, xy0, yaw0: float) -> np.ndarray:
    """x*(t) for t = 0, dt, …: integrates a constant (vx, vy, yaw rate) from (xy0, yaw0). Shape (steps, 2)."""
    vx, vy, wz = command
    t = np.arange(steps) * dt
    if abs(wz) < 1e-9:
        dx = np.stack([vx * t, vy * t], axis=1)
    else:  # closed form of ∫ R(yaw0 + wz·τ)·(vx, vy) dτ, relative to yaw0
        s, c = np.sin(wz * t), np.cos(wz * t)
        dx = np.stack([(vx * s - vy * (1 - c)) / wz, (vx * (1 - c) + vy * s) / wz], axis=1)
    c0, s0 = np.cos(yaw0), np.sin(yaw0)
    R = np.array([[c0, -s0], [s0, c0]])
    return np.asarray(xy0)[None, :2] + dx @ R.T


@dataclass
class EvalResult:
    commands: np.ndarray  # (N, 3)
    errors: np.ndarray  # (N,) tracking error per episode [m]
    fell: np.ndarray  # (N,) bool
    fall_time: np.ndarray  # (N,) [s], nan if no fall
    paths: np.ndarray  # (N, T, 2) base xy
    refs: np.ndarray  # (N, T, 2) x*(t)
    yaw: np.ndarray  # (N, T)
    joint_pos: np.ndarray  # (N, T, 20)
    joint_vel: np.ndarray  # (N, T, 20)

    def summary(self, bootstrap: int = 2000, seed: int = 0) -> dict:
        lo, hi = bootstrap_ci(self.errors, bootstrap, seed)
        return {"tracking_error_mean": float(self.errors.mean()), "tracking_error_ci95": [lo, hi],
                "fall_rate": float(self.fell.mean()), "falls": int(self.fell.sum()),
                "episodes": int(len(self.errors))}


def bootstrap_ci(x: np.ndarray, n: int = 2000, seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean."""
    x = np.asarray(x, float)
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), size=(n, len(x)))].mean(axis=1)
    a = (1 - level) / 2
    return float(np.quantile(means, a)), float(np.quantile(means, 1 - a))


def run_batch(policy: BatchPolicy, commands: np.ndarray, env_cfg: EnvConfig) -> dict:
    """Roll out one batch of envs in lockstep under ``policy``; returns per-episode traces."""
    model = build_model(env_cfg.robot)  # one compiled model; each env has its own MjData
    envs = [DigitEnv(env_cfg, model=model) for _ in range(len(commands))]
    obs = np.stack([e.reset(options={"command": tuple(c)})[0] for e, c in zip(envs, commands, strict=True)])
    policy.reset(envs)
    T = env_cfg.max_steps
    B = len(envs)
    xy, yaw = np.zeros((B, T, 2)), np.zeros((B, T))
    qj, dqj = np.zeros((B, T, 20)), np.zeros((B, T, 20))
    alive = np.ones(B, bool)
    fall_time = np.full(B, np.nan)
    start = [(e.data.qpos[0:2].copy(), float(yaw_of(e.data.qpos[3:7]))) for e in envs]
    for k in range(T):
        actions = policy.act(envs, obs)
        for b, e in enumerate(envs):
            if alive[b]:
                o, _, term, _, info = e.step(actions[b])
                obs[b] = o
                if term:
                    alive[b] = False
                    fall_time[b] = info["time"]
            xy[b, k] = e.data.qpos[0:2]
            yaw[b, k] = yaw_of(e.data.qpos[3:7])
            qj[b, k] = obs[b, 9:29]
            dqj[b, k] = obs[b, 29:49]
    for e in envs:
        e.close()
    refs = np.stack([reference_path(c, T + 1, env_cfg.control_dt, s[0], s[1])[1:] for c, s in
                     zip(commands, start, strict=True)])
    return {"xy": xy, "yaw": yaw, "qj": qj, "dqj": dqj, "fell": ~alive, "fall_time": fall_time, "refs": refs}


def evaluate(policy_factory, cfg: EvalConfig | None = None, *, seed: int = 0, jobs: int = 1,
             env_cfg: EnvConfig | None = None) -> EvalResult:
    """Run the protocol. ``policy_factory()`` returns a fresh :class:`BatchPolicy` (called once per batch, so it
    can be used from worker processes; it must be picklable when ``jobs > 1``)."""
    cfg = cfg or EvalConfig.default()
    env_cfg = dataclasses.replace(env_cfg or EnvConfig.default(), episode_seconds=cfg.seconds)
    commands = sample_commands(cfg, seed)
    n_batches = max(min(jobs, len(commands)), -(-len(commands) // cfg.batch))
    batches = np.array_split(commands, n_batches)
    if jobs > 1 and len(batches) > 1:
        from joblib import Parallel, delayed

        outs = Parallel(n_jobs=jobs)(delayed(_batch_job)(policy_factory, b, env_cfg) for b in batches)
    else:
        outs = [_batch_job(policy_factory, b, env_cfg) for b in batches]

    def cat(key):
        return np.concatenate([o[key] for o in outs])

    xy, refs = cat("xy"), cat("refs")
    errors = np.linalg.norm(xy - refs, axis=2).mean(axis=1)
    return EvalResult(commands=commands, errors=errors, fell=cat("fell"), fall_time=cat("fall_time"), paths=xy,
                      refs=refs, yaw=cat("yaw"), joint_pos=cat("qj"), joint_vel=cat("dqj"))


def _batch_job(policy_factory, commands, env_cfg):
    return run_batch(policy_factory(), commands, env_cfg)


# ---------------------------------------------------------------------------------------------------------------
def teacher_factory():
    return TeacherPolicy()


class StudentFactory:
    """Picklable factory that loads a student checkpoint in each worker."""

    def __init__(self, checkpoint: str | Path):
        self.checkpoint = str(checkpoint)

    def __call__(self):
        from ntp_lite.policy import StudentPolicy

        return StudentBatchPolicy(StudentPolicy.from_checkpoint(self.checkpoint))


def add_cli_arguments(parser) -> None:
    parser.add_argument("--policy", required=True,
                        help="'teacher', 'pretrained' (the shipped default student) or a student checkpoint path")
    parser.add_argument("--episodes", type=int, default=None, help="episodes (default: preset, 245)")
    parser.add_argument("--jobs", type=int, default=1, help="parallel worker processes")


def run_cli(args) -> dict:
    cfg = for_preset(EvalConfig, args.preset)
    if args.episodes is not None:
        cfg = dataclasses.replace(cfg, episodes=args.episodes)
    if args.policy == "teacher":
        factory, tag = teacher_factory, "teacher"
    else:
        from ntp_lite.policy import load_checkpoint, pretrained_path

        if args.policy == "pretrained":
            ckpt, tag = pretrained_path(), "student-pretrained"
        else:
            ckpt = Path(args.policy)
            if not ckpt.exists():
                raise ConfigError(f"--policy: {args.policy!r} is neither 'teacher', 'pretrained' nor an existing "
                                  "checkpoint")
            tag = f"student-{ckpt.parent.name if ckpt.is_file() else ckpt.name}"
        load_checkpoint(ckpt)  # a missing or corrupt file fails here, naming it, before any worker starts
        factory = StudentFactory(ckpt)
    res = evaluate(factory, cfg, seed=args.seed, jobs=args.jobs)
    out = Path(args.out) / "eval"
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / f"{tag}-seed{args.seed}.npz", commands=res.commands, errors=res.errors, fell=res.fell)
    return {**res.summary(cfg.bootstrap, args.seed), "policy": args.policy}
