"""Open-loop analyses of trained weights: their prediction error on episodes they never trained on (the paper's
prediction/tracking correlation, ``ntp_lite.studies``) and what the mask token learned (notebook 05).

Training (``ntp_lite.train``) makes the weights; this module only reads them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ntp_lite.checkpoint import load_checkpoint
from ntp_lite.model import NTPTransformer
from ntp_lite.tokens import EpisodeWindows, Normalizer, prediction_errors
from ntp_lite.train import TrainError, check_dims, open_data, validation_error


@torch.no_grad()
def heldout_error(checkpoint: str | Path, datasets, max_windows: int = 2048) -> dict[str, float | None]:
    """The paper's prediction error (state MSE + action MSE) of ``checkpoint`` on ``datasets`` (teacher episodes it
    never trained on), the same windows and the same units whatever model asks: up to ``max_windows`` windows drawn
    by a fixed rule (rng seed 0); each model normalises its inputs with its own statistics, and its errors are
    rescaled to the held-out episodes' own statistics, so models trained on other data are scored alike. A run's
    ``val_prediction_error`` is on the episodes its training seed held out, in its own units; comparing models
    needs one set (``studies``' correlation). Datasets of other sizes than the checkpoint's are refused, naming
    both (the checkpoint's statistics, not the data's, normalise the inputs)."""
    model, normalizer, _ = load_checkpoint(checkpoint)
    data = open_data(datasets)
    try:
        check_dims(data, model.cfg)
    except TrainError as e:
        raise TrainError(f"{e} (checkpoint {checkpoint})") from None
    episodes = [e for ds in data for e in ds.episodes]
    windows = EpisodeWindows(episodes, model.cfg, normalizer)
    fixed = Normalizer.from_episodes(episodes)
    scale = torch.as_tensor(np.concatenate([normalizer.obs_std / fixed.obs_std, normalizer.act_std / fixed.act_std])
                            ** 2, dtype=torch.float32)
    idx = np.arange(len(windows))
    if len(idx) > max_windows:
        idx = np.sort(np.random.default_rng(0).choice(idx, max_windows, replace=False))
    err = validation_error(model, windows, idx, torch.device("cpu"), scale=scale)
    return {k.replace("val_", "heldout_"): v for k, v in err.items()}


@torch.no_grad()
def mask_token_summary(model: NTPTransformer, windows: EpisodeWindows, n: int = 512, seed: int = 0) -> dict:
    """What the mask token learned (notebook 05), on up to ``n`` windows of complete episodes.

    ``mask_norm`` / ``action_norm``: size of [M] and of a typical real action after the input BatchNorm;
    ``cosine_to_mean_action``: direction of [M] against the mean normalised action; ``action_error_real`` and
    ``action_error_masked``: action MSE when the previous actions are given vs all replaced by [M]."""
    model.eval()
    rows = np.flatnonzero(windows.target[windows.ends])
    idx = np.random.default_rng(seed).choice(rows, size=min(n, len(rows)), replace=False) if len(rows) else rows
    b = windows.batch(np.sort(idx))
    acts = model.bn_act(b.prev_action, b.prev_has)[b.prev_has]
    mean = acts.mean(0)
    tok = model.mask_token
    errs = {}
    for name, has in (("real", b.prev_has), ("masked", torch.zeros_like(b.prev_has))):
        pred, _ = model(b.obs, b.prev_action, has, b.valid)
        e = prediction_errors(pred, b, model.cfg)
        errs[f"action_error_{name}"] = float(e["action_sq"] / e["action_n"].clamp_min(1))
    return {"mask_norm": float(tok.norm()), "action_norm": float(acts.norm(dim=-1).mean()),
            "cosine_to_mean_action": float(torch.nn.functional.cosine_similarity(tok, mean, dim=0)),
            "windows": int(len(idx)), **errs}


__all__ = ["heldout_error", "mask_token_summary"]
