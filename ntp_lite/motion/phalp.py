"""PHALP / 4D-Humans ``.pkl`` tracks from video (pickles: loaded only with ``trusted=True``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ntp_lite.geometry import rodrigues
from ntp_lite.motion.clip import (
    KEYPOINTS,
    KP,
    MotionClip,
    MotionError,
    canonicalize,
    check_leg,
    estimate_contact,
    file_meta,
)
from ntp_lite.motion.sources import ClipRequest, MotionSource, register

# ---------------------------------------------------------------------------------------------------------------
# PHALP / 4D-Humans .pkl
OP25 = {
    8: "pelvis",
    12: "l_hip",
    9: "r_hip",
    13: "l_knee",
    10: "r_knee",
    14: "l_ankle",
    11: "r_ankle",
    21: "l_heel",
    24: "r_heel",
    19: "l_toe",
    22: "r_toe",
    1: "neck",
    0: "head",
    5: "l_shoulder",
    2: "r_shoulder",
    6: "l_elbow",
    3: "r_elbow",
    7: "l_wrist",
    4: "r_wrist",
}


def load_phalp(
    path: str | Path, trusted: bool = False, fps: float = 30.0, track: int | None = None
) -> MotionClip:
    """One track of a PHALP tracker output (``.pkl``, a dict keyed by frame path) as a :class:`MotionClip`.

    Loading a pickle can execute arbitrary code, so this refuses unless ``trusted=True``. Keypoints: the
    OpenPose-25 part of ``3d_joints`` plus ``camera`` (camera frame, x right, y down, z forward); frames with
    ``tracked_time > 0`` (predicted ghosts) are invalid. The world frame is gravity-aligned by fitting the ground
    plane to the lowest foot points. ``track``: the track id (default: the longest track).
    """
    path = Path(path)
    if not trusted:
        raise MotionError(
            path,
            "trusted",
            "PHALP .pkl files are pickles, and loading a pickle can execute "
            "arbitrary code: pass trusted=True (--trust-pickle) only for files "
            "you made or trust",
        )
    per_track = _read_tracks(path)
    if track is None:
        track = max(per_track, key=lambda k: len(per_track[k]))
    if track not in per_track:
        raise MotionError(path, "tid", f"no track {track}; tracks: {sorted(per_track)}")
    fr = per_track[track]
    f0, f1 = min(fr), max(fr)
    T = f1 - f0 + 1
    if T < 2:
        raise MotionError(path, "tid", f"track {track} has fewer than 2 frames")
    pos = np.zeros((T, len(KEYPOINTS), 3))
    valid = np.zeros((T, len(KEYPOINTS)), bool)
    for fi, (j, ghost) in fr.items():
        for o, kp in OP25.items():
            pos[fi - f0, KP[kp]] = j[o]
            valid[fi - f0, KP[kp]] = not ghost and np.isfinite(j[o]).all()
    # camera (x right, y down, z forward) -> (z, -x, -y): x away from the camera, z up (right-handed)
    pos = np.stack([pos[..., 2], -pos[..., 0], -pos[..., 1]], -1)
    mid = 0.5 * (pos[:, KP["l_shoulder"]] + pos[:, KP["r_shoulder"]])
    pos[:, KP["spine"]] = 0.5 * (mid + pos[:, KP["pelvis"]])
    valid[:, KP["spine"]] = valid[:, KP["l_shoulder"]] & valid[:, KP["r_shoulder"]] & valid[:, KP["pelvis"]]
    pos = _gravity_align(pos, valid, path)
    pos[~valid] = 0.0
    if not valid[:, KP["l_hip"]].any():
        raise MotionError(path, "3d_joints", f"track {track} has no detected (non-ghost) frame")
    ok = valid[:, KP["l_hip"]] & valid[:, KP["l_ankle"]]
    check_leg(pos[ok], path, "3d_joints")
    clip = MotionClip(
        pos=pos,
        names=list(KEYPOINTS),
        valid=valid,
        fps=float(fps),
        source="video",
        origin=f"phalp:{path.stem}/{track}",
        meta=file_meta(path, "user-supplied video", track=int(track)),
    )
    clip = canonicalize(clip)
    clip.contact = estimate_contact(clip)
    return clip


def _read_tracks(path: Path) -> dict[int, dict[int, tuple]]:
    """The tracker's pickle as {track id: {frame index: (25 OpenPose joints + camera, is a ghost)}}, frames in
    sorted key order; a malformed file or frame is a :class:`MotionError` naming it."""
    import pickle

    try:
        with open(path, "rb") as f:
            doc = pickle.load(f)  # noqa: S301 - explicitly trusted by the caller
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a malformed file
        raise MotionError(path, "pickle", f"cannot unpickle ({type(e).__name__}: {e})") from None
    if not isinstance(doc, dict) or not doc:
        raise MotionError(
            path, "frames", f"expected a non-empty dict keyed by frame path, got {type(doc).__name__}"
        )
    frames = sorted(doc)
    per_track: dict[int, dict[int, tuple]] = {}
    for fi, key in enumerate(frames):
        rec = doc[key]
        if not isinstance(rec, dict):
            raise MotionError(path, f"{key}", f"expected a dict per frame, got {type(rec).__name__}")
        tids = rec.get("tid", rec.get("tracked_ids"))
        if tids is None or "3d_joints" not in rec or "camera" not in rec:
            raise MotionError(path, f"{key}", "each frame needs 'tid', '3d_joints' and 'camera'")
        ghosts = rec.get("tracked_time", [0] * len(tids))
        for d, tid in enumerate(tids):
            j = np.asarray(rec["3d_joints"][d], float)
            cam = np.asarray(rec["camera"][d], float).reshape(-1)
            if j.ndim != 2 or j.shape[0] < 25 or j.shape[1] != 3 or cam.shape != (3,):
                raise MotionError(
                    path,
                    f"{key}.3d_joints",
                    f"expected (>= 25, 3) joints and a 3-vector camera, got {j.shape} and {cam.shape}",
                )
            per_track.setdefault(int(tid), {})[fi] = (j[:25] + cam, int(ghosts[d]) > 0)
    return per_track


def _gravity_align(pos, valid, path):
    """Fit a plane to the lowest foot points (static camera), rotate its normal to +z and put it at z = 0."""
    feet = [KP[k] for k in ("l_heel", "r_heel", "l_toe", "r_toe", "l_ankle", "r_ankle")]
    P = pos[:, feet][valid[:, feet]]
    if len(P) < 10:
        raise MotionError(path, "3d_joints", "too few valid foot keypoints to find the ground")
    # lowest points along the provisional up axis
    low = P[P[:, 2] <= np.percentile(P[:, 2], 30)]
    c = low.mean(0)
    _, _, vt = np.linalg.svd(low - c)
    n = vt[-1] * np.sign(vt[-1][2] if vt[-1][2] != 0 else 1.0)
    if n[2] < 0.7:  # plane is ill-conditioned (e.g. walking in place): keep the camera's up axis
        n = np.array([0.0, 0.0, 1.0])
    axis = np.cross(n, [0, 0, 1.0])
    s = np.linalg.norm(axis)
    R = np.eye(3) if s < 1e-9 else rodrigues(axis / s * np.arcsin(min(s, 1.0)))
    out = (pos - c) @ R.T
    Pl = out[:, feet][valid[:, feet]]
    out[..., 2] -= np.percentile(Pl[:, 2], 5)
    return out


def _phalp_clip(request: ClipRequest) -> tuple[MotionClip, None]:
    return load_phalp(request.path, trusted=request.trusted), None


register(MotionSource("phalp", task="video", make=_phalp_clip, noisy=True, from_file=True))
