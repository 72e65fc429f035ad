"""Closed-loop evaluation: the paper's tracking-error protocol and the scenarios beyond it, for any policy.

Protocol (paper §Experiments): each episode starts at rest (the ``stand`` keyframe) with one constant command —
heading velocity U[0.35, 0.70] m/s, yaw rate U[-0.4, 0.4] rad/s, lateral 0 — for 10 s. The desired planar
trajectory x*(t) integrates the command from the start pose (heading ψ*(t) = ψ0 + ω·t). The tracking error of an
episode is (1/T)·Σ_t ‖x(t) - x*(t)‖ over the planar base position. A fallen robot stays where it fell, so a fall
keeps accumulating error. We report the mean over N = 245 episodes, a bootstrap 95 % CI and the fall rate, and
beside them the mean achieved velocities and the speed response (:func:`speed_response`: how the achieved forward
speed follows the commanded one).

Scenarios (:data:`SCENARIOS`; each a table of cases, one episode per row, the same for every policy compared):

* ``protocol`` — the above;
* ``yaw`` — trajectory adherence at 0.5 m/s with the yaw rates {0, ±0.05, ±0.1, ±0.2, ±0.3, ±0.4} rad/s (the
  paper's figure of desired and actual paths);
* ``gait`` — straight walking at 0.5 m/s: the left knee's phase portrait and its regularity (``ntp_lite.gait``);
* ``command`` — commands the action-labelled data does not hold (backward to -0.5 m/s) or holds at its edge
  (lateral ±0.15 m/s);
* ``push`` / ``friction`` / ``payload`` / ``legs`` — a push of each force in four directions, the floor's
  friction, a mass on the torso, longer or shorter legs, each while walking straight at 0.5 m/s.

Outside the protocol every scenario runs ``repeats`` episodes per cell, each from the stand pose with its own
seeded joint offset (``start_jitter``, σ 0.01 rad): the simulation is deterministic, so without it repeats would
be copies. Falls are counted, never dropped.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import mujoco
import numpy as np
import pandas as pd

from ntp_lite.config import (
    ConfigError,
    Presets,
    Validated,
    add_set_flag,
    atomic_write_text,
    cli_config,
    config_hash,
    for_preset,
    param,
    stage_dir,
    to_dict,
)
from ntp_lite.geometry import yaw_of
from ntp_lite.layout import ACTION_DIM, OBS_FIELDS
from ntp_lite.robot import TORSO_BODY, build_model
from ntp_lite.rollouts import CommandRange
from ntp_lite.sim import DigitEnv, EnvConfig, feet_on_floor
from ntp_lite.teacher import Teacher, TeacherConfig


@dataclass(frozen=True)
class EvalConfig(Presets):
    episodes: int = param(245, ge=1, integer=True)  # protocol episodes
    seconds: float = param(10.0, gt=0, unit="s")
    heading_velocity: tuple[float, float] = (0.35, 0.70)  # [m/s]
    yaw_rate: tuple[float, float] = (-0.4, 0.4)  # [rad/s]
    lateral: float = 0.0
    bootstrap: int = 2000
    batch: int = param(35, ge=1, integer=True)  # envs stepped together (one batched policy call per tick)
    # the other scenarios
    repeats: int = param(5, ge=1, integer=True)  # episodes per cell
    # σ [rad] of the per-episode joint offset at the start (not in the protocol)
    start_jitter: float = param(0.01, ge=0, le=0.1, unit="rad")
    speed: float = 0.5  # [m/s] forward command of the yaw, gait and sweep scenarios
    yaw_rates: tuple[float, ...] = (0.0, 0.05, -0.05, 0.1, -0.1, 0.2, -0.2, 0.3, -0.3, 0.4, -0.4)
    unseen_commands: tuple[tuple[float, float, float], ...] = ((-0.25, 0.0, 0.0), (-0.5, 0.0, 0.0),
                                                               (0.0, 0.15, 0.0), (0.0, -0.15, 0.0))
    push_forces: tuple[float, ...] = (40.0, 80.0, 120.0, 160.0)  # [N]
    push_directions: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0)  # [deg] 0 = forward, 90 = left
    push_time: float = param(4.0, gt=0, unit="s")  # [s]
    push_duration: float = 0.1  # [s]
    # floor sliding friction (the robot's floor: 1.0)
    frictions: tuple[float, ...] = param((0.2, 0.3, 0.5, 1.0), ge=0, length=-1)
    # [kg] on the torso (the robot: ~48 kg)
    payloads: tuple[float, ...] = param((0.0, 5.0, 10.0, 20.0), ge=0, length=-1, unit="kg")
    leg_scales: tuple[float, ...] = (0.9, 0.95, 1.0, 1.05, 1.1)

    @classmethod
    def tiny(cls) -> EvalConfig:
        return cls(episodes=4, seconds=2.0, bootstrap=200, batch=2, repeats=1, push_time=1.0,
                   yaw_rates=(0.0, 0.4), push_forces=(80.0,), push_directions=(90.0,), frictions=(0.3,),
                   payloads=(10.0,), leg_scales=(1.1,), unseen_commands=((-0.5, 0.0, 0.0),))


class Policy(Protocol):
    """The one policy interface of the kit: ``reset(n)`` starts ``n`` episodes, ``act(obs)`` maps their (n, 49)
    observations to (n, 20) joint targets, ``keep(mask)`` goes on with the episodes where ``mask`` is true (the
    others ended), in order. :class:`ntp_lite.policy.StudentPolicy` is one as it is. A policy that reads the simulator
    state it is privileged to (the teacher, the command-feedback loop) also has ``bind(envs)``, which the runner
    calls before ``reset`` (:func:`bind`), and keeps the same rows of those envs."""

    def reset(self, n: int) -> None: ...

    def act(self, obs: np.ndarray) -> np.ndarray: ...

    def keep(self, mask: np.ndarray) -> None: ...


def bind(policy: Policy, envs: list[DigitEnv]) -> None:
    """Give a privileged policy the envs it acts in (a policy without ``bind`` sees observations only)."""
    if hasattr(policy, "bind"):
        policy.bind(envs)


class TeacherPolicy:
    """The teacher behind the policy interface: one controller per env, its privileged state read from that env."""

    def __init__(self, config: TeacherConfig | None = None):
        self.config = config or TeacherConfig.default()
        self.envs: list[DigitEnv] = []

    def bind(self, envs):
        self.envs = list(envs)

    def reset(self, n):
        if n != len(self.envs):
            raise ValueError(f"TeacherPolicy.reset: {n} episodes but {len(self.envs)} bound envs (bind(envs) first)")
        self.teachers = [Teacher(e.model, self.config, e.config.control_dt) for e in self.envs]
        for t, e in zip(self.teachers, self.envs, strict=True):
            t.reset(e.data)

    def act(self, obs):
        return np.stack([t.act(e.data, e.command)[0] for t, e in zip(self.teachers, self.envs, strict=True)])

    def keep(self, mask):
        self.teachers = [t for t, k in zip(self.teachers, mask, strict=True) if k]
        self.envs = [e for e, k in zip(self.envs, mask, strict=True) if k]


@dataclass(frozen=True)
class CommandFeedback(Validated):
    """The outer loop :class:`FeedbackPolicy` closes around a student (opt-in; a DEPARTURE from the paper).

    Rule: ``c_obs ← c + clip(g · e, ±limit)`` on the command field of the student's observation, where ``e`` is the
    robot's error to the path its command implies — the planar position error in the robot's heading frame and the
    heading error, against x*(t), ψ*(t) integrated from the start pose over the env's filtered command (x* advances
    along ψ*). The correction is ramped in from ``start_s`` over ``ramp_s`` (a start from rest is where students
    fall, and the first second's lag is the stand-still before the first step), and it never takes the command out
    of ``envelope``, the command range of the teacher data the student learnt from (on an axis already outside it,
    only a correction back toward it passes). Why: a student sees no base velocity and no position (its observation is
    proprioception), and each set of weights walks with a velocity bias of its own that nothing in its window
    corrects; the teacher corrects the same error with its velocity integrator and its heading target ψ*. The loop
    uses the simulator's base pose, as the teacher does (on a robot: its state estimator's). The gains and limits
    were chosen on 10 protocol-like episodes of the shipped weights, ``lateral_steer`` from the drift it must undo,
    ``turn_in_s`` as the shorter of the two turn-ins measured (research log, "Command feedback", "Steering toward
    the path" and "Turning in")."""

    gain_xy: float = param(0.3, ge=0, unit="1/s")  # forward and sideways [m/s per m]
    gain_yaw: float = param(2.0, ge=0, unit="1/s")  # yaw rate [rad/s per rad]
    limit_xy: float = param(0.15, ge=0, unit="m/s")  # the largest correction of vx and of vy
    limit_yaw: float = param(0.25, ge=0, unit="rad/s")  # the largest correction of the yaw rate
    # steering toward the path (the Stanley rule of path following): the heading error the yaw loop corrects gains
    # atan(k · e_lateral / (|v_x| + 0.1 m/s)), so a sideways drift that no sideways command undoes is turned into
    # (steady state: a lateral error of drift / k); 0 = off
    lateral_steer: float = param(1.0, ge=0, unit="1/s")
    # the commanded yaw rate the student sees grows linearly from 0 over this time from the start (the heading it
    # lags is then the loop's to catch up): the students' falls are fast turning starts, where the teacher's data is
    # thinnest; 0 = off
    turn_in_s: float = param(1.0, ge=0, unit="s")
    # the same for the commanded forward speed (opt-in; 0 = off): its lag is a position error along the path, which
    # the loop's forward correction can catch up inside the envelope, where a heading lag at the envelope's yaw cap
    # cannot be
    speed_in_s: float = param(0.0, ge=0, unit="s", added=True)
    start_s: float = param(1.0, ge=0, unit="s")  # no correction before this time into the episode
    ramp_s: float = param(2.0, ge=0, unit="s")  # then the correction's share grows linearly to 1 over this time
    envelope: CommandRange = dataclasses.field(default_factory=CommandRange)  # lo, hi and the yaw cap at speed


def _ramp(t: np.ndarray, start: float, length: float) -> np.ndarray:
    """0 before ``start``, then rising linearly to 1 over ``length`` seconds (a step at ``start`` if 0)."""
    return np.clip((t - start) / length, 0, 1) if length > 0 else (t >= start).astype(float)


class FeedbackPolicy:
    """A policy whose observations' command field :class:`CommandFeedback` corrects before ``inner`` acts; it reads
    the robots' base pose, so it is bound to the envs (:func:`bind`)."""

    def __init__(self, inner: Policy, config: CommandFeedback | None = None):
        self.inner, self.config = inner, config or CommandFeedback()
        c = self.config
        self._gain = np.array([c.gain_xy, c.gain_xy, c.gain_yaw])
        self._limit = np.array([c.limit_xy, c.limit_xy, c.limit_yaw])

    def bind(self, envs):
        self.envs = list(envs)
        bind(self.inner, envs)

    def reset(self, n):
        envs = self.envs
        if n != len(envs):
            raise ValueError(f"FeedbackPolicy.reset: {n} episodes but {len(envs)} bound envs (bind(envs) first)")
        self.inner.reset(n)
        self.ticks = np.zeros(len(envs))
        self.x_ref = np.stack([e.data.qpos[0:2] for e in envs]).astype(float)
        self.psi_ref = np.array([float(yaw_of(e.data.qpos[3:7])) for e in envs])

    def act(self, obs):
        envs = self.envs
        cmd = np.stack([e.command for e in envs])
        xy = np.stack([e.data.qpos[0:2] for e in envs])
        psi = np.array([float(yaw_of(e.data.qpos[3:7])) for e in envs])
        dt = envs[0].config.control_dt
        c, s = np.cos(self.psi_ref), np.sin(self.psi_ref)  # x* advances along ψ*, then ψ* turns
        self.x_ref += dt * np.stack([c * cmd[:, 0] - s * cmd[:, 1], s * cmd[:, 0] + c * cmd[:, 1]], axis=1)
        self.psi_ref += dt * cmd[:, 2]
        d = self.x_ref - xy
        c, s = np.cos(psi), np.sin(psi)
        f = self.config
        lateral = -s * d[:, 0] + c * d[:, 1]
        steer = np.arctan(f.lateral_steer * lateral / (np.abs(cmd[:, 0]) + 0.1))
        err = np.stack([c * d[:, 0] + s * d[:, 1], lateral, np.angle(np.exp(1j * (self.psi_ref - psi))) + steer],
                       axis=1)
        t = self.ticks * dt  # time of this tick into the episode [s]
        self.ticks += 1
        corr = _ramp(t, f.start_s, f.ramp_s)[:, None] * np.clip(self._gain * err, -self._limit, self._limit)
        obs = np.array(obs, np.float32, copy=True)
        seen = obs[:, OBS_FIELDS["command"]].astype(float)
        seen[:, 2] *= _ramp(t, 0.0, f.turn_in_s)
        if f.speed_in_s > 0:
            seen[:, 0] *= _ramp(t, 0.0, f.speed_in_s)
        lo, hi = np.tile(f.envelope.lo, (len(envs), 1)), np.tile(f.envelope.hi, (len(envs), 1))
        fast = np.abs(seen[:, 0] + corr[:, 0]) > f.envelope.fast_speed  # the yaw cap at speed
        lo[fast, 2] = np.maximum(lo[fast, 2], -f.envelope.yaw_limit_fast)
        hi[fast, 2] = np.minimum(hi[fast, 2], f.envelope.yaw_limit_fast)
        corr = np.clip(corr, np.minimum(lo - seen, 0), np.maximum(hi - seen, 0))
        obs[:, OBS_FIELDS["command"]] = (seen + corr).astype(np.float32)
        return self.inner.act(obs)

    def keep(self, mask):
        self.inner.keep(mask)
        self.envs = [e for e, k in zip(self.envs, mask, strict=True) if k]
        self.ticks, self.x_ref, self.psi_ref = self.ticks[mask], self.x_ref[mask], self.psi_ref[mask]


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


# --- scenarios: one table of cases each ------------------------------------------------------------------------
CASE_COLUMNS = ("cell", "vx", "vy", "yaw_rate", "push_fx", "push_fy", "push_time", "push_duration", "friction",
                "payload", "leg_scale", "jitter_seed")


def _cases(rows: list[dict]) -> pd.DataFrame:
    """Fill the defaults of a list of case dicts (no push, the robot's floor, no payload, nominal legs)."""
    base = {"vx": 0.0, "vy": 0.0, "yaw_rate": 0.0, "push_fx": 0.0, "push_fy": 0.0, "push_time": np.nan,
            "push_duration": 0.0, "friction": np.nan, "payload": 0.0, "leg_scale": 1.0, "jitter_seed": -1}
    return pd.DataFrame([{**base, **r} for r in rows], columns=list(CASE_COLUMNS))


def _repeat(cfg: EvalConfig, seed: int, cells: list[tuple[str, dict]]) -> pd.DataFrame:
    """``cfg.repeats`` episodes per cell, each from the stand pose jittered by its own seeded offset."""
    return _cases([{"cell": name, **case, "jitter_seed": seed * 100_000 + i * cfg.repeats + r}
                   for i, (name, case) in enumerate(cells) for r in range(cfg.repeats)])


def protocol_cases(cfg: EvalConfig, seed: int) -> pd.DataFrame:
    """The paper's protocol: ``cfg.episodes`` random commands (:func:`sample_commands`), unperturbed starts."""
    c = sample_commands(cfg, seed)
    return _cases([{"cell": "protocol", "vx": vx, "vy": vy, "yaw_rate": wz} for vx, vy, wz in c])


def yaw_cases(cfg: EvalConfig, seed: int) -> pd.DataFrame:
    """Trajectory adherence (the paper's figure): ``cfg.speed`` with each of ``cfg.yaw_rates``."""
    return _repeat(cfg, seed, [(f"yaw {w:+.2f}", {"vx": cfg.speed, "yaw_rate": w}) for w in cfg.yaw_rates])


def gait_cases(cfg: EvalConfig, seed: int, command=None) -> pd.DataFrame:
    """Straight walking at ``cfg.speed`` (or ``command``) for the gait numbers (``ntp_lite.gait``)."""
    vx, vy, wz = command if command is not None else (cfg.speed, 0.0, 0.0)
    return _repeat(cfg, seed, [("gait", {"vx": vx, "vy": vy, "yaw_rate": wz})])


def command_cases(cfg: EvalConfig, seed: int, command=None) -> pd.DataFrame:
    """Commands outside the action-labelled data (backward) or at its edge (lateral); or one ``command``."""
    cmds = [tuple(command)] if command is not None else list(cfg.unseen_commands)
    return _repeat(cfg, seed, [(f"command ({vx:+.2f}, {vy:+.2f}, {wz:+.2f})", {"vx": vx, "vy": vy, "yaw_rate": wz})
                               for vx, vy, wz in cmds])


def push_cases(cfg: EvalConfig, seed: int, command=None, push=None) -> pd.DataFrame:
    """Pushes of each force in each direction (0° = forward, 90° = left) at ``cfg.push_time``, walking straight."""
    vx, vy, wz = command if command is not None else (cfg.speed, 0.0, 0.0)
    forces, at = ((push[0],), push[1]) if push is not None else (cfg.push_forces, cfg.push_time)
    if not 0 < at < cfg.seconds:
        raise ConfigError(f"push time: {at!r} s; expected inside the episode, (0, {cfg.seconds}) s")
    cells = []
    for f in forces:
        for deg in cfg.push_directions:
            a = np.deg2rad(deg)
            cells.append((f"push {f:g} N @ {deg:g} deg", {"vx": vx, "vy": vy, "yaw_rate": wz, "push_fx": f * np.cos(a),
                                                          "push_fy": f * np.sin(a), "push_time": at,
                                                          "push_duration": cfg.push_duration}))
    return _repeat(cfg, seed, cells)


def _sweep(cfg, seed, column, values, unit, command):
    vx, vy, wz = command if command is not None else (cfg.speed, 0.0, 0.0)
    return _repeat(cfg, seed, [(f"{column} {v:g}{unit}", {"vx": vx, "vy": vy, "yaw_rate": wz, column: float(v)})
                               for v in values])


def friction_cases(cfg: EvalConfig, seed: int, command=None, friction=None) -> pd.DataFrame:
    """Floor sliding friction μ (the robot's floor has 1.0), walking straight."""
    return _sweep(cfg, seed, "friction", [friction] if friction is not None else cfg.frictions, "", command)


def payload_cases(cfg: EvalConfig, seed: int, command=None, payload=None) -> pd.DataFrame:
    """A point mass [kg] added at the torso's centre of mass, walking straight."""
    return _sweep(cfg, seed, "payload", [payload] if payload is not None else cfg.payloads, " kg", command)


def legs_cases(cfg: EvalConfig, seed: int, command=None, leg_scale=None) -> pd.DataFrame:
    """Every leg segment below the hip scaled (``RobotConfig.leg_scale``), walking straight."""
    return _sweep(cfg, seed, "leg_scale", [leg_scale] if leg_scale is not None else cfg.leg_scales, "x", command)


SCENARIOS = {"protocol": protocol_cases, "yaw": yaw_cases, "gait": gait_cases, "command": command_cases,
             "push": push_cases, "friction": friction_cases, "payload": payload_cases, "legs": legs_cases}


# --- running cases ----------------------------------------------------------------------------------------------
@dataclass
class EvalResult:
    """Per-episode traces of a set of cases, in the cases' order; ``table()`` and ``summary()`` read them."""

    cases: pd.DataFrame
    errors: np.ndarray  # (N,) tracking error per episode [m]
    fell: np.ndarray  # (N,) bool
    fall_time: np.ndarray  # (N,) [s], nan if no fall
    paths: np.ndarray  # (N, T, 2) base xy
    refs: np.ndarray  # (N, T, 2) x*(t)
    yaw: np.ndarray  # (N, T)
    joint_pos: np.ndarray  # (N, T, 20)
    joint_vel: np.ndarray  # (N, T, 20)
    feet: np.ndarray  # (N, T, 2, 3) foot-site positions [m]
    contact: np.ndarray  # (N, T, 2) bool, foot touching the floor
    dt: float = 0.02

    @property
    def commands(self) -> np.ndarray:
        return self.cases[["vx", "vy", "yaw_rate"]].to_numpy()

    def achieved(self) -> np.ndarray:
        """(N, 3) heading-frame (vx, vy) [m/s] and yaw rate [rad/s], means over the last half of each episode."""
        v = np.diff(self.paths, axis=1) / self.dt  # world frame, (N, T-1, 2)
        c, s = np.cos(self.yaw[:, 1:]), np.sin(self.yaw[:, 1:])
        vh = np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], axis=-1)
        w = np.diff(np.unwrap(self.yaw, axis=1), axis=1) / self.dt
        half = slice(vh.shape[1] // 2, None)
        return np.concatenate([vh[:, half].mean(axis=1), w[:, half].mean(axis=1, keepdims=True)], axis=1)

    def table(self) -> pd.DataFrame:
        """One row per episode: the case, its tracking error, fall, fall time and achieved velocities."""
        a = self.achieved()
        return self.cases.assign(tracking_error=self.errors, fell=self.fell, fall_time=self.fall_time,
                                 achieved_vx=a[:, 0], achieved_vy=a[:, 1], achieved_yaw_rate=a[:, 2])

    def gait(self, skip_s: float = 2.0) -> pd.DataFrame:
        """One row per episode of ``ntp_lite.gait.gait_metrics`` (from ``skip_s`` on, up to a fall)."""
        from ntp_lite.gait import gait_metrics

        rows = []
        for i in range(len(self.errors)):
            T = int(round(self.fall_time[i] / self.dt)) if self.fell[i] else self.paths.shape[1]
            rows.append(gait_metrics(self.joint_pos[i, :T], self.joint_vel[i, :T], self.feet[i, :T],
                                     self.contact[i, :T], self.yaw[i, :T], self.dt, skip_s))
        return pd.concat([self.cases[["cell"]].reset_index(drop=True), pd.DataFrame(rows)], axis=1)

    def summary(self, bootstrap: int = 2000, seed: int = 0) -> dict:
        """The CLI's metrics over every episode: tracking error (mean, bootstrap 95 % CI), falls, velocities."""
        return _summary(self.table(), bootstrap, seed)

    def cells(self, bootstrap: int = 2000, seed: int = 0) -> pd.DataFrame:
        """:meth:`summary` per cell of the scenario (a yaw rate, a push, a friction, …), in the cases' order."""
        t = self.table()
        rows = [{"cell": name, **_summary(g, bootstrap, seed)} for name, g in t.groupby("cell", sort=False)]
        return pd.DataFrame(rows)


def _summary(t: pd.DataFrame, bootstrap: int, seed: int) -> dict:
    err = t["tracking_error"].to_numpy()
    lo, hi = bootstrap_ci(err, bootstrap, seed)
    return {"tracking_error_mean": float(err.mean()), "tracking_error_ci95": [lo, hi],
            "fall_rate": float(t["fell"].mean()), "falls": int(t["fell"].sum()), "episodes": int(len(t)),
            "achieved_vx_mean": float(t["achieved_vx"].mean()), "achieved_vy_mean": float(t["achieved_vy"].mean()),
            "achieved_yaw_rate_mean": float(t["achieved_yaw_rate"].mean()), **speed_response(t)}


def speed_response(t: pd.DataFrame) -> dict:
    """Least-squares line achieved v_x ≈ offset + slope · commanded v_x over the episodes that did not fall (the
    protocol's commands span 0.35-0.70 m/s): a policy that follows its command has slope 1 and offset 0; one that
    drifts toward a speed of its own has slope < 1. None where fewer than 3 walked or the commands do not vary."""
    walked = t[~t["fell"].astype(bool)]
    cmd, got = walked["vx"].to_numpy(float), walked["achieved_vx"].to_numpy(float)
    if len(cmd) < 3 or np.ptp(cmd) < 1e-6:
        return {"speed_response_slope": None, "speed_response_offset": None}
    slope, offset = np.polyfit(cmd, got, 1)
    return {"speed_response_slope": float(slope), "speed_response_offset": float(offset)}


def bootstrap_ci(x: np.ndarray, n: int = 2000, seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean."""
    x = np.asarray(x, float)
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), size=(n, len(x)))].mean(axis=1)
    a = (1 - level) / 2
    return float(np.quantile(means, a)), float(np.quantile(means, 1 - a))


GROUP = ["friction", "payload", "leg_scale"]  # what changes the compiled model: one model per group


def _world(env_cfg: EnvConfig, friction: float, payload: float, leg_scale: float):
    """The compiled model of one group of cases."""
    robot = env_cfg.robot
    if np.isfinite(friction):
        robot = dataclasses.replace(robot, floor_friction=(float(friction), *robot.floor_friction[1:]))
    if leg_scale != robot.leg_scale:
        robot = dataclasses.replace(robot, leg_scale=float(leg_scale))
    model = build_model(robot)
    if payload:
        torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, TORSO_BODY)
        model.body_mass[torso] += payload  # a point mass at the torso's CoM: its inertia about the CoM is unchanged
        mujoco.mj_setConst(model, mujoco.MjData(model))
    return model


# A policy's batch never shrinks below this many rows: a student's actions for an env are then bit for bit those
# it gets in a full batch (measured on a 2-core Xeon, one and two threads: PyTorch's CPU matrix products round
# differently for 1 and 2 rows, for 3 to 34 exactly as in a batch of 35).
MIN_POLICY_BATCH = 4


def _live_rows(live: np.ndarray) -> np.ndarray:
    """Which of the policy's rows to keep once some episodes ended: the live ones, and the first ended ones as
    padding up to ``MIN_POLICY_BATCH`` (their actions are not used)."""
    keep = live.copy()
    for i in np.flatnonzero(~live)[:max(0, min(MIN_POLICY_BATCH, len(live)) - int(live.sum()))]:
        keep[i] = True
    return keep


def run_batch(policy: Policy, cases: pd.DataFrame, env_cfg: EnvConfig, start_jitter: float = 0.0) -> dict:
    """Roll out one batch of cases of one group (same friction, payload, legs) in lockstep under ``policy``.

    An episode that ends (a fall) leaves the policy's batch (``policy.keep``), so a student computes only for the
    robots still walking, and the batch stops when every episode has ended; an ended episode's record holds its
    last state. The episodes do not change: a student's 70 protocol episodes that all fell came out bit for bit as
    when every robot stayed in the batch to the end, in 0.45× the time (one-off check, ``--episodes 70``)."""
    first = cases.iloc[0]
    model = _world(env_cfg, first["friction"], first["payload"], first["leg_scale"])
    envs = [DigitEnv(env_cfg, model=model) for _ in range(len(cases))]
    obs = []
    for e, (_, c) in zip(envs, cases.iterrows(), strict=True):
        off = None
        if c["jitter_seed"] >= 0 and start_jitter > 0:
            off = start_jitter * np.random.default_rng(int(c["jitter_seed"])).standard_normal(ACTION_DIM)
        obs.append(e.reset(options={"command": (c["vx"], c["vy"], c["yaw_rate"]), "joint_offset": off})[0])
    obs = np.stack(obs)
    bind(policy, envs)
    policy.reset(len(envs))
    T, B = env_cfg.max_steps, len(envs)
    xy, yaw = np.zeros((B, T, 2)), np.zeros((B, T))
    qj, dqj = np.zeros((B, T, ACTION_DIM)), np.zeros((B, T, ACTION_DIM))
    feet, contact = np.zeros((B, T, 2, 3)), np.zeros((B, T, 2), bool)
    alive = np.ones(B, bool)
    fall_time = np.full(B, np.nan)
    start = [(e.data.qpos[0:2].copy(), float(yaw_of(e.data.qpos[3:7]))) for e in envs]
    push_k = [int(round(t / env_cfg.control_dt)) if np.isfinite(t) else -1 for t in cases["push_time"]]
    push_f = cases[["push_fx", "push_fy"]].to_numpy()
    idx = envs[0].idx
    rows = np.arange(B)  # the envs the policy acts for: the live ones (padded to MIN_POLICY_BATCH)
    last = np.full(B, T - 1)  # each episode's last recorded tick
    for k in range(T):
        if not alive.any():
            break
        actions = policy.act(obs[rows])
        stepped = np.flatnonzero(alive)
        for a, b in zip(actions, rows, strict=True):
            if alive[b]:
                e = envs[b]
                if k == push_k[b]:
                    e.push(push_f[b], float(cases["push_duration"].iloc[b]))
                o, _, term, _, info = e.step(a)
                obs[b] = o
                if term:
                    alive[b] = False
                    fall_time[b], last[b] = info["time"], k
        keep = _live_rows(alive[rows])
        if alive.any() and not keep.all():
            policy.keep(keep)
            rows = rows[keep]
        for b in stepped:
            d = envs[b].data
            xy[b, k] = d.qpos[0:2]
            yaw[b, k] = yaw_of(d.qpos[3:7])
            qj[b, k] = obs[b, OBS_FIELDS["joint_pos"]]
            dqj[b, k] = obs[b, OBS_FIELDS["joint_vel"]]
            feet[b, k] = d.site_xpos[idx.foot_sites]
            contact[b, k] = feet_on_floor(d, idx)
    for b in np.flatnonzero(~alive):  # an ended episode's record holds its last state
        for rec in (xy, yaw, qj, dqj, feet, contact):
            rec[b, last[b] + 1:] = rec[b, last[b]]
    for e in envs:
        e.close()
    refs = np.stack([reference_path(tuple(c), T + 1, env_cfg.control_dt, s[0], s[1])[1:] for c, s in
                     zip(cases[["vx", "vy", "yaw_rate"]].to_numpy(), start, strict=True)])
    return {"xy": xy, "yaw": yaw, "qj": qj, "dqj": dqj, "feet": feet, "contact": contact, "fell": ~alive,
            "fall_time": fall_time, "refs": refs}


def run_cases(policy_factory, cases: pd.DataFrame, cfg: EvalConfig | None = None, *, jobs: int = 1,
              env_cfg: EnvConfig | None = None) -> EvalResult:
    """Roll out every case (one episode each) and return the traces in the cases' order.

    Cases of one group (friction, payload, legs) share a compiled model and are stepped in lockstep batches of at
    most ``cfg.batch`` envs with one batched policy call per tick; batches run in ``jobs`` processes, as many
    batches per process (245 episodes on 2 processes: 8 batches of 30–31, not 7 of 35, the last of which would
    leave a process idle). The batch size does not change the episodes: a student's 245 protocol episodes came out
    bit for bit the same in 8 batches as in 7.
    ``policy_factory()`` returns a fresh :class:`Policy` per batch (picklable when ``jobs > 1``).
    """
    cfg = cfg or EvalConfig.default()
    env_cfg = dataclasses.replace(env_cfg or EnvConfig.default(), episode_seconds=cfg.seconds)
    cases = cases.reset_index(drop=True)
    batches = []
    for _, g in cases.groupby(GROUP, sort=False, dropna=False):
        n = max(min(jobs, len(g)), -(-len(g) // cfg.batch))
        n = min(len(g), -(-n // jobs) * jobs)  # a multiple of ``jobs``: equal batches, no worker idle at the end
        batches += [g.iloc[ix] for ix in np.array_split(np.arange(len(g)), n)]
    if jobs > 1 and len(batches) > 1:
        from joblib import Parallel, delayed

        outs = Parallel(n_jobs=jobs)(delayed(_batch_job)(policy_factory, b, env_cfg, cfg.start_jitter)
                                     for b in batches)
    else:
        outs = [_batch_job(policy_factory, b, env_cfg, cfg.start_jitter) for b in batches]
    order = np.argsort(np.concatenate([b.index.to_numpy() for b in batches]), kind="stable")

    def cat(key):
        return np.concatenate([o[key] for o in outs])[order]

    xy, refs = cat("xy"), cat("refs")
    return EvalResult(cases=cases, errors=np.linalg.norm(xy - refs, axis=2).mean(axis=1), fell=cat("fell"),
                      fall_time=cat("fall_time"), paths=xy, refs=refs, yaw=cat("yaw"), joint_pos=cat("qj"),
                      joint_vel=cat("dqj"), feet=cat("feet"), contact=cat("contact"), dt=env_cfg.control_dt)


def evaluate(policy_factory, cfg: EvalConfig | None = None, *, seed: int = 0, jobs: int = 1,
             env_cfg: EnvConfig | None = None, scenario: str = "protocol", **options) -> EvalResult:
    """Run one scenario (default: the paper's protocol) for one policy. ``options`` go to the scenario's case
    function (``command``, ``push`` = (force N, time s), ``friction``, ``payload``, ``leg_scale``)."""
    cfg = cfg or EvalConfig.default()
    if scenario not in SCENARIOS:
        raise ConfigError(f"scenario: unknown scenario {scenario!r}; expected one of {tuple(SCENARIOS)}")
    return run_cases(policy_factory, SCENARIOS[scenario](cfg, seed, **options), cfg, jobs=jobs, env_cfg=env_cfg)


def _batch_job(policy_factory, cases, env_cfg, start_jitter):
    return run_batch(policy_factory(), cases, env_cfg, start_jitter)


def clip(policy_factory, command, *, seconds: float = 6.0, push: tuple[float, float, float] | None = None,
         env_cfg: EnvConfig | None = None, every: int = 2) -> tuple[list[np.ndarray], dict]:
    """Frames of one rendered episode (every ``every``-th control step) and what happened.

    ``push``: (fx [N], fy [N], time [s]) for 0.1 s in the world frame. Returns (frames, {"fell", "fall_time",
    "mean_speed", "distance", "tracking_error"}); render with ``mediapy.show_video(frames, fps=50 / every)``.
    ``tracking_error`` is the protocol's for this one episode: the mean distance to the path the command integrates
    from the start pose, a fallen robot staying where it fell.
    """
    env_cfg = dataclasses.replace(env_cfg or EnvConfig.default(), episode_seconds=seconds)
    env = DigitEnv(env_cfg)
    policy = policy_factory()
    obs, _ = env.reset(options={"command": tuple(command)})
    bind(policy, [env])
    policy.reset(1)
    x0, yaw0 = env.data.qpos[:2].copy(), float(yaw_of(env.data.qpos[3:7]))
    frames, xy, fell, fall_time = [], [], False, None
    for k in range(env_cfg.max_steps):
        if push is not None and k == int(round(push[2] / env_cfg.control_dt)):
            env.push(push[:2], 0.1)
        obs, _, term, _, info = env.step(policy.act(obs[None])[0])
        xy.append(env.data.qpos[:2].copy())
        if k % every == 0:
            frames.append(env.render())
        if term:
            fell, fall_time = True, info["time"]
            break
    dist = float(np.linalg.norm(env.data.qpos[:2] - x0))
    env.close()
    xy = np.asarray(xy + [xy[-1]] * (env_cfg.max_steps - len(xy)))  # a fallen robot stays where it fell
    ref = reference_path(command, env_cfg.max_steps + 1, env_cfg.control_dt, x0, yaw0)[1:]
    return frames, {"fell": fell, "fall_time": fall_time, "distance": dist,
                    "mean_speed": dist / ((k + 1) * env_cfg.control_dt),
                    "tracking_error": float(np.linalg.norm(xy - ref, axis=1).mean())}


# ---------------------------------------------------------------------------------------------------------------
def teacher_factory():
    return TeacherPolicy()


class StudentFactory:
    """Picklable factory that loads a student checkpoint in each worker."""

    def __init__(self, checkpoint: str | Path, symmetric: bool = False, feedback: CommandFeedback | None = None):
        self.checkpoint, self.symmetric, self.feedback = str(checkpoint), bool(symmetric), feedback

    def __call__(self):
        from ntp_lite.policy import StudentPolicy

        policy = StudentPolicy.from_checkpoint(self.checkpoint, symmetric=self.symmetric)
        return policy if self.feedback is None else FeedbackPolicy(policy, self.feedback)


def parse_floats(flag: str, text: str, n: int, sep: str = ",") -> tuple[float, ...]:
    """``n`` finite numbers from a flag's text (``"0.5,0,0.2"``), or a ConfigError naming the flag."""
    try:
        vals = tuple(float(v) for v in text.split(sep))
    except ValueError:
        vals = ()
    if len(vals) != n or not np.all(np.isfinite(vals)):
        raise ConfigError(f"{flag}: expected {n} finite numbers separated by {sep!r}, got {text!r}")
    return vals


def add_cli_arguments(parser) -> None:
    parser.add_argument("--policy", required=True,
                        help="'teacher', 'pretrained' (the shipped default student) or a student checkpoint path")
    parser.add_argument("--scenario", default="protocol", choices=tuple(SCENARIOS),
                        help="which evaluation (module docstring of ntp_lite.evaluate); default: the paper's protocol")
    parser.add_argument("--episodes", type=int, default=None,
                        help="protocol: episodes (default 245); other scenarios: episodes per cell (default 5)")
    parser.add_argument("--command", default=None, metavar="VX,VY,WZ",
                        help="the command of the command/gait/push/friction/payload/legs scenarios; write negatives "
                             "as --command=-0.5,0,0")
    parser.add_argument("--push", default=None, metavar="FORCE_N@TIME_S", help="push scenario: one force and time")
    parser.add_argument("--friction", type=float, default=None, metavar="MU", help="friction scenario: one μ")
    parser.add_argument("--payload", type=float, default=None, metavar="KG", help="payload scenario: one mass")
    parser.add_argument("--leg-scale", type=float, default=None, metavar="S", help="legs scenario: one scale")
    parser.add_argument("--symmetric", action="store_true",
                        help="student only, opt-in, not the paper's: run it mirror-symmetrised (StudentPolicy "
                             "symmetric=True: the mean of its action and its mirror image's)")
    parser.add_argument("--command-feedback", action="store_true",
                        help="student only, opt-in, not the paper's: correct the command it sees by its measured "
                             "error to the commanded path (CommandFeedback's gains and limits)")
    parser.add_argument("--jobs", type=int, default=1, help="parallel worker processes")
    add_set_flag(parser)


def _scenario_options(args, cfg: EvalConfig) -> dict:
    """The CLI's scenario flags as :func:`evaluate` options; a flag the scenario does not take is an error."""
    takes = {"command": ("command", "gait", "push", "friction", "payload", "legs"), "push": ("push",),
             "friction": ("friction",), "payload": ("payload",), "leg_scale": ("legs",)}
    opts = {}
    for name, scenarios in takes.items():
        value = getattr(args, name)
        if value is None:
            continue
        flag = "--" + name.replace("_", "-")
        if args.scenario not in scenarios:
            raise ConfigError(f"{flag}: not used by --scenario {args.scenario}; it applies to {', '.join(scenarios)}")
        if name == "command":
            value = parse_floats(flag, value, 3)
        elif name == "push":
            value = parse_floats(flag, value, 2, "@")
            if value[0] < 0 or not 0 < value[1] < cfg.seconds:
                raise ConfigError(f"{flag}: {args.push!r}; expected FORCE_N >= 0 @ TIME_S in (0, {cfg.seconds})")
        elif not np.isfinite(value) or value < 0 or (name == "leg_scale" and not 0.8 <= value <= 1.2):
            raise ConfigError(f"{flag}: {value!r}; expected " + ("[0.8, 1.2]" if name == "leg_scale" else ">= 0"))
        opts[name] = value
    return opts


def policy_factory(policy: str | Path, symmetric: bool = False, feedback: CommandFeedback | None = None):
    """``policy`` ("teacher", "pretrained" or a checkpoint) -> (picklable factory, name, id for the output folder).
    A missing or corrupt checkpoint fails here, naming it, before any worker starts. ``symmetric``: the student
    mirror-symmetrised (``StudentPolicy(symmetric=True)``); ``feedback``: its command corrected by
    :class:`CommandFeedback`."""
    if str(policy) == "teacher":
        for flag, on in (("--symmetric", symmetric), ("--command-feedback", feedback is not None)):
            if on:
                raise ConfigError(f"{flag}: applies to a student policy, not to 'teacher'")
        return teacher_factory, "teacher", "teacher"
    import hashlib

    from ntp_lite.policy import load_checkpoint, pretrained_path

    if str(policy) == "pretrained":
        ckpt, name = pretrained_path(), "student-pretrained"
    else:
        ckpt = Path(policy)
        if not ckpt.exists():
            raise ConfigError(f"--policy: {str(policy)!r} is neither 'teacher', 'pretrained' nor an existing "
                              "checkpoint")
        name = f"student-{ckpt.parent.name if ckpt.is_file() else ckpt.name}"
    load_checkpoint(ckpt)
    weights = ckpt if ckpt.is_file() else ckpt / "model.safetensors"
    digest = hashlib.sha256(weights.read_bytes()).hexdigest()
    if symmetric:
        name, digest = name + "-symmetric", digest + ":symmetric"
    if feedback is not None:
        name, digest = name + "-feedback", digest + ":feedback:" + config_hash(feedback)
    return StudentFactory(ckpt, symmetric, feedback), name, digest


def run(cfg: EvalConfig, out: str | Path, *, seed: int = 0, jobs: int = 1, policy: str | Path = "teacher",
        scenario: str = "protocol", symmetric: bool = False, feedback: CommandFeedback | None = None,
        **options) -> dict:
    """The ``evaluate`` stage: one scenario for one policy ("teacher", "pretrained" or a checkpoint), written under
    ``out/eval/<policy>-<scenario>-<hash of cfg, scenario, options, seed, policy weights>/``: ``episodes.csv`` (one
    row per episode; gait numbers for ``gait``), ``metrics.json`` and, for the protocol, ``errors.npz``. Returns the
    CLI's metrics; an evaluation already in its folder is returned as it is (``"reused": True``)."""
    factory, name, policy_id = policy_factory(policy, symmetric, feedback)
    folder = stage_dir(out, "evaluate", f"{name}-{scenario}", cfg, scenario, options, seed, policy_id)
    if (folder / "metrics.json").is_file():  # this exact evaluation is done: a rerun is free
        return {**json.loads((folder / "metrics.json").read_text()), "reused": True}
    res = evaluate(factory, cfg, seed=seed, jobs=jobs, scenario=scenario, **options)
    folder.mkdir(parents=True, exist_ok=True)
    metrics = {**res.summary(cfg.bootstrap, seed), "policy": str(policy), "scenario": scenario,
               **({"symmetric": True} if symmetric else {}),
               **({"command_feedback": to_dict(feedback)} if feedback is not None else {})}
    if scenario == "protocol":
        np.savez(folder / "errors.npz", commands=res.commands, errors=res.errors, fell=res.fell)
        metrics["errors"] = str(folder / "errors.npz")
    table = res.table()
    gait = res.gait().drop(columns="cell") if scenario == "gait" else None
    (table if gait is None else pd.concat([table, gait], axis=1)).to_csv(folder / "episodes.csv", index=False)
    metrics["table"] = str(folder / "episodes.csv")
    if scenario != "protocol":
        metrics["cells"] = res.cells(cfg.bootstrap, seed).to_dict(orient="records")
    if gait is not None:
        metrics["gait"] = {k: (None if pd.isna(v) else float(v)) for k, v in gait.mean(numeric_only=True).items()}
    plain = json.dumps(metrics, sort_keys=True, default=lambda v: v.item() if hasattr(v, "item") else str(v))
    atomic_write_text(folder / "metrics.json", plain + "\n")
    return metrics


def config_from_args(args) -> EvalConfig:
    """The preset's EvalConfig, ``--episodes`` (protocol episodes, or episodes per cell of another scenario), then
    every ``--set``."""
    if args.episodes is not None and args.episodes < 1:
        raise ConfigError(f"--episodes: {args.episodes!r}; expected >= 1")
    flags = {"episodes": "episodes" if args.scenario == "protocol" else "repeats"}
    return cli_config(for_preset(EvalConfig, args.preset), args, flags)


def run_cli(args) -> dict:
    cfg = config_from_args(args)
    options = _scenario_options(args, cfg)
    return run(cfg, args.out, seed=args.seed, jobs=args.jobs, policy=args.policy, scenario=args.scenario,
               symmetric=args.symmetric, feedback=CommandFeedback() if args.command_feedback else None, **options)
