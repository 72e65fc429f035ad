"""Gait quality from one closed-loop episode: steps, foot slip and the regularity of the knee's phase portrait.

The paper shows the left knee's phase portrait (joint position against velocity) at 0.5 m/s as a picture of a
regular gait. These functions put numbers on it, from traces any rollout records at 50 Hz:

* a **touchdown** of a foot is the first frame of a contact run of at least ``min_frames`` frames after at least
  ``min_frames`` frames in the air (so a flickering contact is not a step);
* ``step_period``: time between successive touchdowns of either foot [s]; ``step_length``: at a touchdown, the
  distance from the other foot along the heading [m]; both with their coefficient of variation (std / mean);
* ``foot_slip``: per stance (touchdown to lift-off), the horizontal distance the foot moved while on the floor [m];
* **knee cycle spread**: the left-knee trace is cut at left touchdowns into gait cycles, each resampled to
  ``phase_points`` points of phase; the spread is the mean over cycles of the RMS distance to the mean cycle,
  separately for position [rad] and velocity [rad/s]. 0 means every cycle retraces the same loop.
"""

from __future__ import annotations

import numpy as np

from ntp_lite.layout import joint

LEFT_KNEE = joint("left_knee")


def touchdowns(contact: np.ndarray, min_frames: int = 2) -> list[tuple[int, int, int]]:
    """[(touchdown frame, lift-off frame or T, side)] of debounced stances, sorted by touchdown; contact (T, 2)."""
    contact = np.asarray(contact, bool)
    out = []
    for side in range(contact.shape[1]):
        c = contact[:, side]
        edges = np.flatnonzero(np.diff(np.r_[False, c, False].astype(np.int8)))
        runs = list(zip(edges[::2], edges[1::2], strict=True))  # [start, end) of each contact run
        runs = [r for r in runs if r[1] - r[0] >= min_frames]
        merged: list[list[int]] = []
        for s, e in runs:  # a gap shorter than min_frames is flicker: the stance goes on
            if merged and s - merged[-1][1] < min_frames:
                merged[-1][1] = e
            else:
                merged.append([s, e])
        out += [(int(s), int(e), side) for s, e in merged]
    return sorted(out)


def _cv(x: np.ndarray) -> float | None:
    return float(np.std(x) / np.mean(x)) if len(x) >= 2 and np.mean(x) > 0 else None


def knee_cycles(q: np.ndarray, dq: np.ndarray, starts: list[int], phase_points: int = 50) -> np.ndarray:
    """(cycles, phase_points, 2) knee (position, velocity) per cycle between successive ``starts`` frames."""
    cycles = []
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        if b - a < 4:
            continue
        ph = np.linspace(0.0, 1.0, b - a + 1)
        grid = np.linspace(0.0, 1.0, phase_points)
        cycles.append(np.stack([np.interp(grid, ph, q[a:b + 1]), np.interp(grid, ph, dq[a:b + 1])], axis=1))
    return np.asarray(cycles).reshape(-1, phase_points, 2)


def gait_metrics(joint_pos: np.ndarray, joint_vel: np.ndarray, feet: np.ndarray, contact: np.ndarray,
                 yaw: np.ndarray, dt: float, skip_s: float = 2.0, min_frames: int = 2,
                 phase_points: int = 50) -> dict:
    """Gait numbers of one episode (module docstring); frames before ``skip_s`` (the start-up) are ignored.

    joint_pos, joint_vel (T, 20); feet (T, 2, 3) foot-site positions [m]; contact (T, 2) bool; yaw (T,) [rad].
    Values are None where the episode has too few steps.
    """
    T = len(joint_pos)
    k0 = int(round(skip_s / dt))
    stances = [s for s in touchdowns(contact[:T], min_frames) if s[0] >= k0 and s[0] > 0]
    td = np.array([s[0] for s in stances], int)
    out: dict = {"steps": len(stances)}
    out["step_period_mean_s"] = float(np.diff(td).mean() * dt) if len(td) >= 2 else None
    out["step_period_cv"] = _cv(np.diff(td) * dt) if len(td) >= 3 else None
    lengths = []
    for k, _, side in stances:
        heading = np.array([np.cos(yaw[k]), np.sin(yaw[k])])
        lengths.append(abs(float((feet[k, side, :2] - feet[k, 1 - side, :2]) @ heading)))
    lengths = np.asarray(lengths)
    out["step_length_mean_m"] = float(lengths.mean()) if len(lengths) else None
    out["step_length_cv"] = _cv(lengths)
    slips = [float(np.linalg.norm(feet[e - 1, side, :2] - feet[k, side, :2])) for k, e, side in stances if e < T]
    out["foot_slip_mean_m"] = float(np.mean(slips)) if slips else None
    left = [k for k, _, side in stances if side == 0]
    cyc = knee_cycles(joint_pos[:, LEFT_KNEE], joint_vel[:, LEFT_KNEE], left, phase_points)
    out["cycles"] = len(cyc)
    if len(cyc) >= 2:
        dev = np.sqrt(((cyc - cyc.mean(axis=0)) ** 2).mean(axis=1))  # (cycles, 2) RMS over phase
        out["knee_cycle_spread_q_rad"] = float(dev[:, 0].mean())
        out["knee_cycle_spread_dq_rads"] = float(dev[:, 1].mean())
    else:
        out["knee_cycle_spread_q_rad"] = out["knee_cycle_spread_dq_rads"] = None
    return out
