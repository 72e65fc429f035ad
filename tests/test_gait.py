"""Gait numbers: debounced touchdowns, steps, slip and the knee's cycle-to-cycle spread on known signals."""

from __future__ import annotations

import numpy as np
import pytest

from ntp_lite.gait import LEFT_KNEE, gait_metrics, knee_cycles, touchdowns


def _walk(T=500, period=18, flicker=False, noise=0.0, seed=0):
    """Alternating stances of ``period`` frames, feet stepping 0.2 m forward each step along +x."""
    contact = np.zeros((T, 2), bool)
    feet = np.zeros((T, 2, 3))
    for k in range(T):
        side = (k // period) % 2
        contact[k, side] = True
        contact[k, 1 - side] = (k % period) < 2  # a short double support
    for side in range(2):
        x = 0.0
        for k in range(T):
            if not contact[k, side]:
                x = 0.2 * (k // period + 1)
            feet[k, side, 0] = x
    if flicker:
        contact[100, 0] = not contact[100, 0]
    t = np.arange(T)
    q = np.zeros((T, 20))
    dq = np.zeros((T, 20))
    rng = np.random.default_rng(seed)
    q[:, LEFT_KNEE] = 0.5 + 0.3 * np.sin(2 * np.pi * t / (2 * period)) + noise * rng.standard_normal(T)
    dq[:, LEFT_KNEE] = np.gradient(q[:, LEFT_KNEE], 0.02)
    return q, dq, feet, contact, np.zeros(T)


def test_touchdowns_alternate_and_ignore_flicker():
    _, _, _, contact, _ = _walk()
    td = touchdowns(contact)
    sides = [s for k, _, s in td if k > 0]
    assert len(sides) >= 20 and all(a != b for a, b in zip(sides[:-1], sides[1:], strict=True))
    _, _, _, flick, _ = _walk(flicker=True)
    assert len(touchdowns(flick)) == len(td)


def test_a_perfect_gait_has_no_spread_and_noise_has_some():
    q, dq, feet, contact, yaw = _walk()
    m = gait_metrics(q, dq, feet, contact, yaw, 0.02, skip_s=1.0)
    assert m["step_period_mean_s"] == pytest.approx(18 * 0.02)
    assert m["step_period_cv"] == pytest.approx(0.0, abs=1e-9)
    assert m["foot_slip_mean_m"] == pytest.approx(0.0, abs=1e-9)
    assert m["knee_cycle_spread_q_rad"] < 0.01 and m["cycles"] >= 8
    noisy = gait_metrics(*_walk(noise=0.05), 0.02, skip_s=1.0)
    assert noisy["knee_cycle_spread_q_rad"] > 0.03


def test_slip_and_too_few_steps():
    q, dq, feet, contact, yaw = _walk()
    k0 = np.flatnonzero(contact[:, 0])[45]  # mid-stance
    feet[k0:, 0, 1] += 0.05  # the left foot slides 5 cm sideways while standing
    m = gait_metrics(q, dq, feet, contact, yaw, 0.02, skip_s=0.0)
    assert m["foot_slip_mean_m"] == pytest.approx(0.05 / m["steps"], rel=0.3)  # one stance of all slid 5 cm
    short = gait_metrics(q[:30], dq[:30], feet[:30], contact[:30], yaw[:30], 0.02, skip_s=0.0)
    assert short["step_period_cv"] is None and short["knee_cycle_spread_q_rad"] is None
    assert knee_cycles(q[:, LEFT_KNEE], dq[:, LEFT_KNEE], [0, 36, 72]).shape == (2, 50, 2)
