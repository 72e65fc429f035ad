"""Teacher and model-based rollouts: commands, pushes, randomization, and the episodes they make.

Two sources:

* ``teacher`` — complete trajectories: observation (``ntp_lite.layout``) + the 20 position targets the teacher sent.
* ``model_based`` — the same controller, at the data teacher's settings, treated as a torque-level controller, so
  actions are withheld (``action`` = 0, ``has_action`` = false), with per-episode randomized walking height ("leg
  length"), step clearance and floor bounciness, and a wider command range that includes backward walking.

Each 10 s episode starts at the ``stand`` keyframe, steps in place for a zero-command warm-up drawn per episode from
``warmup_levels`` (the default preset: none, every episode starts walking at t = 0), then follows one command drawn
from a clipped normal (optionally changed mid-episode). Recovery data: in a share of the teacher episodes the servos get
the teacher's target plus Ornstein-Uhlenbeck noise (``ou_noise``), while the dataset records the clean target.
Falls end the episode; fallen episodes are counted in the metrics and dropped from the dataset
(``ntp_lite.dataset.generate``).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ntp_lite.config import (
    ConfigError,
    Validated,
    add_set_flag,
    config_hash,
    for_preset,
    override,
    param,
    parse_floats,
    parse_set,
    stage_dir,
    to_dict,
)
from ntp_lite.dataset import Episode, generate, open_dataset
from ntp_lite.layout import ACTION_DIM, OBS_FIELDS
from ntp_lite.robot import RobotConfig
from ntp_lite.sim import DigitEnv, EnvConfig, run_lockstep
from ntp_lite.teacher import TeacherConfig, TeacherPolicy

SOURCES = ("teacher", "model_based")


@dataclass(frozen=True)
class CommandRange(Validated):
    """Clipped-normal command sampling: value = clip(N(mean, std), lo, hi), per axis (vx, vy, yaw rate)."""

    # teacher defaults: the paper's RL box vx [0, 1.0], vy [-0.5, 0.5], yaw [-0.5, 0.5], narrowed to where the
    # teacher follows: vx <= 0.85 (it falls at 1.0), |vy| <= 0.15 (feet cross beyond);
    # see data_cards/teacher_rollouts.md
    mean: tuple[float, float, float] = param((0.45, 0.0, 0.0), length=3)
    std: tuple[float, float, float] = param((0.3, 0.08, 0.25), ge=0, length=3)
    lo: tuple[float, float, float] = param((0.0, -0.15, -0.5), length=3)
    hi: tuple[float, float, float] = param((0.85, 0.15, 0.5), length=3)
    # the teacher's envelope: yaw rate limited at speed, feet cross when turning fast
    yaw_limit_fast: float = 0.4  # |yaw| cap when |vx| > fast_speed
    fast_speed: float = 0.3
    backward_fraction: float = param(0.0, ge=0, le=1)  # share of episodes drawn from U(backward_lo, 0) in vx instead
    backward_lo: float = -0.5

    def _cross_checks(self):
        if np.any(np.asarray(self.lo) > np.asarray(self.hi)):
            raise ConfigError(f"CommandRange.lo/hi: lo {self.lo!r} exceeds hi {self.hi!r}")

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        c = np.clip(rng.normal(self.mean, self.std), self.lo, self.hi)
        if self.backward_fraction > 0 and rng.random() < self.backward_fraction:
            c[0] = rng.uniform(self.backward_lo, 0.0)
        if abs(c[0]) > self.fast_speed:
            c[2] = np.clip(c[2], -self.yaw_limit_fast, self.yaw_limit_fast)
        return c


@dataclass(frozen=True)
class RolloutConfig(Validated):
    """One rollout job. Times [s], forces [N]."""

    source: str = param("teacher", choices=SOURCES)
    episodes: int = param(400, ge=1, integer=True)
    env: EnvConfig = field(default_factory=EnvConfig)
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    commands: CommandRange = field(default_factory=CommandRange)
    warmup: float = 1.0
    command_changes: int = param(0, ge=0, integer=True)  # extra mid-episode command draws (piecewise-constant segments)
    push_probability: float = param(0.0, ge=0, le=1)
    # U(lo, hi) [N], fixed random horizontal direction
    push_force: tuple[float, float] = param((60.0, 60.0), ge=0, length=2)
    push_duration: float = 0.1
    push_window: tuple[float, float] = param((2.0, 8.0), ge=0, length=2)
    # model-based randomization, drawn per episode when randomize=True
    randomize: bool = False
    torso_height_range: tuple[float, float] = param((0.94, 1.00), ge=0, length=2)
    swing_apex_range: tuple[float, float] = param((0.05, 0.10), ge=0, length=2)
    floor_timeconst_range: tuple[float, float] = param((0.003, 0.015), ge=0, length=2)  # log-uniform
    floor_dampratio_range: tuple[float, float] = param((0.5, 1.0), ge=0, length=2)
    shard_size: int = param(50, ge=1, integer=True)
    fixed_command: tuple[float, float, float] | None = param(None, length=3, optional=True)
    # recovery data (DART-style noise injection): per episode a σ is drawn from action_noise_levels; the executed
    # target is the teacher's target plus Ornstein-Uhlenbeck noise (stationary std σ [rad], time constant τ [s])
    # on every joint, while the recorded action stays the teacher's clean target
    action_noise_levels: tuple[float, ...] = param((0.0,), ge=0, length=-1, unit="rad")
    action_noise_tau: float = param(0.1, gt=0, unit="s")
    # start states: per episode a zero-command warm-up is drawn from warmup_levels (0 = start walking from rest at
    # t = 0); empty = every episode uses ``warmup``
    warmup_levels: tuple[float, ...] = ()
    # perturbed starts: in this share of the episodes every actuated joint starts at the ``stand`` keyframe plus
    # N(0, start_perturbation²) [rad] (clipped to its range); the teacher has to catch the pose before walking
    perturbed_start_fraction: float = param(0.0, ge=0, le=1)
    start_perturbation: float = param(0.03, ge=0, le=0.5, unit="rad")
    # recovery data up to a loss of balance (opt-in; None = a fallen episode is dropped): a fallen episode is kept
    # up to this many seconds before its fall, so the states where the teacher still recovered from its noise are in
    # the data and the last ones, which no action saves, are not (MoCapAct cuts noisy expert rollouts the same way).
    # It is still counted as a fall; one that falls within this time of its start leaves nothing to keep and is
    # recorded as dropped
    keep_before_fall: float | None = param(None, ge=0, optional=True, unit="s")
    # what the command field of the recorded observations holds: "command" (the env's filtered command, as the paper)
    # or "effective" (opt-in, a DEPARTURE and a diagnostic): the same with the teacher's hidden state folded in
    # (``Teacher.effective_command``: its speed integrator and heading error), so the student sees what the teacher's
    # action depends on; its evaluation runs a shadow teacher to supply it (``evaluate.TeacherStatePolicy``)
    command_channel: str = param("command", choices=("command", "effective"), added=True)

    def _cross_checks(self):
        for w in (self.warmup, *self.warmup_levels):
            if not (np.isfinite(w) and 0 <= w < self.env.episode_seconds):
                raise ConfigError(f"RolloutConfig.warmup: {w!r} s; expected [0, {self.env.episode_seconds}) "
                                  "(0 = start walking at t = 0)")
        for name in ("torso_height_range", "swing_apex_range", "floor_timeconst_range", "floor_dampratio_range",
                     "push_force", "push_window"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ConfigError(f"RolloutConfig.{name}: {(lo, hi)!r}; expected 0 <= lo <= hi")

    @classmethod
    def for_source(cls, source: str, preset: str | None = None) -> RolloutConfig:
        base = for_preset(cls, preset)
        if source == "model_based":
            # wider commands incl. backward walking; the controller family is validated to vx [-0.5, 0.8],
            # |vy| <= 0.15, |yaw| <= 0.5, so the paper's [-1, 1] box is narrowed to that
            # the normal is clipped at 0 in vx; 30 % of episodes instead draw vx ~ U(-0.5, 0)
            cmds = CommandRange(mean=(0.3, 0.0, 0.0), std=(0.3, 0.08, 0.25), lo=(0.0, -0.15, -0.5),
                                hi=(0.8, 0.15, 0.5), backward_fraction=0.3)
            # no action noise: the model-based variant withholds its actions, noise would only blur its states.
            # The controller is the preset's data teacher (``base.teacher``), the one whose actions the complete
            # episodes carry, so the student is not shown a second way of walking the same command (research
            # log, "The model-based episodes from the data teacher")
            return dataclasses.replace(base, source=source, commands=cmds, randomize=True,
                                       episodes=max(1, base.episodes // 2), action_noise_levels=(0.0,),
                                       perturbed_start_fraction=0.0, push_probability=0.0)
        if source not in SOURCES:
            raise ConfigError(f"RolloutConfig.source: unknown source {source!r}; expected one of {SOURCES}")
        return dataclasses.replace(base, source=source)

    # the recovery-data mix of the default and paper presets: per episode one noise level (a quarter of the
    # episodes clean), and every episode starts walking from rest at t = 0, as every protocol episode does (the
    # students fell 2–3 s after a start from rest when only half the data started there, and far less with all
    # from rest: research log, "A recipe at every seed"); see data_cards/teacher_rollouts.md.
    # The data's teacher adapts its step time from the first step (hurry_after_steps = 0): it survives more of the
    # noise, and the episodes it falls in are dropped; the reference teacher of the evaluations keeps the 4-step
    # delay, which never fell from rest (research log, "Starts from rest").
    # Its velocity integrator moves by at most 0.15 m/s a step (integrator_step_limit): a fast command no longer
    # winds it to its bound in the first step, so it falls less often in clean starts from rest and under the noise
    # mix, and the data keeps more of the fast starts (research log, "The integrator limit at every data seed").
    # Perturbed-pose starts and pushes are opt-in (perturbed_start_fraction, push_probability): adding a quarter of
    # perturbed starts (σ 0.03 rad) and a fifth of 60 N pushes made the student worse (row e7 of the research log's
    # "The student walks: the lever table")
    NOISE_MIX = (0.0, 0.01, 0.02, 0.03)
    WARMUP_MIX = (0.0,)
    MIX = dict(action_noise_levels=NOISE_MIX, warmup_levels=WARMUP_MIX,
               teacher=TeacherConfig(hurry_after_steps=0, integrator_step_limit=0.15))

    @classmethod
    def default(cls) -> RolloutConfig:
        # 600 teacher episodes: ~8 % fall under the noise mix and are dropped
        # (research log, "Wall time of `make reproduce`")
        return cls(episodes=600, **cls.MIX)

    @classmethod
    def tiny(cls) -> RolloutConfig:
        return cls(episodes=2, env=EnvConfig.tiny(), warmup=0.5, shard_size=1)

    @classmethod
    def paper(cls) -> RolloutConfig:
        return cls(episodes=10_000, shard_size=100, **cls.MIX)


# ---------------------------------------------------------------------------------------------------------------
@dataclass
class EpisodeResult:
    """An episode plus privileged traces for plots and metrics (never stored as observation or action)."""

    episode: Episode
    base_pos: np.ndarray  # (T, 3) [m]
    base_vel_heading: np.ndarray  # (T, 2) planar base velocity in the heading frame [m/s]
    yaw: np.ndarray  # (T,) [rad]
    command: np.ndarray  # (T, 3) filtered command
    footholds: np.ndarray  # (T, 2) planned foothold u in the heading frame [m]
    stance: np.ndarray  # (T,) 0 left / 1 right
    fell: bool
    fall_time: float | None


def draw_episode(cfg: RolloutConfig, seed: int) -> dict:
    """Every random draw of one episode (its command schedule, noise, start offset, push, teacher and floor
    randomisation), from its seed alone: the episode a seed makes is fixed before it is simulated, so a shard or a
    rerun draws the same."""
    rng = np.random.default_rng([seed, SOURCES.index(cfg.source)])  # sources never share draws
    dur = cfg.env.episode_seconds
    noise_rng = np.random.default_rng([seed, SOURCES.index(cfg.source), 1])  # its own stream: clean draws unchanged
    warmup = float(cfg.warmup_levels[noise_rng.integers(len(cfg.warmup_levels))]) if cfg.warmup_levels else cfg.warmup
    if cfg.fixed_command is not None:
        schedule = [[0.0, 0.0, 0.0, 0.0], [warmup, *map(float, cfg.fixed_command)]]
    else:
        schedule = [[0.0, 0.0, 0.0, 0.0], [warmup, *cfg.commands.sample(rng).tolist()]]
        if cfg.command_changes:
            times = np.sort(rng.uniform(warmup + 1.0, dur, size=cfg.command_changes))
            schedule += [[float(t), *cfg.commands.sample(rng).tolist()] for t in times]
    draws = {"schedule": schedule}  # rows (t [s], vx, vy, yaw rate), the raw command before smoothing
    sigma = float(cfg.action_noise_levels[noise_rng.integers(len(cfg.action_noise_levels))])
    if sigma > 0:
        draws["action_noise"] = {"sigma": sigma, "tau": cfg.action_noise_tau, "seed": [int(seed), 1]}
    start_rng = np.random.default_rng([seed, SOURCES.index(cfg.source), 2])  # its own stream, like the noise
    if cfg.perturbed_start_fraction > 0 and start_rng.random() < cfg.perturbed_start_fraction:
        draws["joint_offset"] = (cfg.start_perturbation * start_rng.standard_normal(ACTION_DIM)).tolist()
    if rng.random() < cfg.push_probability:
        ang = rng.uniform(-np.pi, np.pi)
        f = rng.uniform(*cfg.push_force)
        draws["push"] = {"time": float(rng.uniform(*cfg.push_window)), "force": [f * np.cos(ang), f * np.sin(ang)],
                         "duration": cfg.push_duration}
    if cfg.randomize:
        zb = float(rng.uniform(*cfg.torso_height_range))
        draws["teacher"] = {"torso_height": zb, "alip_height": zb - 0.06,
                            "swing_apex": float(rng.uniform(*cfg.swing_apex_range))}
        tc = float(np.exp(rng.uniform(*np.log(cfg.floor_timeconst_range))))
        draws["floor_solref"] = [tc, float(rng.uniform(*cfg.floor_dampratio_range))]
        draws["floor_solimp"] = [float(rng.uniform(0.80, 0.95)), float(rng.uniform(0.95, 0.995)),
                                 float(rng.uniform(0.001, 0.01)), 0.5, 2.0]
    return draws


def ou_noise(spec: dict | None, n: int, dt: float, dim: int = ACTION_DIM) -> np.ndarray:
    """(n, dim) Ornstein-Uhlenbeck noise, exact discretisation, started from its stationary law; zeros if no spec.

    x[k+1] = a·x[k] + σ·sqrt(1 - a²)·ξ, a = exp(-dt/τ), so every sample has std σ and correlation time τ.
    """
    if not spec:
        return np.zeros((n, dim))
    rng = np.random.default_rng(spec["seed"])
    sigma, a = spec["sigma"], np.exp(-dt / spec["tau"])
    xi = rng.standard_normal((n, dim))
    x = np.empty((n, dim))
    x[0] = sigma * xi[0]
    b = sigma * np.sqrt(1.0 - a * a)
    for k in range(1, n):
        x[k] = a * x[k - 1] + b * xi[k]
    return x


class _Labelled:
    """The policy of a recorded episode (one env): the teacher (:class:`ntp_lite.teacher.TeacherPolicy`) labels every
    tick with its clean target; its target plus the episode's injected noise drives the robot, or the student's
    action does (DAgger)."""

    def __init__(self, teacher: TeacherPolicy, noise: np.ndarray, student=None):
        self.teacher, self.noise, self.student, self.k = teacher, noise, student, 0

    def reset(self, n):
        self.teacher.reset(n)
        if self.student is not None:
            self.student.reset(n)

    def act(self, obs):
        self.label, self.info = self.teacher.act(obs)[0], self.teacher.infos[0]
        executed = self.student.act(obs)[0] if self.student is not None else self.label + self.noise[self.k]
        self.k += 1
        return executed[None]

    def keep(self, mask):
        pass


def run_episode(env: DigitEnv, cfg: RolloutConfig, seed: int, *, record_frames: bool = False, student=None):
    """Roll out one episode of ``cfg`` with the teacher on ``env`` (the kit's one episode runner,
    :func:`ntp_lite.sim.run_lockstep`, over one env). Returns (EpisodeResult, frames or None).

    ``student``: a :class:`ntp_lite.policy.StudentPolicy` that drives the robot instead (DAgger, ``ntp_lite.dagger``):
    the teacher then only labels the states the student visits, and its targets are still the recorded actions.
    """
    draws = draw_episode(cfg, seed)
    model = env.model
    floor = env.idx.floor_geom
    nominal = RobotConfig.default()
    model.geom_solref[floor] = draws.get("floor_solref", list(nominal.floor_solref))
    model.geom_solimp[floor] = draws.get("floor_solimp", [0.9, 0.95, 0.001, 0.5, 2.0])
    labeller = TeacherPolicy(dataclasses.replace(cfg.teacher, **draws.get("teacher", {})))
    labeller.bind([env])
    schedule = draws["schedule"]
    obs, info = env.reset(seed=int(seed % 2**31),
                          options={"command": schedule[0][1:], "joint_offset": draws.get("joint_offset")})
    n = cfg.env.max_steps
    policy = _Labelled(labeller, ou_noise(draws.get("action_noise"), n, cfg.env.control_dt), student)
    policy.reset(1)
    teacher = labeller.teachers[0]
    obs_l, act_l, pos_l, vel_l, yaw_l, cmd_l, u_l, st_l, frames = [], [], [], [], [], [], [], [], []
    seg = 1
    push = draws.get("push")
    obs = obs[None]
    last_info = info

    def before(k, live):  # the schedule's commands, the push; the state the teacher sees, recorded
        nonlocal seg
        t = k * cfg.env.control_dt
        while seg < len(schedule) and t >= schedule[seg][0] - 1e-9:
            env.set_command(schedule[seg][1:])
            seg += 1
        if push is not None and abs(t - push["time"]) < cfg.env.control_dt / 2:
            env.push(push["force"], push["duration"])
        obs_l.append(obs[0].copy())
        pos_l.append(last_info["base_pos"])
        yaw_l.append(last_info["yaw"])
        c, s = np.cos(last_info["yaw"]), np.sin(last_info["yaw"])
        v = last_info["base_lin_vel"]
        vel_l.append((c * v[0] + s * v[1], -s * v[0] + c * v[1]))
        cmd_l.append(env.command.copy())

    def after(k, stepped, infos):  # the teacher's label: its clean target (clipped as the env clips)
        nonlocal last_info
        if cfg.command_channel == "effective":
            obs_l[-1][OBS_FIELDS["command"]] = teacher.effective_command(cmd_l[-1], yaw_l[-1])
        u_l.append(policy.info["foothold"])
        st_l.append(policy.info["stance"])
        act_l.append(np.clip(policy.label, env.action_low, env.action_high))
        if record_frames:
            frames.append(env.render())
        last_info = infos[0]

    run = run_lockstep([env], obs, policy, n, before=before, after=after)
    fell, fall_time = bool(run.fell[0]), (float(run.fall_time[0]) if run.fell[0] else None)
    T = len(obs_l)
    complete = cfg.source == "teacher"
    actions = np.asarray(act_l, np.float32) if complete else np.zeros((T, ACTION_DIM), np.float32)
    meta = {
        "origin": "teacher:alip" if complete else f"model_based:{'randomized' if cfg.randomize else 'default'}",
        "seed": int(seed), "command_schedule": schedule, "licence": "MIT", "fell": fell, "fall_time_s": fall_time,
        "push": push, "action_noise": draws.get("action_noise"), "joint_offset": draws.get("joint_offset"),
        "randomization": {k: v for k, v in draws.items()
                          if k not in ("schedule", "push", "action_noise", "joint_offset")},
        "generator_config_hash": config_hash(cfg, draws),
    }
    res = EpisodeResult(
        episode=Episode(obs=np.asarray(obs_l, np.float32), action=actions, has_action=np.full(T, complete),
                        task=cfg.source, meta=meta),
        base_pos=np.asarray(pos_l), base_vel_heading=np.asarray(vel_l), yaw=np.asarray(yaw_l),
        command=np.asarray(cmd_l), footholds=np.asarray(u_l), stance=np.asarray(st_l), fell=fell,
        fall_time=fall_time)
    res.episode.meta.update(velocity_metrics(res, cfg, warmup=schedule[1][0]))
    return res, (frames if record_frames else None)


def velocity_metrics(res: EpisodeResult, cfg: RolloutConfig, warmup: float | None = None) -> dict:
    """Planar velocity error against the filtered command, after the first second of walking [m/s].

    ``velocity_error``: mean over t > warmup + 1 s of ‖v̄(t) − c(t)‖, where v̄ is the planar base velocity in the
    heading frame averaged over one gait cycle (two steps), which removes the ±0.1 m/s lateral sway within a
    step. ``velocity_error_instant``: the same with the instantaneous velocity. ``achieved_vx``: mean heading
    velocity over the last half of the episode.
    """
    dt = cfg.env.control_dt
    t = np.arange(len(res.base_vel_heading)) * dt
    win = max(1, int(round(2 * cfg.teacher.step_period / dt)))
    v = res.base_vel_heading
    if len(v) == 0:
        return {"velocity_error": None, "velocity_error_instant": None, "achieved_vx": None}
    kernel = np.ones(win) / win
    vbar = np.stack([np.convolve(v[:, i], kernel, mode="full")[: len(v)] for i in range(2)], axis=1)
    warmup = cfg.warmup if warmup is None else warmup  # the episode's own warm-up when drawn from warmup_levels
    mask = t > warmup + 1.0 + win * dt
    cmd = res.command[:, :2]
    if not mask.any():
        return {"velocity_error": None, "velocity_error_instant": None, "achieved_vx": None}
    half = t > t[-1] / 2
    return {
        "velocity_error": float(np.mean(np.linalg.norm(vbar[mask] - cmd[mask], axis=1))),
        "velocity_error_instant": float(np.mean(np.linalg.norm(v[mask] - cmd[mask], axis=1))),
        "achieved_vx": float(np.mean(v[half, 0])),
    }


class EpisodeMaker:
    """Picklable ``make_episode(seed) -> Episode`` for ``dataset.generate``; builds its env once per process."""

    def __init__(self, cfg: RolloutConfig):
        self.cfg = cfg
        self._env = None

    def __getstate__(self):
        return {"cfg": self.cfg, "_env": None}

    def __call__(self, seed: int) -> Episode:
        if self._env is None:
            self._env = DigitEnv(self.cfg.env)
        res, _ = run_episode(self._env, self.cfg, seed)
        if res.fell and self.cfg.keep_before_fall is not None:
            return cut_before_fall(res.episode, res.fall_time - self.cfg.keep_before_fall, self.cfg.env.control_dt)
        return res.episode


def cut_before_fall(ep: Episode, until: float, dt: float) -> Episode | None:
    """The frames of ``ep`` recorded before time ``until`` [s] (``keep_before_fall``), or None under 2 frames."""
    n = int(np.ceil(until / dt - 1e-9))
    if n < 2:
        return None
    return ep._replace(obs=ep.obs[:n], action=ep.action[:n], has_action=ep.has_action[:n],
                       meta={**ep.meta, "cut_at_s": round(n * dt, 6)})


def rollout(cfg: RolloutConfig, out: str | Path, *, seed: int = 0, jobs: int = 1,
            shard: tuple[int, int] | None = None, progress: bool = True) -> dict:
    """Generate ``cfg.episodes`` episodes into a dataset under ``out`` (resumable). Returns the CLI's metrics."""
    out = Path(out)
    t0 = time.perf_counter()
    result = generate(out, EpisodeMaker(cfg), cfg.episodes, seed=seed, config=to_dict(cfg),
                      shard_size=cfg.shard_size, jobs=jobs, shard=shard, progress=progress,
                      keep_falls=cfg.keep_before_fall is not None)
    wall = time.perf_counter() - t0
    metrics = {"episodes": result.attempted, "falls": result.falls, "fall_rate": result.fall_rate,
               "dataset": str(out), "kept": result.episodes_written, "shards_done": len(result.shards_done),
               "shards_skipped": len(result.shards_skipped)}
    if result.shards_done:
        n_new = len(result.records)  # attempts in the shards this call covered (done or skipped)
        done_frac = len(result.shards_done) / max(1, len(result.shards_done) + len(result.shards_skipped))
        metrics["episodes_per_hour"] = float(n_new * done_frac / wall * 3600.0)
    if result.finalized:
        ds = open_dataset(out)
        errs = [ep.meta.get("velocity_error") for ep in ds.episodes]
        errs = [e for e in errs if e is not None]
        metrics["mean_velocity_error"] = float(np.mean(errs)) if errs else None
        ach = [ep.meta.get("achieved_vx") for ep in ds.episodes if ep.meta.get("achieved_vx") is not None]
        metrics["mean_achieved_vx"] = float(np.mean(ach)) if ach else None
    return metrics


