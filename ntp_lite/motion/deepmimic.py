"""The DeepMimic walk / run clips shipped in ``pybullet_data``: forward kinematics, grounding, loop tiling."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ntp_lite.geometry import quat_wxyz_to_mat, rz
from ntp_lite.motion.clip import (
    KEYPOINTS,
    KP,
    MotionClip,
    MotionError,
    canonicalize,
    estimate_contact,
    file_meta,
    put_on_floor,
)
from ntp_lite.motion.sources import ClipRequest, MotionSource, register

# ---------------------------------------------------------------------------------------------------------------
# DeepMimic clips in pybullet_data
DEEPMIMIC_CLIPS = ("walk", "run")
_DM_SCALE = 0.25  # DeepMimic loads humanoid.urdf with globalScaling 0.25
# link offsets (unscaled humanoid.urdf, Y-up, x forward, +z right)
_DM_OFF = {
    "chest": (0, 0.944604, 0),
    "neck": (0, 0.895576, 0),
    "head": (0, 0.7, 0),
    "r_hip": (0, 0, 0.339548),
    "l_hip": (0, 0, -0.339548),
    "knee": (0, -1.686184, 0),
    "ankle": (0, -1.63948, 0),
    "r_shoulder": (-0.0962, 0.974, 0.73244),
    "l_shoulder": (-0.0962, 0.974, -0.73244),
    "elbow": (0, -1.099152, 0),
    "wrist": (0, -1.035788, 0),
    # foot box (0.708 x 0.22 x 0.36 centred at (0.18, -0.09, 0)): heel and toe on the sole, in the ankle frame
    "heel": (-0.174, -0.2, 0),
    "toe": (0.534, -0.2, 0),
}
DEEPMIMIC_LICENCE = "zlib (pybullet_data); mocap origin CMU/SFU per DeepMimic, exact clip source undocumented"


def deepmimic_path(name: str) -> Path:
    """Path of ``humanoid3d_<name>.txt`` inside the installed ``pybullet_data``."""
    if name not in DEEPMIMIC_CLIPS:
        raise MotionError(name, "clip", f"unknown DeepMimic clip {name!r}; expected one of {DEEPMIMIC_CLIPS}")
    try:
        import pybullet_data
    except ImportError as e:  # pragma: no cover - pybullet is a dependency
        raise MotionError("pybullet_data", "import", f"pybullet is not installed ({e})") from None
    return Path(pybullet_data.getDataPath()) / "data" / "motions" / f"humanoid3d_{name}.txt"


def load_deepmimic(name_or_path: str | Path = "walk", strides: int = 4) -> MotionClip:
    """A DeepMimic clip (``"walk"``, ``"run"`` or a path) as a :class:`MotionClip`, tiled to ``strides`` cycles.

    Forward kinematics of the DeepMimic humanoid (``humanoid.urdf`` offsets x 0.25); heel and toe are the corners of
    its foot box on the sole. Tiling drops the duplicate closing frame and adds the per-cycle horizontal root
    displacement to each repeat. The ground is re-estimated per clip (lowest sole point at z = 0).
    """
    path = deepmimic_path(name_or_path) if str(name_or_path) in DEEPMIMIC_CLIPS else Path(name_or_path)
    try:
        doc = json.loads(Path(path).read_text())
        frames = np.asarray(doc["Frames"], float)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise MotionError(path, "Frames", f"not a DeepMimic motion file ({type(e).__name__}: {e})") from None
    if frames.ndim != 2 or frames.shape[1] != 44 or len(frames) < 3:
        raise MotionError(path, "Frames", f"expected (T >= 3, 44) numbers per frame, got {frames.shape}")
    if strides < 1:
        raise MotionError(path, "strides", f"expected >= 1, got {strides}")
    dt = float(frames[0, 0])
    if not dt > 0:
        raise MotionError(path, "Frames[0][0]", f"frame duration must be > 0, got {dt}")
    cyc = frames[:-1]
    shift = frames[-1, 1:4] - frames[0, 1:4]
    shift[1] = 0.0  # y is up: only horizontal displacement
    tiled = np.concatenate(
        [cyc + np.r_[0, k * shift, np.zeros(40)] for k in range(strides)]
        + [frames[-1:] + np.r_[0, (strides - 1) * shift, np.zeros(40)]]
    )
    pos = _deepmimic_fk(tiled)
    # DeepMimic (x fwd, y up, z right) -> kit (x fwd, y left, z up): (x, y, z) -> (x, -z, y)
    pos = np.stack([pos[..., 0], -pos[..., 2], pos[..., 1]], -1)
    put_on_floor(pos)
    label = str(name_or_path) if str(name_or_path) in DEEPMIMIC_CLIPS else Path(path).stem
    clip = MotionClip(
        pos=pos,
        names=list(KEYPOINTS),
        valid=np.ones(pos.shape[:2], bool),
        fps=1.0 / dt,
        source="mocap",
        origin=f"deepmimic:{label}",
        meta=file_meta(Path(path), DEEPMIMIC_LICENCE, strides=strides),
    )
    clip = canonicalize(clip)
    clip.contact = estimate_contact(clip)
    return clip


def _deepmimic_fk(frames: np.ndarray) -> np.ndarray:
    T = len(frames)
    off = {k: np.asarray(v, float) * _DM_SCALE for k, v in _DM_OFF.items()}
    root_p = frames[:, 1:4]
    R_root = quat_wxyz_to_mat(frames[:, 4:8])
    sl = {
        "chest": 8,
        "neck": 12,
        "r_hip": 16,
        "r_knee": 20,
        "r_ankle": 21,
        "r_shoulder": 25,
        "r_elbow": 29,
        "l_hip": 30,
        "l_knee": 34,
        "l_ankle": 35,
        "l_shoulder": 39,
        "l_elbow": 43,
    }

    def q(name):
        return quat_wxyz_to_mat(frames[:, sl[name] : sl[name] + 4])

    def ang(name):
        return rz(frames[:, sl[name]])

    def tf(R, p, v):
        return p + np.einsum("tij,j->ti", R, v)

    out = np.zeros((T, len(KEYPOINTS), 3))
    out[:, KP["pelvis"]] = root_p
    R_chest = R_root @ q("chest")
    p_chest = tf(R_root, root_p, off["chest"])
    out[:, KP["spine"]] = p_chest
    p_neck = tf(R_chest, p_chest, off["neck"])
    out[:, KP["neck"]] = p_neck
    out[:, KP["head"]] = tf(R_chest @ q("neck"), p_neck, off["head"])
    for s in "lr":
        p_hip = tf(R_root, root_p, off[f"{s}_hip"])
        R_hip = R_root @ q(f"{s}_hip")
        p_knee = tf(R_hip, p_hip, off["knee"])
        R_knee = R_hip @ ang(f"{s}_knee")
        p_ank = tf(R_knee, p_knee, off["ankle"])
        R_ank = R_knee @ q(f"{s}_ankle")
        out[:, KP[f"{s}_hip"]], out[:, KP[f"{s}_knee"]], out[:, KP[f"{s}_ankle"]] = p_hip, p_knee, p_ank
        out[:, KP[f"{s}_heel"]] = tf(R_ank, p_ank, off["heel"])
        out[:, KP[f"{s}_toe"]] = tf(R_ank, p_ank, off["toe"])
        p_sh = tf(R_chest, p_chest, off[f"{s}_shoulder"])
        R_sh = R_chest @ q(f"{s}_shoulder")
        p_el = tf(R_sh, p_sh, off["elbow"])
        out[:, KP[f"{s}_shoulder"]], out[:, KP[f"{s}_elbow"]] = p_sh, p_el
        out[:, KP[f"{s}_wrist"]] = tf(R_sh @ ang(f"{s}_elbow"), p_el, off["wrist"])
    return out


def _deepmimic_clip(request: ClipRequest) -> tuple[MotionClip, None]:
    """The ``deepmimic`` source: clip ``index`` of :data:`DEEPMIMIC_CLIPS`, tiled to at least ``seconds``."""
    name = DEEPMIMIC_CLIPS[request.index % len(DEEPMIMIC_CLIPS)]
    strides = max(1, int(np.ceil(request.seconds / load_deepmimic(name, strides=1).duration)))
    return load_deepmimic(name, strides=strides), None


register(MotionSource("deepmimic", task="mocap", make=_deepmimic_clip, clips=len(DEEPMIMIC_CLIPS)))
