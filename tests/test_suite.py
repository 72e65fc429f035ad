"""The dm_control face (ntp_lite.suite): dm_env conformance, and the same episode as the Gymnasium env."""

from __future__ import annotations

import unittest

import numpy as np
import pytest
from dm_env import test_utils

from ntp_lite import suite
from ntp_lite.sim import DigitEnv, EnvConfig
from ntp_lite.teacher import Teacher

CFG = EnvConfig.tiny()


class WalkConformance(test_utils.EnvironmentTestMixin, unittest.TestCase):
    """dm_env's own checks: specs, reset/step/last semantics, random actions within the action spec."""

    def make_object_under_test(self):
        return suite.load("walk", command=(0.4, 0.0, 0.0), config=CFG)


def _both(command, actions_from_gym, push=None):
    """Step both faces with the actions ``actions_from_gym`` picks on the Gymnasium env; return the traces."""
    dm = suite.load("walk", command=command, config=CFG)
    gym_env = DigitEnv(CFG)
    ts = dm.reset()
    obs, _ = gym_env.reset(options={"command": command})
    pick = actions_from_gym(gym_env)
    rows = [(obs, ts.observation["state"])]
    for k in range(CFG.max_steps):
        if push is not None and k == push[0]:
            gym_env.push(push[1], push[2])
            dm.task.push(push[1], push[2])
        a = pick()
        obs, _, term, trunc, _ = gym_env.step(a)
        ts = dm.step(a)
        rows.append((obs, ts.observation["state"]))
        if term or trunc or ts.last():
            return rows, (term, trunc), ts
    raise AssertionError("no episode end")


def _teacher(env):
    t = Teacher(env.model)
    t.reset(env.data)
    return lambda: t.act(env.data, env.command)[0]


def test_same_actions_same_observations_and_the_same_truncation():
    rows, (term, trunc), ts = _both((0.5, 0.0, 0.2), _teacher)
    assert len(rows) == CFG.max_steps + 1
    for k, (a, b) in enumerate(rows):
        np.testing.assert_array_equal(a, b, err_msg=f"step {k}")
    assert trunc and not term and ts.last() and ts.discount == 1.0


def test_a_fall_ends_both_at_the_same_step_with_discount_zero():
    rows, (term, trunc), ts = _both((0.0, 0.0, 0.0), lambda env: (lambda: np.zeros(20)))
    assert term and ts.last() and ts.discount == 0.0 and len(rows) < CFG.max_steps + 1
    np.testing.assert_array_equal(rows[-1][0], rows[-1][1])


def test_a_push_is_the_same_push():
    rows, (term, trunc), ts = _both((0.4, 0.0, 0.0), _teacher, push=(30, (0.0, 300.0), 0.1))
    for k, (a, b) in enumerate(rows):
        np.testing.assert_array_equal(a, b, err_msg=f"step {k}")
    assert not np.array_equal(rows[-1][0], _both((0.4, 0.0, 0.0), _teacher)[0][-1][0])  # the push did act


def test_renders_headless_and_rejects_bad_input():
    env = suite.load("walk", config=CFG)
    env.reset()
    img = env.physics.render(60, 80, camera_id="track")
    assert img.shape == (60, 80, 3) and img.std() > 0
    with pytest.raises(ValueError, match="task"):
        suite.load("run")
    with pytest.raises(ValueError, match="command"):
        suite.load("walk", command=(1.0, 2.0))
