"""Tests for ntp_lite.evaluate: the paper's tracking-error protocol (reference path, bootstrap, teacher)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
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
    assert s["tracking_error_ci95"][0] <= s["tracking_error_mean"] <= s["tracking_error_ci95"][1]


def test_cli_evaluate_teacher(tmp_path, capsys):
    assert cli.main(["evaluate", "--preset", "tiny", "--policy", "teacher", "--episodes", "2", "--out",
                     str(tmp_path)]) == 0
    m = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"tracking_error_mean", "tracking_error_ci95", "fall_rate", "episodes"} <= m.keys()
    assert m["episodes"] == 2 and np.isfinite(m["tracking_error_mean"])
    saved = np.load(tmp_path / "eval" / "teacher-seed0.npz")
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
