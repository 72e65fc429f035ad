"""The MuJoCo environment: 1 kHz physics, 50 Hz control, the observation and action of ``ntp_lite.layout``.

``DigitEnv`` is a Gymnasium env (registered as ``ntp_lite/Digit-v0``).

* observation (49,) float32 = [filtered command (vx, vy, yaw rate) 3 | base angular velocity (gyro, base frame) 3 |
  projected gravity R_baseᵀ·(0, 0, -1) 3 | 20 joint positions [rad] | 20 joint velocities [rad/s]], joints in
  Agility motor-slot order (``ntp_lite.robot.ACTUATED_JOINTS``). No base linear velocity, no clock.
* action (20,) = absolute joint position targets [rad] in the same order and units as the joint positions inside
  the observation, held for 20 ms (20 physics steps). Targets are clipped to the joint ranges; the applied vector is
  returned as ``info["action"]`` so a logger records exactly what the servos saw.
* start: ``reset(options={"joint_offset": (20,) rad})`` starts from the ``stand`` keyframe with those offsets added
  to the actuated joints (clipped to their ranges): a perturbed pose.
* command: ``reset(options={"command": (vx, vy, yaw_rate)})`` or ``env.set_command(...)`` mid-episode; the env owns
  a first-order low-pass (τ = 0.15 s) and observes the filtered command.
* termination: base below 0.6 m, torso tilt beyond ``max_tilt`` (60°), or a diverged simulation (NaN, MuJoCo
  warnings); ``info["fell"]`` / ``info["diverged"]`` say which. Truncation at ``episode_seconds``.
* ``info`` carries privileged state for teachers and metrics (base position, quaternion, world linear velocity,
  yaw, CoM), never part of the observation.

``run_lockstep`` is the kit's one episode runner: envs stepped together under one batched policy, for the
evaluations (``ntp_lite.evaluate``), the teacher's and DAgger's recorded episodes (``ntp_lite.rollouts``) and clips.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import gymnasium as gym
import mujoco
import numpy as np

from ntp_lite.config import ConfigError, Presets, param
from ntp_lite.geometry import projected_gravity, yaw_of
from ntp_lite.layout import ACTION_DIM, OBS_DIM, OBS_FIELDS, make_observation
from ntp_lite.robot import Indices, RobotConfig, build_model


@dataclass(frozen=True)
class EnvConfig(Presets):
    """Environment settings. Times in seconds, angles in radians."""

    robot: RobotConfig = field(default_factory=RobotConfig)
    control_dt: float = 0.02  # 50 Hz
    episode_seconds: float = param(10.0, gt=0, unit="s")
    command_tau: float = param(0.15, ge=0, unit="s")  # command low-pass time constant [s]; 0 = no filter
    fall_height: float = 0.6  # base z below this = fall [m]
    max_tilt: float = param(np.deg2rad(60.0), gt=0, lt=np.pi, unit="rad")  # torso tilt beyond this = fall [rad]
    render_width: int = 320
    render_height: int = 240

    def _cross_checks(self):
        n = self.control_dt / self.robot.timestep
        if self.control_dt <= 0 or abs(n - round(n)) > 1e-9:
            raise ConfigError(f"EnvConfig.control_dt: {self.control_dt!r} must be a positive multiple of the "
                              f"physics timestep {self.robot.timestep}")

    @property
    def substeps(self) -> int:
        return int(round(self.control_dt / self.robot.timestep))

    @property
    def max_steps(self) -> int:
        return int(round(self.episode_seconds / self.control_dt))

    @classmethod
    def tiny(cls) -> EnvConfig:
        return cls(episode_seconds=2.0)




# the env's semantics as functions of the MuJoCo state, shared with the dm_control face (``ntp_lite.suite``)
def observe(data: mujoco.MjData, idx: Indices, command) -> np.ndarray:
    """The observation (``ntp_lite.layout``) of the state in ``data`` under the filtered ``command``."""
    return make_observation(command, data.qvel[3:6], projected_gravity(data.qpos[3:7]), data.qpos[idx.act_qpos],
                            data.qvel[idx.act_dof])


def fallen(data: mujoco.MjData, config: EnvConfig) -> bool:
    """Base below ``fall_height`` or torso tilted beyond ``max_tilt``."""
    g = projected_gravity(data.qpos[3:7])
    tilt = np.arccos(np.clip(-g[2], -1.0, 1.0))
    return bool(data.qpos[2] < config.fall_height or tilt > config.max_tilt)


def feet_on_floor(data: mujoco.MjData, idx: Indices) -> np.ndarray:
    """(2,) bool: which foot (left, right) touches the floor in the current contacts."""
    pairs = data.contact.geom[: data.ncon]
    touch = pairs[(pairs == idx.floor_geom).any(axis=1)].ravel()
    return (idx.foot_geoms[:, None] == touch).any(axis=1)


def state_ok(data: mujoco.MjData) -> bool:
    """No NaN/inf and no MuJoCo bad-qpos/qvel/qacc warning: the simulation has not diverged."""
    warn = any(data.warning[w].number > 0 for w in (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQPOS,
                                                    mujoco.mjtWarning.mjWARN_BADQVEL))
    return not warn and bool(np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel)))


def joint_ranges(model: mujoco.MjModel, idx: Indices) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) [rad] of the actuated joints in action order: the bounds actions are clipped to."""
    jnt = [model.jnt_qposadr.tolist().index(a) for a in idx.act_qpos]
    return model.jnt_range[jnt, 0].astype(np.float64), model.jnt_range[jnt, 1].astype(np.float64)


