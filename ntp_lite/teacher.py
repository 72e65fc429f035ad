"""A training-free walking teacher: ALIP one-step foot placement emitting 20 joint position targets at 50 Hz.

Documented in ``data_cards/teacher_rollouts.md`` and docs/research_log.md, "The teacher's basin and recovery data";
the § numbers only label the steps. Per 50 Hz tick:

1. gait clock: nominal step period T, stance switch at s >= 1 or on swing-foot touchdown after s > 0.5; the
   clock runs faster while the planned foothold is clipped (step-time adaptation, ``step_hurry``);
2. privileged state: CoM c, CoM velocity ċ, stance sole point p_st, angular momentum about the stance point
   L = L_com + M·(c - p_st) × ċ, all in the measured heading frame;
3. ALIP prediction to the end of the step and the foothold u that gives the desired end-of-next-step momentum,
   with a velocity integrator on v_x (rate-limited per step: ``integrator_step_limit``);
4. a cosine swing trajectory to u with task-space feedback on the measured swing foot (``swing_feedback``),
   heading integration with the measured step duration;
5. per-leg damped-least-squares IK from a torso target (the stance hip becomes the torso attitude and height
   controller), with the tarsus column folded into the knee (tarsus = c0 - knee);
6. feed-forward torques folded into the targets as q* = q_IK + τ/kp (incl. the opt-in ankle strategy: the stance
   toes move the centre of pressure while the foothold is clipped, ``ankle_gain``); counter-swinging arms.

Steps 1 and 4's feedback terms are what let the teacher survive joint-level errors (noise on its targets): without
them it falls in most noisy episodes (research log, "What we changed: swing-foot feedback and step-time
adaptation", for the numbers).

The teacher reads privileged simulator state (a teacher may); the student only ever sees the 49-d observation.
``act`` makes no random draws: given the model, the config and the state it is deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from ntp_lite.config import ConfigError, Presets, param
from ntp_lite.geometry import rz, yaw_of
from ntp_lite.layout import ACTION_DIM, FPS, LEG_SLOTS
from ntp_lite.robot import ACTUATED_JOINTS, LEG_ACTUATED, SERVO_GAINS, TARSUS_C0, Indices
from ntp_lite.sim import feet_on_floor

G = 9.81


@dataclass(frozen=True)
class TeacherConfig(Presets):
    """Controller parameters. Lengths [m], times [s], torques [N·m]."""

    step_period: float = param(0.36, gt=0, unit="s")  # T; a multiple of the 20 ms tick
    step_width: float = param(0.30, gt=0, unit="m")  # w
    torso_height: float = param(0.98, gt=0, unit="m")  # z_b, torso origin above the stance sole
    alip_height: float = param(0.92, gt=0, unit="m")  # H (= z_b - 0.06)
    swing_apex: float = param(0.08, ge=0, le=0.15, unit="m")  # h_c
    swing_land: float = param(0.8, gt=0)  # s_land
    touchdown_after: float = 0.5
    max_step_x: float = 0.45
    step_y_range: tuple[float, float] = param((0.10, 0.50), gt=0, length=2, unit="m")
    ik_damping: float = param(1e-4, gt=0)
    ik_iterations: int = 15
    ik_step_clip: float = 0.3
    ik_tolerance: float = 1e-4
    knee_ff_ramp: float = 0.15
    knee_ff_limit: float = 150.0
    hip_roll_support: float = 30.0
    torso_damping: float = 120.0  # K_d [N·m·s/rad]
    velocity_gain: float = 1.25  # k_v: L_y* = M·H·(k_v·v_x + I_x); compensates the end-of-step/mean-velocity gap
    integrator_gain: float = 1.0  # k_i [1/s]
    integrator_limit: float = 0.3  # I_max [m/s]
    integrator_start: float = 0.0  # [s]
    # anti-windup (opt-in): the integrator moves by at most this much per step [m/s]; the default (2 ×
    # integrator_limit) never binds. 0.15 keeps a start from rest at a fast command from winding it up to its limit
    # in the first step, while the robot still accelerates (research log, "Starts from rest")
    integrator_step_limit: float = param(0.6, gt=0, unit="m/s")
    # velocity feed-forward (opt-in; zeros = off): c0 + c1·v + c2·v² + c3·v³ [m/s] added to k_v·v_x in the momentum
    # target, v the commanded v_x ("command") or the last completed step's mean measured v_x ("measured"). It stands
    # in for what the integrator settles at in steady state, so the integrator, which no observation window shows,
    # stays near zero; fitted in docs/research_log.md, "A feed-forward in place of the integrator"
    velocity_feedforward: tuple[float, float, float, float] = param((0.0, 0.0, 0.0, 0.0), ge=-2, le=2, length=4)
    feedforward_on: str = param("command", choices=("command", "measured"))
    # heading memory: at each touchdown the heading target becomes ψ ← ψ_measured + heading_memory·(ψ* − ψ_measured)
    # + ω·t_step. 1 (default) keeps ψ* the integral of the commanded yaw rate since reset, the protocol's own
    # reference, which no observation window shows; 0 keeps only what the current step adds, so the target is a
    # function of the measured heading at the last touchdown and the command, both within a student's window
    heading_memory: float = param(1.0, ge=0, le=1)
    arm_swing_gain: float = 0.6  # shoulder-pitch counter-swing per rad of opposite hip-pitch deviation
    arm_swing_limit: float = 0.2  # [rad]
    slew_linear: float = param(10.0, gt=0)  # command slew limit [m/s²] (after the env's 0.15 s low-pass)
    slew_yaw: float = param(10.0, gt=0)  # [rad/s²]
    # task-space feedback on the swing foot: the IK target is the planned point plus swing_feedback × (last tick's
    # target − the foot's measured position), so servo lag and joint errors are corrected within the step
    # (research log, "What we changed: swing-foot feedback and step-time adaptation")
    swing_feedback: float = param(1.0, ge=0, le=3)
    # step-time adaptation: while the planned foothold is clipped (beyond max_step_x or step_y_range, or crossing)
    # the gait clock runs (1 + step_hurry) times faster, so the foot lands before the state drifts further
    step_hurry: float = param(0.6, ge=0, le=3)
    # not in the first steps from rest: their footholds clip while the gait starts
    hurry_after_steps: int = param(4, ge=0, integer=True)
    # ankle strategy (opt-in, 0 = off): while the planned foothold is clipped, the stance ankle moves the centre of
    # pressure towards where the foot should have gone, by ankle_gain × (wanted − clipped foothold) and at most
    # ankle_cop_limit (sagittal, lateral; the sole is 0.235 × 0.08 m). Off in every preset: it widens the teacher's
    # basin under noise, but its data trained a worse student (research log, "Ankle strategy")
    ankle_gain: float = param(0.0, ge=0, le=20)
    ankle_cop_limit: tuple[float, float] = param((0.06, 0.025), ge=0, le=0.1, length=2, unit="m")
    # which foot takes the first step of an episode: "right" (always; the reference teacher), or "inner": the inner
    # foot of the turn the first commanded yaw rate asks for (the left one in a left turn), so that a left turn
    # starts as the mirror image of a right turn (the students' falls are left-turning starts: research log, "Which
    # foot steps first in a fast turning start")
    first_step: str = param("right", choices=("right", "inner"), added=True)

    def _cross_checks(self):
        if self.alip_height >= self.torso_height + 0.05:
            raise ConfigError(f"TeacherConfig.alip_height: {self.alip_height!r} must be below torso_height")
        lo, hi = self.step_y_range
        if not lo < hi:
            raise ConfigError(f"TeacherConfig.step_y_range: {self.step_y_range!r}; expected 0 < lo < hi")


class Teacher:
    """``Teacher(model, config, control_dt)``; ``reset(data)`` per episode; ``act(data, command) -> (targets, info)``
    once per control tick of ``control_dt`` seconds (the env's ``EnvConfig.control_dt``; default the data contract's
    1 / FPS)."""

    def __init__(self, model: mujoco.MjModel, config: TeacherConfig | None = None, control_dt: float = 1.0 / FPS):
        if not control_dt > 0:
            raise ConfigError(f"Teacher.control_dt: {control_dt!r}; expected a positive tick length [s]")
        self.model, self.cfg, self.dt = model, config or TeacherConfig.default(), float(control_dt)
        self.idx = Indices.of(model)
        self.scratch = mujoco.MjData(model)
        m = model
        jid = {n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in ACTUATED_JOINTS + ("left_tarsus",
                                                                                                  "right_tarsus")}
        self.jid = jid
        # per side: dof indices of the 6 actuated leg joints (knee column gets the tarsus folded in)
        self.leg_dofs = [np.array([m.jnt_dofadr[jid[f"{s}_{j}"]] for j in LEG_ACTUATED]) for s in ("left", "right")]
        self.leg_qpos = [np.array([m.jnt_qposadr[jid[f"{s}_{j}"]] for j in LEG_ACTUATED]) for s in ("left", "right")]
        self.tarsus_dof = [m.jnt_dofadr[jid[f"{s}_tarsus"]] for s in ("left", "right")]
        self.tarsus_qpos = [m.jnt_qposadr[jid[f"{s}_tarsus"]] for s in ("left", "right")]
        self.slot = {n: i for i, n in enumerate(ACTUATED_JOINTS)}
        self.kp = np.array([SERVO_GAINS[n.split("_", 1)[1]][0] for n in ACTUATED_JOINTS])
        jr = np.array([m.jnt_range[jid[n]] for n in ACTUATED_JOINTS])
        self.lo, self.hi = jr[:, 0], jr[:, 1]
        self.q_nom = m.key_ctrl[self.idx.key_stand].copy()
        self.mass = float(m.body_subtreemass[self.idx.torso])
        self.reset(None)

    # ------------------------------------------------------------------------------------------------------------
    def reset(self, data: mujoco.MjData | None) -> None:
        self.stance = 0  # 0 = left stance (the right foot takes the first step), 1 = right stance
        self.t0 = 0.0 if data is None else float(data.time)
        self.psi_star = 0.0 if data is None else float(yaw_of(data.qpos[3:7]))
        self.d0 = None
        self.integ = 0.0
        self.vx_samples: list[float] = []
        self.v_last_step = 0.0  # the last completed step's mean measured v_x (feedforward_on="measured")
        self.cmd = np.zeros(3)
        self.steps_taken = 0
        self.prev_sw = None  # last tick's swing-foot target (swing_feedback)
        self.phase = 0.0
        self.started = False  # the first tick decides the first step (first_step)

    def effective_command(self, command, yaw: float) -> np.ndarray:
        """``command`` (vx, vy, yaw rate) with the teacher's hidden state folded in: vx + integrator / velocity_gain
        (the speed its footholds aim at), vy, and the yaw rate + the heading error to ψ* over one step period (the
        turn its heading target asks for). The teacher's action depends on this state, which no window of the
        observation shows; a student shown this command in place of the plain one (``RolloutConfig.command_channel =
        "effective"``, opt-in) sees it (docs/research_log.md, "A student that sees the teacher's hidden state")."""
        c = np.array(command, float)
        c[0] += self.integ / self.cfg.velocity_gain
        c[2] += ((self.psi_star - yaw + np.pi) % (2 * np.pi) - np.pi) / self.cfg.step_period
        return c

    def _slew(self, command) -> np.ndarray:
        c = np.asarray(command, float)
        lim = np.array([self.cfg.slew_linear, self.cfg.slew_linear, self.cfg.slew_yaw]) * self.dt
        self.cmd = self.cmd + np.clip(c - self.cmd, -lim, lim)
        return self.cmd

    def act(self, data: mujoco.MjData, command) -> tuple[np.ndarray, dict]:
        """One 50 Hz tick. ``command`` = (vx [m/s], vy [m/s], yaw rate [rad/s]) in the heading frame.

        The steps of the module's docstring: the gait clock (1), the ALIP state, prediction and foothold (2-3), the
        swing trajectory (4), the torso target and leg IK (5), the feed-forward torques folded into the targets and
        the arms' counter-swing (6)."""
        cfg = self.cfg
        if not self.started and (self.phase > 0 or np.any(np.asarray(command, float) != 0)):
            # the first tick that shows a command (the env's low-pass holds it at zero on the very first tick of a
            # start from rest) or, failing that, the second: the first step is hardly begun, so it may still change
            self.started = True
            if cfg.first_step == "inner" and float(np.asarray(command, float)[2]) > 0 and self.stance == 0:
                self.stance, self.d0, self.prev_sw = 1, None, None  # right stance: the left foot steps first
        vx, vy, wz = self._slew(command)
        mujoco.mj_forward(self.model, data)  # fresh kinematics, CoM and momenta for the current state
        s = self._clock(data, vx, wz)
        swing = 1 - self.stance
        sigma = 1.0 if self.stance == 0 else -1.0
        psi = float(yaw_of(data.qpos[3:7]))
        Rh = rz(psi)
        p_st = data.site_xpos[self.idx.foot_sites[self.stance]].copy()
        p_sw = data.site_xpos[self.idx.foot_sites[swing]].copy()
        (ux, uy), cop, ff = self._foothold(data, s, sigma, Rh, p_st, vx, vy)
        p_sw_star, p_sw_cmd, R_sw_star = self._swing_target(s, Rh, p_st, p_sw, ux, uy, wz)

        # --- step 5: torso target and IK --------------------------------------------------------------------------
        base = np.array([data.qpos[0], data.qpos[1], p_st[2] + cfg.torso_height])
        base_quat = np.array([np.cos(self.psi_star / 2), 0.0, 0.0, np.sin(self.psi_star / 2)])
        R_st = data.site_xmat[self.idx.foot_sites[self.stance]].reshape(3, 3).copy()
        targets_pose = [None, None]
        targets_pose[self.stance] = (p_st, R_st)
        targets_pose[swing] = (p_sw_cmd, R_sw_star)
        q_leg, ik_err = self._ik(data, base, base_quat, targets_pose)

        tau = self._feedforward_torque(data, s, sigma, Rh, cop)
        targets = self.q_nom.copy()
        targets[LEG_SLOTS] = q_leg
        targets = self._arm_swing(data, targets)
        targets = targets + tau / self.kp
        targets = np.minimum(np.maximum(targets, self.lo), self.hi)
        info = {"phase": s, "stance": self.stance, "foothold": (ux, uy), "ik_error": ik_err,
                "integrator": self.integ, "feedforward": ff,
                "psi_star": self.psi_star, "swing_target": p_sw_star}
        return targets, info

    def _clock(self, data, vx: float, wz: float) -> float:
        """Step 1, the gait clock: at a touchdown (the clock's end, or the swing foot on the floor after
        ``touchdown_after``) the legs swap roles and the velocity integrator and the heading target ψ* advance by the
        finished step. Returns the phase s ∈ [0, 1) of this tick."""
        cfg = self.cfg
        t = float(data.time)
        s = self.phase
        swing = 1 - self.stance
        if s >= 1.0 - 1e-9 or (s > cfg.touchdown_after and feet_on_floor(data, self.idx)[swing]):
            t_step = t - self.t0
            if self.vx_samples:
                self.v_last_step = float(np.mean(self.vx_samples))
            if self.vx_samples and t > cfg.integrator_start:
                vbar = self.v_last_step
                step = np.clip(cfg.integrator_gain * (vx - vbar) * t_step, -cfg.integrator_step_limit,
                               cfg.integrator_step_limit)
                self.integ = float(np.clip(self.integ + step, -cfg.integrator_limit, cfg.integrator_limit))
            if cfg.heading_memory < 1.0:  # forget part of the heading error carried so far (see the field)
                psi_td = float(yaw_of(data.qpos[3:7]))
                err = (self.psi_star - psi_td + np.pi) % (2 * np.pi) - np.pi
                self.psi_star = psi_td + cfg.heading_memory * err
            self.psi_star += wz * t_step
            self.stance = swing
            self.t0, s, self.d0 = t, 0.0, None
            self.phase = 0.0
            self.vx_samples = []
            self.steps_taken += 1
        return s

    def _foothold(self, data, s: float, sigma: float, Rh, p_st, vx: float, vy: float):
        """Steps 2-3, the ALIP state about the stance foot in the heading frame, its prediction at the end of the step
        and the foothold that brings the next step's end-of-step momentum to the command's; advances the clock for
        the next tick (hurried while the foothold is clipped). Returns ((ux, uy) clipped, the ankle strategy's
        centre of pressure or None, the speed feed-forward)."""
        cfg = self.cfg
        T = cfg.step_period
        M, H = self.mass, cfg.alip_height
        w = np.sqrt(G / H)
        c = data.subtree_com[self.idx.torso].copy()
        cdot = data.subtree_linvel[self.idx.torso].copy()
        L = data.subtree_angmom[self.idx.torso] + M * _cross(c - p_st, cdot)
        x, y = (Rh.T @ (c - p_st))[:2]
        Lx, Ly = (Rh.T @ L)[:2]
        self.vx_samples.append(float((Rh.T @ cdot)[0]))
        Tr = max(0.0, (1.0 - s) * T)
        Cr, Sr = np.cosh(w * Tr), np.sinh(w * Tr)
        MHw = M * H * w
        x_e = Cr * x + Sr / MHw * Ly
        Ly_e = MHw * Sr * x + Cr * Ly
        y_e = Cr * y - Sr / MHw * Lx
        Lx_e = -MHw * Sr * y + Cr * Lx
        C, S = np.cosh(w * T), np.sinh(w * T)
        ff = 0.0
        if any(cfg.velocity_feedforward):
            v = vx if cfg.feedforward_on == "command" else self.v_last_step
            c0, c1, c2, c3 = cfg.velocity_feedforward
            ff = c0 + v * (c1 + v * (c2 + v * c3))
        Ly_star = M * H * (cfg.velocity_gain * vx + ff + self.integ)
        Lx_star = -M * H * vy - sigma * 0.5 * M * H * cfg.step_width * w * S / (1.0 + C)
        ux = x_e - (Ly_star - C * Ly_e) / (MHw * S)
        uy = y_e + (Lx_star - C * Lx_e) / (MHw * S)
        lo, hi = cfg.step_y_range
        uy_side = -sigma * uy  # > 0: on the swing foot's own side
        excess = max(uy_side - hi, lo - uy_side, abs(ux) - cfg.max_step_x, 0.0)
        hurry = cfg.step_hurry if excess > 0 and self.steps_taken >= cfg.hurry_after_steps else 0.0
        self.phase = s + self.dt / T * (1.0 + hurry)  # the clock for the next tick
        wanted = np.array([ux, uy])
        ux = _clip(float(ux), -cfg.max_step_x, cfg.max_step_x)
        uy = -sigma * _clip(abs(float(uy)), lo, hi) if np.sign(uy) == -sigma else -sigma * lo
        cop = None  # the ankle strategy's centre of pressure: heading frame, from the sole
        if cfg.ankle_gain:
            cop_limit = np.array(cfg.ankle_cop_limit)
            cop = np.clip(cfg.ankle_gain * (wanted - (ux, uy)), -cop_limit, cop_limit)
        return (ux, uy), cop, ff

    def _swing_target(self, s: float, Rh, p_st, p_sw, ux: float, uy: float, wz: float):
        """Step 4, the swing foot's target: from where it lifted off to the foothold on a cosine blend, with a sine
        apex, its yaw at the heading target half a step ahead, and ``swing_feedback`` on last tick's tracking error.
        Returns (the planned target, the commanded one, the foot's orientation)."""
        cfg = self.cfg
        if self.d0 is None:
            self.d0 = (Rh.T @ (p_sw - p_st))[:2]
        beta = 0.5 * (1.0 - np.cos(np.pi * min(s / cfg.swing_land, 1.0)))
        d = (1.0 - beta) * self.d0 + beta * np.array([ux, uy])
        p_sw_star = p_st + Rh @ np.array([d[0], d[1], 0.0])
        p_sw_star[2] = p_st[2] + cfg.swing_apex * np.sin(np.pi * min(s, 1.0)) - 0.01 * s
        R_sw_star = rz(self.psi_star + 0.5 * wz * cfg.step_period)
        p_sw_cmd = p_sw_star.copy()
        if self.prev_sw is not None and s > 0:  # not on the tick the legs swap roles
            p_sw_cmd += cfg.swing_feedback * (self.prev_sw - p_sw)
        self.prev_sw = p_sw_star.copy()
        return p_sw_star, p_sw_cmd, R_sw_star

    def _feedforward_torque(self, data, s: float, sigma: float, Rh, cop) -> np.ndarray:
        """Step 6, the torques the position servos cannot find by themselves, folded into the targets as τ / kp: the
        knees' gravity load (moved from the swing to the stance knee over ``knee_ff_ramp``), stance hip-roll support,
        the ankle strategy's moment (when on) and damping of the torso's rotation through the stance hip."""
        cfg = self.cfg
        swing = 1 - self.stance
        tau = np.zeros(ACTION_DIM)
        alpha = min(1.0, s / cfg.knee_ff_ramp)
        knee_g = [self._knee_gravity(data, k) for k in (0, 1)]
        st_off, sw_off = 6 * self.stance, 6 * swing
        tau[st_off + 3] += alpha * knee_g[self.stance]
        if s < cfg.knee_ff_ramp:
            tau[sw_off + 3] += (1.0 - alpha) * knee_g[swing]
        tau[st_off + 0] += -sigma * cfg.hip_roll_support * alpha
        if cop is not None and np.any(cop):  # the ankle strategy: the moment that puts the ground reaction at the CoP
            moment = Rh @ np.array([-cop[1], cop[0], 0.0]) * self.mass * G  # (−Δy, Δx)·M·g, heading → world
            toes = [self.jid[ACTUATED_JOINTS[st_off + j]] for j in (4, 5)]  # stance toe_pitch, toe_roll
            axes = np.stack([data.xaxis[j] for j in toes], axis=1)[:2]
            tau[st_off + 4:st_off + 6] += np.linalg.lstsq(axes, moment[:2], rcond=None)[0]
        w_torso = data.xmat[self.idx.torso].reshape(3, 3) @ data.qvel[3:6]
        for j in (0, 2):  # stance hip_roll, hip_pitch
            name = ACTUATED_JOINTS[st_off + j]
            tau[st_off + j] += cfg.torso_damping * float(w_torso @ data.xaxis[self.jid[name]])
        return tau

    def _arm_swing(self, data, targets: np.ndarray) -> np.ndarray:
        """Step 6, the arms: they counter-swing against the opposite leg's hip pitch."""
        qj = data.qpos[self.idx.act_qpos]
        dev_l = qj[2] - self.q_nom[2]
        dev_r = qj[8] - self.q_nom[8]
        g, lim = self.cfg.arm_swing_gain, self.cfg.arm_swing_limit
        targets[self.slot["left_shoulder_pitch"]] += _clip(float(-g * dev_r), -lim, lim)
        targets[self.slot["right_shoulder_pitch"]] += _clip(float(-g * dev_l), -lim, lim)
        return targets

    # ------------------------------------------------------------------------------------------------------------
    def _knee_gravity(self, data, side: int) -> float:
        """Knee component of J_pᵀ·(0, 0, -M·g) at the current state, tarsus folded, clipped."""
        jacp = np.zeros((3, self.model.nv))
        mujoco.mj_jacSite(self.model, data, jacp, None, self.idx.foot_sites[side])
        dk = self.leg_dofs[side][3]
        col = jacp[:, dk] - jacp[:, self.tarsus_dof[side]]
        tau = float(col @ np.array([0.0, 0.0, -self.mass * G]))
        return _clip(tau, -self.cfg.knee_ff_limit, self.cfg.knee_ff_limit)

    def _ik(self, data, base_pos, base_quat, targets_pose):
        """Per-leg DLS IK on the scratch data; returns (12,) leg targets in slot order and the final error norm."""
        cfg, m, sd = self.cfg, self.model, self.scratch
        sd.qpos[:] = data.qpos
        sd.qpos[0:3] = base_pos
        sd.qpos[3:7] = base_quat
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        # task Jacobian (position; half the rotation; Fortran order, as the matmuls below have always seen it: the
        # memory layout picks the BLAS path, and with it the last bits) and error, per leg
        J, e = np.empty((6, 6), order="F"), np.empty(6)
        damping = cfg.ik_damping * np.eye(6)
        done = [False, False]
        err_norm = [0.0, 0.0]
        for _ in range(cfg.ik_iterations):
            for k in (0, 1):
                sd.qpos[self.tarsus_qpos[k]] = TARSUS_C0 * (1 if k == 0 else -1) - sd.qpos[self.leg_qpos[k][3]]
            mujoco.mj_kinematics(m, sd)
            mujoco.mj_comPos(m, sd)
            for k in (0, 1):
                if done[k]:
                    continue
                p_t, R_t = targets_pose[k]
                site = self.idx.foot_sites[k]
                R = sd.site_xmat[site].reshape(3, 3)
                e[:3] = p_t - sd.site_xpos[site]
                # ½·Σ_k r_k × r*_k = ½·vee(R*·Rᵀ − R·R*ᵀ)
                Sk = R_t @ R.T - R @ R_t.T
                e[3], e[4], e[5] = 0.25 * Sk[2, 1], 0.25 * Sk[0, 2], 0.25 * Sk[1, 0]  # ½ · (½·vee): rotation weighs ½
                err_norm[k] = float(np.sqrt(e @ e))
                if err_norm[k] < cfg.ik_tolerance:
                    done[k] = True
                    continue
                mujoco.mj_jacSite(m, sd, jacp, jacr, site)
                dofs, td = self.leg_dofs[k], self.tarsus_dof[k]
                J[:3], J[3:] = jacp[:, dofs], 0.5 * jacr[:, dofs]
                J[:3, 3] -= jacp[:, td]
                J[3:, 3] -= 0.5 * jacr[:, td]
                dq = J.T @ np.linalg.solve(J @ J.T + damping, e)
                sd.qpos[self.leg_qpos[k]] += np.minimum(np.maximum(dq, -cfg.ik_step_clip), cfg.ik_step_clip)
            if all(done):
                break
        q = np.concatenate([sd.qpos[self.leg_qpos[0]], sd.qpos[self.leg_qpos[1]]])
        return q, max(err_norm)


