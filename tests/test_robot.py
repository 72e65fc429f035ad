"""Builder validation, the stand, names in code, bad options."""

from __future__ import annotations

import ast
import dataclasses
import re
from pathlib import Path

import mujoco
import numpy as np
import pytest

from ntp_lite import robot
from ntp_lite.config import ConfigError

PACKAGE = Path(robot.__file__).parent
SIDE_SIGN = {"left": 1.0, "right": -1.0}
MIRROR = np.diag([1.0, -1.0, 1.0])
MODEL_NAME = re.compile(r"(left|right)_[a-z][a-z_]*[a-z]")
# Human-skeleton keypoints (motion, retargeting) share the left_/right_ prefix but are not model names.
HUMAN_KEYPOINTS = {f"{side}_{k}" for side in ("left", "right")
                   for k in ("hip", "ankle", "heel", "toe", "shoulder", "wrist", "collar", "eye", "ear")}

# the builder's joint table (left side, nominal pose, relative to the torso origin): anchor, axis, range [deg], q_nom.
TABLE_4 = {
    "hip_roll": ((-0.0010, 0.0910, 0.0000), (-1.0, 0.0, 0.0), (-60, 60), 0.3330),
    "hip_yaw": ((-0.0450, 0.0931, -0.0505), (0.0, 0.0422, -0.9991), (-40, 40), -0.0266),
    "hip_pitch": ((-0.0451, 0.1000, -0.1182), (-0.0266, 0.9988, 0.0422), (-60, 90), 0.1924),
    "knee": ((0.0221, 0.1015, -0.2178), (0.0266, -0.9988, -0.0422), (-80, 58.4), 0.2290),
    "tarsus": ((-0.2652, 0.1111, -0.6269), (0.0266, -0.9988, -0.0422), (-50.3, 71.6), -0.2315),
    "toe_pitch": ((0.0053, 0.1313, -0.9342), (0.0266, -0.9988, -0.0422), (-44, 34), -0.0035),
    "toe_roll": ((0.0053, 0.1313, -0.9342), (0.8788, 0.0033, 0.4772), (-37, 33), -0.0555),
    "shoulder_roll": ((-0.0010, 0.1200, 0.4000), (-1.0, 0.0, 0.0), (-75, 75), -0.1055),
    "shoulder_pitch": ((-0.0565, 0.1088, 0.3976), (0.0, 0.9780, 0.2087), (-145, 145), 0.8949),
    "shoulder_yaw": ((-0.0745, 0.2408, 0.2581), (-0.1092, 0.2075, -0.9721), (-100, 100), -0.0086),
    "elbow": ((-0.0951, 0.3168, 0.0863), (-0.0086, 0.9777, 0.2096), (-77.5, 77.5), 0.3448),
}
# "direction of motion" (left side, +0.1 rad from nominal): site, expected displacement {axis: metres},
# expected world rotation-vector component {axis: rad}.
MOTION = {
    "hip_roll": ("left_foot_mid", {1: -0.100}, {0: -0.1}),
    "hip_yaw": ("left_foot_mid", {}, {2: -0.1}),
    "hip_pitch": ("left_foot_mid", {0: -0.089}, {1: 0.1}),
    "knee": ("left_foot_mid", {0: 0.042, 2: -0.027}, {0: 0.0, 1: 0.0, 2: 0.0}),
    "toe_pitch": ("left_foot_mid", {}, {1: -0.1}),
    "toe_roll": ("left_foot_mid", {}, {0: 0.0879, 1: 0.0003, 2: 0.0477}),  # 0.1 rad about its inclined axis
    "shoulder_pitch": ("left_hand", {0: -0.062, 2: -0.016}, {}),
    "shoulder_roll": ("left_hand", {1: -0.059, 2: -0.018}, {}),
    "elbow": ("left_hand", {0: -0.027, 2: -0.021}, {}),
}


@pytest.fixture(scope="module")
def model():
    return robot.build_model()


@pytest.fixture(scope="module")
def idx(model):
    return robot.Indices.of(model)


def _id(model, kind, name):
    i = mujoco.mj_name2id(model, kind, name)
    assert i >= 0, f"model has no {kind} named {name!r}"
    return i


