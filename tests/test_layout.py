"""The observation/action contract (ntp_lite.layout) held against the compiled model, the env and the datasets."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from ntp_lite import layout
from ntp_lite.dataset import feature_spec
from ntp_lite.robot import build_model
from ntp_lite.sim import DigitEnv, EnvConfig


def test_fields_tile_the_observation_in_order():
    stops = 0
    for name, sl in layout.OBS_FIELDS.items():
        assert sl.start == stops, name
        stops = sl.stop
    assert stops == layout.OBS_DIM == len(layout.OBS_NAMES) == 49
    assert layout.ACTION_DIM == len(layout.JOINT_NAMES) == len(layout.ACTION_NAMES) == 20
    assert layout.DT == pytest.approx(1 / layout.FPS)
    assert layout.joint("left_knee") == 3
    with pytest.raises(KeyError, match="left_tail"):
        layout.joint("left_tail")


def test_the_compiled_model_actuates_the_joints_in_layout_order():
    model = build_model()
    actuated = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, int(model.actuator_trnid[a, 0]))
                for a in range(model.nu)]
    assert tuple(actuated) == layout.JOINT_NAMES  # ctrl[i] drives JOINT_NAMES[i]


def test_the_env_observation_is_the_layout():
    env = DigitEnv(EnvConfig.tiny())
    obs, _ = env.reset(options={"command": (0.3, 0.1, -0.2), "command_settled": True})
    d = env.data
    qpos = [d.qpos[env.model.jnt_qposadr[mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_JOINT, j)]]
            for j in layout.JOINT_NAMES]
    np.testing.assert_allclose(layout.field(obs, "joint_pos"), qpos, atol=1e-6)
    np.testing.assert_allclose(layout.field(obs, "command"), (0.3, 0.1, -0.2), atol=1e-6)
    np.testing.assert_allclose(layout.field(obs, "gravity"), (0, 0, -1), atol=0.05)
    assert env.observation_space.shape == (layout.OBS_DIM,) and env.action_space.shape == (layout.ACTION_DIM,)
    feats = feature_spec()
    assert feats["observation.state"]["names"] == layout.OBS_NAMES
    assert feats["action"]["names"] == layout.ACTION_NAMES
    env.close()


def test_the_mirror_map_is_the_robots_left_right_symmetry():
    rng = np.random.default_rng(0)
    obs, act = rng.normal(size=(4, layout.OBS_DIM)).astype(np.float32), rng.normal(size=(4, 20)).astype(np.float32)
    np.testing.assert_array_equal(layout.mirror_obs(layout.mirror_obs(obs)), obs)  # an involution
    np.testing.assert_array_equal(layout.mirror_action(layout.mirror_action(act)), act)
    import torch

    np.testing.assert_array_equal(layout.mirror_obs(torch.from_numpy(obs)).numpy(), layout.mirror_obs(obs))
    o = layout.mirror_obs(obs)
    np.testing.assert_array_equal(layout.field(o, "command"), layout.field(obs, "command") * [1, -1, -1])
    left, right = layout.joint("left_knee"), layout.joint("right_knee")
    np.testing.assert_array_equal(layout.field(o, "joint_pos")[:, left], -layout.field(obs, "joint_pos")[:, right])

    model = build_model()  # the bodies: every left body's twin has its mass and inertia, mirrored in y
    for b in range(model.nbody):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or ""
        if name.startswith("left_"):
            r = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "right_" + name[5:])
            assert model.body_mass[r] == pytest.approx(model.body_mass[b]), name
            np.testing.assert_allclose(model.body_inertia[r], model.body_inertia[b], err_msg=name)
            np.testing.assert_allclose(model.body_pos[r], model.body_pos[b] * [1, -1, 1], atol=1e-12, err_msg=name)
    env_a, env_b = DigitEnv(EnvConfig.tiny()), DigitEnv(EnvConfig.tiny())
    oa, _ = env_a.reset(options={"command": (0.4, 0.1, 0.25)})
    ob, _ = env_b.reset(options={"command": (0.4, -0.1, -0.25)})
    np.testing.assert_array_equal(ob, layout.mirror_obs(oa))  # the stand keyframe is its own mirror image
    for _ in range(5):  # mirrored targets, mirrored motion (the torso's centre of mass sits 0.2 mm off the plane)
        a = env_a.data.ctrl.copy() + rng.normal(0, 0.02, 20)
        oa, *_ = env_a.step(a)
        ob, *_ = env_b.step(layout.mirror_action(a))
    assert np.abs(ob - layout.mirror_obs(oa)).max() < 3e-3
    env_a.close()
    env_b.close()
