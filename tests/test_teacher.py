"""Tests for ntp_lite.teacher: structure, gait, tracking, pushes, noise (rollout-level checks: test_rollouts)."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from ntp_lite.config import ConfigError
from ntp_lite.geometry import yaw_of
from ntp_lite.robot import ACTUATED_JOINTS, SERVO_GAINS, TARSUS_C0
from ntp_lite.sim import DigitEnv, EnvConfig
from ntp_lite.teacher import Teacher, TeacherConfig

C0 = (TARSUS_C0, -TARSUS_C0)  # tarsus = c0 - knee, per side (left, right)


@pytest.fixture(scope="module")
def env():
    e = DigitEnv(EnvConfig.tiny())
    yield e
    e.close()


@pytest.fixture(scope="module")
def in_place(env):
    """Step in place for 2 s with zero command; per-tick traces of what the teacher saw, sent and caused."""
    env.reset(seed=0)
    teacher = Teacher(env.model)
    teacher.reset(env.data)
    tq = teacher.tarsus_qpos
    kq = (teacher.leg_qpos[0][3], teacher.leg_qpos[1][3])
    tr = {k: [] for k in ("z", "residual", "ik_error", "stance", "targets", "applied", "ctrl", "fell")}
    for _ in range(100):
        targets, info = teacher.act(env.data, (0.0, 0.0, 0.0))
        _, _, terminated, _, step_info = env.step(targets)
        q = env.data.qpos
        tr["z"].append(q[2])
        tr["residual"].append([q[tq[k]] - (C0[k] - q[kq[k]]) for k in (0, 1)])
        tr["ik_error"].append(info["ik_error"])
        tr["stance"].append(info["stance"])
        tr["targets"].append(targets)
        tr["applied"].append(step_info["action"])
        tr["ctrl"].append(env.data.ctrl.copy())
        tr["fell"].append(terminated)
        if terminated:
            break
    return {k: np.asarray(v) for k, v in tr.items()}


# ----------------------------------------------------------------------------------------------------
def test_t1_steps_in_place_without_falling_at_walking_height(in_place):
    assert not in_place["fell"].any()
    assert len(in_place["z"]) == 100  # the whole 2 s
    z = in_place["z"]
    assert 0.95 <= z.min() and z.max() <= 1.0, (z.min(), z.max())
    # it really steps: 2 s at T = 0.36 s is 5 stance switches
    assert int(np.sum(np.diff(in_place["stance"]) != 0)) >= 4


def test_t6_tarsus_follows_the_knee_coupling(in_place):
    assert np.abs(in_place["residual"]).max() < 0.01


def test_t7_ik_converges_every_tick_while_stepping(in_place):
    assert in_place["ik_error"].max() < 1e-3


def test_t10_action_is_the_ctrl_written_and_inside_joint_ranges(env, in_place):
    # the env did not clip or alter what the teacher sent, and what it reports is what MuJoCo holds in ctrl
    np.testing.assert_array_equal(in_place["applied"], in_place["ctrl"])
    np.testing.assert_array_equal(in_place["targets"], in_place["ctrl"])
    m = env.model
    jr = np.array([m.jnt_range[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in ACTUATED_JOINTS])
    assert np.all(in_place["ctrl"] >= jr[:, 0]) and np.all(in_place["ctrl"] <= jr[:, 1])
    # MuJoCo itself must not clamp ctrl silently (ctrllimited actuators would)
    lim = m.actuator_ctrllimited.astype(bool)
    lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    assert np.all((in_place["ctrl"][:, lim] >= lo[lim]) & (in_place["ctrl"][:, lim] <= hi[lim]))


# ----------------------------------------------------------------------------------------------------
def _coupled_fk(model, data, qpos, teacher, side):
    """foot_mid position and rotation of ``side`` with the tarsus set by the coupling (tarsus = c0 - knee)."""
    data.qpos[:] = qpos
    for k in (0, 1):
        data.qpos[teacher.tarsus_qpos[k]] = C0[k] - data.qpos[teacher.leg_qpos[k][3]]
    mujoco.mj_kinematics(model, data)
    site = teacher.idx.foot_sites[side]
    return data.site_xpos[site].copy(), data.site_xmat[site].reshape(3, 3).copy()


def _perturbed_stand(env, rng, teacher, scale=0.15):
    mujoco.mj_resetDataKeyframe(env.model, env.data, env.idx.key_stand)
    q = env.data.qpos.copy()
    for k in (0, 1):
        q[teacher.leg_qpos[k]] += rng.uniform(-scale, scale, 6)
    return q


@pytest.mark.parametrize("side", [0, 1])
def test_t7_folded_jacobian_matches_finite_differences_of_coupled_fk(env, side):
    m = env.model
    teacher = Teacher(m)
    d = mujoco.MjData(m)
    q = _perturbed_stand(env, np.random.default_rng(side), teacher)
    _coupled_fk(m, d, q, teacher, side)
    mujoco.mj_comPos(m, d)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jacp, jacr, teacher.idx.foot_sites[side])
    J = np.vstack([jacp, jacr])[:, teacher.leg_dofs[side]]
    td = teacher.tarsus_dof[side]
    J[:, 3] -= np.concatenate([jacp[:, td], jacr[:, td]])  # the tarsus fold: J_knee <- J_knee - J_tarsus
    h = 1e-6
    for j, adr in enumerate(teacher.leg_qpos[side]):
        qp, qm = q.copy(), q.copy()
        qp[adr] += h
        qm[adr] -= h
        pp, Rp = _coupled_fk(m, d, qp, teacher, side)
        pm, Rm = _coupled_fk(m, d, qm, teacher, side)
        dp = (pp - pm) / (2 * h)
        W = (Rp - Rm) @ ((Rp + Rm) / 2).T / (2 * h)  # skew(ω) in the world frame
        dw = np.array([W[2, 1], W[0, 2], W[1, 0]])
        np.testing.assert_allclose(J[:3, j], dp, atol=1e-6, err_msg=f"position column {j}")
        np.testing.assert_allclose(J[3:, j], dw, atol=1e-6, err_msg=f"rotation column {j}")
    # the fold matters: the unfolded knee column is measurably wrong
    assert np.linalg.norm(jacp[:, teacher.leg_dofs[side][3]] - J[:3, 3]) > 1e-2


def test_t7_ik_reaches_a_random_feasible_foot_pose(env):
    m = env.model
    teacher = Teacher(m)
    rng = np.random.default_rng(7)
    d = mujoco.MjData(m)
    for _ in range(3):
        q_goal = _perturbed_stand(env, rng, teacher, scale=0.12)
        goals = [_coupled_fk(m, d, q_goal, teacher, k) for k in (0, 1)]
        mujoco.mj_resetDataKeyframe(m, env.data, env.idx.key_stand)  # initial guess: the keyframe
        q_leg, err = teacher._ik(env.data, q_goal[0:3], q_goal[3:7], goals)
        assert err < 1e-4
        q_sol = q_goal.copy()
        q_sol[np.concatenate(teacher.leg_qpos)] = q_leg
        for k in (0, 1):  # independent check of the returned angles through the coupled FK
            p, R = _coupled_fk(m, d, q_sol, teacher, k)
            assert np.linalg.norm(p - goals[k][0]) < 1e-4
            assert np.linalg.norm(R - goals[k][1]) < 1e-3


# ----------------------------------------------------------------------------------------------------
def test_t8_knee_gravity_feed_forward_sign_and_size_standing(env):
    env.reset(seed=0)
    teacher = Teacher(env.model)
    left, right = teacher._knee_gravity(env.data, 0), teacher._knee_gravity(env.data, 1)
    assert 50.0 <= left <= 160.0, left
    assert right == pytest.approx(-left, rel=1e-3)  # mirror sign convention on the right side


def test_t8_feed_forward_offsets_in_the_targets(env):
    """Two teachers see the same states; one has the hip-roll support or knee feed-forward switched off. Their
    targets differ by exactly τ/kp on the stance joint (q* = q_IK + τ/kp)."""
    env.reset(seed=0)
    base = TeacherConfig.default()
    a = Teacher(env.model, base)
    b = Teacher(env.model, dataclasses.replace(base, hip_roll_support=0.0))
    c = Teacher(env.model, dataclasses.replace(base, knee_ff_limit=0.0))
    for t in (a, b, c):
        t.reset(env.data)
    kp = {n: SERVO_GAINS[n.split("_", 1)[1]][0] for n in ACTUATED_JOINTS}
    checked = 0
    for _ in range(15):
        ta, ia = a.act(env.data, (0.0, 0.0, 0.0))
        tb, _ = b.act(env.data, (0.0, 0.0, 0.0))
        tc, _ = c.act(env.data, (0.0, 0.0, 0.0))
        if ia["stance"] == 0 and ia["phase"] >= base.knee_ff_ramp:  # left stance, ramps complete
            assert ta[0] - tb[0] == pytest.approx(-base.hip_roll_support / kp["left_hip_roll"], abs=1e-9)
            knee = a._knee_gravity(env.data, 0)
            assert knee > 0
            assert ta[3] - tc[3] == pytest.approx(knee / kp["left_knee"], abs=1e-9)
            checked += 1
        env.step(ta)
    assert checked >= 3


# ----------------------------------------------------------------------------------------------------
def test_act_is_deterministic_and_makes_no_random_draws(env):
    def run():
        env.reset(seed=0)
        t = Teacher(env.model)
        t.reset(env.data)
        out = []
        for _ in range(10):
            a, _ = t.act(env.data, (0.4, 0.0, 0.2))
            out.append(a)
            env.step(a)
        return np.array(out)

    np.testing.assert_array_equal(run(), run())


def test_command_slew_limit(env):
    env.reset(seed=0)
    t = Teacher(env.model)
    t.reset(env.data)
    t.act(env.data, (5.0, -5.0, 5.0))
    step = np.array([t.cfg.slew_linear, t.cfg.slew_linear, t.cfg.slew_yaw]) * env.config.control_dt
    np.testing.assert_allclose(t.cmd, [step[0], -step[1], step[2]])


def test_arms_counter_swing_against_the_opposite_leg(env):
    env.reset(seed=0)
    t = Teacher(env.model)
    slot = {n: i for i, n in enumerate(ACTUATED_JOINTS)}
    rp, lsp, rsp = slot["right_hip_pitch"], slot["left_shoulder_pitch"], slot["right_shoulder_pitch"]
    q_nom = env.model.key_ctrl[env.idx.key_stand]
    env.data.qpos[env.idx.act_qpos[rp]] += 0.1  # right hip pitched by +0.1 rad
    t.reset(env.data)
    targets, _ = t.act(env.data, (0.0, 0.0, 0.0))
    swing = targets[lsp] - q_nom[lsp]
    assert swing == pytest.approx(-t.cfg.arm_swing_gain * 0.1, abs=1e-9)  # left arm swings the other way
    assert targets[rsp] == pytest.approx(q_nom[rsp], abs=1e-9)  # left hip at nominal: right arm still


@pytest.mark.parametrize("field, value", [("step_period", 0.0), ("swing_apex", 0.3), ("alip_height", 2.0),
                                          ("step_y_range", (0.5, 0.1)), ("swing_feedback", -1.0),
                                          ("step_hurry", 5.0), ("heading_memory", 1.5),
                                          ("heading_memory", -0.1), ("feedforward_on", "integral"),
                                          ("velocity_feedforward", (0.0, 0.1))])
def test_bad_teacher_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        TeacherConfig(**{field: value})


# ----------------------------------------------------------------------------------------------------
# the feedback that lets the teacher recover from joint-level errors
def _noisy_falls(cfg: TeacherConfig, sigma: float, seeds) -> int:
    from ntp_lite.rollouts import RolloutConfig, run_episode

    rc = dataclasses.replace(RolloutConfig.default(), teacher=cfg, action_noise_levels=(sigma,), warmup_levels=(),
                             env=dataclasses.replace(EnvConfig.default(), episode_seconds=6.0))
    env = DigitEnv(rc.env)
    try:
        return sum(run_episode(env, rc, seed)[0].fell for seed in seeds)
    finally:
        env.close()


def test_swing_feedback_and_step_hurry_make_the_teacher_survive_noise():
    """OU σ 0.03 rad on all 20 targets, 6 s, 8 fixed seeds: the default teacher falls far less than with its
    two feedback terms off (60-episode numbers: docs/research_log.md, "The teacher's basin and recovery data")."""
    seeds = range(8)
    plain = dataclasses.replace(TeacherConfig(), swing_feedback=0.0, step_hurry=0.0)
    n_plain = _noisy_falls(plain, 0.03, seeds)
    n_default = _noisy_falls(TeacherConfig(), 0.03, seeds)
    assert n_default <= 1 and n_plain >= 3, (n_default, n_plain)


def test_swing_feedback_tightens_swing_foot_tracking(env):
    """Clean stepping in place: the measured swing foot stays closer to its planned path with feedback on."""
    def tracking_error(cfg):
        env.reset(seed=0)
        teacher = Teacher(env.model, cfg)
        teacher.reset(env.data)
        errs = []
        for _ in range(100):
            targets, info = teacher.act(env.data, (0.3, 0.0, 0.0))
            swing = 1 - info["stance"]
            errs.append(np.linalg.norm(env.data.site_xpos[teacher.idx.foot_sites[swing]] - info["swing_target"]))
            env.step(targets)
        return float(np.mean(errs[25:]))

    on, off = tracking_error(TeacherConfig()), tracking_error(dataclasses.replace(TeacherConfig(), swing_feedback=0.0))
    assert on < 0.8 * off, (on, off)


def test_step_hurry_shortens_a_step_whose_foothold_is_clipped(env):
    """A sideways command beyond the step range clips the lateral foothold: with step_hurry the steps are shorter."""
    def switches(cfg):
        env.reset(seed=0)
        teacher = Teacher(env.model, cfg)
        teacher.reset(env.data)
        for _ in range(60):
            targets, info = teacher.act(env.data, (0.0, 0.6, 0.0))
            env.step(targets)
        return teacher.steps_taken

    from_start = dataclasses.replace(TeacherConfig(), hurry_after_steps=0)
    assert switches(from_start) > switches(dataclasses.replace(from_start, step_hurry=0.0))


def test_ankle_strategy_moves_the_centre_of_pressure_towards_a_clipped_foothold(env):
    """A leftward command beyond the step range clips every lateral foothold towards +y: with the opt-in ankle
    strategy the stance sole's centre of pressure sits further to the left of the sole's middle than without."""
    def cop_offset(cfg):
        env.reset(seed=0)
        teacher = Teacher(env.model, cfg)
        teacher.reset(env.data)
        d, force, offsets = env.data, np.zeros(6), []
        for k in range(60):
            targets, info = teacher.act(env.data, (0.0, 0.6, 0.0))
            env.step(targets)
            g = teacher.idx.foot_geoms[info["stance"]]
            fz, p = 0.0, np.zeros(3)
            for i in range(d.ncon):
                if g in (d.contact[i].geom1, d.contact[i].geom2):
                    mujoco.mj_contactForce(env.model, d, i, force)
                    fz, p = fz + force[0], p + force[0] * d.contact[i].pos
            if k >= 20 and fz > 50.0:
                mid = d.site_xpos[teacher.idx.foot_sites[info["stance"]]]
                yaw = float(yaw_of(d.qpos[3:7]))  # the teacher's heading frame
                offsets.append(-np.sin(yaw) * (p[0] / fz - mid[0]) + np.cos(yaw) * (p[1] / fz - mid[1]))
        return float(np.mean(offsets))

    off = cop_offset(dataclasses.replace(TeacherConfig(), hurry_after_steps=0))
    on = cop_offset(dataclasses.replace(TeacherConfig(), hurry_after_steps=0, ankle_gain=3.0))
    assert on > off + 0.005, (on, off)


def test_integrator_step_limit_keeps_a_fast_start_from_winding_it_up(env):
    """From rest at a fast command the first step's mean speed is far below the command: without the limit the
    velocity integrator jumps to its bound after that one step; with integrator_step_limit it moves by no more
    than that limit."""
    def first_steps(cfg):
        env.reset(seed=0)
        teacher = Teacher(env.model, cfg)
        teacher.reset(env.data)
        values = []
        while teacher.steps_taken < 1:  # up to and including the first touchdown
            targets, info = teacher.act(env.data, (0.85, 0.0, 0.0))
            env.step(targets)
            values.append(info["integrator"])
        return values

    from_step_one = dataclasses.replace(TeacherConfig(), hurry_after_steps=0)
    unlimited = first_steps(from_step_one)
    limited = first_steps(dataclasses.replace(from_step_one, integrator_step_limit=0.05))
    assert max(unlimited) > 0.2, unlimited
    assert 0.0 < max(limited) <= 0.05 + 1e-12, limited


def test_heading_memory_zero_restarts_the_heading_target_from_the_measured_heading(env):
    """With heading_memory 0 every touchdown sets ψ* to the heading measured on that tick plus the commanded yaw
    rate times the step's duration, whatever error it carried; with the default (1) ψ* only integrates the command,
    so the two differ once the torso lags the command."""
    def touchdowns(cfg):
        env.reset(seed=0)
        teacher = Teacher(env.model, cfg)
        teacher.reset(env.data)
        rows, last_t0 = [], teacher.t0
        for _ in range(100):
            psi = float(yaw_of(env.data.qpos[3:7]))
            targets, info = teacher.act(env.data, (0.3, 0.0, 0.4))
            if teacher.t0 != last_t0:  # a touchdown on this tick
                rows.append((info["psi_star"], psi, teacher.t0 - last_t0, teacher.cmd[2]))
                last_t0 = teacher.t0
            env.step(targets)
        return rows

    forgetful = touchdowns(dataclasses.replace(TeacherConfig(), heading_memory=0.0))
    assert len(forgetful) >= 4
    for psi_star, psi, t_step, wz in forgetful:
        assert psi_star == pytest.approx(psi + wz * t_step, abs=1e-9)
    integral = touchdowns(TeacherConfig())
    assert max(abs(a[0] - (a[1] + a[3] * a[2])) for a in integral) > 1e-3  # the default carries the lag along


def test_velocity_feedforward_follows_the_command_or_the_last_steps_measured_speed(env):
    """The feed-forward is the cubic of the (slewed) commanded v_x, or with ``feedforward_on="measured"`` of the last
    completed step's mean measured v_x (c0 during the first step): a function of what a window of observations
    shows, unlike the integrator it replaces."""
    coeffs = (-0.03, 0.2, 0.07, 0.25)

    def poly(v):
        return coeffs[0] + coeffs[1] * v + coeffs[2] * v * v + coeffs[3] * v ** 3

    def walk(on):
        env.reset(seed=0)
        teacher = Teacher(env.model, dataclasses.replace(TeacherConfig(), velocity_feedforward=coeffs,
                                                         feedforward_on=on))
        teacher.reset(env.data)
        rows = []
        for _ in range(60):
            samples = list(teacher.vx_samples)
            steps = teacher.steps_taken
            targets, info = teacher.act(env.data, (0.5, 0.0, 0.0))
            rows.append((info["feedforward"], teacher.cmd[0], samples, steps, teacher.steps_taken))
            env.step(targets)
        return rows

    for ff, vx, _, _, _ in walk("command"):
        assert ff == pytest.approx(poly(vx), abs=1e-12)
    measured = walk("measured")
    assert all(ff == pytest.approx(coeffs[0]) for ff, _, _, _, after in measured if after == 0)
    switches = [(ff, samples) for ff, _, samples, before, after in measured if after == before + 1]
    assert len(switches) >= 2
    for ff, samples in switches:  # on a touchdown tick: the step that just ended
        assert ff == pytest.approx(poly(float(np.mean(samples))), abs=1e-12)
    assert TeacherConfig().velocity_feedforward == (0.0, 0.0, 0.0, 0.0)  # off by default


def test_teacher_tick_comes_from_the_env_and_a_bad_one_is_named(env):
    """The gait clock and the command slew advance by the env's control tick, not a literal."""
    assert Teacher(env.model).dt == env.config.control_dt == 0.02

    def first_tick(dt):
        env.reset(seed=0)
        teacher = Teacher(env.model, control_dt=dt)
        teacher.reset(env.data)
        teacher.act(env.data, (1.0, 0.0, 1.0))  # beyond one tick's slew at either dt
        return teacher.phase, teacher.cmd.copy()

    (p1, c1), (p2, c2) = first_tick(0.02), first_tick(0.04)
    assert p2 == pytest.approx(2 * p1) and np.allclose(c2, 2 * c1)  # clock and slew scale with the tick
    with pytest.raises(ConfigError, match="control_dt"):
        Teacher(env.model, control_dt=0.0)


def test_the_inner_foot_steps_first_when_asked():
    """first_step="inner": a left turn starts in right stance (the left foot swings first), a right turn and a
    straight walk as the reference teacher does; the reference teacher always starts in left stance."""
    from ntp_lite.sim import DigitEnv
    from ntp_lite.teacher import Teacher, TeacherConfig

    env = DigitEnv()
    for first, yaw, stance in (("inner", 0.3, 1), ("inner", -0.3, 0), ("inner", 0.0, 0), ("right", 0.3, 0)):
        env.reset(options={"command": (0.5, 0.0, yaw)})  # from rest: the env's filtered command starts at zero
        t = Teacher(env.model, TeacherConfig(first_step=first))
        t.reset(env.data)
        stances = []
        for _ in range(3):
            targets, info = t.act(env.data, env.command)
            stances.append(info["stance"])
            env.step(targets)
        assert stances[1:] == [stance, stance], (first, yaw, stances)