def _jid(model, name):
    return _id(model, mujoco.mjtObj.mjOBJ_JOINT, name)


def _qadr(model, name):
    return int(model.jnt_qposadr[_jid(model, name)])


def _at_key(model):
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, robot.Indices.of(model).key_stand)
    mujoco.mj_forward(model, data)
    return data


def _couple(model, qpos):
    """Impose tarsus = c0 - knee on both sides (c0 negated on the right)."""
    for side, sign in SIDE_SIGN.items():
        qpos[_qadr(model, f"{side}_tarsus")] = sign * robot.TARSUS_C0 - qpos[_qadr(model, f"{side}_knee")]
    return qpos


def _rotvec(r_new, r_old):
    """World-frame rotation vector of r_new · r_oldᵀ [rad]."""
    quat, vec = np.zeros(4), np.zeros(3)
    mujoco.mju_mat2Quat(quat, (r_new @ r_old.T).ravel())
    mujoco.mju_quat2Vel(vec, quat, 1.0)
    return vec


# ----------------------------------------------------------------------------------------------------------
def test_v1_structure(model):
    assert (model.nq, model.nv, model.nu, model.neq) == (29, 28, 20, 2)
    assert all(model.eq_type[i] == mujoco.mjtEq.mjEQ_JOINT for i in range(model.neq))
    free = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    assert free == [0]
    assert model.nv - model.neq == 26  # independent DoF


def test_v2_actuator_order_and_index_maps(model, idx):
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(model.nu)]
    assert names == list(robot.ACTUATED_JOINTS)
    assert names[:6] == ["left_hip_roll", "left_hip_yaw", "left_hip_pitch", "left_knee", "left_toe_pitch",
                         "left_toe_roll"]
    for i, n in enumerate(names):  # each actuator drives the joint of its own name
        assert model.actuator_trnid[i, 0] == _jid(model, n)
    expected_qpos = [7, 8, 9, 10, 12, 13, 14, 15, 16, 17, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28]
    np.testing.assert_array_equal(idx.act_qpos, expected_qpos)
    np.testing.assert_array_equal(idx.act_dof, np.array(expected_qpos) - 1)
    np.testing.assert_array_equal(idx.tarsus_qpos, [11, 18])
    np.testing.assert_array_equal(idx.knee_qpos, [10, 17])


def test_v3_angle_units(model):
    j = _jid(model, "left_knee")
    np.testing.assert_allclose(model.jnt_range[j], [-1.3963, 1.0193], atol=1e-4)
    np.testing.assert_allclose(model.qpos0[model.jnt_qposadr[j]], 0.2290, atol=1e-4)


def test_v4_mass(model):
    def subtree(name):
        return model.body_subtreemass[_id(model, mujoco.mjtObj.mjOBJ_BODY, name)]

    total = model.body_subtreemass[0]
    assert 46.0 <= total <= 48.5
    assert abs(total - 47.925) <= 0.01
    assert abs(model.body_mass[_id(model, mujoco.mjtObj.mjOBJ_BODY, "torso")] - 15.028) <= 0.01
    for side in robot.SIDES:
        assert abs(subtree(f"{side}_hip_roll_link") - 12.856) <= 0.01
        assert abs(subtree(f"{side}_shoulder_roll_link") - 3.591) <= 0.01


def test_v5_anchors_and_axes(model):
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)  # qpos0 = nominal pose
    torso = data.xpos[_id(model, mujoco.mjtObj.mjOBJ_BODY, "torso")]
    for side, sign in SIDE_SIGN.items():
        for joint, (anchor, axis, rng_deg, q_nom) in TABLE_4.items():
            j = _jid(model, f"{side}_{joint}")
            m = np.eye(3) if side == "left" else MIRROR
            msg = f"{side}_{joint}"
            np.testing.assert_allclose(data.xanchor[j] - torso, m @ anchor, atol=5e-4, err_msg=msg)
            a = m @ np.array(axis)
            np.testing.assert_allclose(data.xaxis[j], a / np.linalg.norm(a), atol=1e-3, err_msg=msg)
            lo, hi = np.deg2rad(rng_deg)
            expected = (lo, hi) if side == "left" else (-hi, -lo)
            np.testing.assert_allclose(model.jnt_range[j], expected, atol=1e-6)
            assert model.qpos0[model.jnt_qposadr[j]] == pytest.approx(sign * q_nom, abs=1e-9)
            assert robot.nominal_qpos_joint(f"{side}_{joint}") == pytest.approx(sign * q_nom, abs=1e-12)


