"""Motion sources: DeepMimic FK and tiling, the synthetic gait generator, loaders (BVH, AMASS, PHALP), video noise."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from ntp_lite import motion as M
from ntp_lite.config import ConfigError


def write_bvh_walk(path, seconds=2.0, fps=60.0, speed=0.8, unit=0.01):
    """A CMU-like BVH walk (Y up, facing +Z, left = +X) driven by the Schwartz curves; lengths in ``unit`` m."""
    T = int(seconds * fps)
    u = 1.0 / unit
    phase = (np.arange(T) / fps) / 1.1
    ang = {
        s: np.rad2deg(M.normative_angles(np.mod(phase + off, 1.0), 0.35))
        for s, off in (("L", 0.0), ("R", 0.5))
    }
    bob = 0.02 * np.cos(4 * np.pi * phase)

    def joint(name, off, children, ind):
        pad = "  " * ind
        ch = "CHANNELS 3 Zrotation Yrotation Xrotation"
        o = f"{off[0] * u:.5f} {off[1] * u:.5f} {off[2] * u:.5f}"
        s = f"{pad}JOINT {name}\n{pad}{{\n{pad}  OFFSET {o}\n{pad}  {ch}\n"
        for c in children:
            s += c(ind + 1)
        if not children:
            s += f"{pad}  End Site\n{pad}  {{\n{pad}    OFFSET 0 {-0.02 * u:.5f} 0\n{pad}  }}\n"
        return s + f"{pad}}}\n"

    def leg(side, sx):
        toe = lambda i: joint(f"{side}ToeBase", (0, -0.06, 0.14), [], i)  # noqa: E731
        foot = lambda i: joint(f"{side}Foot", (0, -0.42, 0), [toe], i)  # noqa: E731
        shin = lambda i: joint(f"{side}Leg", (0, -0.42, 0), [foot], i)  # noqa: E731
        return lambda i: joint(f"{side}UpLeg", (sx * 0.08, -0.05, 0), [shin], i)

    def arm(side, sx):
        hand = lambda i: joint(f"{side}Hand", (0, -0.25, 0), [], i)  # noqa: E731
        fore = lambda i: joint(f"{side}ForeArm", (0, -0.30, 0), [hand], i)  # noqa: E731
        return lambda i: joint(f"{side}Arm", (sx * 0.18, 0.30, 0), [fore], i)

    head = lambda i: joint("Head", (0, 0.1, 0), [], i)  # noqa: E731
    neck = lambda i: joint("Neck", (0, 0.33, 0), [head], i)  # noqa: E731
    spine = lambda i: joint("Spine", (0, 0.12, 0), [neck, arm("Left", 1), arm("Right", -1)], i)  # noqa: E731
    text = (
        "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 6 Xposition Yposition Zposition Zrotation "
        "Yrotation Xrotation\n"
    )
    for c in (leg("Left", 1), leg("Right", -1), spine):
        text += c(1)
    text += "}\nMOTION\n" + f"Frames: {T}\nFrame Time: {1 / fps:.8f}\n"
    order = []  # channel order as written: root, LUpLeg, LLeg, LFoot, LToe, RUpLeg..., Spine, Neck, Head, arms
    for t in range(T):
        hl, kl, al = ang["L"][t]
        hr, kr, ar = ang["R"][t]
        row = [0, (0.91 + bob[t]) * u, speed * t / fps * u, 0, 0, 0]
        for h, k, a in ((hl, kl, al), (hr, kr, ar)):
            row += [0, 0, -(h - 11)] + [0, 0, k] + [0, 0, -a] + [0, 0, 0]
        row += [0, 0, 0] * 3  # spine, neck, head
        for h in (hr, hl):  # arms swing with the contralateral hip
            row += [0, 0, -0.4 * (h - 15)] + [0, 0, -25] + [0, 0, 0]
        order.append(" ".join(f"{v:.5f}" for v in row))
    path.write_text(text + "\n".join(order) + "\n")
    return path


def test_deepmimic_walk_matches_documented_facts():
    c = M.load_deepmimic("walk", strides=4)
    assert c.n_frames == 153 and abs(c.fps - 30.0) < 0.01
    pel = c.get("pelvis")
    speed = (pel[-1, 0] - pel[0, 0]) / (c.duration - 1 / c.fps)
    assert 0.9 < speed < 1.05  # documented 0.98 m/s
    thigh = np.linalg.norm(c.get("l_hip") - c.get("l_knee"), axis=1)
    np.testing.assert_allclose(thigh, 0.4215, atol=1e-3)  # 1.686 * 0.25
    assert 0.83 < pel[:, 2].mean() < 0.9
    assert c.get("head")[:, 2].min() > pel[:, 2].max()  # upright, z up
    assert abs(np.mean(c.get("l_hip")[:, 1] - c.get("r_hip")[:, 1]) - 0.17) < 0.01  # left is +y
    assert c.meta["sha256"] and "zlib" in c.meta["licence"]
    low = np.minimum(c.get("l_toe")[:, 2], c.get("l_heel")[:, 2])
    assert (
        abs(np.percentile(np.minimum(low, np.minimum(c.get("r_toe")[:, 2], c.get("r_heel")[:, 2])), 5)) < 1e-3
    )


def test_deepmimic_tiling_is_continuous():
    c = M.load_deepmimic("run", strides=3)
    assert c.n_frames == 3 * 24 + 1
    step = np.linalg.norm(np.diff(c.get("pelvis"), axis=0), axis=1)
    assert step.max() < 2.5 * np.median(step)  # no jump at the seams


def test_deepmimic_bad_file(tmp_path):
    p = tmp_path / "bad.txt"
    p.write_text('{"Loop": "wrap", "Frames": [[1, 2, 3]]}')
    with pytest.raises(M.MotionError, match="bad.txt.*Frames"):
        M.load_deepmimic(p)


def test_normative_curves_layout():
    ph = np.linspace(0, 1, 201)
    knee = np.rad2deg(M.normative_angles(ph, 0.43)[:, 1])
    assert 56 < knee.max() < 60 and 0.65 < ph[np.argmax(knee)] < 0.8  # Free knee swing peak ~58 deg


@pytest.mark.parametrize("kind", M.GAIT_KINDS)
def test_synthetic_gait_is_contact_consistent(kind):
    cfg = M.GaitConfig(duration_s=4.0, fps=100.0)
    for seed in (3, 11):
        c = M.synthesize_gait(cfg, seed=seed, kind=kind)
        assert c.source == "synthetic" and c.contact.shape == (c.n_frames, 2)
        for f, s in enumerate("lr"):
            st = c.contact[:, f]  # double support included
            heel, toe = c.get(f"{s}_heel").astype(float), c.get(f"{s}_toe").astype(float)
            d = np.minimum(
                np.linalg.norm(np.diff(heel[:, :2], axis=0), axis=1),
                np.linalg.norm(np.diff(toe[:, :2], axis=0), axis=1),
            )
            both = st[1:] & st[:-1]
            stance_id = np.cumsum(np.r_[0, np.diff(st.astype(int)) == 1])[1:]
            for k in np.unique(stance_id[both]):  # the contact point stays put: slip per stance
                assert d[both & (stance_id == k)].sum() < 0.015, (seed, s, k)
            low = np.minimum(heel[:, 2], toe[:, 2])
            assert low[st].min() > -2e-3 and low[st].max() < 2e-3 or not st.any()  # stance feet on the ground
            assert low.min() > -2e-3  # swing feet above it (turns included)
            for a, b, L in (("hip", "knee", "thigh"), ("knee", "ankle", "shank")):
                bone = np.linalg.norm(c.get(f"{s}_{a}") - c.get(f"{s}_{b}"), axis=1)
                assert np.ptp(bone) < 1e-3, L  # segment lengths stay rigid
        assert c.meta["residual_stance_slip_m"] < 0.01
        pel = c.get("pelvis")
        if kind == "standing":
            assert np.ptp(pel[:, 0]) < 0.05
        elif kind == "backward":
            assert pel[-1, 0] - pel[0, 0] < -0.5
        elif kind in ("forward", "running"):
            assert pel[-1, 0] - pel[0, 0] > 0.5


def test_repair_lr_swaps():
    clean = M.synthesize_gait(M.GaitConfig(duration_s=3.0, fps=30.0), seed=2, kind="forward")
    pos = clean.pos.copy()
    swapped = np.zeros(clean.n_frames, bool)
    swapped[20:26] = swapped[50:53] = True
    for a, b in M.LR_PAIRS[:5]:
        pos[swapped, a], pos[swapped, b] = clean.pos[swapped, b], clean.pos[swapped, a]
    noisy = M.MotionClip(pos=pos, names=clean.names, valid=clean.valid, fps=clean.fps, source="video")
    fixed = M.repair_lr_swaps(noisy)
    assert fixed.meta["lr_swaps_repaired"] == swapped.sum()
    np.testing.assert_array_equal(fixed.pos, clean.pos)
    assert M.repair_lr_swaps(clean).meta["lr_swaps_repaired"] == 0


def test_synthetic_speed_and_determinism():
    cfg = M.GaitConfig(duration_s=6.0, fps=100.0)
    c = M.synthesize_gait(cfg, seed=1, kind="forward", speed=1.0)
    pel = c.get("pelvis")
    speed = np.linalg.norm(pel[-1, :2] - pel[0, :2]) / c.duration
    assert 0.8 < speed < 1.2
    c2 = M.synthesize_gait(cfg, seed=1, kind="forward", speed=1.0)
    assert c.pos.tobytes() == c2.pos.tobytes()
    assert M.synthesize_gait(cfg, seed=2, kind="forward").pos.tobytes() != c.pos.tobytes()


def test_gait_config_validation():
    with pytest.raises(ConfigError, match="walk_speed"):
        M.GaitConfig(walk_speed=(1.5, 0.5))
    with pytest.raises(ConfigError, match="kinds"):
        M.GaitConfig(kinds=("moonwalk",), kind_weights=(1.0,))


def test_bvh_loader(tmp_path):
    p = write_bvh_walk(tmp_path / "walk.bvh")
    c = M.load_bvh(p)
    assert c.meta["unit"] == "cm" and abs(c.fps - 60) < 1e-3
    leg = np.linalg.norm(c.get("l_hip") - c.get("l_ankle"), axis=1)
    assert 0.75 < leg.max() < 0.85
    pel = c.get("pelvis")
    assert pel[-1, 0] - pel[0, 0] > 1.0 and abs(pel[-1, 1] - pel[0, 1]) < 0.1  # walks along +x
    assert np.mean(c.get("l_hip")[:, 1] - c.get("r_hip")[:, 1]) > 0.1  # left is +y
    assert c.get("head")[:, 2].min() > pel[:, 2].max()


def test_bvh_malformed(tmp_path):
    p = write_bvh_walk(tmp_path / "walk.bvh")
    trunc = tmp_path / "trunc.bvh"
    trunc.write_text(p.read_text()[:-2000])
    with pytest.raises(M.MotionError, match="trunc.bvh: MOTION.*truncated"):
        M.load_bvh(trunc)
    bad = tmp_path / "bad.bvh"
    bad.write_text("HELLO")
    with pytest.raises(M.MotionError, match="bad.bvh: HIERARCHY"):
        M.load_bvh(bad)
    with pytest.raises(M.MotionError, match="units"):
        M.load_bvh(p, unit="mm")


def test_amass_joints_and_approximate_fk(tmp_path):
    T, fps = 60, 30.0
    c = M.synthesize_gait(M.GaitConfig(duration_s=2.0, fps=fps), seed=0, kind="forward")
    smpl = np.zeros((T, 22, 3))
    for j, kp in M.SMPL_TO_KP.items():
        smpl[:, j] = c.get(kp)[:T]
    p = tmp_path / "walk_poses.npz"
    np.savez(p, joints=smpl, mocap_framerate=fps, trans=np.zeros((T, 3)), poses=np.zeros((T, 156)))
    a = M.load_amass(p)
    assert a.meta["method"] == "joints" and a.n_frames == T
    np.testing.assert_allclose(
        np.linalg.norm(a.get("l_hip") - a.get("l_knee"), axis=1),
        np.linalg.norm(c.get("l_hip") - c.get("l_knee"), axis=1)[:T],
        atol=1e-4,
    )
    # approximate FK: rest pose rotated from SMPL's Y-up into AMASS's Z-up by the root orientation
    poses = np.zeros((T, 156))
    poses[:, 0] = np.pi / 2
    trans = np.c_[np.linspace(0, 1, T), np.zeros(T), np.full(T, 0.95)]
    q = tmp_path / "fk_poses.npz"
    np.savez(q, poses=poses, trans=trans, mocap_frame_rate=fps)
    b = M.load_amass(q)
    assert b.meta["method"] == "approximate_fk"
    assert b.get("head")[:, 2].min() > b.get("pelvis")[:, 2].max() > b.get("l_ankle")[:, 2].max()


def test_amass_malformed(tmp_path):
    p = tmp_path / "x.npz"
    np.savez(p, poses=np.zeros((5, 66)), mocap_framerate=30.0)
    with pytest.raises(M.MotionError, match="x.npz: trans"):
        M.load_amass(p)
    o = tmp_path / "obj.npz"
    np.savez(
        o,
        poses=np.zeros((5, 66)),
        trans=np.zeros((5, 3)),
        mocap_framerate=30.0,
        gender=np.array({"g": 1}, dtype=object),
    )
    with pytest.raises(M.MotionError, match="obj.npz.*trusted"):
        M.load_amass(o)


def _phalp_doc(clip):
    """A PHALP-style dict from a clip: camera frame (x right, y down, z forward), camera 5 m in front."""
    doc = {}
    inv = {v: k for k, v in M.OP25.items()}
    for t in range(clip.n_frames):
        j = np.zeros((45, 3))
        for kp, o in inv.items():
            w = clip.get(kp)[t].astype(float)
            j[o] = [-w[1], -w[2], w[0]]  # world (x fwd, y left, z up) -> camera
        cam = np.array([0.0, 0.0, 5.0])
        doc[f"video/img/{t:06d}.jpg"] = {
            "tid": [7],
            "3d_joints": [j - cam],
            "camera": [cam],
            "tracked_time": [1 if t == 10 else 0],
        }
    return doc


def test_phalp_requires_trust_and_loads(tmp_path):
    c = M.synthesize_gait(M.GaitConfig(duration_s=2.0, fps=30.0), seed=0, kind="forward")
    p = tmp_path / "track.pkl"
    p.write_bytes(pickle.dumps(_phalp_doc(c)))
    with pytest.raises(M.MotionError, match="track.pkl: trusted.*execute arbitrary code"):
        M.load_phalp(p)
    v = M.load_phalp(p, trusted=True)
    assert v.source == "video" and v.n_frames == c.n_frames and not v.valid[10].any() and v.valid[11].all()
    assert v.get("head")[:, 2].mean() > v.get("pelvis")[:, 2].mean() > v.get("l_ankle")[:, 2].mean()
    leg = np.linalg.norm(v.get("l_hip") - v.get("l_ankle"), axis=1)[v.valid[:, M.KP["l_hip"]]]
    ref = np.linalg.norm(c.get("l_hip") - c.get("l_ankle"), axis=1)[v.valid[:, M.KP["l_hip"]]]
    np.testing.assert_allclose(leg, ref, atol=1e-4)
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(pickle.dumps({"f0": {"tid": [1]}}))
    with pytest.raises(M.MotionError, match="bad.pkl.*3d_joints"):
        M.load_phalp(bad, trusted=True)


def test_video_emulator():
    clean = M.synthesize_gait(M.GaitConfig(duration_s=4.0, fps=100.0), seed=0, kind="forward")
    v = M.emulate_video(clean, M.VideoNoiseConfig(), seed=5)
    assert v.fps in (24.0, 25.0, 30.0) and v.source == "video"
    assert 0 < (~v.valid.all(1)).sum() < 0.5 * v.n_frames
    ref = M.resample(clean, v.fps)
    err = M.mpjpe(v, ref)
    assert 0.02 < err < 0.15  # per-joint root-relative error of a few cm
    again = M.emulate_video(clean, M.VideoNoiseConfig(), seed=5)
    assert again.pos.tobytes() == v.pos.tobytes()
    quiet = M.emulate_video(
        clean,
        M.VideoNoiseConfig(sigma_xy=0.0, limb_depth_offset=0.0, bone_scale_sd=0.0, swap_rate=0.0),
        seed=5,
    )
    assert M.mpjpe(quiet, M.resample(clean, quiet.fps)) < err
    with pytest.raises(ConfigError, match="sigma_xy"):
        M.VideoNoiseConfig(sigma_xy=-1.0)


def test_clip_validation():
    with pytest.raises(M.MotionError, match="pos"):
        M.MotionClip(pos=np.zeros((5, 3, 3)), names=["pelvis", "l_hip"], valid=np.ones((5, 2), bool), fps=30)
    with pytest.raises(M.MotionError, match="names"):
        M.MotionClip(pos=np.zeros((5, 1, 3)), names=["nose"], valid=np.ones((5, 1), bool), fps=30)


def test_generated_gaits_follow_the_requested_distribution():
    """ClipRequest.gait (RetargetRunConfig.gait): the synthetic source draws its gait from it, e.g. at robot speeds."""
    from ntp_lite.config import override
    from ntp_lite.retarget.stage import RetargetRunConfig

    slow = M.GaitConfig(kinds=("forward",), kind_weights=(1.0,), walk_speed=(0.4, 0.5))
    for seed in (0, 1, 2):
        c, _ = M.clip_for("synthetic", M.ClipRequest(seed, 4.0, gait=slow))
        pel = c.get("pelvis")
        speed = np.linalg.norm(pel[-1, :2] - pel[0, :2]) / (c.n_frames / c.fps)
        assert 0.3 < speed < 0.6, speed
    assert override(RetargetRunConfig(), {"gait": {"walk_speed": [0.4, 0.5]}}).gait.walk_speed == (0.4, 0.5)
