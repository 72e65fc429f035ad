"""Retargeting: coupling, Jacobians vs finite differences, quality on clean clips, BVH round trip, CLI + data card."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from ntp_lite import motion as M
from ntp_lite import retarget as R
from ntp_lite.config import ConfigError

CARD = Path(__file__).resolve().parents[1] / "data_cards" / "retargeted_motion.md"


@pytest.fixture(scope="module")
def rt():
    return R.Retargeter()


@pytest.fixture(scope="module")
def walk_result(rt):
    clip = M.synthesize_gait(M.GaitConfig(duration_s=2.0, fps=100.0), seed=4, kind="forward", speed=0.8)
    return clip, rt.retarget(clip)


def _random_q(rt, rng):
    q = rt.q_stand.copy()
    q[0:3] += rng.normal(0, 0.05, 3)
    q[0:3] += [0, 0, 0.3]  # feet off the ground: no penetration hinge switching
    q[rt.act_q] = np.clip(q[rt.act_q] + rng.normal(0, 0.1, 20), rt.q_lo + 0.05, rt.q_hi - 0.05)
    return rt.expand(q)


def test_coupling_and_pinocchio_matches_mujoco(rt):
    import mujoco
    import pinocchio as pin

    from ntp_lite.pinocchio_io import pinocchio_to_mujoco_q
    from ntp_lite.robot import build_model

    mj = build_model()
    md = mujoco.MjData(mj)
    rng = np.random.default_rng(0)
    sid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, "left_foot_mid")
    for _ in range(10):
        q = rt.integrate(_random_q(rt, rng), rng.normal(0, 0.1, 26))
        np.testing.assert_allclose(q[rt.tars_q], rt.c0 - q[rt.knee_q], atol=1e-12)
        md.qpos[:] = pinocchio_to_mujoco_q(q)
        mujoco.mj_kinematics(mj, md)
        pin.framesForwardKinematics(rt.model, rt.data, q)
        np.testing.assert_allclose(rt.data.oMf[rt.mid_frames[0]].translation, md.site_xpos[sid], atol=1e-6)
    # the effective knee range respects the tarsus range through tarsus = c0 - knee
    assert rt.q_hi[3] < np.deg2rad(58.4) and rt.q_lo[3] > np.deg2rad(-80)


def _targets_for(rt, q, T=3):
    pin = rt.pin
    pin.framesForwardKinematics(rt.model, rt.data, q)
    pts = np.array([rt.data.oMf[f].translation for f in rt.point_frames])
    rng = np.random.default_rng(1)
    return R.Targets(
        points=np.repeat(pts[None] + rng.normal(0, 0.03, pts.shape), T, 0),
        point_valid=np.ones((T, 10), bool),
        torso_yaw=np.full(T, 0.2),
        foot_yaw=np.full((T, 2), 0.1),
        contact=np.array([[True, False]] * T),
        scales={},
    )


def test_batch_fk_matches_pinocchio(rt):
    rng = np.random.default_rng(5)
    Q = np.array([rt.integrate(_random_q(rt, rng), rng.normal(0, 0.3, 26)) for _ in range(6)])
    for a, b in zip(rt.kinematics(Q), rt.kinematics_pinocchio(Q), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-10)


def _dense(rt, Q, V, tg):
    """Stacked residual vector and dense Jacobian (rows x 52 T) of :meth:`Retargeter.traj_terms`."""
    tt = rt.traj_terms(Q, V, tg)
    T = len(Q)
    rows, Js = [], []
    for t in range(T):
        J = np.zeros((89, 52 * T))
        J[:, 52 * t : 52 * t + 26] = tt["J"][t]
        rows.append(tt["r"][t])
        Js.append(J)
        Jv = np.zeros((40, 52 * T))
        Jv[np.arange(40), 52 * t + 32 + np.r_[np.arange(20), np.arange(20)]] = tt["dv"][t]
        rows.append(tt["rv"][t])
        Js.append(Jv)
    for t in range(T - 1):
        J = np.zeros((56, 52 * T))
        J[:, 52 * t : 52 * t + 52], J[:, 52 * t + 52 : 52 * t + 104] = tt["A0"][t], tt["A1"][t]
        rows.append(tt["rc"][t])
        Js.append(J)
    return np.concatenate(rows), np.vstack(Js), tt


def test_trajectory_jacobian_matches_finite_differences(rt):
    rng = np.random.default_rng(3)
    T = 3
    Q = np.array([_random_q(rt, rng) for _ in range(T)])
    V = rng.normal(0, 0.5, (T, 26))
    tg = _targets_for(rt, Q[0], T)
    tg.contact[:] = True
    tg.points[:, 2:4, 2] = Q[:, 2:3] + 0.5  # targets pull some corners below the ground: penetration rows active
    r0, J, tt = _dense(rt, Q, V, tg)
    assert abs(r0 @ r0 - tt["cost"]) < 1e-6 * tt["cost"]  # the cost is the sum of the squared rows
    num = np.zeros_like(J)
    eps = 1e-6
    for k in range(52 * T):
        f, j = divmod(k, 52)
        Qp, Vp, Qm, Vm = Q.copy(), V.copy(), Q.copy(), V.copy()
        if j < 26:
            e = np.zeros(26)
            e[j] = eps
            Qp[f], Qm[f] = rt.integrate(Q[f], e), rt.integrate(Q[f], -e)
        else:
            Vp[f, j - 26] += eps
            Vm[f, j - 26] -= eps
        num[:, k] = (_dense(rt, Qp, Vp, tg)[0] - _dense(rt, Qm, Vm, tg)[0]) / (2 * eps)
    scale = np.abs(J).max(axis=1, keepdims=True) + 1.0
    assert np.abs((J - num) / scale).max() < 1e-4
    # the block-tridiagonal normal equations are J^T J and J^T r
    D, O, g = rt.normal_equations(tt)
    H = J.T @ J
    for t in range(T):
        np.testing.assert_allclose(D[t], H[52 * t : 52 * t + 52, 52 * t : 52 * t + 52], rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(g[t], (J.T @ r0)[52 * t : 52 * t + 52], rtol=1e-9, atol=1e-6)
    for t in range(T - 1):
        np.testing.assert_allclose(O[t], H[52 * t : 52 * t + 52, 52 * t + 52 : 52 * t + 104], rtol=1e-9, atol=1e-6)


def test_robust_loss():
    e = np.array([0.0, 0.01, 0.1, 1.0])
    w = R.robust_weights(e, 0.05)
    np.testing.assert_allclose(w, [1, 1, 0.5, 0.05])
    assert np.all(R.robust_rho(e, 0.05) <= e**2 + 1e-15) and R.robust_rho(e, 0.05)[1] == e[1] ** 2
    assert np.all(np.diff(R.robust_weights(e, 0.05, "cauchy")) < 0)
    np.testing.assert_allclose(R.robust_weights(e, 0.0), 1.0)
    with pytest.raises(ConfigError, match="robust_loss"):
        R.RetargetConfig(robust_loss="l1")


def test_block_tridiagonal_solver():
    rng = np.random.default_rng(0)
    T, n = 5, 4
    A = rng.normal(size=(T * n + 3, T * n))
    for i in range(T):  # keep it block tridiagonal
        for j in range(T):
            if abs(i - j) > 1:
                A[:, i * n : (i + 1) * n] *= 1.0
    H = A.T @ A + np.eye(T * n)
    for i in range(T):
        for j in range(T):
            if abs(i - j) > 1:
                H[i * n : (i + 1) * n, j * n : (j + 1) * n] = 0
    H += 5 * np.eye(T * n)
    g = rng.normal(size=T * n)
    D = np.array([H[i * n : (i + 1) * n, i * n : (i + 1) * n] for i in range(T)])
    O = np.array([H[i * n : (i + 1) * n, (i + 1) * n : (i + 2) * n] for i in range(T - 1)])
    x = R.block_tridiag_solve(D, O, g.reshape(T, n)).ravel()
    np.testing.assert_allclose(H @ x, g, atol=1e-9)


def test_clean_walk_quality(walk_result):
    _, res = walk_result
    m = res.metrics
    assert m["mean_keypoint_error_cm"] <= 3.0
    assert m["legs_keypoint_error_cm"] <= 2.0
    assert m["limit_violations"] == 0
    assert m["integration_residual_max"] < 1e-4
    # the kit's contact targets: a stance foot slides <= 1 cm per stance, no sole corner > 5 mm below the floor (the
    # contact weights of before, 200 and 100, slid this clip's stance feet 2.7 cm per stance)
    assert m["penetration_max_cm"] < 0.5 and m["foot_slide_cm_per_step"] < 1.0
    assert m["cost_history"][-1] < m["cost_history"][0]


def test_trapezoidal_integration_holds(rt, walk_result):
    _, res = walk_result
    dt = 1 / 50
    for t in range(len(res.q) - 1):
        d = rt.difference(res.q[t], res.q[t + 1])
        np.testing.assert_allclose(d, 0.5 * dt * (res.qd[t] + res.qd[t + 1]), atol=1e-4)
    np.testing.assert_allclose(res.q[:, rt.tars_q], rt.c0 - res.q[:, rt.knee_q], atol=1e-9)


def test_observations(rt, walk_result):
    clip, res = walk_result
    obs = R.observations(rt, res.q, res.qd)
    assert obs.shape == (len(res.q), 49) and obs.dtype == np.float32 and np.isfinite(obs).all()
    assert np.all(obs[:, 8] < -0.95)  # projected gravity ~ (0, 0, -1): upright
    mid = slice(len(obs) // 4, 3 * len(obs) // 4)
    assert 0.5 < obs[mid, 0].mean() < 1.1  # commanded forward speed ~ the clip's 0.8 m/s (scaled)
    np.testing.assert_allclose(obs[:, 9:29], res.q[:, rt.act_q], atol=1e-6)


def test_bvh_walk_round_trip(rt, tmp_path):
    from tests.test_motion import write_bvh_walk

    clip = M.load_bvh(write_bvh_walk(tmp_path / "walk.bvh", seconds=2.0))
    res = rt.retarget(clip)
    assert res.metrics["mean_keypoint_error_cm"] <= 5.0
    assert res.metrics["limit_violations"] == 0


def test_filter_and_config():
    cfg = R.RetargetConfig()
    good = {"mean_keypoint_error_cm": 2.0, "limit_violations": 0, "cost_normalised": 0.01}
    assert R.keep_clip(good, "synthetic", cfg) and R.keep_clip(good, "video", cfg)
    assert not R.keep_clip({**good, "limit_violations": 3}, "deepmimic", cfg)
    assert not R.keep_clip({**good, "cost_normalised": 1.0}, "video", cfg)
    assert not R.keep_clip({**good, "mean_keypoint_error_cm": 6.0}, "bvh", cfg)
    with pytest.raises(ConfigError, match="w_points"):
        R.RetargetConfig(w_points=(1.0,))
    with pytest.raises(ConfigError, match="source"):
        R.RetargetRunConfig(source="kinect")


def test_a_new_motion_source_is_one_register_call(tmp_path):
    from ntp_lite.dataset import open_dataset

    def one_walk(request):  # any loader returning (clip, clean clip or None)
        return M.gait_clip(request)

    src = M.register(M.MotionSource("unit_test_walks", task="mocap", make=one_walk, clips=1))
    try:
        cfg = dataclasses.replace(R.RetargetRunConfig.tiny(), source=src.name, clip_seconds=2.0)
        out = R.run(cfg, tmp_path, seed=0)
        assert out["clips"] == 1  # capped by the source's fixed clip count
        ds = open_dataset(out["dataset"])
        assert [ep.task for ep in ds] == ["mocap"] * out["kept"]
        from ntp_lite.cli import build_parser

        assert build_parser().parse_args(["retarget", "--source", src.name]).source == src.name  # the CLI's choices
        with pytest.raises(ValueError, match="twice"):
            M.register(src)
    finally:
        del M.SOURCES[src.name]
    with pytest.raises(ValueError, match="task"):
        M.register(M.MotionSource("unit_test_bad", task="dance", make=one_walk))
    with pytest.raises(ConfigError, match="unknown motion source 'kinect'.*synthetic"):
        M.clip_for("kinect", M.ClipRequest(0, 2.0))
    with pytest.raises(ConfigError, match="--path"):
        M.clip_for("bvh", M.ClipRequest(0, 2.0))
    assert {s.name for s in M.SOURCES.values() if s.noisy} == {"video", "phalp"}
    assert {s.name for s in M.SOURCES.values() if s.from_file} == {"bvh", "amass", "phalp"}


def _front_matter(text):
    assert text.startswith("---\n")
    return yaml.safe_load(text.split("---\n")[1])


def test_cli_writes_dataset_matching_the_card(tmp_path):
    from ntp_lite.cli import build_parser
    from ntp_lite.dataset import open_dataset

    args = build_parser().parse_args(
        [
            "retarget",
            "--preset",
            "tiny",
            "--source",
            "synthetic",
            "--seed",
            "3",
            "--out",
            str(tmp_path),
            "--clip-seconds",
            "2",
        ]
    )
    assert isinstance(args, argparse.Namespace)
    out = R.run_cli(args)
    for k in ("clips", "kept", "mean_keypoint_error_cm", "limit_violations", "frames_per_second", "dataset"):
        assert k in out
    assert out["clips"] == 2 and out["limit_violations"] == 0
    json.dumps(out)
    ds = open_dataset(out["dataset"])
    assert len(ds) == out["kept"] >= 1
    ep = ds[0]
    assert ep.task == "synthetic" and not ep.has_action.any() and not ep.action.any()
    assert ep.meta["retarget_cost"] is not None and ep.meta["kp_err_mean_m"] < 0.05
    card = _front_matter(CARD.read_text())
    assert card["modalities"] == ["observation"] and card["has_action"] is False
    assert card["fps"] == 50 and card["observation_dim"] == ep.obs.shape[1]
    assert card["generator"] == "ntp_lite.retarget"
    assert set(card["sources"]) >= {"synthetic", "deepmimic", "bvh", "amass", "phalp", "video"}
    assert set(card["tasks"]) == {"mocap", "synthetic", "video"} and ep.task in card["tasks"]
    assert card["tiny"]["clips"] == out["clips"] and card["tiny"]["clip_seconds"] == 2.0
    for field in card["episode_metadata"]:
        assert field in ep.meta
    # resumable and deterministic: a rerun reuses the shards
    again = R.run_cli(args)
    assert again["dataset"] == out["dataset"] and again["kept"] == out["kept"]


def test_time_scaling_option(rt):
    run = M.load_deepmimic("run", strides=1)
    same, f1 = R.time_scale_clip(run, 0.0)
    assert f1 == 1.0 and same is run  # off by default: time is not rescaled (paper)
    slow, f = R.time_scale_clip(run, 1.5)
    assert 0.3 < f < 0.6 and abs(slow.fps - run.fps * f) < 1e-9 and slow.meta["time_scale"] == f
    walk = M.load_deepmimic("walk", strides=1)
    assert R.time_scale_clip(walk, 1.5)[1] == 1.0  # slow enough already


def test_render_trajectory(walk_result):
    from ntp_lite.robot import build_model

    _, res = walk_result
    try:
        frames = R.render_trajectory(build_model(), R.mujoco_qpos(res.q), seconds=0.2, width=64, height=48)
    except Exception as e:  # no OpenGL backend on this machine
        pytest.skip(f"no MuJoCo rendering backend: {e}")
    assert frames.shape == (5, 48, 64, 3) and frames.dtype == np.uint8 and frames.std() > 1
    with pytest.raises(R.RetargetError, match="qpos_seq"):
        R.render_trajectory(build_model(), res.q[:, :5])


def test_retarget_jobs_2_resumes_a_jobs_1_run(tmp_path, capsys):
    from ntp_lite import cli as _cli

    argv = ["retarget", "--preset", "tiny", "--source", "synthetic", "--clips", "2", "--out", str(tmp_path)]
    _cli.main([*argv, "--jobs", "1"])
    first = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    files = {p: p.read_bytes() for p in Path(first["dataset"]).rglob("*.parquet")}
    _cli.main([*argv, "--jobs", "2"])
    second = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert second["dataset"] == first["dataset"]  # the same folder: jobs is not part of the config
    assert second["shards_done"] == 0 and second["shards_skipped"] == first["shards_done"] >= 1
    assert {p: p.read_bytes() for p in files} == files
