"""BVH files (CMU cgspeed, LaFAN1, Mixamo naming), with unit and up-axis detection."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ntp_lite.motion.clip import (
    KEYPOINTS,
    KP,
    MotionClip,
    MotionError,
    add_heels,
    canonicalize,
    check_leg,
    estimate_contact,
    euler_rotation,
    file_meta,
    put_on_floor,
)
from ntp_lite.motion.sources import ClipRequest, MotionSource, register

# ---------------------------------------------------------------------------------------------------------------
# BVH
_BVH_MAP = {  # canonical keypoint: accepted joint names (CMU cgspeed, LaFAN1, Mixamo without prefix)
    "pelvis": ("Hips", "hip", "Hip"),
    "l_hip": ("LeftUpLeg", "LeftHip"),
    "r_hip": ("RightUpLeg", "RightHip"),
    "l_knee": ("LeftLeg", "LeftKnee"),
    "r_knee": ("RightLeg", "RightKnee"),
    "l_ankle": ("LeftFoot", "LeftAnkle"),
    "r_ankle": ("RightFoot", "RightAnkle"),
    "l_toe": ("LeftToeBase", "LeftToe"),
    "r_toe": ("RightToeBase", "RightToe"),
    "spine": ("Spine", "LowerBack", "Spine1"),
    "neck": ("Neck",),
    "head": ("Head",),
    "l_shoulder": ("LeftArm", "LeftShoulder_"),
    "r_shoulder": ("RightArm", "RightShoulder_"),
    "l_elbow": ("LeftForeArm", "LeftElbow"),
    "r_elbow": ("RightForeArm", "RightElbow"),
    "l_wrist": ("LeftHand", "LeftWrist"),
    "r_wrist": ("RightHand", "RightWrist"),
}
BVH_UNITS = {"m": 1.0, "cm": 0.01, "cgspeed": 0.0564, "inch": 0.0254, "mm": 0.001}


def _parse_bvh(path: Path):
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise MotionError(path, "file", f"cannot read ({e})") from None
    tok = text.split()
    if not tok or tok[0] != "HIERARCHY":
        raise MotionError(path, "HIERARCHY", "a BVH file must start with HIERARCHY")
    joints = []  # (name, parent, offset, channels)
    stack = []
    i = 1
    n_ch = 0
    try:
        while tok[i] != "MOTION":
            w = tok[i]
            if w in ("ROOT", "JOINT"):
                joints.append([tok[i + 1], stack[-1] if stack else -1, None, []])
                i += 2
            elif w == "End":
                joints.append(["_end", stack[-1], None, []])
                i += 2
            elif w == "{":
                stack.append(len(joints) - 1)
                i += 1
            elif w == "}":
                stack.pop()
                i += 1
            elif w == "OFFSET":
                joints[stack[-1]][2] = np.array([float(x) for x in tok[i + 1 : i + 4]])
                i += 4
            elif w == "CHANNELS":
                n = int(tok[i + 1])
                joints[stack[-1]][3] = tok[i + 2 : i + 2 + n]
                n_ch += n
                i += 2 + n
            else:
                raise MotionError(path, "HIERARCHY", f"unexpected token {w!r}")
        if tok[i + 1] != "Frames:" or tok[i + 3 : i + 5] != ["Frame", "Time:"]:
            raise MotionError(path, "MOTION", "expected 'Frames: N' and 'Frame Time: dt'")
        n_frames, frame_time = int(tok[i + 2]), float(tok[i + 5])
        vals = np.array([float(x) for x in tok[i + 6 :]])
    except (IndexError, ValueError) as e:
        raise MotionError(
            path, "HIERARCHY/MOTION", f"truncated or malformed ({type(e).__name__}: {e})"
        ) from None
    if stack:
        raise MotionError(path, "HIERARCHY", "unbalanced braces")
    if n_frames < 2 or frame_time <= 0:
        raise MotionError(
            path, "MOTION", f"need >= 2 frames and Frame Time > 0, got {n_frames}, {frame_time}"
        )
    if vals.size != n_frames * n_ch:
        raise MotionError(
            path,
            "MOTION",
            f"expected {n_frames} x {n_ch} = {n_frames * n_ch} numbers, got {vals.size} (truncated file?)",
        )
    return joints, vals.reshape(n_frames, n_ch), frame_time


def load_bvh(path: str | Path, unit: str | float = "auto", up: str = "y") -> MotionClip:
    """A BVH file (CMU cgspeed, LaFAN1, Mixamo) as a :class:`MotionClip`.

    Honours each joint's channel order (Euler rotations applied in the listed order). ``unit``: metres per file
    unit or a name in :data:`BVH_UNITS`; ``"auto"`` picks the unit whose hip-to-ankle length is in [0.6, 1.1] m.
    ``up``: the file's up axis (``"y"`` default, or ``"z"``). The heel is derived from ankle and toe.
    """
    path = Path(path)
    joints, data, frame_time = _parse_bvh(path)
    glob_p = _forward_kinematics(path, joints, data)
    T = len(data)
    by_name = {}
    for j, (name, *_rest) in enumerate(joints):
        by_name.setdefault(name.split(":")[-1], j)
    pos = np.zeros((T, len(KEYPOINTS), 3))
    valid = np.zeros((T, len(KEYPOINTS)), bool)
    for kp, cands in _BVH_MAP.items():
        hit = next((by_name[c] for c in cands if c in by_name), None)
        if hit is not None:
            pos[:, KP[kp]], valid[:, KP[kp]] = glob_p[hit], True
    need = ("l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle")
    missing = [k for k in need if not valid[0, KP[k]]]
    if missing:
        raise MotionError(path, "joints", f"no joints for {missing}; expected names like {_BVH_MAP['l_hip']}")
    if up == "y":
        pos = np.stack([pos[..., 2], pos[..., 0], pos[..., 1]], -1)  # (x, y, z) -> (z, x, y): right-handed, z up
    elif up != "z":
        raise MotionError(path, "up", f"expected 'y' or 'z', got {up!r}")
    raw_leg = np.median(np.linalg.norm(pos[:, KP["l_hip"]] - pos[:, KP["l_ankle"]], axis=1))
    if unit == "auto":
        fits = [n for n, s in BVH_UNITS.items() if 0.6 <= raw_leg * s <= 1.1]
        if len(fits) != 1:
            raise MotionError(
                path,
                "units",
                f"cannot infer the unit: raw hip-to-ankle length {raw_leg:.4g} fits "
                f"{fits or 'none'} of {list(BVH_UNITS)}; pass unit=",
            )
        unit = fits[0]
    scale = BVH_UNITS[unit] if isinstance(unit, str) else float(unit)
    pos = pos * scale
    check_leg(pos, path)
    for s in "lr":  # a skeleton without toes gets one ahead of and below the ankle
        if not valid[0, KP[f"{s}_toe"]]:
            pos[:, KP[f"{s}_toe"]] = pos[:, KP[f"{s}_ankle"]] + np.array([0.13, 0, -0.06])
            valid[:, KP[f"{s}_toe"]] = True
    add_heels(pos, valid)
    put_on_floor(pos)
    clip = MotionClip(
        pos=pos,
        names=list(KEYPOINTS),
        valid=valid,
        fps=1.0 / frame_time,
        source="mocap",
        origin=f"bvh:{path.name}",
        meta=file_meta(path, "user-supplied", unit=str(unit), up=up),
    )
    clip = canonicalize(clip)
    clip.contact = estimate_contact(clip)
    return clip


def _forward_kinematics(path: Path, joints: list, data: np.ndarray) -> list[np.ndarray]:
    """Each joint's (T, 3) world position in file units: its OFFSET plus position channels, its rotation channels
    applied in the listed order, composed down the hierarchy."""
    T = len(data)
    glob_p, glob_R = [None] * len(joints), [None] * len(joints)
    col = 0
    for j, (name, parent, off, ch) in enumerate(joints):
        if off is None:
            raise MotionError(path, f"{name}.OFFSET", "missing OFFSET")
        local_p = np.broadcast_to(off, (T, 3)).copy()
        R = np.broadcast_to(np.eye(3), (T, 3, 3)).copy()
        for c in ch:
            v = data[:, col]
            col += 1
            if c.endswith("position"):
                local_p[:, "XYZ".index(c[0])] += v
            elif c.endswith("rotation"):
                R = R @ euler_rotation(c[0].lower(), np.deg2rad(v))
            else:
                raise MotionError(path, f"{name}.CHANNELS", f"unknown channel {c!r}")
        if parent < 0:
            glob_p[j], glob_R[j] = local_p, R
        else:
            glob_p[j] = glob_p[parent] + np.einsum("tij,tj->ti", glob_R[parent], local_p)
            glob_R[j] = glob_R[parent] @ R
    return glob_p


def _bvh_clip(request: ClipRequest) -> tuple[MotionClip, None]:
    return load_bvh(request.path), None


register(MotionSource("bvh", task="mocap", make=_bvh_clip, from_file=True))
