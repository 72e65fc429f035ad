"""The observation/action contract (ntp_lite.layout) held against the compiled model, the env and the datasets."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from ntp_lite import layout
from ntp_lite.dataset import _features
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
    feats = _features()
    assert feats["observation.state"]["names"] == layout.OBS_NAMES
    assert feats["action"]["names"] == layout.ACTION_NAMES
    env.close()
