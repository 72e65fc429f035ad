"""The checkpoint format: one safetensors file of weights plus one JSON metadata entry, written and read here only.

``model.safetensors`` (deployable) holds the model's tensors and, under the metadata key :data:`META_KEY`, sorted-key
JSON with ``format`` (:data:`FORMAT`), ``model_config``, ``train_config``, the normalisation ``stats``, ``step``,
``config_hash`` and what the trainer adds (e.g. ``data``). ``train_state.safetensors`` (for resuming) adds the
optimizer state. Both are written by :func:`save_checkpoint`; a resumed run reads the second back
(:func:`load_train_state`). One metadata entry, sorted keys: the same run gives the same bytes.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from ntp_lite.config import NtpLiteError, atomic_write_bytes, to_dict
from ntp_lite.model import ModelConfig, NTPTransformer
from ntp_lite.tokens import Normalizer

FORMAT = "ntp_lite.checkpoint/1"
META_KEY = "ntp_lite"  # the one safetensors metadata entry: JSON with config, stats, step, hash


KEPT_NAME = re.compile(r"model_step(\d+)\.safetensors")  # the kept weights' file name; group 1 is the step


def kept_checkpoint(workdir: Path, step: int) -> Path:
    """Where a run keeps the weights of ``step`` (``TrainConfig.keep_checkpoints``); its name matches KEPT_NAME."""
    return Path(workdir) / f"model_step{step}.safetensors"


class CheckpointError(NtpLiteError, ValueError):
    """A checkpoint is missing, foreign or incomplete; the message names the file and the field."""


def write_safetensors(path: Path, tensors: dict, metadata: dict) -> Path:
    """Write ``tensors`` with ``metadata`` as the one :data:`META_KEY` entry (atomically)."""
    from safetensors.torch import save

    tensors = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
    blob = json.dumps(metadata, sort_keys=True, separators=(",", ":"))
    return atomic_write_bytes(path, save(tensors, metadata={META_KEY: blob}))


def read_safetensors(path: str | Path) -> tuple[dict, dict]:
    """Tensors and the ``ntp_lite`` JSON metadata of a kit safetensors file."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            raw = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # safetensors raises its own error types for truncated or foreign files
        raise CheckpointError(f"{path}: not a readable safetensors checkpoint ({e})") from None
    if META_KEY not in raw:
        raise CheckpointError(f"{path}: metadata field {META_KEY!r} is missing (not an ntp_lite "
                              f"checkpoint?)")
    try:
        meta = json.loads(raw[META_KEY])
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}: metadata field {META_KEY!r} is not JSON ({e})") from None
    return tensors, meta


def load_checkpoint(path: str | Path, device="cpu") -> tuple[NTPTransformer, Normalizer, dict]:
    """Model (in eval mode), normalisation statistics and metadata from ``model.safetensors``."""
    path = Path(path)
    if path.is_dir():
        path = path / "model.safetensors"
    state, meta = read_safetensors(path)
    for key in ("model_config", "stats"):
        if key not in meta:
            raise CheckpointError(f"{path}: metadata field {key!r} is missing")
    try:
        cfg = ModelConfig(**meta["model_config"])
    except TypeError as e:
        raise CheckpointError(f"{path}: metadata field 'model_config' does not fit ModelConfig ({e})") from None
    model = NTPTransformer(cfg)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(f"{path}: tensors do not match the model config (missing {missing[:3]}, "
                              f"unexpected {unexpected[:3]})")
    model.to(device).eval()
    return model, Normalizer.from_stats(meta["stats"]), meta


# --- a training run's checkpoint: written every few steps, read back on resume -----------------------------------
def _optimizer_tensors(opt) -> tuple[dict, list]:
    import torch

    sd = opt.state_dict()
    tensors = {f"optim.{i}.{k}": v for i, st in sd["state"].items() for k, v in st.items()
               if isinstance(v, torch.Tensor)}
    return tensors, sd["param_groups"]


def _load_optimizer(opt, tensors: dict, groups: list) -> None:
    state: dict = {}
    for key, v in tensors.items():
        if key.startswith("optim."):
            _, i, k = key.split(".", 2)
            state.setdefault(int(i), {})[k] = v
    opt.load_state_dict({"state": state, "param_groups": groups})


def save_checkpoint(workdir: Path, model: NTPTransformer, opt, normalizer: Normalizer, cfg, step: int,
                    run_hash: str, extra: dict | None = None) -> Path:
    """``model.safetensors`` (deployable) and ``train_state.safetensors`` (weights + AdamW state, for resuming) of
    a run of ``cfg`` (a :class:`ntp_lite.train.TrainConfig`) at ``step``."""
    meta = {"format": FORMAT, "model_config": to_dict(cfg.model), "train_config": to_dict(cfg),
            "stats": json.loads(normalizer.to_json()), "step": step, "config_hash": run_hash, **(extra or {})}
    weights = dict(model.state_dict())
    otensors, groups = _optimizer_tensors(opt)
    write_safetensors(workdir / "train_state.safetensors", {**{f"model.{k}": v for k, v in weights.items()},
                                                            **otensors}, {**meta, "param_groups": groups})
    return write_safetensors(workdir / "model.safetensors", weights, meta)


def load_train_state(workdir: Path, model, opt, run_hash: str) -> int:
    """Load a run's last ``train_state.safetensors`` into ``model`` and ``opt`` -> the step it was written at (0:
    none yet); a state of another config or data is an error naming the file and field."""
    state_path = Path(workdir) / "train_state.safetensors"
    if not state_path.is_file():
        return 0
    tensors, meta = read_safetensors(state_path)
    if meta.get("config_hash") != run_hash:
        raise CheckpointError(f"{state_path}: field 'config_hash' is {meta.get('config_hash')!r}, this run is "
                              f"{run_hash!r}: the checkpoint belongs to another config or data")
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    _load_optimizer(opt, tensors, meta["param_groups"])
    return int(meta["step"])
