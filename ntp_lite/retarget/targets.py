"""Human keypoints -> robot-scaled targets: the robot points tracked, per-clip scaling to Digit's segment lengths,
stance-foot pinning and the optional time scaling of fast clips."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ntp_lite.config import NtpLiteError
from ntp_lite.motion import KP, MotionClip, repair_lr_swaps, resample

#: Robot points tracked, with the human keypoint each follows. Joint names = joint origins; others = sites.
TRACKED: tuple[tuple[str, str], ...] = (
    ("left_hip_pitch", "l_hip"),
    ("right_hip_pitch", "r_hip"),
    ("left_toe_pitch", "l_ankle"),
    ("right_toe_pitch", "r_ankle"),
    ("left_shoulder_roll", "l_shoulder"),
    ("right_shoulder_roll", "r_shoulder"),
    ("left_elbow", "l_elbow"),
    ("right_elbow", "r_elbow"),
    ("left_hand", "l_wrist"),
    ("right_hand", "r_wrist"),
)
LEG_POINTS = (0, 1, 2, 3)
ARM_POINTS = (4, 5, 6, 7, 8, 9)
#: Joint velocity limits [rad/s] by joint type (toes: kit choice 6).
VELOCITY_LIMITS = {
    "hip_roll": 4.58,
    "hip_yaw": 7.33,
    "hip_pitch": 8.51,
    "knee": 8.51,
    "toe_pitch": 6.0,
    "toe_roll": 6.0,
    "shoulder_roll": 4.58,
    "shoulder_pitch": 4.58,
    "shoulder_yaw": 7.33,
    "elbow": 4.58,
}
TOE_HEIGHT = 0.066  # toe-pitch joint above the sole [m]
# Digit segment lengths (nominal; robot.py tables): hip-pitch -> shoulder-roll height, shoulder -> elbow -> hand.
_DIGIT_LEG = 0.818
_DIGIT_HIP_W = 0.200
_DIGIT_SHOULDER_W = 0.240
_DIGIT_TORSO = 0.518
_DIGIT_UPPER_ARM = 0.380
_DIGIT_FOREARM = 0.353
FOOT_CORNERS = np.array([[sx * 0.1175 - 0.0016, sy * 0.040, -0.066] for sx in (-1, 1) for sy in (-1, 1)])


class RetargetError(NtpLiteError, RuntimeError):
    """Retargeting failed for a clip (unreachable targets, no valid frames); names the clip and the reason."""


# ---------------------------------------------------------------------------------------------------------------
@dataclass
class Targets:
    """Scaled human targets at 50 Hz. points (T, 10, 3) [m] for :data:`TRACKED`; point_valid (T, 10);
    torso_yaw (T,) [rad]; foot_yaw (T, 2) [rad]; contact (T, 2); scales: the per-clip factors."""

    points: np.ndarray
    point_valid: np.ndarray
    torso_yaw: np.ndarray
    foot_yaw: np.ndarray
    contact: np.ndarray
    scales: dict

    @property
    def n_frames(self) -> int:
        return len(self.points)


def _smooth(x, sigma):
    from scipy.ndimage import gaussian_filter1d

    return gaussian_filter1d(x, sigma, axis=0, mode="nearest") if sigma > 0 else x


def fill_invalid(x, ok):
    """Linear interpolation of (T, ...) ``x`` over frames where ``ok`` is False (edges: nearest)."""
    if ok.all() or not ok.any():
        return x
    t = np.arange(len(x))
    flat = x.reshape(len(x), -1).copy()
    for j in range(flat.shape[1]):
        flat[~ok, j] = np.interp(t[~ok], t[ok], flat[ok, j])
    return flat.reshape(x.shape)


def _pin_stance(p: np.ndarray, contact: np.ndarray, ramp: int) -> np.ndarray:
    """(T, 3) ankle targets with each stance segment replaced by its median xy at ``TOE_HEIGHT``, blended
    linearly over ``ramp`` frames at both ends. A flat, non-sliding robot foot cannot follow the human ankle's
    heel-to-toe roll, so the stance target is where the foot rests."""
    out = p.copy()
    T = len(p)
    c = np.r_[False, contact, False].astype(int)
    starts, stops = np.flatnonzero(np.diff(c) == 1), np.flatnonzero(np.diff(c) == -1)
    for a, b in zip(starts, stops, strict=True):
        pinned = np.r_[np.median(p[a:b, :2], axis=0), TOE_HEIGHT]
        t = np.arange(max(0, a - ramp), min(T, b + ramp))
        w = np.clip(np.minimum(t - a + 1, b - t) / ramp, 0, 1)[:, None] if b - a > 0 else np.ones((len(t), 1))
        w = np.clip(np.minimum((t - (a - ramp)) / ramp, ((b + ramp) - 1 - t) / ramp), 0, 1)[:, None]
        out[t] = (1 - w) * out[t] + w * pinned
    return out


def scale_targets(clip: MotionClip, fps: float = 50.0, fix_swaps: bool = False) -> Targets:
    """Per-segment scaling of ``clip`` to the robot, resampled to ``fps`` (factors from median lengths).
    ``fix_swaps``: repair left/right leg label swaps first (:func:`ntp_lite.motion.repair_lr_swaps`, video)."""
    c = clip.full()
    n_swaps = 0
    if fix_swaps:
        c = repair_lr_swaps(c)
        n_swaps = int(c.meta.get("lr_swaps_repaired", 0))
    c = resample(c, fps)
    P = c.pos.astype(float)
    V = c.valid
    if c.n_frames < 3:
        raise RetargetError(f"{clip.origin}: needs >= 3 frames at {fps} Hz, got {c.n_frames}")
    need = ["l_hip", "r_hip", "l_ankle", "r_ankle"]
    ok_leg = V[:, [KP[n] for n in need]].all(1)
    if ok_leg.sum() < 3:
        raise RetargetError(f"{clip.origin}: fewer than 3 frames with hips and ankles valid")
    contact = c.contact if c.contact is not None else np.ones((c.n_frames, 2), bool)
    leg = np.concatenate(
        [
            np.linalg.norm(P[:, KP[f"{s}_hip"]] - P[:, KP[f"{s}_ankle"]], axis=1)[ok_leg & contact[:, i]]
            for i, s in enumerate("lr")
        ]
    )
    if len(leg) < 3:
        leg = np.linalg.norm(P[ok_leg, KP["l_hip"]] - P[ok_leg, KP["l_ankle"]], axis=1)
    s_leg = _DIGIT_LEG / float(np.median(leg))
    # fill short gaps so every frame has a heading (tracking weights stay 0 on invalid frames)
    Pf = fill_invalid(P, ok_leg)
    hipmid = 0.5 * (Pf[:, KP["l_hip"]] + Pf[:, KP["r_hip"]])
    left = Pf[:, KP["l_hip"]] - Pf[:, KP["r_hip"]]
    yaw = np.unwrap(np.arctan2(-left[:, 0], left[:, 1]))
    yaw = _smooth(yaw, 0.2 * fps)
    lat = np.stack([-np.sin(yaw), np.cos(yaw), np.zeros_like(yaw)], -1)  # left unit vector
    w_hip = float(np.median(np.linalg.norm(left[ok_leg], axis=1))) * s_leg
    d_hip = 0.5 * (_DIGIT_HIP_W - w_hip)
    out = np.zeros((c.n_frames, len(TRACKED), 3))
    valid = np.zeros((c.n_frames, len(TRACKED)), bool)
    for i, (_, kp) in enumerate(TRACKED[:4]):
        sgn = 1.0 if kp[0] == "l" else -1.0
        out[:, i] = s_leg * P[:, KP[kp]] + sgn * d_hip * lat
        valid[:, i] = V[:, KP[kp]]
    # ground: stance ankle targets at the toe-pitch height
    ank_z = np.concatenate([out[contact[:, 0] & valid[:, 2], 2, 2], out[contact[:, 1] & valid[:, 3], 3, 2]])
    if len(ank_z) < 3:
        ank_z = np.minimum(out[ok_leg, 2, 2], out[ok_leg, 3, 2])
    dz = TOE_HEIGHT - float(np.median(ank_z))
    out[:, :4, 2] += dz
    for i in (0, 1):  # stance: the ankle target stays put at mid-stance, at the toe-pitch height
        out[:, 2 + i] = _pin_stance(out[:, 2 + i], contact[:, i], ramp=max(1, int(round(0.06 * fps))))
    hipmid_s = s_leg * hipmid + np.array([0, 0, dz])
    scales = {"s_leg": s_leg, "hip_width_shift_m": d_hip, "ground_shift_m": dz, "lr_swaps_repaired": n_swaps}
    _scale_arms(P, V, ok_leg, hipmid, hipmid_s, lat, out, valid, scales)
    foot_yaw = _foot_yaw(P, V, yaw)
    return Targets(
        points=out,
        point_valid=valid,
        torso_yaw=yaw,
        foot_yaw=foot_yaw,
        contact=np.asarray(contact, bool),
        scales={k: float(v) for k, v in scales.items()},
    )


def _scale_arms(P, V, ok_leg, hipmid, hipmid_s, lat, out, valid, scales) -> None:
    """The upper body's targets into ``out`` / ``valid`` (rows 4-9): the shoulders from the hip midpoint by the torso
    factor, widened to the robot's shoulder width; elbows and wrists by per-side upper-arm and forearm factors (all
    from median segment lengths over valid frames); the factors into ``scales``. Nothing without 3 frames of
    valid shoulders."""
    sh = [KP["l_shoulder"], KP["r_shoulder"]]
    ok_sh = V[:, sh].all(1) & ok_leg
    if ok_sh.sum() < 3:
        return
    shmid = 0.5 * (P[:, sh[0]] + P[:, sh[1]])
    s_torso = _DIGIT_TORSO / float(np.median(np.linalg.norm(shmid - hipmid, axis=1)[ok_sh]))
    w_sh = float(np.median(np.linalg.norm(P[ok_sh, sh[0]] - P[ok_sh, sh[1]], axis=1))) * s_torso
    d_sh = 0.5 * (_DIGIT_SHOULDER_W - w_sh)
    scales.update(s_torso=s_torso, shoulder_width_shift_m=d_sh)
    for side, sgn, (i_sh, i_el, i_wr) in (("l", 1.0, (4, 6, 8)), ("r", -1.0, (5, 7, 9))):
        ps, pe, pw = P[:, KP[f"{side}_shoulder"]], P[:, KP[f"{side}_elbow"]], P[:, KP[f"{side}_wrist"]]
        ok_e = V[:, KP[f"{side}_elbow"]] & V[:, KP[f"{side}_shoulder"]]
        ok_w = ok_e & V[:, KP[f"{side}_wrist"]]
        s_ua = _DIGIT_UPPER_ARM / float(np.median(np.linalg.norm(pe - ps, axis=1)[ok_e])) if ok_e.sum() > 2 else 1
        s_fa = _DIGIT_FOREARM / float(np.median(np.linalg.norm(pw - pe, axis=1)[ok_w])) if ok_w.sum() > 2 else 1
        scales[f"s_upper_arm_{side}"], scales[f"s_forearm_{side}"] = s_ua, s_fa
        out[:, i_sh] = hipmid_s + s_torso * (ps - hipmid) + sgn * d_sh * lat
        out[:, i_el] = out[:, i_sh] + s_ua * (pe - ps)
        out[:, i_wr] = out[:, i_el] + s_fa * (pw - pe)
        valid[:, i_sh] = ok_sh
        valid[:, i_el] = ok_sh & ok_e
        valid[:, i_wr] = ok_sh & ok_w


def _foot_yaw(P, V, yaw) -> np.ndarray:
    """(n, 2) yaw of each foot (heel to toe, gaps filled), unwrapped next to the torso's and smoothed."""
    foot_yaw = np.zeros((len(P), 2))
    for i, s in enumerate("lr"):
        d = fill_invalid(P[:, KP[f"{s}_toe"]] - P[:, KP[f"{s}_heel"]], V[:, KP[f"{s}_toe"]] & V[:, KP[f"{s}_heel"]])
        fy = np.arctan2(d[:, 1], d[:, 0])
        foot_yaw[:, i] = yaw + np.angle(np.exp(1j * (fy - yaw)))
        foot_yaw[:, i] = _smooth(foot_yaw[:, i], 1.0)
    return foot_yaw


def time_scale_clip(clip: MotionClip, max_speed: float) -> tuple[MotionClip, float]:
    """Slow a clip down (scale its frame rate) so the scaled pelvis speed stays <= ``max_speed`` [m/s]
    (0 = off, the paper's default: time is not rescaled). Returns (clip, factor <= 1 applied to time rate)."""
    if max_speed <= 0:
        return clip, 1.0
    c = clip.full()
    ok = c.valid[:, KP["pelvis"]]
    if ok.sum() < 2:
        return clip, 1.0
    pel = c.pos[ok, KP["pelvis"], :2].astype(float)
    t = np.flatnonzero(ok) / c.fps
    speed = float(np.linalg.norm(pel[-1] - pel[0]) / max(t[-1] - t[0], 1e-9))
    leg = np.linalg.norm(c.pos[ok, KP["l_hip"]] - c.pos[ok, KP["l_ankle"]], axis=1)
    speed *= _DIGIT_LEG / float(np.median(leg))
    if speed <= max_speed:
        return clip, 1.0
    f = max_speed / speed
    return dataclasses.replace(clip, fps=clip.fps * f, meta=dict(clip.meta, time_scale=f)), f
