"""A video-reconstruction noise emulator applied to clean keypoints."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ntp_lite.config import Presets, param
from ntp_lite.geometry import rodrigues
from ntp_lite.motion.clip import KP, LR_PAIRS, MotionClip, resample
from ntp_lite.motion.sources import ClipRequest, MotionSource, register
from ntp_lite.motion.synthetic import gait_clip


# ---------------------------------------------------------------------------------------------------------------
# Video-reconstruction noise emulator
@dataclass(frozen=True)
class VideoNoiseConfig(Presets):
    """Magnitudes of the emulated monocular-reconstruction errors (kit choices, calibrate).

    fps_choices: output frame rates [Hz]; sigma_xy: image-plane joint noise [m]; depth_factor: depth-axis sigma
    multiple; white_frac / ar_rho: temporal correlation (white share, AR(1) coefficient); limb_depth_offset: per-
    limb constant depth offset SD [m]; bone_scale_sd: global body-shape scale SD; scale_sd: log-normal SD of the
    root-distance scale; drift_sd: per-frame AR(1) drift of that scale; depth_jitter: per-frame root-depth jitter
    (fraction of distance); camera_distance [m]; tilt_deg: ground tilt range [deg]; height_offset [m]; swap_rate:
    per-frame probability that a left/right leg swap starts; swap_len: swap length range [frames]; drop_rate:
    Bernoulli frame drop; burst_rate: per-frame probability of an occlusion burst (geometric length, mean 10,
    max 30); smooth_sigma: tracker smoothing [frames] (0 = none).
    """

    fps_choices: tuple[float, ...] = param((24.0, 25.0, 30.0), gt=0, length=-1, unit="Hz")
    sigma_xy: float = param(0.02, ge=0)
    depth_factor: float = param(2.5, ge=1)
    white_frac: float = param(0.3, ge=0, le=1)
    ar_rho: float = param(0.9, ge=0, lt=1)
    limb_depth_offset: float = param(0.02, ge=0)
    bone_scale_sd: float = param(0.05, ge=0)
    scale_sd: float = param(0.1, ge=0)
    drift_sd: float = param(0.003, ge=0)
    depth_jitter: float = param(0.005, ge=0)
    camera_distance: tuple[float, float] = (3.0, 12.0)
    tilt_deg: tuple[float, float] = (1.0, 5.0)
    height_offset: tuple[float, float] = (0.03, 0.08)
    swap_rate: float = param(0.0075, ge=0, lt=0.2)
    swap_len: tuple[int, int] = (2, 10)
    drop_rate: float = param(0.03, ge=0, lt=0.5)
    burst_rate: float = param(0.003, ge=0)
    smooth_sigma: float = param(1.0, ge=0)

def _ar_noise(rng, shape, rho, white_frac):
    """Unit-variance noise along axis 0: white_frac share white, the rest AR(1) with coefficient rho."""
    e = rng.normal(size=shape)
    ar = np.zeros(shape)
    ar[0] = rng.normal(size=shape[1:])
    s = np.sqrt(1 - rho**2)
    for t in range(1, shape[0]):
        ar[t] = rho * ar[t - 1] + s * e[t]
    return np.sqrt(white_frac) * rng.normal(size=shape) + np.sqrt(1 - white_frac) * ar


def emulate_video(clip: MotionClip, cfg: VideoNoiseConfig | None = None, seed: int = 0) -> MotionClip:
    """What a monocular tracker would output for ``clip``. ``meta["video_noise"]`` records the
    per-clip draws (camera, fps, swaps, drops); the clip's source becomes ``video``."""
    cfg = cfg or VideoNoiseConfig.default()
    rng = np.random.default_rng(seed)
    fps = float(cfg.fps_choices[int(rng.integers(len(cfg.fps_choices)))])
    c = resample(clip.full(), fps)  # 8: frame rate
    pos = c.pos.astype(float).copy()
    T, K = pos.shape[:2]
    pel = pos[:, KP["pelvis"]]
    # 1: static camera somewhere around the subject's mean position
    centre = pel.mean(0)
    az = rng.uniform(-np.pi, np.pi)
    dist = rng.uniform(*cfg.camera_distance)
    cam = centre + dist * np.array([np.cos(az), np.sin(az), 0.0])
    cam[2] = rng.uniform(1.0, 2.0)
    # 2: body shape (global bone scale about the pelvis)
    rel = (pos - pel[:, None]) * rng.normal(1.0, cfg.bone_scale_sd)
    # 3: articulated noise, anisotropic in camera axes, correlated in time, per-limb depth offsets
    noise = _articulated_noise(rng, cfg, pel, cam, K)
    rel = rel + noise
    # 4: root depth scale drift
    s0 = np.exp(rng.normal(0, cfg.scale_sd))
    drift = np.cumsum(rng.normal(0, cfg.drift_sd, T))
    scale = s0 * np.exp(drift) * (1 + rng.normal(0, cfg.depth_jitter, T))
    root = cam + (pel - cam) * scale[:, None]
    pos = root[:, None] + rel
    # 5: ground tilt and height offset
    tilt = np.deg2rad(rng.uniform(*cfg.tilt_deg))
    tax = rng.uniform(-np.pi, np.pi)
    Rt = rodrigues(np.array([np.cos(tax), np.sin(tax), 0.0]) * tilt)
    pos = (pos - centre) @ Rt.T + centre
    pos[..., 2] += rng.choice([-1, 1]) * rng.uniform(*cfg.height_offset)
    # 6: left/right leg swaps
    swaps = _swap_legs(rng, cfg, pos)
    # 9: tracker smoothing (before drops: the tracker smooths what it saw)
    if cfg.smooth_sigma > 0:
        from scipy.ndimage import gaussian_filter1d

        pos = gaussian_filter1d(pos, cfg.smooth_sigma, axis=0, mode="nearest")
    # 7: dropped frames and occlusion bursts
    valid = c.valid.copy()
    drop = _dropped_frames(rng, cfg, T)
    valid[drop] = False
    meta = dict(
        c.meta,
        video_noise={
            "seed": int(seed),
            "fps": fps,
            "camera_distance_m": round(float(dist), 3),
            "tilt_deg": round(float(np.rad2deg(tilt)), 3),
            "scale": round(float(s0), 4),
            "swaps": swaps,
            "dropped_frames": int(drop.sum()),
        },
        clean_origin=c.origin,
    )
    return dataclasses.replace(
        c,
        pos=pos.astype(np.float32),
        valid=valid,
        source="video",
        origin=f"video_emulated:{c.origin}",
        meta=meta,
    )


