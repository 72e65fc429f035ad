"""Tests for ntp_lite.evaluate: the paper's tracking-error protocol (reference path, bootstrap, teacher)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ntp_lite import cli
from ntp_lite.config import ConfigError
from ntp_lite.evaluate import (
    EvalConfig,
    bootstrap_ci,
    evaluate,
    reference_path,
    sample_commands,
    teacher_factory,
)


def _integrate(command, steps, dt, xy0, yaw0, sub=200):
    """x*(t) by midpoint integration of ẋ = R(yaw0 + ω·t)·(vx, vy) with ``sub`` substeps per dt."""
    vx, vy, wz = command
    h = dt / sub
    xy = np.array(xy0[:2], float)
    out = [xy.copy()]
    t = 0.0
    for _ in range(steps - 1):
        for _ in range(sub):
            a = yaw0 + wz * (t + h / 2)
            xy += h * np.array([np.cos(a) * vx - np.sin(a) * vy, np.sin(a) * vx + np.cos(a) * vy])
            t += h
        out.append(xy.copy())
    return np.array(out)


@pytest.mark.parametrize("command", [(0.5, 0.0, 0.4), (0.35, 0.1, -0.3), (0.6, 0.0, 0.0), (0.4, -0.2, 0.0),
                                     (0.0, 0.0, 0.5)])
def test_reference_path_closed_form_equals_numerical_integration(command):
    xy0, yaw0 = np.array([1.5, -0.7, 0.98]), 0.8
    ref = reference_path(command, 101, 0.02, xy0, yaw0)
    assert ref.shape == (101, 2)
    np.testing.assert_allclose(ref, _integrate(command, 101, 0.02, xy0, yaw0), atol=1e-8)
    np.testing.assert_array_equal(ref[0], xy0[:2])


def test_reference_path_turns_a_full_circle():
    steps = 501
    w = 2 * np.pi / ((steps - 1) * 0.02)  # one turn in exactly 10 s
    ref = reference_path((0.5, 0.0, w), steps, 0.02, np.zeros(2), 0.0)
    assert np.linalg.norm(ref[-1]) < 1e-3  # back at the start after one turn
    radius = 0.5 / w
    assert np.max(np.abs(np.linalg.norm(ref - [0.0, radius], axis=1) - radius)) < 1e-9  # on the circle


def test_bootstrap_ci_contains_the_mean_and_is_reproducible():
    x = np.random.default_rng(0).exponential(0.4, size=60)
    lo, hi = bootstrap_ci(x, 2000, seed=1)
    assert lo < x.mean() < hi
    assert (lo, hi) == bootstrap_ci(x, 2000, seed=1)
    lo90, hi90 = bootstrap_ci(x, 2000, seed=1, level=0.90)
    assert lo <= lo90 and hi90 <= hi  # a lower level is a narrower interval
    # width ≈ 2·1.96·σ/√n for a near-normal mean
    assert hi - lo == pytest.approx(2 * 1.96 * x.std() / np.sqrt(len(x)), rel=0.25)
    assert bootstrap_ci(np.full(5, 0.3), 100) == (pytest.approx(0.3), pytest.approx(0.3))


def test_protocol_commands():
    cfg = EvalConfig.default()
    c = sample_commands(cfg, seed=0)
    assert c.shape == (245, 3)
    assert np.all((c[:, 0] >= 0.35) & (c[:, 0] <= 0.70)) and np.all(c[:, 1] == 0.0)
    assert np.all(np.abs(c[:, 2]) <= 0.4) and c[:, 2].min() < -0.3 and c[:, 2].max() > 0.3
    np.testing.assert_array_equal(c, sample_commands(cfg, seed=0))


def test_teacher_evaluation_on_two_tiny_episodes():
    cfg = dataclasses.replace(EvalConfig.tiny(), episodes=2)
    res = evaluate(teacher_factory, cfg, seed=0)
    T = int(round(cfg.seconds / 0.02))
    assert res.paths.shape == res.refs.shape == (2, T, 2) and res.joint_pos.shape == (2, T, 20)
    assert np.all(np.isfinite(res.errors)) and not res.fell.any() and np.all(np.isnan(res.fall_time))
    # the error is the protocol's mean planar distance to x*(t)
    np.testing.assert_allclose(res.errors, np.linalg.norm(res.paths - res.refs, axis=2).mean(axis=1))
    # x*(t) starts at the start pose (the keyframe) and follows the command
    for b in range(2):
        first = res.commands[b, 0] * 0.02 * np.array([1.0, 0.0])
        np.testing.assert_allclose(res.refs[b, 0], first, atol=1e-3)
    assert np.all(res.errors < 0.5)  # 2 s from rest: the start-up lag, not a fall
    assert np.all(res.paths[:, -1, 0] > 0.1)  # it did walk forward
    s = res.summary(cfg.bootstrap)
    assert s["episodes"] == 2 and s["falls"] == 0 and s["fall_rate"] == 0.0
    # the percentile bootstrap of two episodes' mean: resampled means are e1, (e1 + e2) / 2 or e2, a quarter of
    # them at each end, so its 95 % interval is exactly [min, max]
    assert s["tracking_error_mean"] == pytest.approx(res.errors.mean())
    assert s["tracking_error_ci95"] == pytest.approx([res.errors.min(), res.errors.max()])
    from ntp_lite.evaluate.metrics import SUMMARY_KEYS

    assert tuple(s) == SUMMARY_KEYS  # the one list of summary keys (student_lever copies them by it)


def test_cli_evaluate_teacher(tmp_path, capsys):
    assert cli.main(["evaluate", "--preset", "tiny", "--policy", "teacher", "--episodes", "2", "--out",
                     str(tmp_path)]) == 0
    m = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"tracking_error_mean", "tracking_error_ci95", "fall_rate", "episodes"} <= m.keys()
    assert m["episodes"] == 2 and np.isfinite(m["tracking_error_mean"])
    saved = np.load(m["errors"])
    assert Path(m["errors"]).parent.parent == tmp_path / "eval" and Path(m["errors"]).parent.name.startswith(
        "teacher-protocol-")
    assert saved["errors"].shape == (2,) and saved["errors"].mean() == pytest.approx(m["tracking_error_mean"])


def test_cli_evaluate_rejects_a_missing_checkpoint(tmp_path):
    with pytest.raises(ConfigError, match="--policy.*nope.safetensors"):
        cli.main(["evaluate", "--preset", "tiny", "--policy", str(tmp_path / "nope.safetensors"),
                  "--out", str(tmp_path)])
    assert not (tmp_path / "eval").exists()


@pytest.mark.parametrize("field, value", [("episodes", 0), ("seconds", -1.0), ("batch", 0)])
def test_bad_eval_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=f"EvalConfig.{field}"):
        EvalConfig(**{field: value})


# ----------------------------------------------------------------------------------------------------
# scenarios
from ntp_lite.evaluate import SCENARIOS, run_cases, world_model  # noqa: E402
from ntp_lite.sim import EnvConfig  # noqa: E402


def test_every_scenario_makes_the_same_cases_for_the_same_seed():
    cfg = EvalConfig.default()
    for name, make in SCENARIOS.items():
        a, b = make(cfg, 3), make(cfg, 3)
        pd_equal = a.equals(b)
        assert pd_equal, name
        assert len(a) == (cfg.episodes if name == "protocol" else cfg.repeats * a["cell"].nunique()), name
    yaw = SCENARIOS["yaw"](cfg, 0)
    assert sorted(yaw.groupby("cell")["yaw_rate"].first()) == sorted(cfg.yaw_rates)
    assert (yaw["vx"] == 0.5).all() and yaw["jitter_seed"].is_unique
    push = SCENARIOS["push"](cfg, 0)
    f = np.hypot(push["push_fx"], push["push_fy"])
    assert sorted(set(np.round(f, 6))) == sorted(cfg.push_forces) and push["cell"].nunique() == 16
    back = SCENARIOS["command"](cfg, 0)
    assert back["vx"].min() == -0.5


def test_world_applies_friction_payload_and_legs():
    import mujoco

    env_cfg = EnvConfig.tiny()
    plain = world_model(env_cfg, np.nan, 0.0, 1.0)
    heavy = world_model(env_cfg, 0.3, 10.0, 1.1)
    floor = mujoco.mj_name2id(plain, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    assert plain.geom_friction[floor, 0] == 1.0 and heavy.geom_friction[floor, 0] == pytest.approx(0.3)
    assert heavy.body_subtreemass[0] == pytest.approx(plain.body_subtreemass[0] + 10.0)
    assert heavy.key_qpos[0, 2] > plain.key_qpos[0, 2] + 0.03  # longer legs stand taller


def test_cases_of_several_worlds_come_back_in_order_and_a_shove_is_a_fall():
    cfg = dataclasses.replace(EvalConfig.tiny(), seconds=1.5, batch=3)
    from ntp_lite.evaluate import cases_table

    cases = cases_table([{"cell": "a", "vx": 0.3, "friction": 0.5}, {"cell": "shove", "vx": 0.3, "push_fx": 3000.0,
                    "push_time": 0.5, "push_duration": 0.2}, {"cell": "b", "vx": 0.3, "friction": 0.5},
                    {"cell": "c", "vx": 0.3}])
    res = run_cases(teacher_factory, cases, cfg)
    t = res.table()
    assert list(t["cell"]) == ["a", "shove", "b", "c"]
    assert t["fell"].tolist() == [False, True, False, False]
    assert 0.5 < t.loc[1, "fall_time"] < 1.5
    # a and b are the same case in the same world: the same episode
    np.testing.assert_array_equal(res.paths[0], res.paths[2])
    s = res.summary(cfg.bootstrap)
    assert s["falls"] == 1 and {"achieved_vx_mean", "achieved_vy_mean", "achieved_yaw_rate_mean"} <= s.keys()
    assert list(res.cells(cfg.bootstrap)["cell"]) == ["a", "shove", "b", "c"]


def test_a_batch_drops_its_ended_episodes_from_the_policy_and_keeps_every_record():
    """Episodes that fell leave the policy's batch (down to MIN_POLICY_BATCH rows, padded with ended ones) and the
    batch stops once all have ended; each episode is still exactly the one it is alone (the teacher is per env)."""
    from ntp_lite.evaluate import MIN_POLICY_BATCH, TeacherPolicy, cases_table, run_batch

    env_cfg = dataclasses.replace(EnvConfig.default(), episode_seconds=1.2)
    shove = {"push_fx": 3000.0, "push_duration": 0.2}
    rows = [{"cell": f"c{i}", "vx": 0.3, **({**shove, "push_time": 0.1 + 0.1 * i} if i < 4 else {})}
            for i in range(6)]

    class Recording(TeacherPolicy):
        def __init__(self):
            super().__init__()
            self.sizes = []

        def act(self, obs):
            self.sizes.append(len(obs))
            assert len(self.envs) == len(obs)  # the bound envs follow the rows the runner keeps
            return super().act(obs)

    policy = Recording()
    together = run_batch(policy, cases_table(rows), env_cfg)
    assert together["fell"].tolist() == [True] * 4 + [False] * 2
    assert policy.sizes[0] == 6 and min(policy.sizes) == MIN_POLICY_BATCH == policy.sizes[-1]
    assert all(a >= b for a, b in zip(policy.sizes, policy.sizes[1:], strict=False))
    for i, row in enumerate(rows):
        alone = run_batch(TeacherPolicy(), cases_table([row]), env_cfg)
        for key in ("xy", "yaw", "qj", "dqj", "feet", "contact", "fell", "fall_time"):
            np.testing.assert_array_equal(together[key][i], alone[key][0], err_msg=f"{key} of episode {i}")
    # all ended: the batch stops and the record repeats the last tick
    policy = Recording()
    ended = run_batch(policy, cases_table(rows[:2]), env_cfg)
    assert ended["fell"].all() and len(policy.sizes) < env_cfg.max_steps
    last = int(round(np.nanmax(ended["fall_time"]) / env_cfg.control_dt)) - 1  # the tick the last one fell
    np.testing.assert_array_equal(ended["xy"][:, -1], ended["xy"][:, last])


def test_speed_response_is_the_line_from_commanded_to_achieved_speed_of_the_episodes_that_walked():
    from ntp_lite.evaluate import speed_response

    cmd = np.array([0.35, 0.45, 0.55, 0.65, 0.70])
    follows = pd.DataFrame({"vx": cmd, "achieved_vx": cmd, "fell": False})
    assert speed_response(follows) == pytest.approx({"speed_response_slope": 1.0, "speed_response_offset": 0.0})
    drifts = follows.assign(achieved_vx=0.25 + 0.67 * cmd)  # toward a speed of its own
    drifts.loc[0, ["achieved_vx", "fell"]] = [0.0, True]  # a fall does not count
    assert speed_response(drifts) == pytest.approx({"speed_response_slope": 0.67, "speed_response_offset": 0.25})
    assert speed_response(follows.assign(fell=[True, True, True, False, False]))["speed_response_slope"] is None
    assert speed_response(follows.assign(vx=0.5))["speed_response_slope"] is None


def test_achieved_velocity_of_a_walking_teacher():
    cfg = dataclasses.replace(EvalConfig.tiny(), seconds=4.0, repeats=1)
    res = evaluate(teacher_factory, cfg, scenario="gait", command=(0.4, 0.0, 0.3))
    t = res.table()
    assert not t["fell"].any()
    assert t["achieved_vx"].iloc[0] == pytest.approx(0.4, abs=0.12)
    assert t["achieved_yaw_rate"].iloc[0] == pytest.approx(0.3, abs=0.12)
    assert abs(t["achieved_vy"].iloc[0]) < 0.1
    g = res.gait(skip_s=1.0)
    assert g["steps"].iloc[0] >= 5 and 0.25 < g["step_period_mean_s"].iloc[0] < 0.5


def test_cli_scenario_prints_cells_and_writes_the_table(tmp_path, capsys):
    assert cli.main(["evaluate", "--preset", "tiny", "--policy", "teacher", "--scenario", "push", "--push", "80@1.0",
                     "--out", str(tmp_path)]) == 0
    m = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("tracking_error_mean", "tracking_error_ci95", "fall_rate", "falls", "episodes", "achieved_vx_mean",
                "achieved_vy_mean", "achieved_yaw_rate_mean"):
        assert key in m, key
    assert m["scenario"] == "push" and [c["cell"] for c in m["cells"]] == ["push 80 N @ 90 deg"]
    import pandas as pd

    t = pd.read_csv(m["table"])
    assert len(t) == m["episodes"] == 1 and t["push_fy"].iloc[0] == pytest.approx(80.0)


@pytest.mark.parametrize("argv, named", [(["--scenario", "yaw", "--push", "80@1"], "--push"),
                                         (["--scenario", "push", "--push", "80"], "--push"),
                                         (["--scenario", "push", "--push", "80@9"], "--push"),
                                         (["--scenario", "friction", "--friction", "-1"], "--friction"),
                                         (["--scenario", "legs", "--leg-scale", "2"], "--leg-scale"),
                                         (["--scenario", "command", "--command", "1,2"], "--command"),
                                         (["--episodes", "0"], "--episodes"),
                                         (["--symmetric"], "--symmetric"),
                                         (["--command-feedback"], "--command-feedback")])
def test_bad_scenario_flags_name_the_flag(tmp_path, argv, named):
    with pytest.raises(ConfigError, match=named):
        cli.main(["evaluate", "--preset", "tiny", "--policy", "teacher", *argv, "--out", str(tmp_path)])
    assert not (tmp_path / "eval").exists()


def test_command_feedback_corrects_the_command_the_student_sees_by_its_error_to_the_commanded_path():
    """A robot that stands while told to walk lags its path: the policy inside sees its forward command raised by
    gain · lag, capped at the limit; a robot turned off its heading sees a yaw-rate correction toward it, and one
    on its path sees the command unchanged. The correction ramps in after ``start_s`` and never leaves the data's
    command envelope; ``keep`` carries each remaining env's state on."""
    from ntp_lite.evaluate import CommandFeedback, FeedbackPolicy
    from ntp_lite.geometry import yaw_of
    from ntp_lite.layout import ACTION_DIM, OBS_FIELDS
    from ntp_lite.sim import DigitEnv

    class Seen:  # a policy of observations only
        def reset(self, n):
            self.commands = []

        def act(self, obs):
            self.commands.append(obs[:, OBS_FIELDS["command"]].copy())
            return np.zeros((len(obs), ACTION_DIM), np.float32)

        def keep(self, mask):
            pass

    def standing(commands, feedback, turn=0.0, shift=0.0):
        """The command each env's policy saw at every tick while the robots stand (the envs are never stepped); the
        last one stands turned by ``turn`` and moved ``shift`` to its left of where its path starts."""
        envs = [DigitEnv(EnvConfig.default()) for _ in commands]
        obs = np.stack([e.reset(options={"command": c, "command_settled": True})[0] for e, c in zip(envs, commands,
                                                                                                   strict=True)])
        policy = FeedbackPolicy(Seen(), feedback)
        policy.bind(envs)
        policy.reset(len(envs))
        q = envs[-1].data.qpos  # the last env stands turned by ``turn`` against its heading target
        yaw = float(yaw_of(q[3:7])) + turn
        q[3:7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        q[0:2] += shift * np.array([-np.sin(yaw), np.cos(yaw)])
        for _ in range(60):
            policy.act(obs)
        return policy, envs, obs, np.array(policy.inner.commands)  # (ticks, envs, 3)

    dt = EnvConfig.default().control_dt
    now = CommandFeedback(gain_xy=0.3, gain_yaw=2.0, limit_xy=0.15, limit_yaw=0.25, lateral_steer=0.0, turn_in_s=0.0,
                          start_s=0.0, ramp_s=0.0)
    policy, envs, obs, seen = standing([(0.5, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)], now, turn=0.05)
    for k in range(60):
        lag = 0.5 * (k + 1) * dt  # env 0's path error [m], straight ahead
        assert seen[k, 0, 0] == pytest.approx(0.5 + min(0.3 * lag, 0.15), abs=1e-5)
        assert seen[k, 0, 1:] == pytest.approx([0.0, 0.0], abs=1e-5)
        assert seen[k, 1] == pytest.approx([0.0, 0.0, 0.0], abs=1e-6)
        assert seen[k, 2, 2] == pytest.approx(-min(2.0 * 0.05, 0.25), abs=1e-4) and abs(seen[k, 2, 0]) < 1e-5
    policy.keep(np.array([True, False, True]))
    policy.act(obs[[0, 2]])
    assert policy.inner.commands[-1][:, 0] == pytest.approx([0.65, 0.0], abs=1e-5)
    # ramped in: nothing before start_s, then a growing share of the same correction
    ramp = dataclasses.replace(now, start_s=0.4, ramp_s=0.4)
    seen = standing([(0.5, 0.0, 0.0)], ramp)[3][:, 0, 0]
    assert seen[:20] == pytest.approx(0.5, abs=1e-6)
    share = (np.arange(60) * dt - 0.4).clip(0, 0.4) / 0.4
    assert seen == pytest.approx(0.5 + share * np.minimum(0.3 * 0.5 * (np.arange(60) + 1) * dt, 0.15), abs=1e-5)
    # the envelope: at 0.8 m/s the forward correction stops at 0.85; a 0.4 rad/s turn at speed gets no more yaw
    seen = standing([(0.8, 0.0, 0.0), (0.5, 0.0, 0.4)], now, turn=-0.05)[3][-1]
    assert seen[0, 0] == pytest.approx(0.85, abs=1e-5)
    assert seen[1, 2] == pytest.approx(0.4, abs=1e-5) and seen[1, 0] > 0.6
    # steering toward the path: a robot 5 cm left of its straight path turns right by gain_yaw · atan(k e / (v + 0.1))
    # (without the rule its yaw rate is left alone); the sideways command corrects the same error as before
    steer = dataclasses.replace(now, lateral_steer=1.0)
    for fb, yaw in ((now, 0.0), (steer, -2.0 * np.arctan(0.05 / 0.6))):
        seen = standing([(0.5, 0.0, 0.0)], fb, shift=0.05)[3][-1, 0]
        assert seen[2] == pytest.approx(yaw, abs=1e-4) and seen[1] == pytest.approx(-0.3 * 0.05, abs=1e-4)
    # ... and walking backward it turns the other way (left), which carries it back toward the path: the robot
    # starts 2 cm left of the path, and it lags the path, which runs backward (no forward correction passes)
    seen = standing([(-0.25, 0.0, 0.0)], steer, shift=0.02)[3][-1, 0]
    assert seen[2] == pytest.approx(2.0 * np.arctan(0.02 / 0.35), abs=1e-4) and seen[0] == pytest.approx(-0.25)
    # turning in: the commanded yaw rate the student sees grows from 0 over turn_in_s (heading loop off here)
    turn_in = dataclasses.replace(now, gain_yaw=0.0, turn_in_s=0.4)
    seen = standing([(0.5, 0.0, 0.3)], turn_in)[3][:, 0, 2]
    assert seen == pytest.approx(0.3 * np.minimum(np.arange(60) * dt / 0.4, 1.0), abs=1e-5)
    # easing the speed in: the same ramp on the forward command (the forward loop off here), the yaw rate left alone
    speed_in = dataclasses.replace(now, gain_xy=0.0, gain_yaw=0.0, speed_in_s=0.4)
    seen = standing([(0.5, 0.0, 0.3)], speed_in)[3][:, 0]
    assert seen[:, 0] == pytest.approx(0.5 * np.minimum(np.arange(60) * dt / 0.4, 1.0), abs=1e-5)
    assert seen[:, 2] == pytest.approx(0.3, abs=1e-6)
    with pytest.raises(ConfigError, match="CommandFeedback.gain_xy"):
        CommandFeedback(gain_xy=-1.0)


def test_the_teacher_behind_the_policy_interface_needs_its_envs():
    from ntp_lite.evaluate import TeacherPolicy, bind
    from ntp_lite.sim import DigitEnv
    from ntp_lite.teacher import Teacher

    envs = [DigitEnv(EnvConfig.tiny()) for _ in range(2)]
    obs = np.stack([e.reset(options={"command": (0.3, 0.0, 0.0)})[0] for e in envs])
    policy = TeacherPolicy()
    with pytest.raises(ValueError, match="bind"):
        policy.reset(2)
    bind(policy, envs)
    policy.reset(2)
    direct = [Teacher(e.model) for e in envs]
    for t, e in zip(direct, envs, strict=True):
        t.reset(e.data)
    np.testing.assert_array_equal(policy.act(obs), np.stack([t.act(e.data, e.command)[0]
                                                              for t, e in zip(direct, envs, strict=True)]))
    policy.keep(np.array([False, True]))
    assert policy.envs == [envs[1]] and policy.act(obs[1:]).shape == (1, 20)