def filter_alpha(config: EnvConfig) -> float:
    """Per-step gain of the command low-pass: c ← c + α·(c_raw − c), α = 1 − exp(−dt/τ) (1 without a filter)."""
    return 1.0 - np.exp(-config.control_dt / config.command_tau) if config.command_tau > 0 else 1.0


def check_command(command) -> np.ndarray:
    """``command`` as a (3,) float array (vx [m/s], vy [m/s], yaw rate [rad/s]); ValueError unless 3 finite numbers."""
    c = np.asarray(command, float).reshape(-1)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise ValueError(f"command: expected 3 finite numbers (vx, vy, yaw_rate), got {command!r}")
    return c


class Drive:
    """What a control step does before and while the physics runs, shared by both faces (``DigitEnv`` and the
    dm_control task of ``ntp_lite.suite``) so that they cannot drift apart: the raw command and its first-order
    low-pass, the joint targets clipped to the joint ranges (a non-finite vector keeps the last targets, and the
    episode ends as diverged: NaN never reaches the servos), and a pending push counted in physics steps."""

    def __init__(self, config: EnvConfig, low: np.ndarray, high: np.ndarray):
        self.config, self.low, self.high = config, low, high
        self.alpha = filter_alpha(config)
        self.reset((0.0, 0.0, 0.0))

    def reset(self, command, settled: bool = False) -> None:
        """A new episode: ``command`` raw, the filtered one at zero (or already at ``command`` if ``settled``)."""
        self.set_command(command)
        self.command = self.command_raw.copy() if settled else np.zeros(3)
        self.push_force, self.push_steps = np.zeros(3), 0

    def set_command(self, command) -> None:
        self.command_raw = check_command(command)

    def push(self, force_xy, duration: float) -> None:
        """A horizontal force [N] on the torso for ``duration`` seconds from the next control step on."""
        self.push_force = np.array([force_xy[0], force_xy[1], 0.0])
        self.push_steps = int(round(duration / self.config.robot.timestep))

    def begin_step(self, data: mujoco.MjData, action) -> tuple[np.ndarray, bool]:
        """Set ``data.ctrl`` from ``action`` and advance the command filter; returns (applied targets, diverged)."""
        a = np.clip(np.asarray(action, np.float64).reshape(-1), self.low, self.high)
        diverged = not np.all(np.isfinite(a))
        if diverged:
            a = data.ctrl.copy()
        data.ctrl[:] = a
        self.command = self.command + self.alpha * (self.command_raw - self.command)
        return a, diverged

    def take_push(self, n: int) -> int:
        """How many of the next ``n`` physics steps the push acts in (and count them off)."""
        k = min(self.push_steps, n)
        self.push_steps -= k
        return k


