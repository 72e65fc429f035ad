"""Load the exported MJCF in Pinocchio, with the two fixes the kit relies on.

* Position limits: Pinocchio 4.1 stores ``range - ref`` for hinges with ``ref != 0`` while its FK uses the
  unshifted coordinate, so :func:`load_pinocchio` overwrites every limited joint's limits with ``jnt_range``.
* Base quaternion: MuJoCo ``qpos[3:7]`` is (w, x, y, z), Pinocchio ``q[3:7]`` is (x, y, z, w);
  :func:`mujoco_to_pinocchio_q` / :func:`pinocchio_to_mujoco_q` reorder it (the joint order is the same).
* Base velocity: MuJoCo ``qvel[0:3]`` is world-frame linear velocity, Pinocchio ``v[0:3]`` is body-frame;
  :func:`mujoco_to_pinocchio_v` rotates it.

Pinocchio drops MuJoCo's joint equalities: whoever uses the Pinocchio model must impose the tarsus coupling
``q_tarsus = c0 - q_knee`` (``ntp_lite.robot.TARSUS_C0``, negated on the right) itself.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from ntp_lite.config import NtpLiteError


class PinocchioLoadError(NtpLiteError, RuntimeError):
    """The MJCF could not be loaded in Pinocchio, or the result does not match MuJoCo's model of it."""


def load_pinocchio(xml_path: str | Path):
    """``pin.buildModelFromMJCF(xml_path)`` with position limits taken from MuJoCo's ``jnt_range``.

    Returns a ``pinocchio.Model`` whose joint order equals MuJoCo's (free joint first). Raises
    ``PinocchioLoadError`` naming the file if the two parsers disagree on the joints.
    """
    import pinocchio as pin

    xml_path = Path(xml_path)
    if not xml_path.is_file():
        raise PinocchioLoadError(f"{xml_path}: no such MJCF file")
    model = pin.buildModelFromMJCF(str(xml_path))
    mj = mujoco.MjModel.from_xml_path(str(xml_path))
    if (model.nq, model.nv) != (mj.nq, mj.nv):
        raise PinocchioLoadError(f"{xml_path}: Pinocchio nq/nv {model.nq}/{model.nv} "
                                 f"!= MuJoCo {mj.nq}/{mj.nv}")
    lower, upper = model.lowerPositionLimit.copy(), model.upperPositionLimit.copy()
    for j in range(mj.njnt):
        if int(mj.jnt_type[j]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
            continue
        name = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_JOINT, j)
        if not model.existJointName(name):
            raise PinocchioLoadError(f"{xml_path}: joint {name!r} is missing from the Pinocchio model")
        pj = model.getJointId(name)
        iq = model.idx_qs[pj]
        if iq != mj.jnt_qposadr[j]:
            raise PinocchioLoadError(f"{xml_path}: joint {name!r} at q index {iq} in Pinocchio, "
                                     f"{mj.jnt_qposadr[j]} in MuJoCo")
        if mj.jnt_limited[j]:
            lower[iq], upper[iq] = mj.jnt_range[j]
        else:
            lower[iq], upper[iq] = -np.inf, np.inf
    model.lowerPositionLimit, model.upperPositionLimit = lower, upper
    return model


def mujoco_to_pinocchio_q(qpos: np.ndarray) -> np.ndarray:
    """MuJoCo qpos (..., nq) with a free base -> Pinocchio q: quaternion (w, x, y, z) -> (x, y, z, w)."""
    q = np.array(qpos, dtype=float, copy=True)
    q[..., 3:7] = q[..., [4, 5, 6, 3]]
    return q


def pinocchio_to_mujoco_q(q: np.ndarray) -> np.ndarray:
    """Inverse of :func:`mujoco_to_pinocchio_q`: quaternion (x, y, z, w) -> (w, x, y, z)."""
    qpos = np.array(q, dtype=float, copy=True)
    qpos[..., 3:7] = qpos[..., [6, 3, 4, 5]]
    return qpos


def mujoco_to_pinocchio_v(qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """MuJoCo qvel (nv,) -> Pinocchio v: base linear velocity into the base frame (v[0:3] = Rᵀ·qvel[0:3])."""
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, np.asarray(qpos[3:7], float))
    v = np.array(qvel, dtype=float, copy=True)
    v[0:3] = rot.reshape(3, 3).T @ v[0:3]
    return v


def fk_parity(xml_path: str | Path, n: int = 20, seed: int = 0) -> dict:
    """Compare MuJoCo and Pinocchio on ``n`` random configurations of the model at ``xml_path``.

    Each configuration has a random base position (|x|, |y| <= 1 m, z in [0.5, 1.5] m), a uniformly random
    base orientation and joint values uniform in their ranges, with both tarsus joints set to the coupled
    value ``c0 - knee``. Returns the largest site-position and CoM differences [m] and the mass error [kg].
    """
    import pinocchio as pin

    from ntp_lite.robot import FOOT_SITES, HAND_SITES, SIDES, TARSUS_C0

    mj = mujoco.MjModel.from_xml_path(str(xml_path))
    md = mujoco.MjData(mj)
    pm = load_pinocchio(xml_path)
    pd = pm.createData()
    sites = FOOT_SITES + HAND_SITES
    site_ids = [mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, s) for s in sites]
    frame_ids = [pm.getFrameId(s) for s in sites]
    rng = np.random.default_rng(seed)
    err_site = err_com = 0.0
    for _ in range(n):
        md.qpos[:] = random_qpos(mj, rng)
        for side, sign in zip(SIDES, (1.0, -1.0), strict=True):
            kn = mj.jnt_qposadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, f"{side}_knee")]
            ta = mj.jnt_qposadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, f"{side}_tarsus")]
            md.qpos[ta] = sign * TARSUS_C0 - md.qpos[kn]
        mujoco.mj_kinematics(mj, md)
        mujoco.mj_comPos(mj, md)
        q = mujoco_to_pinocchio_q(md.qpos)
        pin.framesForwardKinematics(pm, pd, q)
        com = pin.centerOfMass(pm, pd, q)
        for si, fi in zip(site_ids, frame_ids, strict=True):
            err_site = max(err_site, float(np.abs(md.site_xpos[si] - pd.oMf[fi].translation).max()))
        err_com = max(err_com, float(np.abs(md.subtree_com[0] - com).max()))
    mass_mj = float(mj.body_subtreemass[0])
    mass_pin = float(sum(inertia.mass for inertia in pm.inertias))
    return {"configurations": n, "max_site_error_m": err_site, "max_com_error_m": err_com,
            "mass_mujoco_kg": mass_mj, "mass_pinocchio_kg": mass_pin,
            "mass_error_kg": abs(mass_mj - mass_pin)}


def random_qpos(model: mujoco.MjModel, rng: np.random.Generator) -> np.ndarray:
    """A random qpos: free base at a random pose, every limited hinge uniform in its range (others ±pi)."""
    qpos = model.qpos0.copy()
    for j in range(model.njnt):
        a = model.jnt_qposadr[j]
        if int(model.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_FREE):
            qpos[a:a + 3] = rng.uniform([-1.0, -1.0, 0.5], [1.0, 1.0, 1.5])
            quat = rng.normal(size=4)
            qpos[a + 3:a + 7] = quat / np.linalg.norm(quat)
        elif int(model.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_HINGE):
            lo, hi = model.jnt_range[j] if model.jnt_limited[j] else (-np.pi, np.pi)
            qpos[a] = rng.uniform(lo, hi)
    return qpos
