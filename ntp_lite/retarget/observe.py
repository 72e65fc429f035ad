"""What a retargeted trajectory looks like to the student (observations) and to a person (rendering)."""

from __future__ import annotations

import numpy as np

from ntp_lite.geometry import projected_gravity, quat_wxyz_to_mat, quat_xyzw_to_wxyz, yaw_of
from ntp_lite.retarget.solver import Retargeter
from ntp_lite.retarget.targets import RetargetError


# ---------------------------------------------------------------------------------------------------------------
# Observations
def observations(rt: Retargeter, Q: np.ndarray, V: np.ndarray, window_s: float = 1.0) -> np.ndarray:
    """(T, 49) observation (``ntp_lite.layout``)s of a retargeted trajectory.

    command: base velocity in the heading frame (vx, vy) and yaw rate, averaged over a centred window of
    ``window_s`` (about one stride); gyro: base angular velocity (base frame, = the angular part of the twist);
    projected gravity R_base^T (0, 0, -1); joint positions and velocities (motor-slot order).
    """
    from ntp_lite.layout import make_observation

    quat = quat_xyzw_to_wxyz(Q[:, 3:7])
    R = quat_wxyz_to_mat(quat)
    v_world = np.einsum("tij,tj->ti", R, V[:, 0:3])
    yaw = np.unwrap(yaw_of(quat))
    c, s = np.cos(yaw), np.sin(yaw)
    vx = c * v_world[:, 0] + s * v_world[:, 1]
    vy = -s * v_world[:, 0] + c * v_world[:, 1]
    yaw_rate = np.gradient(yaw) * rt.cfg.fps
    from scipy.ndimage import uniform_filter1d

    n = max(1, int(round(window_s * rt.cfg.fps)))
    cmd = uniform_filter1d(np.stack([vx, vy, yaw_rate], -1), n, axis=0, mode="nearest")
    return make_observation(cmd, V[:, 3:6], projected_gravity(quat), Q[:, rt.act_q], V[:, 6:])


# ---------------------------------------------------------------------------------------------------------------
# Rendering
def mujoco_qpos(q: np.ndarray) -> np.ndarray:
    """(T, nq) MuJoCo qpos of a retargeted trajectory (:attr:`RetargetResult.q`, Pinocchio order; same joint
    order, base quaternion reordered to w, x, y, z)."""
    from ntp_lite.pinocchio_io import pinocchio_to_mujoco_q

    return pinocchio_to_mujoco_q(np.asarray(q, float))


def render_trajectory(
    model,
    qpos_seq: np.ndarray,
    fps: float = 50.0,
    video_fps: float = 25.0,
    seconds: float | None = 2.0,
    width: int = 160,
    height: int = 120,
    camera: str = "track",
) -> np.ndarray:
    """Frames (N, height, width, 3) uint8 of the robot posed at MuJoCo configurations ``qpos_seq`` (T, nq)
    sampled at ``fps``: kinematics only (``mj_forward``, no physics), every ``fps / video_fps``-th frame, the
    first ``seconds`` (None = all). Uses the model's ``camera`` if it has one, else a free camera following the
    base. Needs an OpenGL backend (set ``MUJOCO_GL=egl`` headless before importing mujoco)."""
    import mujoco

    qpos_seq = np.asarray(qpos_seq, float)
    if qpos_seq.ndim != 2 or qpos_seq.shape[1] != model.nq:
        raise RetargetError(f"render_trajectory: qpos_seq shape {qpos_seq.shape}; expected (T, {model.nq})")
    step = max(1, int(round(fps / video_fps)))
    n = len(qpos_seq) if seconds is None else min(len(qpos_seq), int(round(seconds * fps)))
    data = mujoco.MjData(model)
    has_cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) >= 0
    cam = None
    if not has_cam:
        cam = mujoco.MjvCamera()
        cam.distance, cam.elevation, cam.azimuth = 3.0, -15.0, 120.0
    frames = []
    with mujoco.Renderer(model, height, width) as r:
        for t in range(0, n, step):
            data.qpos[:] = qpos_seq[t]
            mujoco.mj_forward(model, data)
            if has_cam:
                r.update_scene(data, camera=camera)
            else:
                cam.lookat[:] = data.qpos[:3]
                r.update_scene(data, camera=cam)
            frames.append(r.render().copy())
    return np.array(frames, np.uint8)


