"""The evaluation's settings and its scenarios: each a table of cases, one episode per row, the same for every
policy compared (the package docstring lists them)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from ntp_lite.config import ConfigError, Presets, param


@dataclass(frozen=True)
class EvalConfig(Presets):
    episodes: int = param(245, ge=1, integer=True)  # protocol episodes
    seconds: float = param(10.0, gt=0, unit="s")
    heading_velocity: tuple[float, float] = (0.35, 0.70)  # [m/s]
    yaw_rate: tuple[float, float] = (-0.4, 0.4)  # [rad/s]
    lateral: float = 0.0
    bootstrap: int = 2000
    batch: int = param(35, ge=1, integer=True)  # envs stepped together (one batched policy call per tick)
    # the other scenarios
    repeats: int = param(5, ge=1, integer=True)  # episodes per cell
    # σ [rad] of the per-episode joint offset at the start (not in the protocol)
    start_jitter: float = param(0.01, ge=0, le=0.1, unit="rad")
    speed: float = 0.5  # [m/s] forward command of the yaw, gait and sweep scenarios
    yaw_rates: tuple[float, ...] = (0.0, 0.05, -0.05, 0.1, -0.1, 0.2, -0.2, 0.3, -0.3, 0.4, -0.4)
    unseen_commands: tuple[tuple[float, float, float], ...] = ((-0.25, 0.0, 0.0), (-0.5, 0.0, 0.0),
                                                               (0.0, 0.15, 0.0), (0.0, -0.15, 0.0))
    push_forces: tuple[float, ...] = (40.0, 80.0, 120.0, 160.0)  # [N]
    push_directions: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0)  # [deg] 0 = forward, 90 = left
    push_time: float = param(4.0, gt=0, unit="s")  # [s]
    push_duration: float = 0.1  # [s]
    # floor sliding friction (the robot's floor: 1.0)
    frictions: tuple[float, ...] = param((0.2, 0.3, 0.5, 1.0), ge=0, length=-1)
    # [kg] on the torso (the robot: ~48 kg)
    payloads: tuple[float, ...] = param((0.0, 5.0, 10.0, 20.0), ge=0, length=-1, unit="kg")
    leg_scales: tuple[float, ...] = (0.9, 0.95, 1.0, 1.05, 1.1)

    @classmethod
    def tiny(cls) -> EvalConfig:
        return cls(episodes=4, seconds=2.0, bootstrap=200, batch=2, repeats=1, push_time=1.0,
                   yaw_rates=(0.0, 0.4), push_forces=(80.0,), push_directions=(90.0,), frictions=(0.3,),
                   payloads=(10.0,), leg_scales=(1.1,), unseen_commands=((-0.5, 0.0, 0.0),))



def sample_commands(cfg: EvalConfig, seed: int) -> np.ndarray:
    """(N, 3) constant commands (vx, vy, yaw rate) of the protocol."""
    rng = np.random.default_rng(seed)
    n = cfg.episodes
    return np.stack([rng.uniform(*cfg.heading_velocity, n), np.full(n, cfg.lateral), rng.uniform(*cfg.yaw_rate, n)],
                    axis=1)



# --- scenarios: one table of cases each ------------------------------------------------------------------------
CASE_COLUMNS = ("cell", "vx", "vy", "yaw_rate", "push_fx", "push_fy", "push_time", "push_duration", "friction",
                "payload", "leg_scale", "jitter_seed")


def cases_table(rows: list[dict]) -> pd.DataFrame:
    """Fill the defaults of a list of case dicts (no push, the robot's floor, no payload, nominal legs)."""
    base = {"vx": 0.0, "vy": 0.0, "yaw_rate": 0.0, "push_fx": 0.0, "push_fy": 0.0, "push_time": np.nan,
            "push_duration": 0.0, "friction": np.nan, "payload": 0.0, "leg_scale": 1.0, "jitter_seed": -1}
    return pd.DataFrame([{**base, **r} for r in rows], columns=list(CASE_COLUMNS))


def _repeat(cfg: EvalConfig, seed: int, cells: list[tuple[str, dict]]) -> pd.DataFrame:
    """``cfg.repeats`` episodes per cell, each from the stand pose jittered by its own seeded offset."""
    return cases_table([{"cell": name, **case, "jitter_seed": seed * 100_000 + i * cfg.repeats + r}
                   for i, (name, case) in enumerate(cells) for r in range(cfg.repeats)])


def protocol_cases(cfg: EvalConfig, seed: int) -> pd.DataFrame:
    """The paper's protocol: ``cfg.episodes`` random commands (:func:`sample_commands`), unperturbed starts."""
    c = sample_commands(cfg, seed)
    return cases_table([{"cell": "protocol", "vx": vx, "vy": vy, "yaw_rate": wz} for vx, vy, wz in c])


def yaw_cases(cfg: EvalConfig, seed: int) -> pd.DataFrame:
    """Trajectory adherence (the paper's figure): ``cfg.speed`` with each of ``cfg.yaw_rates``."""
    return _repeat(cfg, seed, [(f"yaw {w:+.2f}", {"vx": cfg.speed, "yaw_rate": w}) for w in cfg.yaw_rates])


def gait_cases(cfg: EvalConfig, seed: int, command=None) -> pd.DataFrame:
    """Straight walking at ``cfg.speed`` (or ``command``) for the gait numbers (``ntp_lite.gait``)."""
    vx, vy, wz = command if command is not None else (cfg.speed, 0.0, 0.0)
    return _repeat(cfg, seed, [("gait", {"vx": vx, "vy": vy, "yaw_rate": wz})])


def command_cases(cfg: EvalConfig, seed: int, command=None) -> pd.DataFrame:
    """Commands outside the action-labelled data (backward) or at its edge (lateral); or one ``command``."""
    cmds = [tuple(command)] if command is not None else list(cfg.unseen_commands)
    return _repeat(cfg, seed, [(f"command ({vx:+.2f}, {vy:+.2f}, {wz:+.2f})", {"vx": vx, "vy": vy, "yaw_rate": wz})
                               for vx, vy, wz in cmds])


def push_cases(cfg: EvalConfig, seed: int, command=None, push=None) -> pd.DataFrame:
    """Pushes of each force in each direction (0° = forward, 90° = left) at ``cfg.push_time``, walking straight."""
    vx, vy, wz = command if command is not None else (cfg.speed, 0.0, 0.0)
    forces, at = ((push[0],), push[1]) if push is not None else (cfg.push_forces, cfg.push_time)
    if not 0 < at < cfg.seconds:
        raise ConfigError(f"push time: {at!r} s; expected inside the episode, (0, {cfg.seconds}) s")
    cells = []
    for f in forces:
        for deg in cfg.push_directions:
            a = np.deg2rad(deg)
            cells.append((f"push {f:g} N @ {deg:g} deg", {"vx": vx, "vy": vy, "yaw_rate": wz, "push_fx": f * np.cos(a),
                                                          "push_fy": f * np.sin(a), "push_time": at,
                                                          "push_duration": cfg.push_duration}))
    return _repeat(cfg, seed, cells)


def _sweep(cfg, seed, column, values, unit, command):
    vx, vy, wz = command if command is not None else (cfg.speed, 0.0, 0.0)
    return _repeat(cfg, seed, [(f"{column} {v:g}{unit}", {"vx": vx, "vy": vy, "yaw_rate": wz, column: float(v)})
                               for v in values])


def friction_cases(cfg: EvalConfig, seed: int, command=None, friction=None) -> pd.DataFrame:
    """Floor sliding friction μ (the robot's floor has 1.0), walking straight."""
    return _sweep(cfg, seed, "friction", [friction] if friction is not None else cfg.frictions, "", command)


def payload_cases(cfg: EvalConfig, seed: int, command=None, payload=None) -> pd.DataFrame:
    """A point mass [kg] added at the torso's centre of mass, walking straight."""
    return _sweep(cfg, seed, "payload", [payload] if payload is not None else cfg.payloads, " kg", command)


def legs_cases(cfg: EvalConfig, seed: int, command=None, leg_scale=None) -> pd.DataFrame:
    """Every leg segment below the hip scaled (``RobotConfig.leg_scale``), walking straight."""
    return _sweep(cfg, seed, "leg_scale", [leg_scale] if leg_scale is not None else cfg.leg_scales, "x", command)


SCENARIOS = {"protocol": protocol_cases, "yaw": yaw_cases, "gait": gait_cases, "command": command_cases,
             "push": push_cases, "friction": friction_cases, "payload": payload_cases, "legs": legs_cases}
