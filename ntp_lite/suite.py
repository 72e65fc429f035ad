"""A dm_control face for the Digit-like robot: ``ntp_lite.suite.load("walk", command=…)``.

It returns a ``dm_control.rl.control.Environment`` over the same compiled model and with the same semantics as the
Gymnasium env ``ntp_lite/Digit-v0`` (``ntp_lite.sim.DigitEnv``): the reset to the ``stand`` keyframe, the 49-d
observation (``ntp_lite.layout``) under ``"state"``, the 20 joint position targets as the action (clipped to the
joint ranges), 20 physics steps of 1 ms per control step, the command's first-order low-pass, and the same fall
test. A fall ends the episode with discount 0; the time limit (``episode_seconds``) ends it with discount 1, as
dm_env expects of a truncation. The reward is 0: the kit imitates, it does not learn from reward.

    env = ntp_lite.suite.load("walk", command=(0.5, 0.0, 0.2))
    ts = env.reset()
    ts = env.step(action)               # ts.observation["state"]: (49,) float32
    pixels = env.physics.render(240, 320, camera_id="track")

Pushes: ``env.task.push(force_xy, duration)`` applies a horizontal force on the torso from the next step on, in
every control step that ``duration`` reaches (DigitEnv stops it at the physics step; the two agree for multiples
of 20 ms).
"""

from __future__ import annotations

import collections

import mujoco
import numpy as np
from dm_control.mujoco import Physics, wrapper
from dm_control.rl import control
from dm_env import specs

from ntp_lite.layout import ACTION_DIM, OBS_DIM
from ntp_lite.robot import Indices, build_model
from ntp_lite.sim import Drive, Driven, EnvConfig, fallen, joint_ranges, observe, state_ok

TASKS = ("walk",)


class Walk(Driven, control.Task):
    """Follow a (vx [m/s], vy [m/s], yaw rate [rad/s]) command; ``set_command`` changes it mid-episode.

    The command, its low-pass, the targets' clipping and the push are ``ntp_lite.sim.Drive``'s, as in ``DigitEnv``.
    """

    def __init__(self, config: EnvConfig, command=(0.0, 0.0, 0.0), command_settled: bool = False,
                 model: mujoco.MjModel | None = None):
        self.config = config
        self.command_settled = command_settled
        model = model if model is not None else build_model(config.robot)
        self.drive = Drive(config, *joint_ranges(model, Indices.of(model)))
        self.drive.reset(command, command_settled)
        self.idx: Indices | None = None

    # --- dm_control.rl.control.Task -----------------------------------------------------------------------------
    def initialize_episode(self, physics: Physics) -> None:
        model, data = physics.model.ptr, physics.data.ptr
        self.idx = Indices.of(model)
        mujoco.mj_resetDataKeyframe(model, data, self.idx.key_stand)
        mujoco.mj_forward(model, data)
        self.drive.reset(self.drive.command_raw, self.command_settled)

    def action_spec(self, physics: Physics) -> specs.BoundedArray:
        return specs.BoundedArray((ACTION_DIM,), np.float64, self.drive.low, self.drive.high,
                                  name="joint_position_targets")

    def before_step(self, action, physics: Physics) -> None:
        data = physics.data.ptr
        self.drive.begin_step(data, np.asarray(action, np.float64).reshape(ACTION_DIM))
        # dm_control runs the control step's physics steps after this, under one applied force: a push acts in
        # every physics step of a control step it reaches (DigitEnv stops it at the physics step)
        pushing = self.drive.take_push(self.config.substeps) > 0
        data.xfrc_applied[self.idx.torso, :3] = self.drive.push_force if pushing else 0.0

    def get_observation(self, physics: Physics) -> collections.OrderedDict:
        return collections.OrderedDict(state=observe(physics.data.ptr, self.idx, self.command))

    def observation_spec(self, physics: Physics) -> collections.OrderedDict:
        return collections.OrderedDict(state=specs.Array((OBS_DIM,), np.float32, name="state"))

    def get_reward(self, physics: Physics) -> float:
        return 0.0

    def get_termination(self, physics: Physics):
        data = physics.data.ptr
        if not state_ok(data) or fallen(data, self.config):
            return 0.0
        return None


def load(task: str = "walk", *, command=(0.0, 0.0, 0.0), config: EnvConfig | None = None,
         command_settled: bool = False) -> control.Environment:
    """A ``dm_control.rl.control.Environment`` for ``task`` (module docstring)."""
    if task not in TASKS:
        raise ValueError(f"task: unknown task {task!r}; expected one of {TASKS}")
    config = config or EnvConfig.default()
    model = build_model(config.robot)
    physics = Physics.from_model(wrapper.MjModel(model))
    return control.Environment(physics, Walk(config, command, command_settled, model),
                               time_limit=config.episode_seconds - 1e-9, n_sub_steps=config.substeps,
                               legacy_step=False)


__all__ = ["load", "Walk", "TASKS"]
