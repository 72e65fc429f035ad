"""The retargeting solver: per-frame IK and the whole-trajectory optimisation over scaled targets (``targets``),
with batched forward kinematics and the numerics in ``numerics``."""

from __future__ import annotations

import dataclasses
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ntp_lite.config import ConfigError, Presets, param
from ntp_lite.geometry import quat_xyzw_to_mat, rz
from ntp_lite.layout import ACTION_DIM
from ntp_lite.motion import MotionClip
from ntp_lite.retarget.numerics import (
    block_tridiag_solve,
    limit_blas_threads,
    log3_many,
    robust_rho,
    robust_weights,
    skew_many,
)
from ntp_lite.retarget.targets import (
    ARM_POINTS,
    FOOT_CORNERS,
    LEG_POINTS,
    TRACKED,
    VELOCITY_LIMITS,
    RetargetError,
    Targets,
    fill_invalid,
    scale_targets,
    time_scale_clip,
)
from ntp_lite.robot import ACTUATED_JOINTS, TARSUS_C0, RobotConfig, export_xml


@dataclass(frozen=True)
class RetargetConfig(Presets):
    """Weights and solver settings (kit choices). Weights multiply squared residuals.

    w_points: weights of the 10 :data:`TRACKED` points; w_torso_yaw / w_torso_tilt: torso heading and upright;
    w_foot_yaw: foot heading from heel -> toe; w_foot_flat: stance foot flat; w_foot_swing: swing-foot roll/pitch
    (towards flat); w_stance_height: stance sole on the ground; w_slip: stance-foot xy change between frames;
    w_penetration: sole corners below z = 0; lam_q: joint posture; lam_v: joint velocity; lam_a: qdot
    change / dt; w_integration: trapezoidal integration residual; w_limits / limit_margin [rad] / vel_margin
    [rad/s]: hinge penalties inside the bounds; ik_iters: per-frame damped-least-squares iterations (all frames
    at once, from the nominal pose); ik_damping; traj_iters: Levenberg-Marquardt iterations of the trajectory
    optimisation, which stops early when the cost falls by less than the fraction traj_rtol; robust_loss
    ("huber" / "cauchy") with robust_m [m] the scale on the point errors (0 = plain least squares);
    video_robust_m / video_lam_a / video_fix_swaps: the same for clips whose source is ``video`` (robust loss,
    stronger qdot smoothing, left/right label repair); max_root_speed [m/s]: slow clips down whose scaled pelvis
    speed is higher (0 = off, time is not rescaled, as in the paper); mocap_max_error_m: MoCap filter (mean
    keypoint error); video_max_error_m / video_max_cost: video filter caps (normalised cost).
    """

    fps: float = param(50.0, choices=(50.0,))  # the dataset rate [Hz]
    w_points: tuple[float, ...] = param((50.0, 50.0, 100.0, 100.0, 2.0, 2.0, 5.0, 5.0, 5.0, 5.0), ge=0,
                                        length=len(TRACKED))
    w_torso_yaw: float = 20.0
    w_torso_tilt: float = 5.0
    w_foot_yaw: float = 20.0
    w_foot_flat: float = 20.0
    w_foot_swing: float = 1.0
    w_stance_height: float = 20.0
    # the stance contact terms are hard in effect: the slip rows charge the foot's frame-to-frame motion, so a slide D
    # spread over n frames costs only w_slip·D²/n, and a weight near the point weights (the kit's first, 200 and 100)
    # let the solver slide the stance foot at toe-off and sink it rather than miss a hip or ankle target
    w_slip: float = 2e5
    w_penetration: float = 1e5
    lam_q: float = 0.02
    lam_v: float = 0.01
    lam_a: float = 1e-5
    w_integration: float = 1e6
    w_limits: float = 1e4
    limit_margin: float = 0.02
    vel_margin: float = 0.3
    ik_iters: int = param(3, ge=1, integer=True)
    ik_damping: float = 1e-2
    traj_iters: int = 5
    traj_rtol: float = param(0.01, gt=0, lt=1)
    robust_loss: str = param("huber", choices=("huber", "cauchy"))
    robust_m: float = 0.0
    video_robust_m: float = 0.04
    video_lam_a: float = 1e-3
    video_fix_swaps: bool = True
    max_root_speed: float = 0.0
    mocap_max_error_m: float = 0.05
    video_max_error_m: float = 0.10
    video_max_cost: float = 0.7
    single_thread_blas: bool = True
    robot: RobotConfig = dataclasses.field(default_factory=RobotConfig)

    def _cross_checks(self):
        for f in dataclasses.fields(self):  # every weight, margin and cap is >= 0
            v = getattr(self, f.name)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and v < 0:
                raise ConfigError(f"RetargetConfig.{f.name}: expected >= 0, got {v!r}")

    @classmethod
    def paper(cls) -> RetargetConfig:
        return cls(traj_iters=12, traj_rtol=1e-4)


