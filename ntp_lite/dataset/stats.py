"""Normalisation statistics (``meta/stats.json``): actions over ``has_action`` frames only."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ntp_lite.dataset.episode import Episode
from ntp_lite.dataset.format import QUANTILE_MAX_FRAMES, QUANTILES
from ntp_lite.dataset.trajectories import TrajectoryDataset

# ----------------------------------------------------------------------------------------------------
# Statistics
# ----------------------------------------------------------------------------------------------------


def _array_stats(x: np.ndarray) -> dict[str, list]:
    x64 = x.astype(np.float64)
    n = x64.shape[0]
    q = x64 if n <= QUANTILE_MAX_FRAMES else x64[:: math.ceil(n / QUANTILE_MAX_FRAMES)]
    out = {
        "min": x64.min(0).tolist(),
        "max": x64.max(0).tolist(),
        "mean": x64.mean(0).tolist(),
        "std": x64.std(0).tolist(),  # population std (ddof=0), as LeRobot
        "count": [int(n)],
    }
    s = np.sort(q, axis=0)  # one sort for all quantiles; numpy's default "linear" interpolation
    for key, p in QUANTILES.items():
        pos = p * (len(s) - 1)
        lo, hi = math.floor(pos), math.ceil(pos)
        out[key] = (s[lo] + (s[hi] - s[lo]) * (pos - lo)).tolist()
    return out


def compute_stats(obs: np.ndarray, action: np.ndarray, has_action: np.ndarray) -> dict[str, dict[str, list]]:
    """``stats.json`` content: obs (N, 49) over all frames; action (N, 20) over ``has_action`` frames only.

    An entry with no frames is left out (NaN is never written).
    """
    stats = {}
    if len(obs):
        stats["observation.state"] = _array_stats(np.asarray(obs))
    has = np.asarray(has_action, dtype=bool)
    if has.any():
        stats["action"] = _array_stats(np.asarray(action)[has])
    return stats


def episode_stats(episodes: Sequence[Episode]) -> dict[str, dict[str, list]]:
    if not episodes:
        return {}
    return compute_stats(
        np.concatenate([e.obs for e in episodes]),
        np.concatenate([e.action for e in episodes]),
        np.concatenate([e.has_action for e in episodes]),
    )


def combined_stats(datasets: Sequence[TrajectoryDataset]) -> dict[str, dict[str, list]]:
    """Normalisation stats over several datasets' frames pooled (obs: all frames; action: has_action ones).

    Same format as ``meta/stats.json``. Quantiles are recomputed from the pooled frames, not averaged.
    """
    return episode_stats([ep for ds in datasets for ep in ds.episodes])