class Driven:
    """The command and push API of a face that steps with a :class:`Drive` (``self.drive``): ``DigitEnv`` and the
    dm_control task of ``ntp_lite.suite`` offer it alike."""

    drive: Drive

    @property
    def command(self) -> np.ndarray:
        """The filtered command the observation holds (vx [m/s], vy [m/s], yaw rate [rad/s])."""
        return self.drive.command

    @property
    def command_raw(self) -> np.ndarray:
        """The command as last set, before the low-pass."""
        return self.drive.command_raw

    def set_command(self, command) -> None:
        """Change the raw command (vx [m/s], vy [m/s], yaw rate [rad/s]); the filtered one follows."""
        self.drive.set_command(command)

    def push(self, force_xy, duration: float) -> None:
        """Apply a horizontal force [N] to the torso for ``duration`` seconds from the next control step on."""
        self.drive.push(force_xy, duration)


class DigitEnv(Driven, gym.Env):
    """Digit-like humanoid on flat ground (see module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None,
                 model: mujoco.MjModel | None = None):
        self.config = config or EnvConfig.default()
        self.model = model if model is not None else build_model(self.config.robot)
        self.data = mujoco.MjData(self.model)
        self.idx = Indices.of(self.model)
        self.render_mode = render_mode
        self.action_low, self.action_high = joint_ranges(self.model, self.idx)
        self.action_space = gym.spaces.Box(self.action_low.astype(np.float32), self.action_high.astype(np.float32),
                                           dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)
        self._renderer = None
        self.drive = Drive(self.config, self.action_low, self.action_high)
        self.steps = 0

    # -- gym API ---------------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        mujoco.mj_resetDataKeyframe(self.model, self.data, self.idx.key_stand)
        if options.get("joint_offset") is not None:
            off = np.asarray(options["joint_offset"], float).reshape(-1)
            if off.shape != (ACTION_DIM,) or not np.all(np.isfinite(off)):
                raise ValueError(f"joint_offset: expected {ACTION_DIM} finite numbers [rad], got {np.shape(off)}")
            q = self.data.qpos[self.idx.act_qpos] + off
            self.data.qpos[self.idx.act_qpos] = np.clip(q, self.action_low, self.action_high)
        mujoco.mj_forward(self.model, self.data)
        self.drive.reset(options.get("command", (0.0, 0.0, 0.0)), options.get("command_settled", False))
        self.steps = 0
        return self._obs(), self._info(fell=False, diverged=False)

    def step(self, action):
        a = np.asarray(action, np.float64).reshape(-1)
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"action: expected shape ({ACTION_DIM},), got {np.shape(action)}")
        a, diverged = self.drive.begin_step(self.data, a)
        n = self.config.substeps  # physics steps per control step: the push's first, then the rest at once
        k = self.drive.take_push(n)
        if k:
            self.data.xfrc_applied[self.idx.torso, :3] = self.drive.push_force
            mujoco.mj_step(self.model, self.data, k)
        if n > k:
            self.data.xfrc_applied[self.idx.torso, :3] = 0.0
            mujoco.mj_step(self.model, self.data, n - k)
        self.steps += 1
        diverged = diverged or not self._state_ok()
        fell = diverged or self._fallen()
        truncated = (self.steps >= self.config.max_steps) and not fell
        obs = self._obs() if not diverged else np.zeros(OBS_DIM, np.float32)
        info = self._info(fell=fell, diverged=diverged)
        info["action"] = a
        return obs, 0.0, bool(fell), bool(truncated), info

    def render(self):
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.config.render_height, self.config.render_width)
        self._renderer.update_scene(self.data, camera="track")
        return self._renderer.render().copy()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- internals -------------------------------------------------------------------------------------------------
    def _state_ok(self) -> bool:
        return state_ok(self.data)

    def _fallen(self) -> bool:
        return fallen(self.data, self.config)

    def _obs(self) -> np.ndarray:
        return observe(self.data, self.idx, self.command)

    def _info(self, fell: bool, diverged: bool) -> dict:
        d = self.data
        return {
            "time": float(d.time), "fell": fell, "diverged": diverged,
            "base_pos": d.qpos[0:3].copy(), "base_quat": d.qpos[3:7].copy(),
            "base_lin_vel": d.qvel[0:3].copy(), "base_ang_vel": d.qvel[3:6].copy(),
            "yaw": float(yaw_of(d.qpos[3:7])), "com": d.subtree_com[self.idx.torso].copy(),
            "command_raw": self.command_raw.copy(), "command": self.command.copy(),
        }


# ----------------------------------------------------------------------------------------------------------
# The one episode runner: envs stepped in lockstep under one batched policy (evaluations, rollouts, clips).

# A policy's batch never shrinks below this many rows: a student's actions for an env are then bit for bit those
# it gets in a full batch (measured on a 2-core Xeon, one and two threads: PyTorch's CPU matrix products round
# differently for 1 and 2 rows, for 3 to 34 exactly as in a batch of 35).
MIN_POLICY_BATCH = 4


def live_rows(live: np.ndarray) -> np.ndarray:
    """Which of the policy's rows to keep once some episodes ended: the live ones, and the first ended ones as
    padding up to ``MIN_POLICY_BATCH`` (their actions are not used)."""
    keep = live.copy()
    for i in np.flatnonzero(~live)[:max(0, min(MIN_POLICY_BATCH, len(live)) - int(live.sum()))]:
        keep[i] = True
    return keep


class Lockstep(NamedTuple):
    """What :func:`run_lockstep` returns, per env: whether it fell, when [s] (NaN if not), its last tick."""

    fell: np.ndarray  # (B,) bool
    fall_time: np.ndarray  # (B,)
    last: np.ndarray  # (B,) int


def run_lockstep(envs: list[DigitEnv], obs: np.ndarray, policy, steps: int, *, before=None,
                 after=None) -> Lockstep:
    """Step ``envs`` (already reset; ``obs`` their (B, 49) observations, updated in place) under one batched
    ``policy`` (``act(obs) -> actions``, ``keep(mask)``, already reset) for at most ``steps`` ticks.

    Each tick: ``before(k, live)`` (what acts on the robots from outside: commands, pushes), one ``policy.act`` for
    the robots still walking, one ``env.step`` each, then ``after(k, stepped, infos)`` (the envs that stepped and
    their ``info``, for records). An episode that ends (a fall) leaves the policy's batch (``policy.keep``, padded to
    :data:`MIN_POLICY_BATCH` rows), so a student computes only for the robots still walking, and the run stops when
    every episode has ended."""
    B = len(envs)
    alive = np.ones(B, bool)
    fall_time = np.full(B, np.nan)
    last = np.full(B, steps - 1)
    rows = np.arange(B)  # the envs the policy acts for: the live ones (padded to MIN_POLICY_BATCH)
    for k in range(steps):
        if not alive.any():
            break
        if before is not None:
            before(k, alive)
        actions = policy.act(obs[rows])
        stepped = np.flatnonzero(alive)
        infos = {}
        for a, b in zip(actions, rows, strict=True):
            if alive[b]:
                obs[b], _, term, _, infos[b] = envs[b].step(a)
                if term:
                    alive[b] = False
                    fall_time[b], last[b] = infos[b]["time"], k
        keep = live_rows(alive[rows])
        if alive.any() and not keep.all():
            policy.keep(keep)
            rows = rows[keep]
        if after is not None:
            after(k, stepped, infos)
    return Lockstep(~alive, fall_time, last)


# ----------------------------------------------------------------------------------------------------------
# Standing under pure PD (notebook 01, tests).
class StandResult(NamedTuple):
    """Per control step of :func:`stand`: time [s], base height [m], torso tilt [rad]; ``fell`` if it fell."""

    time: np.ndarray  # (T,)
    height: np.ndarray  # (T,)
    tilt: np.ndarray  # (T,)
    start_height: float
    fell: bool


def stand(env: DigitEnv, seconds: float = 5.0) -> StandResult:
    """Reset ``env`` to the keyframe and hold its targets (ctrl = q_nom) for ``seconds`` with servos alone.

    No balance controller: this shows what the PD gains and the geometry do on their own.
    """
    env.reset(seed=0)
    target = env.model.key_ctrl[env.idx.key_stand].copy()
    start = float(env.data.qpos[2])
    t, z, tilt = [], [], []
    fell = False
    for _ in range(int(round(seconds / env.config.control_dt))):
        obs, _, fell, _, info = env.step(target)
        t.append(info["time"])
        z.append(info["base_pos"][2])
        tilt.append(float(np.arccos(np.clip(-obs[OBS_FIELDS["gravity"]][2], -1.0, 1.0))))
        if fell:
            break
    return StandResult(np.array(t), np.array(z), np.array(tilt), start, bool(fell))