def test_v6_com_at_keyframe(model, idx):
    data = _at_key(model)
    com = data.subtree_com[idx.torso]
    np.testing.assert_allclose(com - data.qpos[:3], [-0.0365, 0.0, -0.0443], atol=3e-3)
    assert abs(com[2] - 0.956) <= 3e-3
    assert 0.90 <= robot.summary(model)["com_height_m"] <= 0.97


def test_v7_feet(model, idx):
    data = _at_key(model)
    torso = data.qpos[:3]
    left, right = (data.site_xpos[s] - torso for s in idx.foot_sites)
    np.testing.assert_allclose(left[:2], [0.0188, 0.1309], atol=2e-3)
    np.testing.assert_allclose(right[:2], [0.0188, -0.1309], atol=2e-3)
    assert abs(np.linalg.norm(left[:2] - right[:2]) - 0.262) <= 2e-3
    for side, site in zip(robot.SIDES, idx.foot_sites, strict=True):
        assert data.site_xmat[site].reshape(3, 3)[2, 2] > 0.9998  # sole z-axis · world z
        toe = data.xanchor[_jid(model, f"{side}_toe_pitch")]
        assert abs(toe[2] - data.site_xpos[site][2] - 0.066) <= 2e-3
    # soles are flat and 0.5 mm above the floor at the keyframe
    np.testing.assert_allclose(data.site_xpos[idx.foot_sites][:, 2], 0.0005, atol=1e-6)


def test_v8_two_link_leg(model):
    """Hip-pitch anchor -> toe joint is a planar 2-link arm: |p|² = a² + b² + 2ab·cos(q_knee + φ)."""
    data = mujoco.MjData(model)
    knees = np.linspace(-1.2, 0.85, 41)
    dist2 = []
    for k in knees:
        data.qpos[:] = model.qpos0
        data.qpos[_qadr(model, "left_knee")] = k
        _couple(model, data.qpos)
        mujoco.mj_kinematics(model, data)
        p = data.xanchor[_jid(model, "left_toe_pitch")] - data.xanchor[_jid(model, "left_hip_pitch")]
        dist2.append(p @ p)
    basis = np.stack([np.ones_like(knees), np.cos(knees), np.sin(knees)], axis=1)
    (c, bc, bs), *_ = np.linalg.lstsq(basis, np.array(dist2), rcond=None)
    two_ab, phi = np.hypot(bc, bs), np.arctan2(-bs, bc)
    a = np.sqrt((c + np.sqrt(c * c - two_ab * two_ab)) / 2)
    b = two_ab / (2 * a)
    assert abs(a - 0.5294) < 2e-3 and abs(b - 0.4998) < 2e-3 and abs(phi - (-1.5355)) < 5e-3
    resid = np.sqrt(np.maximum(basis @ [c, bc, bs], 0)) - np.sqrt(dist2)
    assert np.abs(resid).max() < 1e-3
    nominal = np.sqrt(np.interp(robot.nominal_qpos_joint("left_knee"), knees, dist2))
    assert abs(nominal - 0.818) < 2e-3


def test_v9_knee_leaves_foot_orientation_alone(model):
    data = mujoco.MjData(model)
    ref = {}
    for k in np.linspace(-1.2, 0.85, 21):
        for side, sign in SIDE_SIGN.items():
            data.qpos[:] = model.qpos0
            data.qpos[_qadr(model, f"{side}_knee")] = sign * k
            _couple(model, data.qpos)
            mujoco.mj_kinematics(model, data)
            r = data.xmat[_id(model, mujoco.mjtObj.mjOBJ_BODY, f"{side}_foot")].reshape(3, 3).copy()
            ref.setdefault(side, r)
            assert np.linalg.norm(_rotvec(r, ref[side])) < 1e-6


