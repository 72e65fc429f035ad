"""AMASS ``.npz`` files (SMPL poses and translations) through the kit's own SMPL skeleton."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ntp_lite.geometry import rodrigues
from ntp_lite.motion.clip import (
    KEYPOINTS,
    KP,
    MotionClip,
    MotionError,
    add_heels,
    canonicalize,
    check_leg,
    estimate_contact,
    file_meta,
    put_on_floor,
)
from ntp_lite.motion.sources import ClipRequest, MotionSource, register

# ---------------------------------------------------------------------------------------------------------------
# AMASS .npz
SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)
SMPL_TO_KP = {
    0: "pelvis",
    1: "l_hip",
    2: "r_hip",
    4: "l_knee",
    5: "r_knee",
    7: "l_ankle",
    8: "r_ankle",
    10: "l_toe",
    11: "r_toe",
    6: "spine",
    12: "neck",
    15: "head",
    16: "l_shoulder",
    17: "r_shoulder",
    18: "l_elbow",
    19: "r_elbow",
    20: "l_wrist",
    21: "r_wrist",
}


def _smpl_rest_offsets(H: float = 1.72) -> np.ndarray:
    """Our own anthropometric rest offsets (22, 3) in the SMPL canonical frame (x left, y up, z forward), from
    stature fractions; nothing is taken from the SMPL template."""
    o = np.zeros((22, 3))
    o[1], o[2] = (0.045 * H, -0.05, 0.0), (-0.045 * H, -0.05, 0.0)
    o[3], o[6], o[9] = (0, 0.10, -0.01), (0, 0.13, 0.0), (0, 0.05, 0.01)
    o[4], o[5] = (0, -0.245 * H, 0), (0, -0.245 * H, 0)
    o[7], o[8] = (0, -0.246 * H, 0), (0, -0.246 * H, 0)
    o[10], o[11] = (0, -0.039 * H, 0.11 * H * 0.8), (0, -0.039 * H, 0.11 * H * 0.8)
    o[12], o[15] = (0, 0.21, 0.0), (0, 0.10, 0.03)
    o[13], o[14] = (0.07, 0.11, 0), (-0.07, 0.11, 0)
    o[16], o[17] = (0.12, 0.02, 0), (-0.12, 0.02, 0)
    o[18], o[19] = (0.186 * H, 0, 0), (-0.186 * H, 0, 0)
    o[20], o[21] = (0.146 * H, 0, 0), (-0.146 * H, 0, 0)
    return o


def smpl_fk(poses: np.ndarray, trans: np.ndarray, height: float = 1.72) -> np.ndarray:
    """Approximate SMPL joint positions (T, 22, 3): Rodrigues rotations along the SMPL tree with the rest offsets
    of :func:`_smpl_rest_offsets`. ``poses`` (T, >= 66) axis-angle, ``trans`` (T, 3) [m]."""
    T = len(poses)
    R_loc = rodrigues(poses[:, :66].reshape(T, 22, 3))
    off = _smpl_rest_offsets(height)
    P = np.zeros((T, 22, 3))
    Rg = [None] * 22
    for j, par in enumerate(SMPL_PARENTS):
        if par < 0:
            Rg[j], P[:, j] = R_loc[:, j], trans
        else:
            Rg[j] = Rg[par] @ R_loc[:, j]
            P[:, j] = P[:, par] + np.einsum("tij,j->ti", Rg[par], off[j])
    return P


def load_amass(path: str | Path, trusted: bool = False, height: float = 1.72) -> MotionClip:
    """An AMASS ``.npz`` (SMPL-family, z up) as a :class:`MotionClip`.

    Uses joint positions when the file has them (``joints`` or ``Jtr``, (T, >= 22, 3), SMPL order); otherwise the
    documented approximate skeleton (:func:`smpl_fk` on ``poses`` + ``trans``; error a few cm, immaterial after
    scaling). Opens with ``allow_pickle=False``; files with object arrays need ``trusted=True``.
    """
    path = Path(path)
    try:
        z = np.load(path, allow_pickle=bool(trusted))
        keys = set(z.files)
        z = {k: z[k] for k in keys}  # object arrays raise here without allow_pickle
    except ValueError as e:
        raise MotionError(
            path,
            "npz",
            f"needs pickle to load ({e}); pass trusted=True only for files you "
            "trust (pickles can execute code)",
        ) from None
    except (OSError, EOFError) as e:
        raise MotionError(path, "npz", f"not a readable .npz ({type(e).__name__}: {e})") from None
    fps_key = "mocap_framerate" if "mocap_framerate" in keys else "mocap_frame_rate"
    if fps_key not in keys:
        raise MotionError(path, "mocap_framerate", f"missing frame rate (keys: {sorted(keys)})")
    try:
        fps = float(np.asarray(z[fps_key]))
        jkey = "joints" if "joints" in keys else ("Jtr" if "Jtr" in keys else None)
        if jkey is not None:
            J = np.asarray(z[jkey], float)
            if J.ndim != 3 or J.shape[1] < 22 or J.shape[2] != 3:
                raise MotionError(path, jkey, f"expected (T, >= 22, 3), got {J.shape}")
            J = J[:, :22]
            method = "joints"
        else:
            for k in ("poses", "trans"):
                if k not in keys:
                    raise MotionError(path, k, f"missing (keys: {sorted(keys)})")
            poses, trans = np.asarray(z["poses"], float), np.asarray(z["trans"], float)
            if poses.ndim != 2 or poses.shape[1] < 66:
                raise MotionError(path, "poses", f"expected (T, >= 66) axis-angle, got {poses.shape}")
            if trans.shape != (len(poses), 3):
                raise MotionError(path, "trans", f"expected ({len(poses)}, 3), got {trans.shape}")
            J = smpl_fk(poses, trans, height)
            method = "approximate_fk"
    except ValueError as e:
        if isinstance(e, MotionError):
            raise
        raise MotionError(path, "npz", f"cannot read arrays ({e})") from None
    if not np.isfinite(J).all():
        raise MotionError(path, "joints" if method == "joints" else "poses", "non-finite values")
    T = len(J)
    if T < 2:
        raise MotionError(path, "poses", f"need >= 2 frames, got {T}")
    pos = np.zeros((T, len(KEYPOINTS), 3))
    valid = np.zeros((T, len(KEYPOINTS)), bool)
    for j, kp in SMPL_TO_KP.items():
        pos[:, KP[kp]], valid[:, KP[kp]] = J[:, j], True
    add_heels(pos, valid)
    check_leg(pos, path)
    put_on_floor(pos)
    clip = MotionClip(
        pos=pos,
        names=list(KEYPOINTS),
        valid=valid,
        fps=fps,
        source="mocap",
        origin=f"amass:{path.stem}",
        meta=file_meta(path, "user-supplied (AMASS licence)", method=method),
    )
    clip = canonicalize(clip)
    clip.contact = estimate_contact(clip)
    return clip


def _amass_clip(request: ClipRequest) -> tuple[MotionClip, None]:
    return load_amass(request.path, trusted=request.trusted), None


register(MotionSource("amass", task="mocap", make=_amass_clip, from_file=True))