def _clip(x: float, lo: float, hi: float) -> float:
    """``np.clip`` for one float (same result, NaN included), without its per-call cost."""
    return min(max(x, lo), hi)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


class TeacherPolicy:
    """The teacher behind the kit's policy interface (``bind(envs)``, ``reset(n)``, ``act(obs)``, ``keep(mask)``:
    ``ntp_lite.evaluate.Policy``): one controller per env, its privileged state read from that env, not from the
    observation. ``teachers`` and ``infos`` (each controller's info of the last ``act``: foothold, stance) are what a
    recording reads besides the targets (``ntp_lite.rollouts``)."""

    def __init__(self, config: TeacherConfig | None = None):
        self.config = config or TeacherConfig.default()
        self.envs: list = []
        self.infos: list[dict] = []

    def bind(self, envs):
        self.envs = list(envs)

    def reset(self, n):
        if n != len(self.envs):
            raise ValueError(f"TeacherPolicy.reset: {n} episodes but {len(self.envs)} bound envs (bind(envs) first)")
        self.teachers = [Teacher(e.model, self.config, e.config.control_dt) for e in self.envs]
        for t, e in zip(self.teachers, self.envs, strict=True):
            t.reset(e.data)

    def act(self, obs):
        out = [t.act(e.data, e.command) for t, e in zip(self.teachers, self.envs, strict=True)]
        self.infos = [info for _, info in out]
        return np.stack([targets for targets, _ in out])

    def keep(self, mask):
        self.teachers = [t for t, k in zip(self.teachers, mask, strict=True) if k]
        self.envs = [e for e, k in zip(self.envs, mask, strict=True) if k]
        self.infos = [i for i, k in zip(self.infos, mask, strict=True) if k] if self.infos else []