@pytest.mark.parametrize("joint", sorted(MOTION))
def test_v10_direction_of_motion(model, joint):
    site_l, dpos, drot = MOTION[joint]
    moves = {}
    for side, sign in SIDE_SIGN.items():
        data = mujoco.MjData(model)
        site = _id(model, mujoco.mjtObj.mjOBJ_SITE, site_l.replace("left", side))
        frames = []
        for delta in (0.0, 0.1):
            data.qpos[:] = model.qpos0
            data.qpos[_qadr(model, f"{side}_{joint}")] += sign * delta  # right side: negated Δq
            _couple(model, data.qpos)
            mujoco.mj_kinematics(model, data)
            frames.append((data.site_xpos[site].copy(), data.site_xmat[site].reshape(3, 3).copy()))
        moves[side] = (frames[1][0] - frames[0][0], _rotvec(frames[1][1], frames[0][1]))
    dp, dr = moves["left"]
    for axis, value in dpos.items():
        assert np.sign(dp[axis]) == np.sign(value) and abs(dp[axis] - value) <= 5e-3, (joint, axis, dp)
    for axis, value in drot.items():
        assert abs(dr[axis] - value) <= 5e-3, (joint, axis, dr)
    # the right side, moved by -Δq, mirrors the left: positions (x, -y, z), rotation vectors (-x, y, -z)
    np.testing.assert_allclose(moves["right"][0], MIRROR @ dp, atol=1e-9)
    np.testing.assert_allclose(moves["right"][1], -(MIRROR @ dr), atol=1e-9)


def test_v11_mirror_symmetry(model):
    rng = np.random.default_rng(0)
    data = mujoco.MjData(model)
    left_bodies = [i for i in range(model.nbody) if model.body(i).name.startswith("left_")]
    assert len(left_bodies) == 11  # 7 leg + 4 arm links
    for _ in range(10):
        data.qpos[:] = model.qpos0
        for name in (*robot.LEG_JOINTS, *robot.ARM_JOINTS):
            j = _jid(model, f"left_{name}")
            q = rng.uniform(*model.jnt_range[j])
            data.qpos[model.jnt_qposadr[j]] = q
            data.qpos[_qadr(model, f"right_{name}")] = -q
        mujoco.mj_kinematics(model, data)
        for b in left_bodies:
            rb = _id(model, mujoco.mjtObj.mjOBJ_BODY, model.body(b).name.replace("left_", "right_", 1))
            np.testing.assert_allclose(data.xpos[rb], MIRROR @ data.xpos[b], atol=1e-9)
            np.testing.assert_allclose(data.xipos[rb], MIRROR @ data.xipos[b], atol=1e-9)
            rot_l = data.xmat[b].reshape(3, 3)
            np.testing.assert_allclose(data.xmat[rb].reshape(3, 3), MIRROR @ rot_l @ MIRROR, atol=1e-9)


def test_v12_coupling_at_keyframe(model, idx):
    data = _at_key(model)
    c0 = np.array([robot.TARSUS_C0, -robot.TARSUS_C0])
    np.testing.assert_allclose(data.qpos[idx.tarsus_qpos], c0 - data.qpos[idx.knee_qpos], atol=1e-9)
    eq_rows = data.efc_type[: data.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY
    assert eq_rows.sum() == 2
    assert np.abs(data.efc_pos[: data.nefc][eq_rows]).max() < 1e-9


def test_v14_contacts(model, idx):
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, idx.key_stand)
    data.qpos[2] -= 0.0006  # soles 0.1 mm into the floor
    mujoco.mj_forward(model, data)
    pairs = [(data.contact.geom1[i], data.contact.geom2[i]) for i in range(data.ncon)]
    assert len(pairs) == 8
    for g in idx.foot_geoms:
        assert sum(g in p and idx.floor_geom in p for p in pairs) == 4
    assert all(idx.floor_geom in p for p in pairs)  # no robot-robot contact
    # a robot lying on its back: the torso box touches the floor
    mujoco.mj_resetDataKeyframe(model, data, idx.key_stand)
    data.qpos[2], data.qpos[3:7] = 0.08, [np.cos(np.pi / 4), 0, -np.sin(np.pi / 4), 0]
    mujoco.mj_forward(model, data)
    torso_geom = _id(model, mujoco.mjtObj.mjOBJ_GEOM, "torso")
    assert any({data.contact.geom1[i], data.contact.geom2[i]} == {torso_geom, idx.floor_geom}
               for i in range(data.ncon))


