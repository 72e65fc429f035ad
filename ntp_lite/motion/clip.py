"""The one clip type every source yields (:class:`MotionClip`), its keypoints, and operations on clips."""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ntp_lite.config import NtpLiteError
from ntp_lite.geometry import rx, ry, rz

#: Canonical keypoints. Hips are hip joint centres.
KEYPOINTS: tuple[str, ...] = (
    "pelvis",
    "l_hip",
    "r_hip",
    "l_knee",
    "r_knee",
    "l_ankle",
    "r_ankle",
    "l_heel",
    "r_heel",
    "l_toe",
    "r_toe",
    "spine",
    "neck",
    "head",
    "l_shoulder",
    "r_shoulder",
    "l_elbow",
    "r_elbow",
    "l_wrist",
    "r_wrist",
)
KP = {n: i for i, n in enumerate(KEYPOINTS)}
LR_PAIRS = [
    (KP[f"l_{n}"], KP[f"r_{n}"])
    for n in ("hip", "knee", "ankle", "heel", "toe", "shoulder", "elbow", "wrist")
]
GRAVITY = 9.81
LOADER_VERSION = 1


class MotionError(NtpLiteError, ValueError):
    """A motion file (or clip) is malformed: names the file, the field and what is wrong."""

    def __init__(self, path, field: str, message: str):
        self.path, self.field, self.detail = str(path), field, message
        super().__init__(f"{path}: {field}: {message}")

    def __reduce__(self):
        return (MotionError, (self.path, self.field, self.detail))


@dataclass
class MotionClip:
    """Keypoint trajectory of one person.

    pos (T, K, 3) float32 [m], world frame, z up; names: K keypoint names (a subset of :data:`KEYPOINTS`, usually
    all of them in that order); valid (T, K) bool (False = missing, never a silent 0/NaN); fps [Hz]; contact (T, 2)
    bool (left, right foot) or None; source: dataset source label (``mocap``, ``synthetic``, ``video``); origin:
    provenance id (``deepmimic:walk``, ``synthetic_gait``, ``bvh:<file>``...); meta: JSON-able extras.
    """

    pos: np.ndarray
    names: list[str]
    valid: np.ndarray
    fps: float
    contact: np.ndarray | None = None
    source: str = "mocap"
    origin: str = "unknown"
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.pos = np.asarray(self.pos, np.float32)
        self.valid = np.asarray(self.valid, bool)
        where = self.origin
        if self.pos.ndim != 3 or self.pos.shape[2] != 3 or self.pos.shape[1] != len(self.names):
            raise MotionError(where, "pos", f"expected (T, {len(self.names)}, 3), got {self.pos.shape}")
        if self.valid.shape != self.pos.shape[:2]:
            raise MotionError(where, "valid", f"expected {self.pos.shape[:2]}, got {self.valid.shape}")
        unknown = [n for n in self.names if n not in KP]
        if unknown:
            raise MotionError(where, "names", f"unknown keypoints {unknown}; expected names from {KEYPOINTS}")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise MotionError(where, "fps", f"expected a positive frame rate, got {self.fps!r}")
        bad = ~np.isfinite(self.pos).all(axis=2)
        if np.any(bad & self.valid):
            raise MotionError(where, "pos", "non-finite keypoints marked valid")
        self.pos[bad] = 0.0
        if self.contact is not None:
            self.contact = np.asarray(self.contact, bool)
            if self.contact.shape != (self.pos.shape[0], 2):
                raise MotionError(
                    where, "contact", f"expected ({self.pos.shape[0]}, 2), got {self.contact.shape}"
                )

    @property
    def n_frames(self) -> int:
        return int(self.pos.shape[0])

    @property
    def duration(self) -> float:
        return self.n_frames / self.fps

    def get(self, name: str) -> np.ndarray:
        """(T, 3) positions of keypoint ``name``."""
        return self.pos[:, self.names.index(name)]

    def full(self) -> MotionClip:
        """The clip with all :data:`KEYPOINTS` in canonical order (missing ones invalid)."""
        if list(self.names) == list(KEYPOINTS):
            return self
        pos = np.zeros((self.n_frames, len(KEYPOINTS), 3), np.float32)
        valid = np.zeros((self.n_frames, len(KEYPOINTS)), bool)
        for i, n in enumerate(self.names):
            pos[:, KP[n]], valid[:, KP[n]] = self.pos[:, i], self.valid[:, i]
        return dataclasses.replace(self, pos=pos, names=list(KEYPOINTS), valid=valid)


