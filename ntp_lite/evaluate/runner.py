"""Running cases: each group of cases (same friction, payload, legs) on one compiled model, stepped in lockstep
batches under one batched policy call per tick, in worker processes."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pandas as pd

from ntp_lite.config import ConfigError
from ntp_lite.evaluate.metrics import EvalResult, reference_path
from ntp_lite.evaluate.policies import Policy, bind
from ntp_lite.evaluate.scenarios import SCENARIOS, EvalConfig
from ntp_lite.geometry import yaw_of
from ntp_lite.layout import ACTION_DIM, OBS_FIELDS
from ntp_lite.robot import TORSO_BODY, build_model
from ntp_lite.sim import DigitEnv, EnvConfig, feet_on_floor, run_lockstep

GROUP = ["friction", "payload", "leg_scale"]  # what changes the compiled model: one model per group


def world_model(env_cfg: EnvConfig, friction: float, payload: float, leg_scale: float):
    """The compiled model of one group of cases."""
    robot = env_cfg.robot
    if np.isfinite(friction):
        robot = dataclasses.replace(robot, floor_friction=(float(friction), *robot.floor_friction[1:]))
    if leg_scale != robot.leg_scale:
        robot = dataclasses.replace(robot, leg_scale=float(leg_scale))
    model = build_model(robot)
    if payload:
        torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, TORSO_BODY)
        model.body_mass[torso] += payload  # a point mass at the torso's CoM: its inertia about the CoM is unchanged
        mujoco.mj_setConst(model, mujoco.MjData(model))
    return model


def run_batch(policy: Policy, cases: pd.DataFrame, env_cfg: EnvConfig, start_jitter: float = 0.0) -> dict:
    """Roll out one batch of cases of one group (same friction, payload, legs) in lockstep under ``policy``.

    An episode that ends (a fall) leaves the policy's batch (``policy.keep``), so a student computes only for the
    robots still walking, and the batch stops when every episode has ended; an ended episode's record holds its
    last state. The episodes do not change: a student's 70 protocol episodes that all fell came out bit for bit as
    when every robot stayed in the batch to the end, in 0.45× the time (one-off check, ``--episodes 70``)."""
    first = cases.iloc[0]
    model = world_model(env_cfg, first["friction"], first["payload"], first["leg_scale"])
    envs = [DigitEnv(env_cfg, model=model) for _ in range(len(cases))]
    obs = []
    for e, (_, c) in zip(envs, cases.iterrows(), strict=True):
        off = None
        if c["jitter_seed"] >= 0 and start_jitter > 0:
            off = start_jitter * np.random.default_rng(int(c["jitter_seed"])).standard_normal(ACTION_DIM)
        obs.append(e.reset(options={"command": (c["vx"], c["vy"], c["yaw_rate"]), "joint_offset": off})[0])
    obs = np.stack(obs)
    bind(policy, envs)
    policy.reset(len(envs))
    T, B = env_cfg.max_steps, len(envs)
    xy, yaw = np.zeros((B, T, 2)), np.zeros((B, T))
    qj, dqj = np.zeros((B, T, ACTION_DIM)), np.zeros((B, T, ACTION_DIM))
    feet, contact = np.zeros((B, T, 2, 3)), np.zeros((B, T, 2), bool)
    start = [(e.data.qpos[0:2].copy(), float(yaw_of(e.data.qpos[3:7]))) for e in envs]
    push_k = [int(round(t / env_cfg.control_dt)) if np.isfinite(t) else -1 for t in cases["push_time"]]
    push_f = cases[["push_fx", "push_fy"]].to_numpy()
    push_s = cases["push_duration"].to_numpy(float)
    idx = envs[0].idx

    def push(k, live):
        for b in np.flatnonzero(live):
            if k == push_k[b]:
                envs[b].push(push_f[b], float(push_s[b]))

    def record(k, stepped, infos):
        for b in stepped:
            d = envs[b].data
            xy[b, k] = d.qpos[0:2]
            yaw[b, k] = yaw_of(d.qpos[3:7])
            qj[b, k] = obs[b, OBS_FIELDS["joint_pos"]]
            dqj[b, k] = obs[b, OBS_FIELDS["joint_vel"]]
            feet[b, k] = d.site_xpos[idx.foot_sites]
            contact[b, k] = feet_on_floor(d, idx)

    run = run_lockstep(envs, obs, policy, T, before=push, after=record)
    for b in np.flatnonzero(run.fell):  # an ended episode's record holds its last state
        for rec in (xy, yaw, qj, dqj, feet, contact):
            rec[b, run.last[b] + 1:] = rec[b, run.last[b]]
    for e in envs:
        e.close()
    refs = np.stack([reference_path(tuple(c), T + 1, env_cfg.control_dt, s[0], s[1])[1:] for c, s in
                     zip(cases[["vx", "vy", "yaw_rate"]].to_numpy(), start, strict=True)])
    return {"xy": xy, "yaw": yaw, "qj": qj, "dqj": dqj, "feet": feet, "contact": contact, "fell": run.fell,
            "fall_time": run.fall_time, "refs": refs}


def run_cases(policy_factory, cases: pd.DataFrame, cfg: EvalConfig | None = None, *, jobs: int = 1,
              env_cfg: EnvConfig | None = None) -> EvalResult:
    """Roll out every case (one episode each) and return the traces in the cases' order.

    Cases of one group (friction, payload, legs) share a compiled model and are stepped in lockstep batches of at
    most ``cfg.batch`` envs with one batched policy call per tick; batches run in ``jobs`` processes, as many
    batches per process (245 episodes on 2 processes: 8 batches of 30–31, not 7 of 35, the last of which would
    leave a process idle). The batch size does not change the episodes: a student's 245 protocol episodes came out
    bit for bit the same in 8 batches as in 7.
    ``policy_factory()`` returns a fresh :class:`Policy` per batch (picklable when ``jobs > 1``).
    """
    cfg = cfg or EvalConfig.default()
    env_cfg = dataclasses.replace(env_cfg or EnvConfig.default(), episode_seconds=cfg.seconds)
    cases = cases.reset_index(drop=True)
    batches = []
    for _, g in cases.groupby(GROUP, sort=False, dropna=False):
        n = max(min(jobs, len(g)), -(-len(g) // cfg.batch))
        n = min(len(g), -(-n // jobs) * jobs)  # a multiple of ``jobs``: equal batches, no worker idle at the end
        batches += [g.iloc[ix] for ix in np.array_split(np.arange(len(g)), n)]
    if jobs > 1 and len(batches) > 1:
        from joblib import Parallel, delayed

        outs = Parallel(n_jobs=jobs)(delayed(_batch_job)(policy_factory, b, env_cfg, cfg.start_jitter)
                                     for b in batches)
    else:
        outs = [_batch_job(policy_factory, b, env_cfg, cfg.start_jitter) for b in batches]
    order = np.argsort(np.concatenate([b.index.to_numpy() for b in batches]), kind="stable")

    def cat(key):
        return np.concatenate([o[key] for o in outs])[order]

    xy, refs = cat("xy"), cat("refs")
    return EvalResult(cases=cases, errors=np.linalg.norm(xy - refs, axis=2).mean(axis=1), fell=cat("fell"),
                      fall_time=cat("fall_time"), paths=xy, refs=refs, yaw=cat("yaw"), joint_pos=cat("qj"),
                      joint_vel=cat("dqj"), feet=cat("feet"), contact=cat("contact"), dt=env_cfg.control_dt)


def evaluate(policy_factory, cfg: EvalConfig | None = None, *, seed: int = 0, jobs: int = 1,
             env_cfg: EnvConfig | None = None, scenario: str = "protocol", **options) -> EvalResult:
    """Run one scenario (default: the paper's protocol) for one policy. ``options`` go to the scenario's case
    function (``command``, ``push`` = (force N, time s), ``friction``, ``payload``, ``leg_scale``)."""
    cfg = cfg or EvalConfig.default()
    if scenario not in SCENARIOS:
        raise ConfigError(f"scenario: unknown scenario {scenario!r}; expected one of {tuple(SCENARIOS)}")
    return run_cases(policy_factory, SCENARIOS[scenario](cfg, seed, **options), cfg, jobs=jobs, env_cfg=env_cfg)


def _batch_job(policy_factory, cases, env_cfg, start_jitter):
    return run_batch(policy_factory(), cases, env_cfg, start_jitter)


def clip(policy_factory, command, *, seconds: float = 6.0, push: tuple[float, float, float] | None = None,
         env_cfg: EnvConfig | None = None, every: int = 2) -> tuple[list[np.ndarray], dict]:
    """Frames of one rendered episode (every ``every``-th control step) and what happened.

    ``push``: (fx [N], fy [N], time [s]) for 0.1 s in the world frame. Returns (frames, {"fell", "fall_time",
    "mean_speed", "distance", "tracking_error"}); render with ``mediapy.show_video(frames, fps=50 / every)``.
    ``tracking_error`` is the protocol's for this one episode: the mean distance to the path the command integrates
    from the start pose, a fallen robot staying where it fell.
    """
    env_cfg = dataclasses.replace(env_cfg or EnvConfig.default(), episode_seconds=seconds)
    env = DigitEnv(env_cfg)
    policy = policy_factory()
    obs = env.reset(options={"command": tuple(command)})[0][None]
    bind(policy, [env])
    policy.reset(1)
    x0, yaw0 = env.data.qpos[:2].copy(), float(yaw_of(env.data.qpos[3:7]))
    frames, xy = [], []

    def shove(k, live):
        if push is not None and k == int(round(push[2] / env_cfg.control_dt)):
            env.push(push[:2], 0.1)

    def record(k, stepped, infos):
        xy.append(env.data.qpos[:2].copy())
        if k % every == 0:
            frames.append(env.render())

    run = run_lockstep([env], obs, policy, env_cfg.max_steps, before=shove, after=record)
    fell, fall_time, k = bool(run.fell[0]), (float(run.fall_time[0]) if run.fell[0] else None), int(run.last[0])
    dist = float(np.linalg.norm(env.data.qpos[:2] - x0))
    env.close()
    xy = np.asarray(xy + [xy[-1]] * (env_cfg.max_steps - len(xy)))  # a fallen robot stays where it fell
    ref = reference_path(command, env_cfg.max_steps + 1, env_cfg.control_dt, x0, yaw0)[1:]
    return frames, {"fell": fell, "fall_time": fall_time, "distance": dist,
                    "mean_speed": dist / ((k + 1) * env_cfg.control_dt),
                    "tracking_error": float(np.linalg.norm(xy - ref, axis=1).mean())}


# ---------------------------------------------------------------------------------------------------------------