def test_v15_servo_law(model, idx):
    data = _at_key(model)
    data.ctrl[:] = data.qpos[idx.act_qpos] + 0.01
    mujoco.mj_forward(model, data)
    kp = np.array([robot.SERVO_GAINS[n.split("_", 1)[1]][0] for n in robot.ACTUATED_JOINTS])
    np.testing.assert_allclose(data.actuator_force, 0.01 * kp, rtol=1e-6)
    np.testing.assert_allclose(model.actuator_gainprm[:, 0], kp)
    assert not model.actuator_ctrllimited.any() and model.actuator_forcelimited.all()


def test_tarsus_follows_knee_under_pd(model, idx):
    data = _at_key(model)
    c0 = np.array([robot.TARSUS_C0, -robot.TARSUS_C0])
    worst = 0.0
    for _ in range(2000):  # 2 s holding the keyframe targets
        mujoco.mj_step(model, data)
        worst = max(worst, np.abs(data.qpos[idx.tarsus_qpos] - (c0 - data.qpos[idx.knee_qpos])).max())
    assert worst < 0.01
    assert data.qpos[2] > 0.9  # and it is still standing


def _stand(model, seconds=5.0):
    data = _at_key(model)
    z = np.empty(int(round(seconds / model.opt.timestep)))
    tilt = np.empty_like(z)
    for k in range(z.size):
        mujoco.mj_step(model, data)
        z[k] = data.qpos[2]
        tilt[k] = np.arccos(np.clip(data.xmat[1, 8], -1, 1))  # torso z-axis · world z
    return z, tilt


def test_stand_under_pd_kit_gains(model):
    """Holding ctrl = q_nom for 5 s with the kit gains: no fall, base within 3.5 cm of its start height.

    Measured: start 1.0007 m, minimum 0.9698 m at 0.18 s (a 3.1 cm transient dip), settles at 0.9766 m.
    """
    z, tilt = _stand(model)
    start = model.key_qpos[0, 2]
    assert start == pytest.approx(1.0007, abs=1e-4)
    assert start - z.min() < 0.035
    assert abs(z[-1] - 0.972) < 0.01  # settled height, V13
    assert np.rad2deg(tilt.max()) < 3.0
    assert np.ptp(z[-1000:]) < 1e-3  # at rest in the last second


def test_v13_stand_stiff_toes():
    """V13 as written: toe pitch kp 800 / kv 20; settles at 0.972 ± 0.01 m, torso tilt < 3°, dip < 3 cm."""
    model = robot.build_model()
    for side in robot.SIDES:
        a = _id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{side}_toe_pitch")
        model.actuator_gainprm[a, 0], model.actuator_biasprm[a, 1:3] = 800.0, (-800.0, -20.0)
    z, tilt = _stand(model)
    assert abs(z[-1] - 0.972) < 0.01
    assert model.key_qpos[0, 2] - z.min() < 0.03
    assert np.rad2deg(tilt.max()) < 3.0


# ----------------------------------------------------------------------------------------------------------
def _model_names_in_source() -> set[str]:
    """String literals in ntp_lite/*.py that look like model names: 'left_xxx', 'right_xxx', f'{side}_xxx'."""
    names = set()
    for path in PACKAGE.glob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str):
                if MODEL_NAME.fullmatch(node.value):
                    names.add(node.value)
            elif isinstance(node, ast.JoinedStr) and len(node.values) == 2:
                var, rest = node.values
                if (isinstance(var, ast.FormattedValue) and isinstance(var.value, ast.Name)
                        and var.value.id in ("side", "s", "sd") and isinstance(rest, ast.Constant)
                        and isinstance(rest.value, str) and MODEL_NAME.fullmatch(f"left{rest.value}")):
                    names.update(f"{side}{rest.value}" for side in robot.SIDES)
    return names


