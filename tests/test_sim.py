"""DigitEnv: Gymnasium contract, observation layout, commands, termination, rendering, determinism."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede the first `import mujoco`

import copy  # noqa: E402
import dataclasses  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import warnings  # noqa: E402

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

import ntp_lite  # noqa: E402,F401  (registers ntp_lite/Digit-v0)
from ntp_lite import robot  # noqa: E402
from ntp_lite.config import ConfigError  # noqa: E402
from ntp_lite.geometry import projected_gravity, yaw_of  # noqa: E402
from ntp_lite.layout import OBS_DIM, make_observation  # noqa: E402
from ntp_lite.sim import DigitEnv, EnvConfig  # noqa: E402

CMD, GYRO, GRAV, QPOS, QVEL = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 29), slice(29, 49)


@pytest.fixture(scope="module")
def env():
    e = DigitEnv()
    yield e
    e.close()


def _qpos_of(env, name):
    return env.data.qpos[env.model.jnt_qposadr[mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_JOINT, name)]]


def _qvel_of(env, name):
    return env.data.qvel[env.model.jnt_dofadr[mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_JOINT, name)]]


def test_check_env_passes():
    e = gym.make("ntp_lite/Digit-v0").unwrapped
    assert isinstance(e, DigitEnv)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium's advice on unbounded / unnormalised boxes
        check_env(e, skip_render_check=True)


def test_observation_layout(env):
    obs, info = env.reset(seed=0)
    assert obs.shape == (OBS_DIM,) and obs.dtype == np.float32 and env.observation_space.contains(obs)
    np.testing.assert_allclose(obs[GRAV], [0, 0, -1], atol=1e-7)  # upright
    np.testing.assert_array_equal(obs[CMD], 0.0)
    np.testing.assert_allclose(info["base_pos"], [0, 0, 1.0007], atol=1e-4)
    act = env.action_space.sample() * 0 + obs[QPOS]
    for _ in range(5):  # move a little so velocities and gyro are non-zero
        act[3] += 0.05
        obs, *_ = env.step(act)
    for i, name in enumerate(robot.ACTUATED_JOINTS):
        assert obs[QPOS][i] == np.float32(_qpos_of(env, name)), name
        assert obs[QVEL][i] == np.float32(_qvel_of(env, name)), name
    assert np.abs(obs[QVEL]).max() > 1e-3
    fresh = copy.copy(env.data)  # sensors evaluated at the current state (mj_step's lag one step)
    mujoco.mj_forward(env.model, fresh)
    gyro = fresh.sensor("gyro").data
    np.testing.assert_allclose(obs[GYRO], gyro, rtol=1e-5, atol=1e-6)  # base-frame angular velocity
    r = fresh.xmat[env.idx.torso].reshape(3, 3)
    np.testing.assert_allclose(obs[GRAV], r.T @ [0, 0, -1], atol=1e-6)
    # the action space is the actuated joints' range
    lo = [env.model.jnt_range[mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_JOINT, n), 0]
          for n in robot.ACTUATED_JOINTS]
    np.testing.assert_allclose(env.action_space.low, lo, rtol=1e-6)


def test_quaternion_helpers():
    rng = np.random.default_rng(0)
    quats = rng.normal(size=(50, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    g, yaw = projected_gravity(quats), yaw_of(quats)
    for q, gi, yi in zip(quats, g, yaw, strict=True):
        r = np.zeros(9)
        mujoco.mju_quat2Mat(r, q)
        r = r.reshape(3, 3)
        np.testing.assert_allclose(gi, r.T @ [0, 0, -1], atol=1e-12)
        np.testing.assert_allclose(yi, np.arctan2(r[1, 0], r[0, 0]), atol=1e-12)
    packed = make_observation(np.zeros((2, 7, 3)), np.ones((2, 7, 3)), g[:14].reshape(2, 7, 3),
                              np.zeros((2, 7, 20)), np.zeros((2, 7, 20)))
    assert packed.shape == (2, 7, OBS_DIM) and packed.dtype == np.float32


def test_holding_observed_positions_holds_the_pose(env):
    obs0, _ = env.reset(seed=0)
    target = obs0[QPOS].copy()
    for _ in range(50):  # 1 s
        obs, _, term, trunc, info = env.step(target)
        assert not term and not trunc
        np.testing.assert_array_equal(info["action"], target.astype(np.float64))
    # static PD sag under gravity (knee ≈ 0.078 rad at kp 800) but no drift, no fall
    assert np.abs(obs[QPOS] - target).max() < 0.1
    assert np.abs(obs[QVEL]).max() < 0.05
    assert info["base_pos"][2] > 0.96 and obs[GRAV][2] < -0.999


def test_action_is_clipped_to_joint_ranges(env):
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.full(20, 100.0, np.float32))
    np.testing.assert_allclose(info["action"], env.action_high)
    np.testing.assert_allclose(env.data.ctrl, env.action_high)


def test_command_via_reset_and_set_command_is_filtered(env):
    cmd = np.array([0.5, -0.2, 0.3])
    obs, info = env.reset(seed=0, options={"command": cmd})
    np.testing.assert_array_equal(obs[CMD], 0.0)  # the filter starts at rest
    np.testing.assert_array_equal(info["command_raw"], cmd)
    alpha = 1 - np.exp(-env.config.control_dt / env.config.command_tau)
    hold = obs[QPOS].copy()
    for k in range(1, 11):
        obs, *_ = env.step(hold)
        np.testing.assert_allclose(obs[CMD], cmd * (1 - (1 - alpha) ** k), rtol=1e-5)
    start = obs[CMD].astype(float)
    env.set_command((0.0, 0.0, -0.4))  # mid-episode
    obs, _, _, _, info = env.step(hold)
    new = np.array([0.0, 0.0, -0.4])
    np.testing.assert_allclose(obs[CMD], start + alpha * (new - start), rtol=1e-5, atol=1e-7)
    for _ in range(100):
        obs, *_ = env.step(hold)
    np.testing.assert_allclose(obs[CMD], [0.0, 0.0, -0.4], atol=1e-3)  # 2 s ≫ τ = 0.15 s
    obs, _ = env.reset(options={"command": cmd, "command_settled": True})
    np.testing.assert_allclose(obs[CMD], cmd, rtol=1e-6)
    with pytest.raises(ValueError, match="command"):
        env.set_command((1.0, 2.0))
    with pytest.raises(ValueError, match="command"):
        env.set_command((np.nan, 0.0, 0.0))


def test_termination_on_tilt(env):
    obs, _ = env.reset(seed=0)
    env.data.qpos[3:7] = [np.cos(np.deg2rad(35)), np.sin(np.deg2rad(35)), 0, 0]  # 70° roll
    mujoco.mj_forward(env.model, env.data)
    _, _, term, trunc, info = env.step(obs[QPOS])
    assert term and not trunc and info["fell"] and not info["diverged"]


def test_termination_on_fall_with_zero_gains():
    e = DigitEnv()
    e.model.actuator_gainprm[:, 0] = 0.0
    e.model.actuator_biasprm[:, 1:3] = 0.0
    obs, _ = e.reset(seed=0)
    for _ in range(150):  # 3 s
        obs, _, term, trunc, info = e.step(obs[QPOS])
        if term:
            break
    assert term and info["fell"] and not info["diverged"]
    assert info["base_pos"][2] < e.config.fall_height or np.arccos(-obs[GRAV][2]) > e.config.max_tilt


def test_nan_action_and_diverged_state_end_the_episode_without_raising(env, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its warnings to ./MUJOCO_LOG.TXT
    obs0, _ = env.reset(seed=0)
    obs, _, term, trunc, info = env.step(np.full(20, np.nan))
    assert term and info["diverged"] and info["fell"] and np.all(np.isfinite(obs))
    assert np.all(np.isfinite(env.data.ctrl))  # NaN never reached the servos
    env.reset(seed=0)
    env.data.qvel[:] = 1e12
    obs, _, term, _, info = env.step(obs0[QPOS])
    assert term and info["diverged"] and np.all(np.isfinite(obs))
    env.reset(seed=0)
    env.data.qpos[10] = np.nan
    obs, _, term, _, info = env.step(obs0[QPOS])
    assert term and info["diverged"] and np.all(np.isfinite(obs))
    obs, _ = env.reset(seed=0)  # and the env is usable again
    _, _, term, _, info = env.step(obs[QPOS])
    assert not term and not info["diverged"]
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(19))


def test_truncation_at_episode_seconds():
    e = DigitEnv(EnvConfig(episode_seconds=0.2))
    obs, _ = e.reset(seed=0)
    flags = [e.step(obs[QPOS])[3] for _ in range(10)]
    assert flags == [False] * 9 + [True]
    assert EnvConfig.tiny().max_steps == 100 and EnvConfig.default().substeps == 20


def test_determinism_same_actions_same_bytes():
    def run():
        e = DigitEnv()
        obs, _ = e.reset(seed=3, options={"command": (0.3, 0.0, 0.1)})
        rng = np.random.default_rng(3)
        out = [obs.tobytes()]
        for _ in range(25):
            a = obs[QPOS] + rng.normal(0, 0.05, 20).astype(np.float32)
            obs, *_ = e.step(a)
            out.append(obs.tobytes())
        return b"".join(out)

    assert run() == run()


@pytest.mark.parametrize("field, value", [
    ("control_dt", 0.0155), ("control_dt", -0.02), ("episode_seconds", 0.0), ("command_tau", -0.1),
    ("max_tilt", 4.0),
])
def test_bad_env_config_raises(field, value):
    with pytest.raises(ConfigError, match=field):
        dataclasses.replace(EnvConfig.default(), **{field: value})


RENDER_SCRIPT = """
import numpy as np, gymnasium as gym, ntp_lite
env = gym.make("ntp_lite/Digit-v0", render_mode="rgb_array").unwrapped
env.reset(seed=0)
img = env.render()
assert img.shape == (env.config.render_height, env.config.render_width, 3), img.shape
assert img.dtype == np.uint8, img.dtype
assert img.std() > 5, "blank image"
env.close()
print("ok", img.shape)
"""


def test_render_returns_rgb_array():
    # a fresh process, because MuJoCo picks its GL backend when first imported (maybe before this module)
    out = subprocess.run([sys.executable, "-c", RENDER_SCRIPT], env={**os.environ, "MUJOCO_GL": "egl"},
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().startswith("ok")


def test_stand_helper(env):
    from ntp_lite.sim import stand

    r = stand(env, 1.0)
    assert not r.fell and r.time.shape == r.height.shape == r.tilt.shape == (50,)
    assert r.start_height == pytest.approx(1.0007, abs=1e-4)
    assert r.start_height - r.height.min() < 0.035 and np.rad2deg(r.tilt.max()) < 3.0
    np.testing.assert_allclose(r.time[-1], 1.0)