# ---------------------------------------------------------------------------------------------------------------
@dataclass
class RetargetResult:
    """A retargeted clip. q (T, 29) Pinocchio configurations (tarsus expanded); qd (T, 26) reduced velocities
    (base twist in the base frame, then the 20 actuated joints); points (T, 10, 3) robot points; metrics."""

    q: np.ndarray
    qd: np.ndarray
    points: np.ndarray
    targets: Targets
    metrics: dict
    q_ik: np.ndarray | None = None


class _BatchFK:
    """Forward kinematics and world-aligned frame Jacobians of many configurations at once, in numpy.

    Reproduces Pinocchio's ``framesForwardKinematics`` / ``getFrameJacobian(LOCAL_WORLD_ALIGNED)`` for a tree of
    one free flyer (joint 1) and revolute joints (checked against Pinocchio in ``tests/test_retarget.py``).
    Reading placements out of Pinocchio costs microseconds per SE3 object in Python; this costs microseconds
    per joint for a whole clip."""

    def __init__(self, model, data, q_ref: np.ndarray, frames: list[int]):
        import pinocchio as pin

        m = model
        if m.joints[1].shortname() != "JointModelFreeFlyer":
            raise RetargetError(f"batch FK expects joint 1 to be a free flyer, got {m.joints[1].shortname()}")
        self.nj, self.nv = m.njoints, m.nv
        self.parents = np.array(m.parents)
        self.pl_R = np.array([m.jointPlacements[j].rotation for j in range(m.njoints)])
        self.pl_p = np.array([m.jointPlacements[j].translation for j in range(m.njoints)])
        self.iq = np.array(m.idx_qs)
        self.iv = np.array(m.idx_vs)
        pin.computeJointJacobians(m, data, q_ref)
        self.axis = np.zeros((m.njoints, 3))
        for j in range(2, m.njoints):
            if m.nvs[j] != 1:
                raise RetargetError(f"batch FK expects revolute joints, joint {m.names[j]!r} has nv {m.nvs[j]}")
            a = data.oMi[j].rotation.T @ data.J[3:, m.idx_vs[j]]
            self.axis[j] = a / np.linalg.norm(a)
        K = skew_many(self.axis)
        self.K, self.K2 = K, K @ K
        depth = np.zeros(m.njoints, int)
        for j in range(2, m.njoints):
            depth[j] = depth[m.parents[j]] + 1
        self.levels = [np.flatnonzero(depth == d) for d in range(1, depth.max() + 1)]
        self.frames = list(frames)
        self.f_joint = np.array([m.frames[f].parentJoint for f in frames])
        self.f_R = np.array([m.frames[f].placement.rotation for f in frames])
        self.f_p = np.array([m.frames[f].placement.translation for f in frames])
        # per frame: the revolute joints on its support path (padded to the longest path; padding is masked)
        sup = [[k for k in m.supports[int(j)] if k >= 2] for j in self.f_joint]
        S = max(len(s) for s in sup)
        self.sup = np.array([s + [s[-1] if s else 2] * (S - len(s)) for s in sup])
        self.sup_mask = np.array([[1.0] * len(s) + [0.0] * (S - len(s)) for s in sup])
        self.sup_v = np.where(self.sup_mask > 0, self.iv[self.sup], m.nv)  # padding -> a dummy column nv

    def __call__(self, Q: np.ndarray, jac: bool = True):
        """Frame positions (T, F, 3), rotations (T, F, 3, 3), and with ``jac`` Jacobians (T, F, 6, nv)."""
        T = len(Q)
        oR = np.empty((T, self.nj, 3, 3))
        op = np.empty((T, self.nj, 3))
        Rb = quat_xyzw_to_mat(Q[:, 3:7])
        oR[:, 1] = self.pl_R[1] @ Rb
        op[:, 1] = self.pl_p[1] + Q[:, 0:3] @ self.pl_R[1].T
        for js in self.levels:  # all joints of one tree depth at once
            Rp = oR[:, self.parents[js]]
            th = Q[:, self.iq[js]][..., None, None]
            Rq = np.eye(3) + np.sin(th) * self.K[js] + (1 - np.cos(th)) * self.K2[js]
            op[:, js] = op[:, self.parents[js]] + (Rp @ self.pl_p[js][..., None])[..., 0]
            oR[:, js] = (Rp @ self.pl_R[js]) @ Rq
        Rj = oR[:, self.f_joint]
        P = op[:, self.f_joint] + np.einsum("tfij,fj->tfi", Rj, self.f_p)
        R = Rj @ self.f_R
        if not jac:
            return P, R, None
        F = len(self.frames)
        Jt = np.zeros((T, F, self.nv + 1, 6))  # transposed, with a dummy column for the padding
        A = np.einsum("tkij,kj->tki", oR, self.axis)[:, self.sup]  # world joint axes (T, F, S, 3)
        fi = np.arange(F)[:, None]
        Jt[:, fi, self.sup_v, :3] = np.cross(A, P[:, :, None, :] - op[:, self.sup])
        Jt[:, fi, self.sup_v, 3:] = A
        J = Jt[:, :, : self.nv].transpose(0, 1, 3, 2)
        # free flyer: v_p = R_b v + (R_b w) x (p - p_b)
        Rb = oR[:, 1]
        J[:, :, :3, 0:3] = Rb[:, None]
        J[:, :, :3, 3:6] = -skew_many(P - op[:, 1, None]) @ Rb[:, None]
        J[:, :, 3:, 3:6] = Rb[:, None]
        return P, R, J