def run(cfg: RolloutConfig, out: str | Path, *, seed: int = 0, jobs: int = 1,
        shard: tuple[int, int] | None = None, progress: bool = True) -> dict:
    """The ``rollout`` stage: :func:`rollout` into ``out/datasets/<source>-<hash of cfg, seed>``."""
    return rollout(cfg, stage_dir(out, "rollout", cfg.source, cfg, seed), seed=seed, jobs=jobs, shard=shard,
                   progress=progress)


# ---------------------------------------------------------------------------------------------------------------
def _parse_shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise ConfigError(f"--shard: expected i/n, got {text!r}") from None
    if not 0 <= i < n:
        raise ConfigError(f"--shard: expected i/n with 0 <= i < n, got {text!r}")
    return i, n


def add_cli_arguments(parser) -> None:
    parser.add_argument("--source", choices=SOURCES, default="teacher", help="which controller rolls out")
    parser.add_argument("--episodes", type=int, default=None, help="number of episodes (default: preset)")
    parser.add_argument("--command", default=None,
                        help="fixed command vx,vy,yaw_rate after the warm-up; write negatives as --command=-0.5,0,0")
    parser.add_argument("--push-probability", type=float, default=None, help="share of episodes with one push")
    parser.add_argument("--seconds", type=float, default=None, help="episode length [s] (default: preset)")
    parser.add_argument("--action-noise", type=float, default=None, metavar="SIGMA",
                        help="OU noise σ [rad] (τ 0.1 s) on every executed target in every episode; the recorded "
                             "action stays the clean target (default: the preset's per-episode mix)")
    parser.add_argument("--warmup", type=float, default=None, metavar="SECONDS",
                        help="zero-command warm-up before walking, every episode; 0 = start walking at t = 0 "
                             "(default: the preset's per-episode mix)")
    parser.add_argument("--shard", default=None, help="run only shards k with k %% n == i, as i/n")
    add_set_flag(parser)


