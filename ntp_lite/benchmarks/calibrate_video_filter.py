"""Calibrate the video cost filter: retarget emulated-video clips, compare the robot against the CLEAN targets,
and print the cost quantiles, the errors before / after a cost threshold and the kept fraction.

    .venv/bin/python -m ntp_lite.benchmarks.calibrate_video_filter [--clips 8] [--seconds 6] [--plain]

``--plain``: plain least squares, no swap repair and the clean-clip smoothing (the settings before the video
options), for comparison.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

from ntp_lite import retarget as R
from ntp_lite.motion import ClipRequest, clip_for


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--plain", action="store_true")
    ap.add_argument("--keep", type=float, default=0.6, help="fraction to keep when proposing a threshold")
    a = ap.parse_args()
    cfg = R.RetargetConfig()
    if a.plain:
        cfg = dataclasses.replace(cfg, video_robust_m=0.0, video_lam_a=cfg.lam_a, video_fix_swaps=False)
    rt = R.Retargeter(cfg)
    recs = []
    for i in range(a.clips):
        seed = a.seed + i
        clip, clean = clip_for("video", ClipRequest(seed, a.seconds))
        ep, rec = R.make_episode_from(rt, clip, "video", seed, clean)
        recs.append(rec)
        print(json.dumps({k: rec.get(k) for k in ("seed", "cost_normalised", "mean_keypoint_error_cm",
                                                  "clean_keypoint_error_cm", "limit_violations", "kept")}))
    ok = [r for r in recs if "cost_normalised" in r]
    cost = np.array([r["cost_normalised"] for r in ok])
    clean = np.array([r.get("clean_keypoint_error_cm", np.nan) for r in ok])
    viol = np.array([r["limit_violations"] for r in ok])
    thr = float(np.quantile(cost, a.keep))
    sel = (cost <= thr) & (viol == 0)
    kept_now = np.array([r["kept"] for r in ok])
    print(json.dumps({
        "clips": len(recs),
        "cost_quantiles_10_50_90": [float(np.quantile(cost, q)) for q in (0.1, 0.5, 0.9)],
        "clean_error_cm_all": float(np.nanmean(clean)),
        f"threshold_keeping_{a.keep:.2f}": thr,
        "clean_error_cm_below_threshold": float(np.nanmean(clean[sel])) if sel.any() else None,
        "kept_fraction_at_threshold": float(sel.mean()),
        "kept_with_current_config": int(kept_now.sum()),
        "clean_error_cm_kept_current": float(np.nanmean(clean[kept_now])) if kept_now.any() else None,
        "spearman_cost_vs_clean_error": float(np.corrcoef(np.argsort(np.argsort(cost)),
                                                          np.argsort(np.argsort(clean)))[0, 1]),
    }))


if __name__ == "__main__":
    main()