def _articulated_noise(rng, cfg: VideoNoiseConfig, pel: np.ndarray, cam: np.ndarray, K: int) -> np.ndarray:
    """(T, K, 3) keypoint noise: AR(1) in time, σ across and up the image, depth_factor × σ along the viewing ray
    (monocular depth is the worst-measured axis), 1.5 × σ on wrists, ankles and toes (motion blur), plus a constant
    depth offset per keypoint."""
    T = len(pel)
    ray = pel - cam
    ray[:, 2] = 0
    depth = ray / np.linalg.norm(ray, axis=1, keepdims=True)  # (T, 3) horizontal viewing direction
    lat = np.stack([-depth[:, 1], depth[:, 0], np.zeros(T)], -1)
    up = np.array([0.0, 0.0, 1.0])
    n = _ar_noise(rng, (T, K, 3), cfg.ar_rho, cfg.white_frac)
    fast = np.zeros(K)
    fast[[KP["l_ankle"], KP["r_ankle"], KP["l_toe"], KP["r_toe"], KP["l_wrist"], KP["r_wrist"]]] = 1.0
    sig = cfg.sigma_xy * (1 + 0.5 * fast)[None, :, None]  # motion-blur inflation on fast segments
    limb_off = rng.normal(0, cfg.limb_depth_offset, K)
    return (
        n[..., 0:1] * sig * lat[:, None]
        + n[..., 1:2] * sig * up
        + (n[..., 2:3] * sig * cfg.depth_factor + limb_off[None, :, None]) * depth[:, None]
    )


def _swap_legs(rng, cfg: VideoNoiseConfig, pos: np.ndarray) -> list[list[int]]:
    """Swap the left and right leg keypoints of ``pos`` in place over random spans (a tracker's label swaps); returns
    the spans [start, stop)."""
    T = len(pos)
    swaps = []
    t = 0
    while t < T:
        if rng.random() < cfg.swap_rate:
            L = int(rng.integers(cfg.swap_len[0], cfg.swap_len[1] + 1))
            for a, b in LR_PAIRS[:5]:
                pos[t : t + L, [a, b]] = pos[t : t + L, [b, a]]
            swaps.append([t, min(T, t + L)])
            t += L
        t += 1
    return swaps


def _dropped_frames(rng, cfg: VideoNoiseConfig, T: int) -> np.ndarray:
    """(T,) bool: frames the tracker lost, single drops at ``drop_rate`` and occlusion bursts (up to 30 frames)."""
    drop = rng.random(T) < cfg.drop_rate
    t = 0
    while t < T:
        if rng.random() < cfg.burst_rate:
            L = int(min(30, rng.geometric(1 / 10)))
            drop[t : t + L] = True
            t += L
        t += 1
    return drop


def _video_clip(request: ClipRequest) -> tuple[MotionClip, MotionClip]:
    """The ``video`` source: a synthetic gait seen through the emulated video reconstruction (and the clean gait)."""
    clean, _ = gait_clip(request)
    return emulate_video(clean, VideoNoiseConfig.default(), seed=request.seed + 1), clean


register(MotionSource("video", task="video", make=_video_clip, noisy=True))
