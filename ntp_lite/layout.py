"""The observation/action contract: one home for every dimension, name, order and slice the kit shares.

Everything else (the robot builder, the env, the datasets, the model, the teacher, retargeting, evaluation)
imports these; nothing here imports the rest of the kit. ``tests/test_robot.py`` holds the layout against the
compiled MuJoCo model.

* Control and data rate: :data:`FPS` = 50 Hz (``DT`` = 0.02 s); physics runs at 1 kHz below it.
* Joint order (:data:`JOINT_NAMES`): the 20 actuated joints in Agility's motor-slot order — left leg (hip roll,
  hip yaw, hip pitch, knee, toe pitch, toe roll), right leg, left arm (shoulder roll, pitch, yaw, elbow), right arm.
  The action, the servo targets (``ctrl``) and the joint parts of the observation all use it.
* Observation (:data:`OBS_DIM` = 49, float32), fields in :data:`OBS_FIELDS`: filtered command (vx [m/s],
  vy [m/s], yaw rate [rad/s]; heading frame) 3 | gyro (base angular velocity [rad/s], base frame) 3 | projected
  gravity R_baseᵀ·(0, 0, -1) 3 | joint positions [rad] 20 | joint velocities [rad/s] 20. No base linear velocity
  and no clock: what a real robot's proprioception gives.
* Action (:data:`ACTION_DIM` = 20): absolute joint position targets [rad] for the PD servos, held one control
  step, in joint order.
* Sources (:data:`TASKS`): the LeRobot task strings; only :data:`ACTION_SOURCES` carry actions.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np

FPS = 50
DT = 1.0 / FPS

SIDES = ("left", "right")
LEG_ACTUATED = ("hip_roll", "hip_yaw", "hip_pitch", "knee", "toe_pitch", "toe_roll")
ARM_JOINTS = ("shoulder_roll", "shoulder_pitch", "shoulder_yaw", "elbow")

#: The 20 actuated joints in Agility motor-slot order: action, ctrl and observation order.
JOINT_NAMES: tuple[str, ...] = (
    *(f"left_{j}" for j in LEG_ACTUATED),
    *(f"right_{j}" for j in LEG_ACTUATED),
    *(f"left_{j}" for j in ARM_JOINTS),
    *(f"right_{j}" for j in ARM_JOINTS),
)
ACTION_DIM = len(JOINT_NAMES)
#: The leg joints' slots of an action (both legs, left first); the arms' follow
LEG_SLOTS = slice(0, 2 * len(LEG_ACTUATED))

#: Slices of the observation, by name (module docstring for units and frames).
OBS_FIELDS: dict[str, slice] = {
    "command": slice(0, 3),
    "gyro": slice(3, 6),
    "gravity": slice(6, 9),
    "joint_pos": slice(9, 9 + ACTION_DIM),
    "joint_vel": slice(9 + ACTION_DIM, 9 + 2 * ACTION_DIM),
}
OBS_DIM = OBS_FIELDS["joint_vel"].stop

OBS_NAMES: list[str] = (
    ["cmd_vx", "cmd_vy", "cmd_yaw_rate"]
    + [f"base_ang_vel_{a}" for a in "xyz"]
    + [f"proj_gravity_{a}" for a in "xyz"]
    + [f"pos_{j}" for j in JOINT_NAMES]
    + [f"vel_{j}" for j in JOINT_NAMES]
)
ACTION_NAMES: list[str] = [f"target_{j}" for j in JOINT_NAMES]
JOINT_ORDER_HASH = "sha256:" + hashlib.sha256(json.dumps(list(JOINT_NAMES)).encode()).hexdigest()

#: Source labels = LeRobot task strings; ``task_index`` is the position here, the same in every kit dataset.
TASKS: tuple[str, ...] = ("teacher", "model_based", "mocap", "synthetic", "video")
#: Only these sources may carry actions (``has_action`` true).
ACTION_SOURCES: tuple[str, ...] = ("teacher",)


def joint(name: str) -> int:
    """Index of an actuated joint in the action and in the observation's joint fields."""
    try:
        return JOINT_NAMES.index(name)
    except ValueError:
        raise KeyError(f"no actuated joint {name!r}; the joints are {JOINT_NAMES}") from None


def field(obs: np.ndarray, name: str) -> np.ndarray:
    """The named field of one or many observations (..., 49) -> (..., width), a view."""
    return np.asarray(obs)[..., OBS_FIELDS[name]]


# --- left-right mirror symmetry --------------------------------------------------------------------------------
# The robot is its own mirror image in the sagittal plane (y = 0): every right joint is its left twin's mirror,
# with the opposite sign (the axes are mirrored, so the stand keyframe has q_right = -q_left for all 20 joints).
# Mirroring a state or an action therefore swaps the twins and negates both; commands, gyro and gravity map as a
# vector (vx, vy, ·) -> (vx, -vy, ·) and a rotation rate (wx, wy, wz) -> (-wx, wy, -wz) do.
# ``tests/test_layout.py`` checks it on the compiled model and in the physics.
_TWIN = [JOINT_NAMES.index(j.replace("left_", "right_") if j.startswith("left_") else j.replace("right_", "left_"))
         for j in JOINT_NAMES]
_JOINT_SLOTS = (OBS_FIELDS["joint_pos"].start, OBS_FIELDS["joint_vel"].start)
#: ``mirror_obs(o) = o[..., OBS_MIRROR_INDEX] * OBS_MIRROR_SIGN``; ``mirror_action(a) = -a[..., ACTION_MIRROR_INDEX]``
ACTION_MIRROR_INDEX = np.array(_TWIN)
OBS_MIRROR_INDEX = np.concatenate([np.arange(9), *(s0 + ACTION_MIRROR_INDEX for s0 in _JOINT_SLOTS)])
OBS_MIRROR_SIGN = np.concatenate([[1, -1, -1], [-1, 1, -1], [1, -1, 1], -np.ones(2 * ACTION_DIM)]).astype(np.float32)


def mirror_obs(obs):
    """The left-right mirror image of observations (..., 49): numpy arrays or torch tensors."""
    sign = OBS_MIRROR_SIGN if isinstance(obs, np.ndarray) else obs.new_tensor(OBS_MIRROR_SIGN)
    return obs[..., OBS_MIRROR_INDEX] * sign


def mirror_action(action):
    """The left-right mirror image of actions (..., 20) [rad]: the twins swapped and negated."""
    return -action[..., ACTION_MIRROR_INDEX]


def make_observation(command, gyro, gravity, joint_pos, joint_vel) -> np.ndarray:
    """Pack the observation from its fields; every argument may carry leading batch/time dims. float32 (..., 49)."""
    return np.concatenate([np.asarray(a, np.float64) for a in (command, gyro, gravity, joint_pos, joint_vel)],
                          axis=-1).astype(np.float32)