def test_every_model_name_used_in_code_exists(model):
    kinds = (mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_SITE,
             mujoco.mjtObj.mjOBJ_GEOM, mujoco.mjtObj.mjOBJ_ACTUATOR, mujoco.mjtObj.mjOBJ_EQUALITY,
             mujoco.mjtObj.mjOBJ_SENSOR)
    found = _model_names_in_source()
    assert {"left_foot_mid", "right_knee", "left_tarsus"} <= found  # the scan sees robot.py's names
    missing = sorted(n for n in found - HUMAN_KEYPOINTS
                     if all(mujoco.mj_name2id(model, k, n) < 0 for k in kinds))
    assert not missing, f"names used in ntp_lite but absent from the model: {missing}"
    constants = (*robot.ACTUATED_JOINTS, *robot.TARSUS_JOINTS)
    assert all(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) >= 0 for n in constants)
    assert all(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, n) >= 0
               for n in (*robot.FOOT_SITES, *robot.HAND_SITES, robot.IMU_SITE))
    for sensor in ("gyro", "accelerometer", "orientation", "com", "com_vel", "angmom"):
        assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, sensor) >= 0


@pytest.mark.parametrize("field, value", [
    ("leg_scale", -1.0), ("leg_scale", 0.0), ("variant", "full_springs"), ("floor_solref", (-0.005, 1.0)),
    ("floor_solref", (0.0005, 1.0)), ("floor_solimp", (0.9, 0.95)), ("floor_friction", (-1.0, 0.005, 0.0001)),
    ("timestep", 0.0), ("iterations", 0),
])
def test_bad_options_raise_config_error(field, value):
    with pytest.raises(ConfigError, match=field):
        dataclasses.replace(robot.RobotConfig.default(), **{field: value})


def test_leg_scale_changes_leg_length_only():
    short = robot.build_model(robot.RobotConfig(leg_scale=0.9))
    base = robot.build_model()
    assert short.nq == base.nq and short.body_subtreemass[0] == pytest.approx(base.body_subtreemass[0])
    assert short.key_qpos[0, 2] < base.key_qpos[0, 2] - 0.05  # shorter legs, lower standing height
    data = _at_key(short)
    np.testing.assert_allclose(data.site_xpos[robot.Indices.of(short).foot_sites][:, 2], 0.0005, atol=1e-6)


# ----------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    return robot.export_xml(tmp_path_factory.mktemp("robot") / "digit.xml")


def test_v17_pinocchio_parity(exported):
    pin = pytest.importorskip("pinocchio")
    from ntp_lite.pinocchio_io import load_pinocchio, mujoco_to_pinocchio_q, random_qpos

    mj = mujoco.MjModel.from_xml_path(str(exported))
    md = mujoco.MjData(mj)
    pm = load_pinocchio(exported)
    pd = pm.createData()
    assert (pm.nq, pm.nv) == (mj.nq, mj.nv)
    assert sum(i.mass for i in pm.inertias) == pytest.approx(mj.body_subtreemass[0], abs=1e-9)
    assert np.all(pm.armature[6:] == mj.dof_armature[6:]) and pm.armature.max() > 0
    sites = (*robot.FOOT_SITES, *robot.HAND_SITES)
    rng = np.random.default_rng(17)
    for _ in range(20):
        md.qpos[:] = _couple(mj, random_qpos(mj, rng))
        mujoco.mj_forward(mj, md)
        q = mujoco_to_pinocchio_q(md.qpos)
        pin.framesForwardKinematics(pm, pd, q)
        for s in sites:
            got = pd.oMf[pm.getFrameId(s)].translation
            np.testing.assert_allclose(got, md.site_xpos[_id(mj, mujoco.mjtObj.mjOBJ_SITE, s)], atol=1e-6)
        np.testing.assert_allclose(pin.centerOfMass(pm, pd, q), md.subtree_com[0], atol=1e-6)
        full = np.zeros((mj.nv, mj.nv))
        mujoco.mj_fullM(mj, md, full)
        np.testing.assert_allclose(pin.crba(pm, pd, q)[6:, 6:], full[6:, 6:], atol=1e-10)


