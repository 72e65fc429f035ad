"""The one policy interface (``reset(n)``, ``act(obs)``, ``keep(mask)``), the opt-in command-feedback loop around a
student, and the picklable factories the runner's workers build policies from. The teacher behind the interface,
:class:`ntp_lite.teacher.TeacherPolicy`, lives with the teacher (the rollouts label with it) and is re-exported here."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from ntp_lite.config import Validated, override, param
from ntp_lite.geometry import yaw_of
from ntp_lite.layout import OBS_FIELDS
from ntp_lite.rollouts import CommandRange
from ntp_lite.sim import DigitEnv
from ntp_lite.teacher import TeacherConfig, TeacherPolicy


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
    # sign(v_x) · atan(k · e_lateral / (|v_x| + 0.1 m/s)), so a sideways drift that no sideways command undoes is
    # turned into (steady state: a lateral error of drift / k); 0 = off. The sign: a robot walking backward that
    # turned toward its path would walk away from it (until December 2026 the rule ignored it, and every backward
    # command in the loop steered away from its path)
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


#: the revision of :class:`FeedbackPolicy`'s rule, part of every cached evaluation's key inside the loop, so that an
#: evaluation made under an earlier rule is not reused (2: the steer follows the direction of travel, b4e7ba5)
FEEDBACK_RULE = 2


def ramp(t: np.ndarray, start: float, length: float) -> np.ndarray:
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
        # walking backward, a turn toward the path carries the robot away from it: the steer's sign follows the
        # commanded direction of travel (forward when vx = 0)
        back = np.where(cmd[:, 0] < 0, -1.0, 1.0)
        steer = back * np.arctan(f.lateral_steer * lateral / (np.abs(cmd[:, 0]) + 0.1))
        err = np.stack([c * d[:, 0] + s * d[:, 1], lateral, np.angle(np.exp(1j * (self.psi_ref - psi))) + steer],
                       axis=1)
        t = self.ticks * dt  # time of this tick into the episode [s]
        self.ticks += 1
        corr = ramp(t, f.start_s, f.ramp_s)[:, None] * np.clip(self._gain * err, -self._limit, self._limit)
        obs = np.array(obs, np.float32, copy=True)
        seen = obs[:, OBS_FIELDS["command"]].astype(float)
        seen[:, 2] *= ramp(t, 0.0, f.turn_in_s)
        if f.speed_in_s > 0:
            seen[:, 0] *= ramp(t, 0.0, f.speed_in_s)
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



class TeacherStatePolicy:
    """A student trained on the teacher's effective commands (``RolloutConfig.command_channel = "effective"``, opt-in,
    a diagnostic): a shadow teacher per env (a :class:`TeacherPolicy`, stepping along the robot) adds its hidden
    state (speed integrator, heading error to ψ*) to the command field of the student's observations as the data did
    (``Teacher.effective_command``); the student's own commands still come from the episode."""

    def __init__(self, inner: Policy, config: TeacherConfig):
        self.inner, self.config = inner, config
        self.shadow = TeacherPolicy(config)

    def bind(self, envs):
        self.shadow.bind(envs)
        bind(self.inner, envs)

    def reset(self, n):
        self.shadow.reset(n)
        self.inner.reset(n)

    def act(self, obs):
        obs = np.array(obs, np.float32, copy=True)
        self.shadow.act(obs)  # advances each teacher's clock, integrator and ψ* on the robot's own motion
        for i, (t, e) in enumerate(zip(self.shadow.teachers, self.shadow.envs, strict=True)):
            hidden = t.effective_command(e.command, float(yaw_of(e.data.qpos[3:7]))) - e.command
            obs[i, OBS_FIELDS["command"]] += hidden.astype(np.float32)
        return self.inner.act(obs)

    def keep(self, mask):
        self.inner.keep(mask)
        self.shadow.keep(mask)


def teacher_state_of(meta: dict) -> TeacherConfig | None:
    """The data teacher a checkpoint's student must walk beside (its training data recorded the teacher's effective
    commands: :class:`TeacherStatePolicy`), from the checkpoint's metadata; None for a plain student."""
    for d in meta.get("data") or ():
        if d.get("command_channel") == "effective":
            return override(TeacherConfig(), d.get("teacher") or {})
    return None


def teacher_factory():
    return TeacherPolicy()


class StudentFactory:
    """Picklable factory that loads a student checkpoint in each worker."""

    def __init__(self, checkpoint: str | Path, symmetric: bool = False, feedback: CommandFeedback | None = None):
        self.checkpoint, self.symmetric, self.feedback = str(checkpoint), bool(symmetric), feedback

    def __call__(self):
        from ntp_lite.checkpoint import load_checkpoint
        from ntp_lite.policy import StudentPolicy

        model, normalizer, meta = load_checkpoint(self.checkpoint)
        policy = StudentPolicy(model, normalizer, symmetric=self.symmetric)
        teacher = teacher_state_of(meta)
        if teacher is not None:
            policy = TeacherStatePolicy(policy, teacher)
        return policy if self.feedback is None else FeedbackPolicy(policy, self.feedback)
