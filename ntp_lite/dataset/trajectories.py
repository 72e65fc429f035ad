"""The dataset object (``TrajectoryDataset``) and its fixed-length torch windows (``WindowDataset``)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ntp_lite.dataset.episode import Episode
from ntp_lite.layout import (
    ACTION_DIM,
    OBS_DIM,
    TASKS,
)

# ----------------------------------------------------------------------------------------------------
# The dataset object and fixed-length windows
# ----------------------------------------------------------------------------------------------------


class TrajectoryDataset:
    """An opened, validated dataset: ``episodes`` (list of :class:`Episode`), ``info``, ``stats``, ``config``
    (the generating config stored in ``info.json["ntp"]``)."""

    def __init__(self, root: Path, info: dict, stats: dict, episodes: list[Episode]):
        self.root = Path(root)
        self.info = info
        self.stats = stats
        self.config: dict = info["ntp"]["config"]
        self.episodes = episodes

    def __len__(self) -> int:
        return len(self.episodes)

    def __getitem__(self, i: int) -> Episode:
        return self.episodes[i]

    def __repr__(self) -> str:
        return (
            f"TrajectoryDataset({str(self.root)!r}, episodes={len(self)}, frames={self.num_frames}, "
            f"tasks={self.task_counts()})"
        )

    @property
    def num_frames(self) -> int:
        return int(sum(e.obs.shape[0] for e in self.episodes))

    def task_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for e in self.episodes:
            counts[e.task] = counts.get(e.task, 0) + 1
        return counts

    def indices(self, *, task: str | None = None, split: str | None = None) -> list[int]:
        """Episode indices with the given task and/or ``meta["split"]``."""
        return [
            i
            for i, e in enumerate(self.episodes)
            if (task is None or e.task == task) and (split is None or e.meta.get("split") == split)
        ]

    def arrays(self, episodes: Sequence[int] | None = None) -> dict[str, np.ndarray]:
        """Frames of the selected episodes concatenated: obs (N, 49), action (N, 20), has_action (N,),
        episode_index (N,), task_index (N,)."""
        sel = [self.episodes[i] for i in (range(len(self)) if episodes is None else episodes)]
        idx = list(range(len(self))) if episodes is None else list(episodes)
        if not sel:
            return {
                "obs": np.zeros((0, OBS_DIM), np.float32),
                "action": np.zeros((0, ACTION_DIM), np.float32),
                "has_action": np.zeros(0, bool),
                "episode_index": np.zeros(0, np.int64),
                "task_index": np.zeros(0, np.int64),
            }
        return {
            "obs": np.concatenate([e.obs for e in sel]),
            "action": np.concatenate([e.action for e in sel]),
            "has_action": np.concatenate([e.has_action for e in sel]),
            "episode_index": np.concatenate(
                [np.full(len(e.obs), i, np.int64) for i, e in zip(idx, sel, strict=True)]
            ),
            "task_index": np.concatenate([np.full(len(e.obs), TASKS.index(e.task), np.int64) for e in sel]),
        }

    def windows(self, K: int, *, episodes: Sequence[int] | None = None):
        """A ``torch.utils.data.Dataset`` of K-step windows, one per end step t of every selected episode.

        Item: obs (K, 49) f32, action (K, 20) f32, has_action (K,) bool, valid (K,) bool, task_index () long.
        A window ending at t < K-1 is left-padded with zeros (valid and has_action False there).
        """
        return window_dataset_class()(self, K, episodes=episodes)


def _make_window_dataset_class():
    import torch

    class WindowDataset(torch.utils.data.Dataset):
        """Fixed-length windows over episodes; see :meth:`TrajectoryDataset.windows`.

        ``window_task_index`` (num_windows,) and ``window_episode`` / ``window_step`` tell where each window
        ends (e.g. for per-source sampling weights). Items are views into shared tensors: do not modify them
        in place (DataLoader batches are fresh copies).
        """

        def __init__(self, dataset: TrajectoryDataset, K: int, *, episodes: Sequence[int] | None = None):
            if isinstance(K, bool) or not isinstance(K, (int, np.integer)) or K < 1:
                raise ValueError(f"K: expected a positive int window length, got {K!r}")
            self.K = K = int(K)
            idx = list(range(len(dataset))) if episodes is None else [int(i) for i in episodes]
            for i in idx:
                if not 0 <= i < len(dataset):
                    raise IndexError(f"episodes: index {i} out of range for {len(dataset)} episodes")
            # Each episode is stored after K-1 zero rows, so every window is one contiguous slice.
            obs, act, has, valid, starts, ends_ep, ends_t, tasks = [], [], [], [], [], [], [], []
            offset = 0
            for i in idx:
                ep = dataset.episodes[i]
                T = ep.obs.shape[0]
                obs += [np.zeros((K - 1, OBS_DIM), np.float32), ep.obs]
                act += [np.zeros((K - 1, ACTION_DIM), np.float32), ep.action]
                has += [np.zeros(K - 1, bool), ep.has_action]
                valid += [np.zeros(K - 1, bool), np.ones(T, bool)]
                starts.append(offset + np.arange(T))  # slice [start, start + K) ends at step t
                ends_ep.append(np.full(T, i, np.int64))
                ends_t.append(np.arange(T, dtype=np.int64))
                tasks.append(np.full(T, TASKS.index(ep.task), np.int64))
                offset += K - 1 + T

            def cat(xs, shape, dtype):
                return np.concatenate(xs) if xs else np.zeros(shape, dtype)

            self._obs = torch.from_numpy(cat(obs, (0, OBS_DIM), np.float32))
            self._action = torch.from_numpy(cat(act, (0, ACTION_DIM), np.float32))
            self._has = torch.from_numpy(cat(has, (0,), bool))
            self._valid = torch.from_numpy(cat(valid, (0,), bool))
            self._start = cat(starts, (0,), np.int64)
            self.window_episode = cat(ends_ep, (0,), np.int64)
            self.window_step = cat(ends_t, (0,), np.int64)
            self.window_task_index = cat(tasks, (0,), np.int64)
            self._task = torch.from_numpy(self.window_task_index)

        def __len__(self) -> int:
            return len(self._start)

        def __getitem__(self, j: int) -> dict[str, Any]:
            if not -len(self) <= j < len(self):
                raise IndexError(f"window {j} out of range for {len(self)} windows")
            s = int(self._start[j])
            sl = slice(s, s + self.K)
            return {
                "obs": self._obs[sl],
                "action": self._action[sl],
                "has_action": self._has[sl],
                "valid": self._valid[sl],
                "task_index": self._task[j],
            }

    WindowDataset.__module__ = __name__
    WindowDataset.__qualname__ = "WindowDataset"
    return WindowDataset


def window_dataset_class():
    # WindowDataset subclasses torch's Dataset; it is built on first use so importing this module stays cheap
    # (rollout workers never need torch). Cached as a module global, so pickling it by name works.
    cls = globals().get("WindowDataset")
    if cls is None:
        cls = globals()["WindowDataset"] = _make_window_dataset_class()
    return cls


def __getattr__(name: str):
    if name == "WindowDataset":
        return window_dataset_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