class Retargeter:
    """Pinocchio model of the robot in reduced coordinates, the per-frame IK and the trajectory optimisation.

    All residuals and Jacobians are assembled for the whole clip at once in numpy: the only per-frame Python is
    one loop that reads Pinocchio's frame placements and Jacobians (:meth:`kinematics`)."""

    NV = 26
    NX = 52

    def __init__(self, cfg: RetargetConfig | None = None, xml_path: str | Path | None = None):
        import mujoco
        import pinocchio as pin

        from ntp_lite.pinocchio_io import load_pinocchio

        self.cfg = cfg or RetargetConfig.default()
        if self.cfg.single_thread_blas:
            limit_blas_threads(1)
        if xml_path is None:
            with tempfile.TemporaryDirectory() as d:
                xml_path = export_xml(Path(d) / "digit.xml", self.cfg.robot)
                self.model = load_pinocchio(xml_path)
                mj = mujoco.MjModel.from_xml_path(str(xml_path))
        else:
            self.model = load_pinocchio(xml_path)
            mj = mujoco.MjModel.from_xml_path(str(xml_path))
        self.pin = pin
        self.data = self.model.createData()
        m = self.model
        self.act_q = np.array([m.idx_qs[m.getJointId(n)] for n in ACTUATED_JOINTS])
        self.act_v = np.array([m.idx_vs[m.getJointId(n)] for n in ACTUATED_JOINTS])
        self.knee_q = np.array([m.idx_qs[m.getJointId(f"{s}_knee")] for s in ("left", "right")])
        self.tars_q = np.array([m.idx_qs[m.getJointId(f"{s}_tarsus")] for s in ("left", "right")])
        self.tars_v = np.array([m.idx_vs[m.getJointId(f"{s}_tarsus")] for s in ("left", "right")])
        self.knee_red = np.array([6 + ACTUATED_JOINTS.index(f"{s}_knee") for s in ("left", "right")])
        self.c0 = np.array([TARSUS_C0, -TARSUS_C0])
        self.red_cols = np.r_[np.arange(6), self.act_v]
        lo, hi = m.lowerPositionLimit[self.act_q].copy(), m.upperPositionLimit[self.act_q].copy()
        for i, s in enumerate(("left", "right")):  # effective knee range through tarsus = c0 - knee
            k = ACTUATED_JOINTS.index(f"{s}_knee")
            tl, th = m.lowerPositionLimit[self.tars_q[i]], m.upperPositionLimit[self.tars_q[i]]
            lo[k], hi[k] = max(lo[k], self.c0[i] - th), min(hi[k], self.c0[i] - tl)
        self.q_lo, self.q_hi = lo, hi
        self.v_max = np.array([VELOCITY_LIMITS[n.split("_", 1)[1]] for n in ACTUATED_JOINTS])
        key = mj.key("stand")
        from ntp_lite.pinocchio_io import mujoco_to_pinocchio_q

        self.q_stand = mujoco_to_pinocchio_q(np.array(key.qpos))
        self.q_nom = self.q_stand[self.act_q].copy()
        fid = m.getFrameId
        self.point_frames = [
            fid(n, pin.FrameType.JOINT) if n != "left_hand" and n != "right_hand" else fid(n)
            for n, _ in TRACKED
        ]
        self.torso_frame = fid("torso", pin.FrameType.BODY)
        self.foot_frames = [fid(f"{s}_foot", pin.FrameType.BODY) for s in ("left", "right")]
        self.mid_frames = [fid(f"{s}_foot_mid") for s in ("left", "right")]
        # frames read per configuration: 10 tracked points, torso, feet (rotations too); foot-mid sites are
        # derived from the foot frames (same body)
        self.frames = list(self.point_frames) + [self.torso_frame] + list(self.foot_frames)
        pin.framesForwardKinematics(m, self.data, self.q_stand)
        self.mid_offset = np.array(
            [
                self.data.oMf[f].rotation.T @ (self.data.oMf[g].translation - self.data.oMf[f].translation)
                for f, g in zip(self.foot_frames, self.mid_frames, strict=True)
            ]
        )
        self.w_pts = np.sqrt(np.asarray(self.cfg.w_points))
        self._fk = _BatchFK(m, self.data, self.q_stand, self.frames)

    # -- coordinates -----------------------------------------------------------------------------------------
    def expand(self, q: np.ndarray) -> np.ndarray:
        """Impose tarsus = c0 - knee (left; negated c0 on the right) on configuration(s) ``q`` (..., nq), in
        place."""
        q[..., self.tars_q] = self.c0 - q[..., self.knee_q]
        return q

    def integrate(self, q: np.ndarray, dx: np.ndarray) -> np.ndarray:
        """q (+) dx for a reduced tangent dx (26,): base via the free-flyer exponential, joints additive."""
        v = np.zeros(self.model.nv)
        v[self.red_cols] = dx
        v[self.tars_v] = -dx[self.knee_red]
        out = self.pin.integrate(self.model, q, v)
        return self.expand(out)

    def integrate_many(self, Q: np.ndarray, DX: np.ndarray) -> np.ndarray:
        """Row-wise :meth:`integrate` of (T, nq) configurations by (T, 26) reduced tangents."""
        out = Q.copy()
        out[:, self.act_q] += DX[:, 6:]
        integ, model = self.pin.integrate, self.model
        nv = np.zeros(model.nv)
        for t in range(len(Q)):  # free-flyer exponential of the base (the joints are additive)
            nv[:6] = DX[t, :6]
            out[t, :7] = integ(model, Q[t], nv)[:7]
        return self.expand(out)

    def difference(self, q0, q1) -> np.ndarray:
        """Reduced tangent (26,) with q0 (+) d = q1."""
        return self.pin.difference(self.model, q0, q1)[self.red_cols]

    def clamp(self, Q: np.ndarray) -> np.ndarray:
        """Clip the actuated joints of (T, nq) configurations to the bounds (in place) and expand the tarsus."""
        Q[..., self.act_q] = np.clip(Q[..., self.act_q], self.q_lo, self.q_hi)
        return self.expand(Q)

    # -- kinematics of a whole trajectory -------------------------------------------------------------------------
    def kinematics(self, Q: np.ndarray, jac: bool = True):
        """Positions P (T, 13, 3) of :attr:`frames`, their rotations R (T, 13, 3, 3), and, with ``jac``,
        world-aligned Jacobians (T, 13, 6, 26) w.r.t. the reduced tangent (knee column includes -d/d tarsus).
        Batched numpy FK (:class:`_BatchFK`), equal to Pinocchio's to rounding."""
        P, R, J = self._fk(Q, jac)
        Jr = None
        if jac:
            Jr = J[..., self.red_cols]
            Jr[..., self.knee_red] -= J[..., self.tars_v]
        return P, R[:, 10:], Jr

    def kinematics_pinocchio(self, Q: np.ndarray, jac: bool = True):
        """:meth:`kinematics` computed frame by frame with Pinocchio (the reference for the batched FK)."""
        pin, m, d = self.pin, self.model, self.data
        T, F = len(Q), len(self.frames)
        P, R = np.empty((T, F, 3)), np.empty((T, F, 3, 3))
        J = np.empty((T, F, 6, m.nv))
        for t in range(T):
            pin.computeJointJacobians(m, d, Q[t])
            pin.updateFramePlacements(m, d)
            for i, f in enumerate(self.frames):
                P[t, i], R[t, i] = d.oMf[f].translation, d.oMf[f].rotation
                J[t, i] = pin.getFrameJacobian(m, d, f, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        Jr = J[..., self.red_cols]
        Jr[..., self.knee_red] -= J[..., self.tars_v]
        return P, R[:, 10:], Jr if jac else None

    def _mids(self, P, R, Jr):
        """Foot-mid sites (T, 2, 3) and, with Jacobians, their linear Jacobians (T, 2, 3, 26)."""
        off = np.einsum("tfij,fj->tfi", R[:, 1:], self.mid_offset)
        mids = P[:, 11:13] + off
        if Jr is None:
            return mids, None
        Jf = Jr[:, 11:13]
        return mids, Jf[:, :, :3] - np.einsum("tfij,tfjk->tfik", skew_many(off), Jf[:, :, 3:])

    # -- per-frame residuals (vectorised over frames) -----------------------------------------------------------
    def frame_terms(self, Q, tg: Targets, kin=None, jac: bool = True, robust: float = 0.0, rw=None):
        """Residual rows of every frame that depend on q_t only.

        Returns a dict: ``r`` (T, 89) weighted residuals (tracked points 30, torso orientation 3, feet orientation
        6, stance sole height 2, sole-corner penetration 8, posture 20, position-limit hinges 20), ``J`` (T, 89,
        26) their Jacobians, ``pts`` (T, 10, 3) robot points, ``mids`` / ``Jmid`` the foot-mid sites and their
        Jacobians, ``cost`` (T,) the per-frame cost (Huber/Cauchy on the point errors if ``robust`` > 0 [m])
        and ``rw`` (T, 10) the robust IRLS weights used (``rw`` given: use those instead)."""
        cfg = self.cfg
        P, R, Jr = kin if kin is not None else self.kinematics(Q, jac)
        T = len(Q)
        pts = P[:, :10]
        diff = pts - tg.points[:T]
        wv = tg.point_valid[:T] * self.w_pts
        err = np.linalg.norm(diff, axis=2)
        if rw is None:
            rw = robust_weights(err, robust, cfg.robust_loss)
        w = wv * np.sqrt(rw)
        r_pts = (diff * w[..., None]).reshape(T, 30)
        if robust > 0:
            c_pts = (wv**2 * robust_rho(err, robust, cfg.robust_loss)).sum(1)
        else:
            c_pts = (r_pts**2).sum(1)
        # torso: yaw to the heading, roll/pitch upright; feet: yaw from heel -> toe, flat in stance
        Rz = rz(tg.torso_yaw[:T])
        E_t = np.einsum("tji,tjk->tik", Rz, R[:, 0])
        e_t, JL_t = log3_many(E_t, jac)
        wt = np.sqrt([cfg.w_torso_tilt, cfg.w_torso_tilt, cfg.w_torso_yaw])
        r_tor = wt * e_t
        Ef = np.einsum("tfji,tfjk->tfik", rz(tg.foot_yaw[:T]), R[:, 1:])
        e_f, JL_f = log3_many(Ef.reshape(T * 2, 3, 3), jac)
        stance = tg.contact[:T].astype(float)
        wfl = np.where(stance > 0, np.sqrt(cfg.w_foot_flat), np.sqrt(cfg.w_foot_swing))
        wf = np.stack([wfl, wfl, np.full_like(wfl, np.sqrt(cfg.w_foot_yaw))], -1)  # (T, 2, 3)
        r_feet = wf * e_f.reshape(T, 2, 3)
        mids, Jmid = self._mids(P, R, Jr)
        ws = np.sqrt(cfg.w_stance_height) * stance
        r_st = ws * mids[:, :, 2]
        # sole corners below the ground (hinge)
        off = np.einsum("tfij,cj->tfci", R[:, 1:], FOOT_CORNERS)  # (T, 2, 4, 3)
        cz = P[:, 11:13, None, 2] + off[..., 2]
        pen = cz < 0
        wp = np.sqrt(cfg.w_penetration)
        r_pen = wp * np.where(pen, cz, 0.0)
        qa = Q[:, self.act_q]
        lq, wl = np.sqrt(cfg.lam_q), np.sqrt(cfg.w_limits)
        over = qa - (self.q_hi - cfg.limit_margin)
        under = (self.q_lo + cfg.limit_margin) - qa
        hinge = np.where(over > 0, over, 0.0) - np.where(under > 0, under, 0.0)
        r = np.concatenate(
            [r_pts, r_tor, r_feet.reshape(T, 6), r_st, r_pen.reshape(T, 8), lq * (qa - self.q_nom), wl * hinge],
            axis=1,
        )
        rest = r[:, 30:]
        out = {"r": r, "pts": pts, "mids": mids, "Jmid": Jmid, "rw": rw, "cost": c_pts + (rest**2).sum(1)}
        if not jac:
            return out
        J = np.zeros((T, 89, 26))
        J[:, :30] = (w[..., None, None] * Jr[:, :10, :3]).reshape(T, 30, 26)
        # orientation: d log(E) = Jlog3(E) R^T omega_world
        Jw_t = np.einsum("tji,tjk->tik", R[:, 0], Jr[:, 10, 3:])
        J[:, 30:33] = wt[:, None] * np.einsum("tij,tjk->tik", JL_t, Jw_t)
        Jw_f = np.einsum("tfji,tfjk->tfik", R[:, 1:], Jr[:, 11:13, 3:])
        J[:, 33:39] = (wf[..., None] * np.einsum("tfij,tfjk->tfik", JL_f.reshape(T, 2, 3, 3), Jw_f)).reshape(
            T, 6, 26
        )
        J[:, 39:41] = ws[..., None] * Jmid[:, :, 2]
        # corner z: J_lin_z + a_y * J_ang_x - a_x * J_ang_y  (a = corner - foot origin)
        Jf = Jr[:, 11:13]
        Jc = (
            Jf[:, :, None, 2]
            + off[..., 1, None] * Jf[:, :, None, 3]
            - off[..., 0, None] * Jf[:, :, None, 4]
        )
        J[:, 41:49] = (wp * pen[..., None] * Jc).reshape(T, 8, 26)
        ar = np.arange(20)
        J[:, 49 + ar, 6 + ar] = lq
        J[:, 69 + ar, 6 + ar] = wl * ((over > 0) | (under > 0))
        out["J"] = J
        return out

    # -- per-frame IK (warm start) -----------------------------------------------------------------------
    def initial_q(self, tg: Targets) -> np.ndarray:
        """(T, nq) nominal standing pose under the hip-midpoint target, yawed to the target heading."""
        T = tg.n_frames
        Q = np.repeat(self.q_stand[None], T, 0)
        ok = tg.point_valid[:, 0] & tg.point_valid[:, 1]
        hm = fill_invalid(0.5 * (tg.points[:, 0] + tg.points[:, 1]), ok)
        Q[:, 0:3] = hm + np.array([0.0, 0.0, 0.118])
        yaw = tg.torso_yaw
        Q[:, 3:7] = np.stack([np.zeros(T), np.zeros(T), np.sin(yaw / 2), np.cos(yaw / 2)], -1)  # (x, y, z, w)
        return Q

    def per_frame_ik(self, tg: Targets, Q0: np.ndarray | None = None, iters: int | None = None) -> np.ndarray:
        """(T, 29) damped-least-squares IK of the per-frame terms, all frames at once (each frame's
        Levenberg-Marquardt step is accepted or rejected on its own cost), clamped to the position bounds.
        Starts from ``Q0`` or :meth:`initial_q`."""
        Q = self.clamp(self.initial_q(tg) if Q0 is None else Q0.copy())
        iters = self.cfg.ik_iters if iters is None else iters
        T = len(Q)
        mu = np.full(T, self.cfg.ik_damping)
        ft = self.frame_terms(Q, tg)
        idx = np.arange(26)
        for _ in range(iters):
            J, r = ft["J"], ft["r"]
            H = np.matmul(J.transpose(0, 2, 1), J)
            g = np.einsum("tmi,tm->ti", J, r)
            H[:, idx, idx] += mu[:, None] * (1.0 + H[:, idx, idx])
            dx = -np.linalg.solve(H, g[..., None])[..., 0]
            Qn = self.clamp(self.integrate_many(Q, dx))
            fn = self.frame_terms(Qn, tg)  # linearised at the trial point: reused where it is accepted
            acc = fn["cost"] < ft["cost"]
            mu = np.where(acc, np.maximum(mu / 3, 1e-6), mu * 10)
            if not acc.any():
                break
            Q[acc] = Qn[acc]
            for k, v in fn.items():
                ft[k][acc] = v[acc]
            if np.abs(dx[acc]).max() < 1e-5:
                break
        return Q

    def finite_difference_velocities(self, Q: np.ndarray) -> np.ndarray:
        """(T, 26) central differences of a configuration trajectory (one-sided at the ends)."""
        T, dt = len(Q), 1.0 / self.cfg.fps
        V = np.zeros((T, 26))
        if T < 2:
            return V
        D = np.array([self.difference(Q[t], Q[t + 1]) for t in range(T - 1)]) / dt  # (T-1, 26)
        V[0], V[-1] = D[0], D[-1]
        V[1:-1] = 0.5 * (D[:-1] + D[1:])
        return V

    # -- trajectory optimisation -------------------------------------------------------------------------
    def traj_terms(self, Q, V, tg, jac: bool = True, robust: float = 0.0, rw=None, lam_a: float | None = None):
        """All residual groups of the trajectory problem.

        Frame terms (:meth:`frame_terms`); velocity rows ``rv`` (T, 40) = joint velocity regularisation and
        velocity-limit hinges (diagonal Jacobian ``dv`` (T, 40) on the joint-velocity columns); coupling rows
        ``rc`` (T-1, 56) between frames t and t+1 = smoothness of qdot 26, trapezoidal integration 26, stance
        foot slip 4, with Jacobians ``A0`` / ``A1`` (T-1, 56, 52) w.r.t. x_t / x_t+1 = (dq, dqdot). ``cost``:
        the total objective."""
        cfg, T, dt = self.cfg, len(Q), 1.0 / self.cfg.fps
        ft = self.frame_terms(Q, tg, jac=jac, robust=robust, rw=rw)
        lam_a = cfg.lam_a if lam_a is None else lam_a
        wi, wa, wv = np.sqrt(cfg.w_integration), np.sqrt(lam_a) / dt, np.sqrt(cfg.lam_v)
        wl, wsl = np.sqrt(cfg.w_limits), np.sqrt(cfg.w_slip)
        va = V[:, 6:]
        over = np.abs(va) - (self.v_max - cfg.vel_margin)
        act = over > 0
        rv = np.concatenate([wv * va, wl * np.where(act, over, 0.0)], axis=1)
        n = T - 1
        rc = np.zeros((n, 56))
        if n > 0:
            rc[:, :26] = wa * (V[1:] - V[:-1])
            dq = np.empty((n, 26))
            base = np.empty((n, 2, 6, 6)) if jac else None
            pin, m = self.pin, self.model
            for t in range(n):
                dq[t, :6] = pin.difference(m, Q[t], Q[t + 1])[:6]
                if jac:
                    base[t, 0] = pin.dDifference(m, Q[t], Q[t + 1], pin.ARG0)[:6, :6]
                    base[t, 1] = pin.dDifference(m, Q[t], Q[t + 1], pin.ARG1)[:6, :6]
            dq[:, 6:] = Q[1:, self.act_q] - Q[:-1, self.act_q]
            rc[:, 26:52] = wi * (dq - 0.5 * dt * (V[:-1] + V[1:]))
            both = (tg.contact[:-1] & tg.contact[1:])[:T - 1].astype(float)  # (n, 2)
            mids = ft["mids"]
            rc[:, 52:56] = (wsl * both[..., None] * (mids[1:, :, :2] - mids[:-1, :, :2])).reshape(n, 4)
        out = dict(ft, rv=rv, rc=rc, cost=float(ft["cost"].sum() + (rv**2).sum() + (rc**2).sum()))
        if not jac:
            return out
        dv = np.concatenate([np.full((T, ACTION_DIM), wv), wl * act * np.sign(va)], axis=1)
        A0 = np.zeros((n, 56, 52))
        A1 = np.zeros((n, 56, 52))
        if n > 0:
            ar = np.arange(26)
            A0[:, ar, 26 + ar], A1[:, ar, 26 + ar] = -wa, wa
            ai = 26 + ar
            A0[:, 26:32, :6], A1[:, 26:32, :6] = wi * base[:, 0], wi * base[:, 1]
            A0[:, ai[6:], ar[6:]], A1[:, ai[6:], ar[6:]] = -wi, wi
            A0[:, ai, 26 + ar] = A1[:, ai, 26 + ar] = -0.5 * dt * wi
            Jm = ft["Jmid"][:, :, :2]  # (T, 2, 2, 26)
            s = (wsl * both)[..., None, None]
            A0[:, 52:56, :26] = (-s * Jm[:-1]).reshape(n, 4, 26)
            A1[:, 52:56, :26] = (s * Jm[1:]).reshape(n, 4, 26)
        out.update(dv=dv, A0=A0, A1=A1)
        return out

    def normal_equations(self, tt):
        """Block-tridiagonal Gauss-Newton system of :meth:`traj_terms`: diagonal blocks D (T, 52, 52), upper
        off-diagonal blocks O (T-1, 52, 52), gradient g (T, 52) (H x = g, step = -x)."""
        J, r, A0, A1, rc = tt["J"], tt["r"], tt["A0"], tt["A1"], tt["rc"]
        T = len(r)
        D = np.zeros((T, 52, 52))
        g = np.zeros((T, 52))
        D[:, :26, :26] = np.matmul(J.transpose(0, 2, 1), J)
        g[:, :26] = np.einsum("tmi,tm->ti", J, r)
        iv = 32 + np.arange(20)
        dv, rv = tt["dv"], tt["rv"]
        D[:, iv, iv] += dv[:, :20] ** 2 + dv[:, 20:] ** 2
        g[:, iv] += dv[:, :20] * rv[:, :20] + dv[:, 20:] * rv[:, 20:]
        A0t, A1t = A0.transpose(0, 2, 1), A1.transpose(0, 2, 1)
        D[:-1] += np.matmul(A0t, A0)
        D[1:] += np.matmul(A1t, A1)
        O = np.matmul(A0t, A1)
        g[:-1] += np.einsum("tij,tj->ti", A0t, rc)
        g[1:] += np.einsum("tij,tj->ti", A1t, rc)
        return D, O, g

    def optimize(self, Q: np.ndarray, V: np.ndarray, tg: Targets, iters: int | None = None, video: bool = False):
        """Levenberg-Marquardt over the stacked trajectory (banded Cholesky of the block-tridiagonal normal
        matrix); returns (Q, V, cost history). ``video``: the robust point loss and smoothing of the video
        stream (:attr:`RetargetConfig.video_robust_m`, ``video_lam_a``). Stops when the relative cost
        decrease is below ``traj_rtol``."""
        cfg = self.cfg
        iters = cfg.traj_iters if iters is None else iters
        robust = cfg.video_robust_m if video else cfg.robust_m
        lam_a = cfg.video_lam_a if video else cfg.lam_a
        Q, V = Q.copy(), V.copy()
        tt = self.traj_terms(Q, V, tg, robust=robust, lam_a=lam_a)
        cost = tt["cost"]
        hist = [cost]
        mu = 1e-4
        for _ in range(iters):
            D, O, g = self.normal_equations(tt)
            idx = np.arange(52)
            for _ in range(6):
                Dm = D.copy()
                Dm[:, idx, idx] += mu * (1.0 + D[:, idx, idx]) + 1e-9
                step = -block_tridiag_solve(Dm, O, g)
                Qn = self.clamp(self.integrate_many(Q, step[:, :26]))
                Vn = V + step[:, 26:]
                tn = self.traj_terms(Qn, Vn, tg, robust=robust, lam_a=lam_a)  # linearised at the trial point
                if tn["cost"] < cost:
                    Q, V, tt, cost = Qn, Vn, tn, tn["cost"]
                    mu = max(mu / 3, 1e-7)
                    break
                mu *= 10
            else:
                break
            hist.append(cost)
            if hist[-2] - hist[-1] < cfg.traj_rtol * hist[-2]:
                break
        return Q, V, hist

    # -- whole pipeline ------------------------------------------------------------------------------------------
    def retarget(self, clip: MotionClip, optimize: bool = True) -> RetargetResult:
        """Scale, per-frame IK, trajectory optimisation and metrics for one clip. Video clips (``source ==
        'video'``) get left/right swap repair, the robust point loss and stronger smoothing."""
        cfg = self.cfg
        video = clip.source == "video"
        clip, time_scale = time_scale_clip(clip, cfg.max_root_speed)
        tg = scale_targets(clip, cfg.fps, fix_swaps=video and cfg.video_fix_swaps)
        tg.scales["time_scale"] = time_scale
        Q_ik = self.per_frame_ik(tg)
        V = self.finite_difference_velocities(Q_ik)
        Q, hist = Q_ik, []
        if optimize and cfg.traj_iters > 0:
            Q, V, hist = self.optimize(Q_ik, V, tg, video=video)
        robust = cfg.video_robust_m if video else cfg.robust_m
        tt = self.traj_terms(Q, V, tg, jac=False, robust=robust, lam_a=cfg.video_lam_a if video else cfg.lam_a)
        metrics = self.metrics(Q, V, tg, tt["pts"], tt["mids"], tt["cost"])
        metrics["cost_history"] = [round(h, 6) for h in hist]
        return RetargetResult(q=Q, qd=V, points=tt["pts"], targets=tg, metrics=metrics, q_ik=Q_ik)

    def metrics(self, Q, V, tg, pts, mids, total_cost) -> dict:
        """QA metrics for a retargeted clip."""
        T, dt = len(Q), 1.0 / self.cfg.fps
        err = np.linalg.norm(pts - tg.points, axis=2)
        m = tg.point_valid
        legs, arms = m.copy(), m.copy()
        legs[:, list(ARM_POINTS)] = False
        arms[:, list(LEG_POINTS)] = False
        qa = Q[:, self.act_q]
        pos_excess = np.maximum(qa - self.q_hi, self.q_lo - qa)
        vel_excess = np.abs(V[:, 6:]) - self.v_max
        integ = (
            np.array(
                [np.abs(self.difference(Q[t], Q[t + 1]) - 0.5 * dt * (V[t] + V[t + 1])).max() for t in range(T - 1)]
            )
            if T > 1
            else np.zeros(1)
        )
        # foot sliding on stance frames, robot vs source (scaled ankle targets)
        slip_r, slip_h, steps = 0.0, 0.0, 0
        speed_r = []
        for i in range(2):
            c = tg.contact[:, i]
            both = c[:-1] & c[1:]
            dr = np.linalg.norm(np.diff(mids[:, i, :2], axis=0), axis=1)
            dh = np.linalg.norm(np.diff(tg.points[:, 2 + i, :2], axis=0), axis=1)
            slip_r += float(dr[both].sum())
            slip_h += float(dh[both].sum())
            steps += int(np.sum(np.diff(c.astype(int)) == 1) + int(c[0]))
            speed_r.extend((dr[both] / dt).tolist())
        steps = max(steps, 1)
        low = self.lowest_corners(Q)
        k_active = max(int(m.sum()) / max(T, 1), 1.0)
        return {
            "frames": int(T),
            "mean_keypoint_error_cm": float(100 * err[m].mean()) if m.any() else float("nan"),
            "legs_keypoint_error_cm": float(100 * err[legs].mean()) if legs.any() else float("nan"),
            "arms_keypoint_error_cm": float(100 * err[arms].mean()) if arms.any() else float("nan"),
            "p95_keypoint_error_cm": float(100 * np.percentile(err[m], 95)) if m.any() else float("nan"),
            "limit_violations": int((pos_excess > 1e-3).sum() + (vel_excess > 1e-3).sum()),
            "max_position_excess_rad": float(max(pos_excess.max(), 0.0)),
            "max_velocity_excess_rad_s": float(max(vel_excess.max(), 0.0)),
            "integration_residual_max": float(integ.max()),
            "foot_slide_cm_per_step": 100 * slip_r / steps,
            "source_foot_slide_cm_per_step": 100 * slip_h / steps,
            "stance_foot_speed_cm_s": float(100 * np.mean(speed_r)) if speed_r else 0.0,
            "penetration_max_cm": float(100 * max(0.0, -low.min())),
            "penetration_mean_cm": float(100 * np.maximum(0.0, -low).mean()),
            "penetration_frames_over_5mm_pct": float(100 * np.mean(low.min(axis=1) < -0.005)),
            "cost_normalised": float(total_cost / (T * k_active)),
            "time_scale": float(tg.scales.get("time_scale", 1.0)),
        }

    def lowest_corners(self, Q):
        """(T, 2) height of the lowest sole corner of each foot."""
        P, R, _ = self.kinematics(Q, jac=False)
        z = P[:, 11:13, None, 2] + np.einsum("tfij,cj->tfci", R[:, 1:], FOOT_CORNERS)[..., 2]
        return z.min(axis=2)