def test_v18_pinocchio_limits(exported):
    pytest.importorskip("pinocchio")
    from ntp_lite.pinocchio_io import load_pinocchio

    mj = mujoco.MjModel.from_xml_path(str(exported))
    pm = load_pinocchio(exported)
    for j in range(1, mj.njnt):
        a = mj.jnt_qposadr[j]
        assert (pm.lowerPositionLimit[a], pm.upperPositionLimit[a]) == tuple(mj.jnt_range[j])


def test_pinocchio_quaternion_round_trip():
    from ntp_lite.pinocchio_io import mujoco_to_pinocchio_q, pinocchio_to_mujoco_q

    qpos = np.arange(2 * 29, dtype=float).reshape(2, 29)
    q = mujoco_to_pinocchio_q(qpos)
    np.testing.assert_array_equal(q[:, 3:7], qpos[:, [4, 5, 6, 3]])
    np.testing.assert_array_equal(pinocchio_to_mujoco_q(q), qpos)


def test_fk_parity_helper(exported):
    pytest.importorskip("pinocchio")
    from ntp_lite.pinocchio_io import PinocchioLoadError, fk_parity, load_pinocchio

    r = fk_parity(exported, n=5, seed=1)
    assert r["max_site_error_m"] < 1e-6 and r["max_com_error_m"] < 1e-6 and r["mass_error_kg"] < 1e-9
    with pytest.raises(PinocchioLoadError, match="missing.xml"):
        load_pinocchio(exported.parent / "missing.xml")


def test_joint_table_and_digit_comparison(model):
    table = robot.joint_table(model)
    assert len(table) == 22  # 20 actuated + 2 tarsus
    actuated = table[table.slot >= 0].sort_values("slot")
    assert list(actuated.index) == list(robot.ACTUATED_JOINTS)
    assert list(table[table.slot < 0].index) == list(robot.TARSUS_JOINTS)
    assert table.mass_kg.sum() + model.body_mass[robot.Indices.of(model).torso] == pytest.approx(
        model.body_subtreemass[0])
    knee = table.loc["left_knee"]
    assert knee.range_deg == (-80.0, 58.4) and knee.kp == 800.0 and knee.kv == 30.0
    assert table.loc["right_knee"].range_deg == (-58.4, 80.0)
    # kit force limits are the real motors' joint torque limits (toes: mapped A/B limits, checked separately)
    legs_arms = actuated[~actuated.index.str.contains("toe")]
    np.testing.assert_allclose(legs_arms.force_limit_Nm, legs_arms.digit_torque_limit_Nm, atol=0.1)
    comp = robot.digit_comparison(model)
    assert comp.loc["actuated"].tolist() == [20, 20] and comp.loc["dof", "kit"] == 26
    assert 1.45 < comp.loc["height_m", "kit"] < 1.6


def test_pinocchio_base_velocity_transform(exported):
    """Same kinetic energy of a random base twist in both libraries once qvel[0:3] is rotated (base frame)."""
    pin = pytest.importorskip("pinocchio")
    from ntp_lite import pinocchio_io as pio

    mj = mujoco.MjModel.from_xml_path(str(exported))
    md = mujoco.MjData(mj)
    pm = pio.load_pinocchio(exported)
    pd = pm.createData()
    rng = np.random.default_rng(5)
    for _ in range(5):
        md.qpos[:] = _couple(mj, pio.random_qpos(mj, rng))
        md.qvel[:] = 0.0
        md.qvel[:6] = rng.normal(size=6)  # base dofs carry no armature, so both energies are comparable
        mujoco.mj_forward(mj, md)
        m_qvel = np.zeros(mj.nv)
        mujoco.mj_mulM(mj, md, m_qvel, md.qvel)
        energy_mj = 0.5 * md.qvel @ m_qvel
        v = pio.mujoco_to_pinocchio_v(md.qpos, md.qvel)
        energy_pin = pin.computeKineticEnergy(pm, pd, pio.mujoco_to_pinocchio_q(md.qpos), v)
        assert energy_pin == pytest.approx(energy_mj, rel=1e-10)
        assert not np.allclose(v[:3], md.qvel[:3])  # the transform did something
