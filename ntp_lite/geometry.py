"""Rotations and quaternions, shared by the env, the teacher, motion sources and retargeting (numpy, vectorised).

Conventions: MuJoCo and the observation use quaternions (w, x, y, z); Pinocchio uses (x, y, z, w). Rotation
matrices map body to world coordinates. Every function takes leading batch dimensions.
"""

from __future__ import annotations

import numpy as np


def rx(a):
    """(...,) angles [rad] -> (..., 3, 3) rotations about x."""
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(c), np.zeros_like(c)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def ry(a):
    """(...,) angles [rad] -> (..., 3, 3) rotations about y."""
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(c), np.zeros_like(c)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rz(a):
    """(...,) angles [rad] -> (..., 3, 3) rotations about z."""
    c, s = np.cos(a), np.sin(a)
    if np.ndim(a) == 0:  # one angle (the teacher, every tick): the same numbers without the stacking
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    o, z = np.ones_like(c), np.zeros_like(c)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def quat_wxyz_to_mat(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z), normalised here -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rodrigues(aa: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle vectors -> (..., 3, 3) rotation matrices."""
    aa = np.asarray(aa, float)
    th = np.linalg.norm(aa, axis=-1, keepdims=True)
    k = aa / np.maximum(th, 1e-12)
    kx, ky, kz = np.moveaxis(k, -1, 0)
    z = np.zeros_like(kx)
    K = np.stack([np.stack([z, -kz, ky], -1), np.stack([kz, z, -kx], -1), np.stack([-ky, kx, z], -1)], -2)
    th = th[..., None]
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)


def quat_xyzw_to_mat(q):
    """(T, 4) unit quaternions (x, y, z, w), Pinocchio's order, to rotation matrices (T, 3, 3)."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_xyzw_to_wxyz(q):
    """Pinocchio's (x, y, z, w) -> MuJoCo's (w, x, y, z)."""
    return np.concatenate([q[..., 3:4], q[..., 0:3]], -1)


def projected_gravity(quat_wxyz: np.ndarray) -> np.ndarray:
    """R_baseᵀ·(0, 0, -1) for a base quaternion (w, x, y, z); shape (..., 4) -> (..., 3)."""
    w, x, y, z = _components(quat_wxyz)
    # third row of R (R[2, :]) negated: R^T e_z = R[2, :]
    row = [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]
    return -(np.array(row) if isinstance(w, float) else np.stack(row, axis=-1))


def yaw_of(quat_wxyz: np.ndarray) -> np.ndarray:
    """Heading (yaw) of a quaternion (w, x, y, z) [rad]."""
    w, x, y, z = _components(quat_wxyz)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _components(quat_wxyz):
    """w, x, y, z of (..., 4) quaternions; Python floats for a single one (the env and the teacher, every step),
    which give the same IEEE double arithmetic as numpy at a fraction of the per-call cost."""
    q = np.asarray(quat_wxyz, float)
    return q.tolist() if q.ndim == 1 else np.moveaxis(q, -1, 0)
