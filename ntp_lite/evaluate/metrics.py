"""What an evaluation measures: the path a command implies, each episode's tracking error and velocities, and the
summaries (bootstrap CI of the mean, the speed response)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from ntp_lite.layout import DT


def reference_path(command, steps: int, dt: float, xy0, yaw0: float) -> np.ndarray:
    """x*(t) for t = 0, dt, …: integrates a constant (vx, vy, yaw rate) from (xy0, yaw0). Shape (steps, 2)."""
    vx, vy, wz = command
    t = np.arange(steps) * dt
    if abs(wz) < 1e-9:
        dx = np.stack([vx * t, vy * t], axis=1)
    else:  # closed form of ∫ R(yaw0 + wz·τ)·(vx, vy) dτ, relative to yaw0
        s, c = np.sin(wz * t), np.cos(wz * t)
        dx = np.stack([(vx * s - vy * (1 - c)) / wz, (vx * (1 - c) + vy * s) / wz], axis=1)
    c0, s0 = np.cos(yaw0), np.sin(yaw0)
    R = np.array([[c0, -s0], [s0, c0]])
    return np.asarray(xy0)[None, :2] + dx @ R.T



# --- running cases ----------------------------------------------------------------------------------------------
@dataclass
class EvalResult:
    """Per-episode traces of a set of cases, in the cases' order; ``table()`` and ``summary()`` read them."""

    cases: pd.DataFrame
    errors: np.ndarray  # (N,) tracking error per episode [m]
    fell: np.ndarray  # (N,) bool
    fall_time: np.ndarray  # (N,) [s], nan if no fall
    paths: np.ndarray  # (N, T, 2) base xy
    refs: np.ndarray  # (N, T, 2) x*(t)
    yaw: np.ndarray  # (N, T)
    joint_pos: np.ndarray  # (N, T, 20)
    joint_vel: np.ndarray  # (N, T, 20)
    feet: np.ndarray  # (N, T, 2, 3) foot-site positions [m]
    contact: np.ndarray  # (N, T, 2) bool, foot touching the floor
    dt: float = DT  # the control step [s]

    @property
    def commands(self) -> np.ndarray:
        return self.cases[["vx", "vy", "yaw_rate"]].to_numpy()

    def achieved(self) -> np.ndarray:
        """(N, 3) heading-frame (vx, vy) [m/s] and yaw rate [rad/s], means over the last half of each episode."""
        v = np.diff(self.paths, axis=1) / self.dt  # world frame, (N, T-1, 2)
        c, s = np.cos(self.yaw[:, 1:]), np.sin(self.yaw[:, 1:])
        vh = np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], axis=-1)
        w = np.diff(np.unwrap(self.yaw, axis=1), axis=1) / self.dt
        half = slice(vh.shape[1] // 2, None)
        return np.concatenate([vh[:, half].mean(axis=1), w[:, half].mean(axis=1, keepdims=True)], axis=1)

    def table(self) -> pd.DataFrame:
        """One row per episode: the case, its tracking error, fall, fall time and achieved velocities."""
        a = self.achieved()
        return self.cases.assign(tracking_error=self.errors, fell=self.fell, fall_time=self.fall_time,
                                 achieved_vx=a[:, 0], achieved_vy=a[:, 1], achieved_yaw_rate=a[:, 2])

    def gait(self, skip_s: float = 2.0) -> pd.DataFrame:
        """One row per episode of ``ntp_lite.gait.gait_metrics`` (from ``skip_s`` on, up to a fall)."""
        from ntp_lite.gait import gait_metrics

        rows = []
        for i in range(len(self.errors)):
            T = int(round(self.fall_time[i] / self.dt)) if self.fell[i] else self.paths.shape[1]
            rows.append(gait_metrics(self.joint_pos[i, :T], self.joint_vel[i, :T], self.feet[i, :T],
                                     self.contact[i, :T], self.yaw[i, :T], self.dt, skip_s))
        return pd.concat([self.cases[["cell"]].reset_index(drop=True), pd.DataFrame(rows)], axis=1)

    def summary(self, bootstrap: int = 2000, seed: int = 0) -> dict:
        """The CLI's metrics over every episode: tracking error (mean, bootstrap 95 % CI), falls, velocities."""
        return _summary(self.table(), bootstrap, seed)

    def cells(self, bootstrap: int = 2000, seed: int = 0) -> pd.DataFrame:
        """:meth:`summary` per cell of the scenario (a yaw rate, a push, a friction, …), in the cases' order."""
        t = self.table()
        rows = [{"cell": name, **_summary(g, bootstrap, seed)} for name, g in t.groupby("cell", sort=False)]
        return pd.DataFrame(rows)


# The keys of an evaluation's summary (:meth:`EvalResult.summary`, the CLI's metrics), for readers that copy them.
SUMMARY_KEYS = ("tracking_error_mean", "tracking_error_ci95", "fall_rate", "falls", "episodes", "achieved_vx_mean",
                "achieved_vy_mean", "achieved_yaw_rate_mean", "speed_response_slope", "speed_response_offset")


def _summary(t: pd.DataFrame, bootstrap: int, seed: int) -> dict:
    err = t["tracking_error"].to_numpy()
    lo, hi = bootstrap_ci(err, bootstrap, seed)
    return {"tracking_error_mean": float(err.mean()), "tracking_error_ci95": [lo, hi],
            "fall_rate": float(t["fell"].mean()), "falls": int(t["fell"].sum()), "episodes": int(len(t)),
            "achieved_vx_mean": float(t["achieved_vx"].mean()), "achieved_vy_mean": float(t["achieved_vy"].mean()),
            "achieved_yaw_rate_mean": float(t["achieved_yaw_rate"].mean()), **speed_response(t)}


def speed_response(t: pd.DataFrame) -> dict:
    """Least-squares line achieved v_x ≈ offset + slope · commanded v_x over the episodes that did not fall (the
    protocol's commands span 0.35-0.70 m/s): a policy that follows its command has slope 1 and offset 0; one that
    drifts toward a speed of its own has slope < 1. None where fewer than 3 walked or the commands do not vary."""
    walked = t[~t["fell"].astype(bool)]
    cmd, got = walked["vx"].to_numpy(float), walked["achieved_vx"].to_numpy(float)
    if len(cmd) < 3 or np.ptp(cmd) < 1e-6:
        return {"speed_response_slope": None, "speed_response_offset": None}
    slope, offset = np.polyfit(cmd, got, 1)
    return {"speed_response_slope": float(slope), "speed_response_offset": float(offset)}


def bootstrap_ci(x: np.ndarray, n: int = 2000, seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean."""
    x = np.asarray(x, float)
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), size=(n, len(x)))].mean(axis=1)
    a = (1 - level) / 2
    return float(np.quantile(means, a)), float(np.quantile(means, 1 - a))