#: the named flags that set a field of RolloutConfig (argparse dest -> field path)
CONFIG_FLAGS = {"episodes": "episodes", "push_probability": "push_probability", "seconds": "env.episode_seconds"}


def config_from_args(args) -> RolloutConfig:
    """The stage's config from its flags: the source's preset, the named flags, ``--command`` / ``--action-noise`` /
    ``--warmup`` (which set one value for every episode), then every ``--set``."""
    cfg = RolloutConfig.for_source(args.source, args.preset)
    named = {path: getattr(args, dest) for dest, path in CONFIG_FLAGS.items() if getattr(args, dest) is not None}
    over = {}
    if args.command is not None:
        over["fixed_command"] = parse_floats("--command", args.command, 3)
    if args.action_noise is not None:
        if not (np.isfinite(args.action_noise) and args.action_noise >= 0):
            raise ConfigError(f"--action-noise: {args.action_noise!r}; expected a finite σ >= 0 [rad]")
        over["action_noise_levels"] = (float(args.action_noise),)
    if args.warmup is not None:
        seconds = named.get("env.episode_seconds", cfg.env.episode_seconds)
        if not (np.isfinite(args.warmup) and 0 <= args.warmup < seconds):
            raise ConfigError(f"--warmup: {args.warmup!r}; expected [0, {seconds}) s (0 = start walking at t = 0)")
        over["warmup"], over["warmup_levels"] = float(args.warmup), ()
    return override(override(cfg, {**named, **over}), parse_set(args.set), where="--set ")


def run_cli(args) -> dict:
    cfg = config_from_args(args)
    shard = _parse_shard(args.shard) if args.shard else None
    return run(cfg, args.out, seed=args.seed, jobs=args.jobs, shard=shard)