# ---------------------------------------------------------------------------------------------------------------
# Small geometry helpers (rotations in ntp_lite.geometry)
def euler_rotation(axis: str, a):
    return {"x": rx, "y": ry, "z": rz}[axis](a)


def heading_of(clip: MotionClip) -> np.ndarray:
    """(T,) pelvis heading [rad] from the hip line (forward = left-hip direction rotated by -90 deg)."""
    c = clip.full()
    left = c.pos[:, KP["l_hip"], :2] - c.pos[:, KP["r_hip"], :2]
    return np.unwrap(np.arctan2(-left[:, 0], left[:, 1]))


def canonicalize(clip: MotionClip) -> MotionClip:
    """Rotate about z and shift so the pelvis starts at the xy origin and the initial heading is +x."""
    c = clip.full()
    pel = c.get("pelvis")
    ok = c.valid[:, KP["l_hip"]] & c.valid[:, KP["r_hip"]]
    if not ok.any():
        raise MotionError(clip.origin, "l_hip/r_hip", "no frame with both hips valid")
    i0 = int(np.argmax(ok))
    n = max(1, min(int(0.5 * c.fps), int(ok.sum())))
    idx = np.flatnonzero(ok)[:n]
    head = heading_of(c)[idx]
    psi = float(np.arctan2(np.sin(head).mean(), np.cos(head).mean()))
    R = rz(np.array(-psi))
    pos = (c.pos - np.array([pel[i0, 0], pel[i0, 1], 0.0])) @ R.T
    return dataclasses.replace(c, pos=pos.astype(np.float32))


def estimate_contact(clip: MotionClip, height: float = 0.06, speed: float = 0.6) -> np.ndarray:
    """(T, 2) foot contact from the lowest of ankle/heel/toe: below ``height`` [m] above the clip's ground and
    moving slower than ``speed`` [m/s] horizontally."""
    c = clip.full()
    out = np.zeros((c.n_frames, 2), bool)
    for j, s in enumerate("lr"):
        pts = c.pos[:, [KP[f"{s}_ankle"], KP[f"{s}_heel"], KP[f"{s}_toe"]]]
        low = pts[:, :, 2].min(axis=1)
        ground = np.percentile(low, 5)
        v = np.gradient(pts[:, :, :2].mean(axis=1), axis=0) * c.fps
        out[:, j] = (low - ground < height) & (np.linalg.norm(v, axis=1) < speed)
    return out


def resample(clip: MotionClip, fps: float) -> MotionClip:
    """Linear resampling to ``fps`` over valid frames. A new frame is valid if its two source neighbours are."""
    if abs(fps - clip.fps) < 1e-9:
        return clip
    T = clip.n_frames
    t_src = np.arange(T) / clip.fps
    n_new = max(1, int(np.floor((T - 1) / clip.fps * fps + 1e-9)) + 1)
    t_new = np.arange(n_new) / fps
    f = np.clip(t_new * clip.fps, 0, T - 1)
    i0 = np.floor(f).astype(int)
    i1 = np.minimum(i0 + 1, T - 1)
    a = (f - i0)[:, None, None]
    pos = (1 - a) * clip.pos[i0] + a * clip.pos[i1]
    valid = clip.valid[i0] & (clip.valid[i1] | (a[:, :, 0] < 1e-9))
    contact = None
    if clip.contact is not None:
        contact = np.where(a[:, 0, 0] < 0.5, clip.contact[i0].T, clip.contact[i1].T).T
    del t_src
    return dataclasses.replace(clip, pos=pos.astype(np.float32), valid=valid, fps=float(fps), contact=contact)


def file_meta(path: Path, licence: str, **extra) -> dict:
    return {
        "file": path.name,
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "licence": licence,
        "loader_version": LOADER_VERSION,
        **extra,
    }


def add_heels(pos: np.ndarray, valid: np.ndarray) -> None:
    """Heels, in place: behind each ankle (0.35 of the toe-to-ankle offset, horizontally) at the toe's sole level."""
    for s in "lr":
        a, t = pos[:, KP[f"{s}_ankle"]], pos[:, KP[f"{s}_toe"]]
        d = (a - t) * np.array([1, 1, 0])
        pos[:, KP[f"{s}_heel"]] = a + 0.35 * d
        pos[:, KP[f"{s}_heel"], 2] = t[:, 2]
        valid[:, KP[f"{s}_heel"]] = True


def put_on_floor(pos: np.ndarray) -> None:
    """Shift z in place so the 5th percentile of the lowest heel/toe point per frame is the floor (z = 0)."""
    low = pos[:, [KP["l_heel"], KP["l_toe"], KP["r_heel"], KP["r_toe"]], 2].min(axis=1)
    pos[..., 2] -= np.percentile(low, 5)


def check_leg(pos: np.ndarray, path, where: str = "units") -> float:
    leg = np.median(np.linalg.norm(pos[:, KP["l_hip"]] - pos[:, KP["l_ankle"]], axis=1))
    if not (0.6 <= leg <= 1.1):
        raise MotionError(
            path, where, f"hip-to-ankle length {leg:.3f} m is outside [0.6, 1.1] m: wrong units?"
        )
    return float(leg)


def repair_lr_swaps(clip: MotionClip, margin: float = 0.8) -> MotionClip:
    """Undo left/right leg label swaps of a tracker by per-frame assignment.

    Going through the frames in order, each frame's leg keypoints (hip, knee, ankle, heel, toe; relative to the
    hip midpoint, which a swap does not move) are relabelled when the swapped labelling is closer, by the factor
    ``margin``, to a constant-velocity prediction from the last two labelled frames; the labelling that agrees
    with the input on most frames is kept globally. ``meta["lr_swaps_repaired"]`` is
    the number of frames relabelled."""
    c = clip.full()
    pairs = LR_PAIRS[:5]
    li, ri = [a for a, _ in pairs], [b for _, b in pairs]
    ok = c.valid[:, li + ri].all(1)
    pos = c.pos.astype(float)
    mid = 0.5 * (pos[:, KP["l_hip"]] + pos[:, KP["r_hip"]])
    rel = pos - mid[:, None]
    swap = np.zeros(c.n_frames, bool)
    hist: list = []  # last labelled frames: (t, left, right)
    for t in np.flatnonzero(ok):
        L, R = rel[t, li], rel[t, ri]
        if hist:
            t1, L1, R1 = hist[-1]
            if len(hist) > 1 and hist[-2][0] == t1 - 1:  # constant-velocity prediction
                _, L0, R0 = hist[-2]
                k = t - t1
                L1, R1 = L1 + k * (L1 - L0), R1 + k * (R1 - R0)
            same = np.linalg.norm(L - L1, axis=1).sum() + np.linalg.norm(R - R1, axis=1).sum()
            cross = np.linalg.norm(L - R1, axis=1).sum() + np.linalg.norm(R - L1, axis=1).sum()
            swap[t] = cross < margin * same
        hist = (hist + [(t, R, L) if swap[t] else (t, L, R)])[-2:]
    if swap[ok].sum() > 0.5 * ok.sum():  # the tracked labelling disagrees with the input on most frames
        swap[ok] = ~swap[ok]
    if not swap.any():
        return dataclasses.replace(c, meta=dict(c.meta, lr_swaps_repaired=0))
    out = c.pos.copy()
    val = c.valid.copy()
    for a, b in pairs:
        out[swap, a], out[swap, b] = c.pos[swap, b], c.pos[swap, a]
        val[swap, a], val[swap, b] = c.valid[swap, b], c.valid[swap, a]
    return dataclasses.replace(c, pos=out, valid=val, meta=dict(c.meta, lr_swaps_repaired=int(swap.sum())))


def mpjpe(a: MotionClip, b: MotionClip, root_relative: bool = True) -> float:
    """Mean per-joint position error [m] between two clips of equal shape over frames valid in both."""
    pa_, pb = a.full().pos.astype(float), b.full().pos.astype(float)
    if pa_.shape != pb.shape:
        raise MotionError(a.origin, "pos", f"shapes differ: {pa_.shape} vs {pb.shape}")
    if root_relative:
        pa_ = pa_ - pa_[:, KP["pelvis"]][:, None]
        pb = pb - pb[:, KP["pelvis"]][:, None]
    m = a.full().valid & b.full().valid
    return float(np.linalg.norm(pa_ - pb, axis=2)[m].mean())
