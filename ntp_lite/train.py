"""Training by masked next-token prediction (paper §3; notebook 05; ``python -m ntp_lite train``).

``train(cfg, datasets, workdir)`` fits the transformer of :mod:`ntp_lite.model` to the windows of
:mod:`ntp_lite.tokens`: AdamW, linear warm-up then cosine decay, gradient clipping. Joint training (default) uses
every episode from the start; staged training first pre-trains on observation prediction over all episodes, then
fine-tunes with actions on the complete ones (paper "Joint training"; with ``action_free_actions =
"inverse_dynamics"`` the labelled episodes count as complete, with ``"inverse_dynamics_inputs"`` they do not).

Validation is episode-level: held-out teacher episodes (episodes marked ``split = "val"`` in the dataset when
there are any), else held-out episodes of any complete source. Its metric is the paper's prediction error: the
next-token MSE of the state plus that of the action, summed, in normalised units.

Reliability: the batch of step ``s`` is drawn from ``seed`` and ``s`` alone, and every checkpoint holds the
weights, the AdamW moments and the step, so a run killed and resumed ends with the same weights as one that ran
through (CPU, same thread count). Artifacts: ``model.safetensors`` (weights; config and normalisation statistics
as JSON metadata), ``train_state.safetensors`` (for resuming), ``log.csv``, ``config.json``, ``metrics.json``.
Under ``torchrun`` each process takes a slice of every batch (gloo on CPU, NCCL on CUDA); gradients and the input
BatchNorm statistics are summed across processes, so the result matches one process up to float rounding.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ntp_lite.checkpoint import kept_checkpoint, load_train_state, save_checkpoint
from ntp_lite.config import (
    ConfigError,
    NtpLiteError,
    Presets,
    add_set_flag,
    atomic_write_bytes,
    atomic_write_text,
    cli_config,
    config_hash,
    for_preset,
    param,
    parse_set,
    stage_dir,
    write_config_json,
)
from ntp_lite.inverse_dynamics import INPUTS_ONLY, InverseDynamics, action_targets
from ntp_lite.layout import mirror_action, mirror_obs
from ntp_lite.model import ModelConfig, ModelError, NTPTransformer
from ntp_lite.tokens import Batch, EpisodeWindows, Normalizer, prediction_errors

DEVICES = ("auto", "cpu", "cuda")
LOG_FIELDS = ("step", "stage", "lr", "train_loss", "val_prediction_error", "val_state_error", "val_action_error",
              "samples_per_second", "elapsed_s")


class TrainError(NtpLiteError, ValueError):
    """Training data or a checkpoint do not fit the run; the message names the file and the field."""


@dataclass(frozen=True)
class TrainConfig(Presets):
    """Everything that determines a training run (the data aside). Stored beside every checkpoint."""

    model: ModelConfig = field(default_factory=ModelConfig.default)
    steps: int = param(4000, ge=1, integer=True)  # optimizer steps (the whole run, both stages when staged)
    batch_size: int = param(64, ge=1, integer=True)  # windows per step (global: split across torchrun processes)
    lr: float = param(1e-3, gt=0)  # peak learning rate
    min_lr_ratio: float = param(0.1, ge=0, le=1)  # cosine decays to lr * min_lr_ratio
    warmup_steps: int = param(200, ge=0, integer=True)  # linear warm-up (restarted for the fine-tuning stage)
    weight_decay: float = param(0.01, ge=0)  # AdamW, on matrices only (not biases, norms, the mask token)
    betas: tuple[float, float] = param((0.9, 0.95), ge=0, lt=1, length=2)
    grad_clip: float = param(1.0, ge=0)  # max global gradient norm; 0 disables
    staged: bool = False  # False: joint training; True: pre-train on observations, then fine-tune with actions
    pretrain_fraction: float = param(0.5, ge=0, le=1)  # share of the steps spent pre-training when staged
    # share of every fine-tuning batch drawn from the observation-only episodes' windows (state loss only), the
    # rest from the complete ones; 0: the paper's fine-tuning on complete episodes alone. Opt-in, a DEPARTURE:
    # the fine-tuning on forward actions alone forgets the backward walking the pre-training learnt (research log)
    finetune_observation_share: float = param(0.0, ge=0, lt=1, added=True)
    # share of the validation pool's episodes held out (0: no validation)
    val_fraction: float = param(0.1, ge=0, le=0.9)
    # validation windows (a fixed, seeded subset when there are more)
    val_max_windows: int = param(4096, ge=1, integer=True)
    seed: int = param(0, ge=0, integer=True)
    device: str = param("auto", choices=DEVICES)  # "auto" = CUDA when present, else CPU
    # torch CPU threads per process; 0 = min(2, cores), one each under torchrun. Tiny models
    threads: int = param(0, ge=0, integer=True)
    #                   run fastest on one thread (more only adds synchronisation, badly so on a busy machine)
    # std (normalised units) of Gaussian noise on the previous-action inputs ā_t during training (0 = off): the
    # student then cannot just copy its last action, and sees contexts like the imperfect ones it makes itself
    action_input_noise: float = param(0.0, ge=0, le=5)
    # add the left-right mirror image of every training episode (``ntp_lite.layout.mirror_obs``; opt-in, not in
    # the paper): the teacher always takes its first step with the right foot, and a mirror-symmetrised policy
    # (``StudentPolicy(symmetric=True)``) runs the model on mirrored contexts too (research log, "Mirror symmetry").
    # Validation episodes stay as recorded
    mirror_augment: bool = False
    # what the student is shown for the actions of observation-only episodes: "mask" (the paper: the mask token
    # [M], their windows train the state prediction only) or "inverse_dynamics" (opt-in, a DEPARTURE): actions
    # inferred from consecutive observations by a map fitted on the training split's teacher-driven complete
    # episodes (not DAgger's, whose states the student drove; ``ntp_lite.inverse_dynamics``); the labelled episodes
    # then count as complete everywhere: in the action loss, the action statistics and a staged run's fine-tuning;
    # or "inverse_dynamics_inputs" (opt-in, a DEPARTURE): the inferred actions replace [M] on the previous-action
    # inputs only, their targets stay out of the loss and the statistics and fine-tuning are the mask token's
    action_free_actions: str = param("mask", choices=("mask", "inverse_dynamics", INPUTS_ONLY),
                                     added=True)
    # weight of the observation-only episodes' windows (state prediction only) in the training loss, the complete
    # episodes' windows weighing 1: the loss is the weighted mean over the scored elements, in every stage. 1: the
    # paper's plain mean; below 1 (opt-in, a DEPARTURE) the action-free data shapes the model less than the
    # teacher's episodes. Episodes whose actions are loss targets (inferred ones included) are complete
    observation_only_weight: float = param(1.0, ge=0, le=1, added=True)
    # the episodes the normalisation statistics come from: "all" training episodes (the paper: one set of statistics
    # for the whole mix; the actions' over the frames that are loss targets) or "complete" (opt-in, a DIAGNOSTIC):
    # the complete episodes' alone, so that a run with observation_only_weight 0 takes nothing from the
    # observation-only episodes but the share of each batch they fill
    statistics_from: str = param("all", choices=("all", "complete"), added=True)
    # what the observation-only episodes are used for: "train" (the paper: their windows are drawn into the batches,
    # their state prediction in the loss at observation_only_weight) or "statistics" (opt-in, a DEPARTURE): none of
    # their windows is drawn, the batches are the complete episodes' alone, and they add only their observations to
    # the normalisation statistics
    observation_only_use: str = param("train", choices=("train", "statistics"), added=True)
    log_interval: int = param(50, ge=1, integer=True)
    eval_interval: int = param(500, ge=1, integer=True)
    ckpt_interval: int = param(250, ge=1, integer=True)  # also the spacing of the kept weights
    # also keep the weights of the last N checkpoints before the final one (every ``ckpt_interval`` steps) as
    # ``model_step<S>.safetensors``: the candidates of closed-loop checkpoint selection (``ntp_lite.selection``);
    # 0 = only the final weights. Keeping changes nothing in the optimisation (the same weights at every step)
    keep_checkpoints: int = param(0, ge=0, integer=True)

    def kept_steps(self) -> list[int]:
        """The steps whose weights are kept beside the final ones (``keep_checkpoints``), in order."""
        steps = list(range(self.ckpt_interval, self.steps, self.ckpt_interval))
        return steps[max(0, len(steps) - self.keep_checkpoints):] if self.keep_checkpoints else []

    def _cross_checks(self) -> None:
        if not isinstance(self.model, ModelConfig):
            raise ConfigError(f"TrainConfig.model: expected a ModelConfig, got {type(self.model).__name__}")
        share = self.finetune_observation_share
        if share and not self.staged:
            raise ConfigError(f"TrainConfig.finetune_observation_share: {share!r} needs staged training "
                              f"(staged=True); a joint run has no fine-tuning stage")
        if share and not 0 < round(share * self.batch_size) < self.batch_size:
            raise ConfigError(f"TrainConfig.finetune_observation_share: {share!r} of a batch of {self.batch_size} is "
                              f"{round(share * self.batch_size)} windows; expected at least one and fewer than all")
        # both act on observation-only windows that train the state prediction; elsewhere they would do nothing
        if self.model.loss != "state_action" or self.action_free_actions == "inverse_dynamics":
            for name, value, off in (("finetune_observation_share", share, 0.0),
                                     ("observation_only_weight", self.observation_only_weight, 1.0)):
                if value != off:
                    raise ConfigError(f"TrainConfig.{name}: {value!r} needs observation-only windows that train the "
                                      f"state prediction (model.loss 'state_action', action_free_actions not "
                                      f"'inverse_dynamics'), got {self.model.loss!r} and {self.action_free_actions!r}")
        if self.observation_only_use == "statistics":  # every other setting here acts on their windows
            for name, value, off in (("statistics_from", self.statistics_from, "all"),
                                     ("observation_only_weight", self.observation_only_weight, 1.0),
                                     ("finetune_observation_share", share, 0.0), ("staged", self.staged, False),
                                     ("action_free_actions", self.action_free_actions, "mask")):
                if value != off:
                    raise ConfigError(f"TrainConfig.observation_only_use: 'statistics' draws no observation-only "
                                      f"window, so {name} must stay {off!r}, got {value!r}")

    @classmethod
    def tiny(cls) -> TrainConfig:
        """Seconds on a laptop core: for tests and notebooks."""
        return cls(model=ModelConfig.tiny(), steps=60, batch_size=16, warmup_steps=5, lr=3e-3, log_interval=10,
                   eval_interval=30, ckpt_interval=30, val_max_windows=256, threads=1)

    @classmethod
    def paper(cls) -> TrainConfig:
        """The paper's model at the largest budget that is sensible for a study run (CUDA when present)."""
        return cls(model=ModelConfig.paper(), steps=20000, batch_size=256, warmup_steps=500, lr=1e-3,
                   eval_interval=1000, ckpt_interval=1000, log_interval=100)

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class TrainResult:
    steps: int
    train_loss: float
    val_prediction_error: float | None  # state + action MSE (normalised units), summed; None without actions
    val_state_error: float | None
    val_action_error: float | None
    samples_per_second: float
    checkpoint: str
    workdir: str
    log: str
    n_params: int
    train_episodes: int
    val_episodes: int
    val_source: str  # which episodes validation uses
    complete: bool  # False when stopped early by ``stop_after``
    reused: bool = False
    kept: tuple[str, ...] = ()  # earlier weights kept beside the final ones (``TrainConfig.keep_checkpoints``)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# --- learning-rate schedule -----------------------------------------------------------------------------------
def stage_bounds(cfg: TrainConfig) -> list[tuple[str, int, int]]:
    """[(stage, first_step, end_step)]: one "joint" stage, or "pretrain" then "finetune"."""
    if not cfg.staged:
        return [("joint", 0, cfg.steps)]
    n_pre = min(cfg.steps - 1, max(1, round(cfg.pretrain_fraction * cfg.steps)))
    return [("pretrain", 0, n_pre), ("finetune", n_pre, cfg.steps)]


def learning_rate(cfg: TrainConfig, step: int) -> float:
    """Linear warm-up to ``lr``, then cosine to ``lr * min_lr_ratio``, restarted at each stage."""
    for _, lo, hi in stage_bounds(cfg):
        if lo <= step < hi:
            s, n = step - lo, hi - lo
            warm = min(cfg.warmup_steps, max(n - 1, 0))
            if s < warm:
                return cfg.lr * (s + 1) / warm
            frac = (s - warm) / max(n - warm, 1)
            return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * frac)))
    return cfg.lr * cfg.min_lr_ratio


def stage_at(cfg: TrainConfig, step: int) -> str:
    return next(name for name, lo, hi in stage_bounds(cfg) if lo <= step < hi)


# --- data -----------------------------------------------------------------------------------------------------
def open_data(datasets) -> list:
    """Dataset folders or opened datasets (one or a sequence) -> opened :class:`TrajectoryDataset` list."""
    from ntp_lite.dataset import TrajectoryDataset, open_dataset

    if isinstance(datasets, (str, Path, TrajectoryDataset)):
        datasets = [datasets]
    return [d if isinstance(d, TrajectoryDataset) else open_dataset(d) for d in datasets]


def check_dims(datasets, mcfg: ModelConfig) -> None:
    """Raise :class:`TrainError`, naming the dataset, episode and field, where ``datasets`` do not have the model's
    observation and action sizes."""
    for ds in datasets:
        for i, e in enumerate(ds.episodes):
            for name, arr, want in (("observation.state", e.obs, mcfg.obs_dim), ("action", e.action,
                                                                                mcfg.action_dim)):
                if arr.shape[-1] != want:
                    raise TrainError(f"{ds.root}: episode {i}: field {name!r} has {arr.shape[-1]} values per "
                                     f"frame, the model expects {want}")


def mirror_episode(e):
    """An episode's left-right mirror image (the same task; meta gains ``"mirrored": True``)."""
    action = np.where(e.has_action[:, None], mirror_action(e.action), 0.0).astype(np.float32)
    return e._replace(obs=mirror_obs(e.obs).astype(np.float32), action=action, meta={**e.meta, "mirrored": True})


def teacher_driven(e) -> bool:
    """A complete teacher episode whose states the teacher drove: not DAgger's (``ntp_lite.dagger``), which carry
    teacher labels on the student's states."""
    return (bool(np.all(e.has_action)) and e.task == "teacher"
            and not str(e.meta.get("origin", "")).startswith("dagger:"))


def split_episodes(datasets, cfg: TrainConfig) -> tuple[list, list, str]:
    """Episode-level split -> (train episodes, validation episodes, description of the validation pool)."""
    episodes = [e for ds in datasets for e in ds.episodes if e.meta.get("split") != "test"]
    complete = [i for i, e in enumerate(episodes) if bool(np.all(e.has_action))]
    # DAgger episodes are never validation, so every round is validated on the same held-out teacher episodes
    teacher = [i for i in complete if teacher_driven(episodes[i])]
    pool, source = (teacher, "teacher") if teacher else (complete, "complete")
    marked = [i for i in pool if episodes[i].meta.get("split") == "val"]
    if marked:
        val = marked
        source += " (split=val)"
    elif cfg.val_fraction > 0 and len(pool) >= 2:
        n_val = min(len(pool) - 1, max(1, round(cfg.val_fraction * len(pool))))
        rng = np.random.default_rng([cfg.seed, 7])
        val = sorted(int(i) for i in rng.choice(pool, size=n_val, replace=False))
    else:
        val, source = [], "none"
    held = set(val)
    train = [e for i, e in enumerate(episodes) if i not in held]
    return train, [episodes[i] for i in val], source


def generator_config(ds) -> dict:
    """The config that generated a dataset (``info.json["ntp"]["config"]``), {} where it has none."""
    return ((getattr(ds, "info", None) or {}).get("ntp") or {}).get("config") or {}


def data_summary(datasets) -> list[dict]:
    """What a checkpoint was trained on, portable (folder names, not paths): stored in its metadata as ``data``."""
    out = []
    for ds in datasets:
        ntp = (getattr(ds, "info", None) or {}).get("ntp", {})
        gen = generator_config(ds)
        out.append({"dataset": Path(ds.root).name, "episodes": len(ds), "frames": ds.num_frames,
                    "generator_config_hash": ntp.get("config_hash"), "seed": ntp.get("seed"),
                    # a student shown the teacher's effective commands needs that teacher beside it to walk
                    **({"command_channel": "effective", "teacher": gen.get("teacher")}
                       if gen.get("command_channel") == "effective" else {})})
    return out


def data_id(datasets) -> list:
    """What identifies the training data in a run's hash: each dataset's generating config hash, a hash of its
    statistics (a content fingerprint) and its size — never its folder, so the same data copied or regenerated
    elsewhere gives the same run hash and the same run folder name."""
    return [{"config_hash": ds.info["ntp"]["config_hash"], "stats": config_hash(ds.stats), "episodes": len(ds),
             "frames": ds.num_frames} for ds in datasets]


# --- evaluation -----------------------------------------------------------------------------------------------
@torch.no_grad()
def validation_error(model: NTPTransformer, windows: EpisodeWindows, idx: np.ndarray, device, batch_size: int = 512,
                     scale: torch.Tensor | None = None) -> dict[str, float | None]:
    """The paper's prediction error on windows ``idx``: state MSE + action MSE (normalised units; ``scale``: see
    :func:`ntp_lite.tokens.prediction_errors`)."""
    was_training = model.training
    model.eval()
    tot = {"state_sq": 0.0, "state_n": 0.0, "action_sq": 0.0, "action_n": 0.0}
    for lo in range(0, len(idx), batch_size):
        b = windows.batch(idx[lo:lo + batch_size]).to(device)
        pred, _ = model(*b.inputs())
        for k, v in prediction_errors(pred, b, model.cfg, scale).items():
            tot[k] += float(v)
    model.train(was_training)
    state = tot["state_sq"] / tot["state_n"] if tot["state_n"] else None
    action = tot["action_sq"] / tot["action_n"] if tot["action_n"] else None
    both = state + action if state is not None and action is not None else None
    return {"val_prediction_error": both, "val_state_error": state, "val_action_error": action}


# --- distributed ----------------------------------------------------------------------------------------------
def _dist_setup(device_kind: str) -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
    return dist.get_rank(), dist.get_world_size()


def _all_reduce(t: torch.Tensor, world: int) -> torch.Tensor:
    if world > 1:
        torch.distributed.all_reduce(t)
    return t


# --- the loop -------------------------------------------------------------------------------------------------
def _resolve_device(cfg: TrainConfig) -> torch.device:
    if cfg.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("TrainConfig.device: 'cuda' requested but CUDA is not available")
    return torch.device(cfg.device)


def _read_log(path: Path, upto: int) -> list[dict]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return [r for r in csv.DictReader(f) if int(r["step"]) <= upto]


def _write_log(path: Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=LOG_FIELDS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def _run_files(workdir: Path, cfg: TrainConfig) -> dict:
    """Where a run folder's files lie: the paths a :class:`TrainResult` reports."""
    return {"checkpoint": str(workdir / "model.safetensors"), "workdir": str(workdir), "log": str(workdir / "log.csv"),
            "kept": tuple(str(kept_checkpoint(workdir, s)) for s in cfg.kept_steps())}


def _run_data(cfg: TrainConfig, datasets) -> RunData:
    """The windows a run trains and validates on, and its normaliser, from its datasets' episodes."""
    train_eps, val_eps, val_source = split_episodes(datasets, cfg)
    if not any(bool(np.any(e.has_action)) for e in train_eps):
        raise TrainError(f"{[str(d.root) for d in datasets]}: field 'has_action': no training episode has "
                         f"actions; the model needs at least one complete (teacher) episode")
    if cfg.action_free_actions != "mask":
        inverse = InverseDynamics.fit([e for e in train_eps if teacher_driven(e)])
        train_eps = [inverse.label(e, cfg.action_free_actions == "inverse_dynamics") for e in train_eps]
    if cfg.mirror_augment:
        train_eps = train_eps + [mirror_episode(e) for e in train_eps]
    # whether each episode's actions are loss targets: only inputs-only labels are not (a dataset's stored meta
    # decides nothing in the other modes)
    targets = action_targets(train_eps) if cfg.action_free_actions == INPUTS_ONLY else [True] * len(train_eps)
    # the action statistics and the fine-tuning stage are the action targets' (inputs-only labels are neither)
    is_complete = [t and bool(np.any(e.has_action)) for e, t in zip(train_eps, targets, strict=True)]
    normalizer = Normalizer.from_episodes([e if t else e._replace(has_action=np.zeros_like(e.has_action))
                                           for e, t, c in zip(train_eps, targets, is_complete, strict=True)
                                           if c or cfg.statistics_from == "all"])
    if cfg.observation_only_use == "statistics":  # in the normaliser only: none of their windows is drawn
        train_eps = [e for e, c in zip(train_eps, is_complete, strict=True) if c]
        targets = is_complete = [True] * len(train_eps)
    win = EpisodeWindows(train_eps, cfg.model, normalizer, targets, cfg.observation_only_weight)
    complete_eps = [e for e, c in zip(train_eps, is_complete, strict=True) if c]
    # the fine-tuning stage's windows: the complete episodes' first, then (``finetune_observation_share``) the others'
    finetune_eps = complete_eps + ([e for e, c in zip(train_eps, is_complete, strict=True) if not c]
                                   if cfg.finetune_observation_share else [])
    if cfg.finetune_observation_share and not any(len(e.obs) > 1 for e in finetune_eps[len(complete_eps):]):
        raise TrainError(f"{[str(d.root) for d in datasets]}: TrainConfig.finetune_observation_share is "
                         f"{cfg.finetune_observation_share!r} but no training episode is observation-only "
                         f"(with a window)")
    val_win = EpisodeWindows(val_eps, cfg.model, normalizer)
    val_idx = np.arange(len(val_win))
    if len(val_idx) > cfg.val_max_windows:
        val_idx = np.sort(np.random.default_rng([cfg.seed, 11]).choice(val_idx, cfg.val_max_windows, False))
    if len(win) == 0:
        raise TrainError(f"{[str(d.root) for d in datasets]}: episodes are too short to make a window "
                         f"(need at least 2 frames)")
    finetune = win
    if cfg.staged:
        finetune = EpisodeWindows(finetune_eps, cfg.model, normalizer,
                                  [True] * len(complete_eps) + [False] * (len(finetune_eps) - len(complete_eps)),
                                  cfg.observation_only_weight)
    return RunData(windows=win, finetune=finetune, finetune_complete=sum(max(len(e.obs) - 1, 0) for e in complete_eps),
                   val=val_win, val_idx=val_idx, normalizer=normalizer, train_episodes=len(train_eps),
                   val_episodes=len(val_eps), val_source=val_source, summary=data_summary(datasets))


def train(cfg: TrainConfig, datasets, workdir: str | Path, *, resume: bool = False, stop_after: int | None = None,
          progress: bool | None = None) -> TrainResult:
    """Train on ``datasets`` (TrajectoryDataset objects or dataset folders), writing into ``workdir``.

    ``resume``: continue from ``workdir/train_state.safetensors`` if present. ``stop_after``: stop once that many
    steps are done (a checkpoint is written): a deliberate "kill" for resume tests. A workdir that already holds
    the finished run of this exact config and data is reused. ``progress``: tqdm bar (None: only on a terminal).
    """
    workdir = Path(workdir)
    datasets = open_data(datasets)
    check_dims(datasets, cfg.model)
    run_hash = config_hash(cfg, data_id(datasets))
    metrics_path = workdir / "metrics.json"
    if stop_after is None and metrics_path.is_file():  # a finished run is reused, resumed or not
        done = json.loads(metrics_path.read_text())
        if done.get("config_hash") == run_hash and done.get("complete"):
            done.pop("config_hash")
            # the files are where the run was found, whatever path the run itself recorded (a moved or copied run)
            return TrainResult(**{**done, **_run_files(workdir, cfg), "reused": True})

    data = _run_data(cfg, datasets)

    device = _resolve_device(cfg)
    rank, world = _dist_setup(device.type)
    if world > 1 and device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    if cfg.batch_size % world:
        raise ConfigError(f"TrainConfig.batch_size: {cfg.batch_size} does not split over {world} processes")
    prev_threads, prev_det = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(cfg.threads or (1 if world > 1 else max(1, min(2, os.cpu_count() or 1))))
    if device.type == "cpu":
        torch.use_deterministic_algorithms(True)
    try:
        return _train_loop(cfg, workdir, data, Process(device, rank, world), run_hash, resume=resume,
                           stop_after=stop_after, progress=progress)
    finally:
        torch.set_num_threads(prev_threads)
        torch.use_deterministic_algorithms(prev_det)


def _param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    decay = [p for n, p in model.named_parameters() if p.dim() >= 2]
    no_decay = [p for n, p in model.named_parameters() if p.dim() < 2]
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW (weight decay on matrices only) in its fused kernel: one pass over all parameters instead of a dozen
    small ops per tensor (about 7% of a CPU step for the default model). Deterministic, like the per-tensor one."""
    return torch.optim.AdamW(_param_groups(model, cfg.weight_decay), lr=cfg.lr, betas=cfg.betas, fused=True)


def train_step(model: NTPTransformer, opt: torch.optim.Optimizer, batch: Batch, cfg: TrainConfig,
               world: int = 1) -> torch.Tensor:
    """One optimizer step on ``batch`` (this process's slice of the global batch) -> the global batch's loss.

    The loss is the masked mean of paper eq. 3 over the whole global batch, whatever the process count: the
    squared errors (a binned head's cross-entropies) are summed here and divided by the all-reduced count;
    gradients are all-reduced (summed). With ``observation_only_weight`` below 1, sums and count are weighted by
    each window's weight (:attr:`Batch.weight`)."""
    terms, mask = model.loss_terms(*batch.inputs(), batch.targets, batch.loss_mask), batch.loss_mask.to(torch.float32)
    if cfg.observation_only_weight != 1:  # weighted windows (at 1 the sums are the plain ones, bit for bit)
        w = batch.weight[:, None, None]
        terms, mask = torch.where(w > 0, terms * w, 0.0), mask * w
    sq = terms.sum()
    count = _all_reduce(mask.sum(), world)
    count = torch.where(count > 0, count, 1.0)  # a batch with nothing scored: loss 0
    loss = sq / count
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if world > 1:
        for p in model.parameters():
            if p.grad is not None:
                torch.distributed.all_reduce(p.grad)
    if cfg.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    opt.step()
    return _all_reduce(loss.detach().clone(), world)


@dataclass(frozen=True)
class RunData:
    """The windows one run trains and validates on, fixed before its first step."""

    windows: EpisodeWindows  # training windows (every episode)
    # the fine-tuning stage's: the episodes whose actions are targets (their windows first, ``finetune_complete``
    # of them), then any observation-only ones (``TrainConfig.finetune_observation_share``); ``windows`` if joint
    finetune: EpisodeWindows
    finetune_complete: int
    val: EpisodeWindows
    val_idx: np.ndarray  # the validation windows used (a fixed, seeded subset when there are more)
    normalizer: Normalizer
    train_episodes: int
    val_episodes: int
    val_source: str
    summary: list[dict]  # :func:`data_summary`, stored in every checkpoint


@dataclass(frozen=True)
class Process:
    """Where this process trains: its device and its place among ``world`` torchrun processes."""

    device: torch.device
    rank: int = 0
    world: int = 1


def step_batch(cfg: TrainConfig, data: RunData, step: int, proc: Process) -> Batch:
    """This process's slice of step ``step``'s batch: windows drawn by a generator seeded by (seed, step), so a
    resumed run or one split over torchrun processes sees the same batches; the previous-action inputs carry
    ``action_input_noise`` (the targets stay clean)."""
    stage = stage_at(cfg, step)
    w = data.finetune if stage == "finetune" else data.windows
    rng = np.random.default_rng([cfg.seed, step])
    if stage == "finetune" and cfg.finetune_observation_share:
        k = round(cfg.finetune_observation_share * cfg.batch_size)  # observation-only windows, the batch's last
        n = data.finetune_complete
        idx = np.concatenate([rng.integers(0, n, cfg.batch_size - k), rng.integers(n, len(w), k)])
    else:
        idx = rng.integers(0, len(w), cfg.batch_size)
    b = w.batch(idx[proc.rank::proc.world], predict_actions=stage != "pretrain").to(proc.device)
    if cfg.action_input_noise > 0:
        g = torch.Generator().manual_seed(int(np.random.default_rng([cfg.seed, step, 3]).integers(2**62)))
        noise = torch.randn(b.prev_action.shape, generator=g).to(proc.device) * cfg.action_input_noise
        b.prev_action = torch.where(b.prev_has[..., None], b.prev_action + noise, b.prev_action)
    return b


def _train_loop(cfg: TrainConfig, workdir: Path, data: RunData, proc: Process, run_hash: str, *, resume: bool,
                stop_after: int | None, progress: bool | None) -> TrainResult:
    from tqdm.auto import tqdm

    torch.manual_seed(cfg.seed)
    model = NTPTransformer(cfg.model).to(proc.device)
    opt = make_optimizer(model, cfg)
    start = load_train_state(workdir, model, opt, run_hash) if resume else 0
    log_path, lead = workdir / "log.csv", proc.rank == 0
    if lead:
        workdir.mkdir(parents=True, exist_ok=True)
        write_config_json(workdir / "config.json", train=cfg)
    rows = _read_log(log_path, start) if start else []
    end = cfg.steps if stop_after is None else min(cfg.steps, max(stop_after, start))
    model.train()
    train_time, samples, last_loss = 0.0, 0, float("nan")
    val: dict = {"val_prediction_error": None, "val_state_error": None, "val_action_error": None}
    quiet = not lead or progress is False
    bar = tqdm(total=cfg.steps, initial=start, desc="train", dynamic_ncols=True,
               disable=True if quiet else (None if progress is None else False))
    t_run = time.perf_counter()
    kept = set(cfg.kept_steps())
    for step in range(start, end):
        t0 = time.perf_counter()
        stage, lr = stage_at(cfg, step), learning_rate(cfg, step)
        for g in opt.param_groups:
            g["lr"] = lr
        b = step_batch(cfg, data, step, proc)
        torch.manual_seed(cfg.seed * 1_000_003 + step * 7919 + proc.rank)  # dropout stream: a function of the step
        last_loss = float(train_step(model, opt, b, cfg, proc.world))
        train_time += time.perf_counter() - t0
        samples += cfg.batch_size
        done = step + 1
        bar.update(1)
        bar.set_postfix(loss=f"{last_loss:.4f}", stage=stage)
        is_last = done == end
        if lead and (done % cfg.eval_interval == 0 or is_last) and len(data.val_idx):
            val = validation_error(model, data.val, data.val_idx, proc.device)
        if lead and (done % cfg.log_interval == 0 or is_last):
            rows.append({"step": done, "stage": stage, "lr": f"{lr:.6g}", "train_loss": f"{last_loss:.6g}",
                         **{k: "" if v is None else f"{v:.6g}" for k, v in val.items()},
                         "samples_per_second": f"{samples / max(train_time, 1e-9):.1f}",
                         "elapsed_s": f"{time.perf_counter() - t_run:.2f}"})
        if lead and (done % cfg.ckpt_interval == 0 or is_last):
            path = save_checkpoint(workdir, model, opt, data.normalizer, cfg, done, run_hash,
                                   extra={"data": data.summary})
            if done in kept:
                atomic_write_bytes(kept_checkpoint(workdir, done), path.read_bytes())
            _write_log(log_path, rows)
    bar.close()
    if start == end and lead and len(data.val_idx):  # nothing left to do: report the checkpoint as it is
        val = validation_error(model, data.val, data.val_idx, proc.device)
    if proc.world > 1:  # every process reports rank 0's validation numbers
        box = [val]
        torch.distributed.broadcast_object_list(box, src=0)
        val = box[0]
    result = TrainResult(steps=end, train_loss=last_loss, **val,
                         samples_per_second=samples / train_time if train_time else 0.0,
                         **_run_files(workdir, cfg), n_params=model.num_parameters(),
                         train_episodes=data.train_episodes, val_episodes=data.val_episodes,
                         val_source=data.val_source, complete=end == cfg.steps)
    if lead and result.complete:
        atomic_write_text(workdir / "metrics.json",
                          json.dumps({**result.to_dict(), "config_hash": run_hash}, indent=2, sort_keys=True))
    return result


# --- CLI ------------------------------------------------------------------------------------------------------
def add_cli_arguments(parser) -> None:
    parser.add_argument("--data", nargs="+", required=True, metavar="DIR", help="dataset folder(s)")
    parser.add_argument("--steps", type=int, default=None, help="optimizer steps (default: the preset's)")
    parser.add_argument("--resume", action="store_true", help="continue from the run's last checkpoint")
    parser.add_argument("--stop-after", type=int, default=None, metavar="N",
                        help="stop after N steps (checkpointed), e.g. to split a run in two")
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--lr", type=float, default=None)
    parser.add_argument("--device", default=None, help="auto | cpu | cuda")
    parser.add_argument("--size", default=None, help="model size: small | medium | large (paper 1M/2M/8M)")
    parser.add_argument("--context", type=int, default=None, help="context K in steps (16, 32, 48 in the paper)")
    parser.add_argument("--layout", default=None, help="token layout: concat | separate")
    parser.add_argument("--alignment", default=None, help="aligned | nonaligned")
    parser.add_argument("--loss", default=None, help="state_action | action_only")
    parser.add_argument("--staged", action="store_true", help="pre-train on observations, then fine-tune")
    parser.add_argument("--mirror-augment", action="store_true",
                        help="also train on each episode's left-right mirror image (opt-in, not the paper's)")
    parser.add_argument("--action-input-noise", type=float, default=None, metavar="STD",
                        help="Gaussian noise (normalised units) on the previous-action inputs while training")
    add_set_flag(parser)
    parser.add_argument("--keep-checkpoints", type=int, default=None, metavar="N",
                        help="also keep the weights of the last N checkpoints (every ckpt_interval steps) for "
                             "`ntp_lite select` (closed-loop checkpoint selection)")


#: the named flags that set a field of TrainConfig (argparse dest -> field path); ``--size`` and ``--set`` are apart
CONFIG_FLAGS = {"steps": "steps", "batch_size": "batch_size", "lr": "lr", "device": "device",
                "context": "model.context", "layout": "model.token_layout", "alignment": "model.alignment",
                "loss": "model.loss", "staged": "staged", "mirror_augment": "mirror_augment",
                "action_input_noise": "action_input_noise", "keep_checkpoints": "keep_checkpoints"}


def config_from_args(args) -> TrainConfig:
    cfg = for_preset(TrainConfig, args.preset)
    if args.size is not None:
        m = cfg.model
        cfg = cfg.replace(model=ModelConfig.sized(args.size, context=m.context, token_layout=m.token_layout,
                                                  alignment=m.alignment, loss=m.loss, dropout=m.dropout))
    if "seed" in parse_set(args.set):
        raise ConfigError("--set seed: the training seed is the stage's --seed flag")
    cfg = cli_config(cfg, args, CONFIG_FLAGS)
    if args.steps is not None or "steps" in parse_set(args.set):  # keep evaluation and checkpoints inside the run
        n = cfg.steps
        cfg = cfg.replace(eval_interval=min(cfg.eval_interval, n), ckpt_interval=min(cfg.ckpt_interval, n),
                          log_interval=min(cfg.log_interval, n), warmup_steps=min(cfg.warmup_steps, max(n // 10, 0)))
    return cfg.replace(seed=args.seed)


def with_seed(cfg: TrainConfig, seed: int | None) -> TrainConfig:
    """``cfg`` with the stage's training seed (None: ``cfg.seed`` as it is). A ``cfg`` that carries another
    non-zero seed of its own is an error, never silently replaced: one seed, set in one place."""
    if seed is None:
        return cfg
    if cfg.seed not in (0, seed):
        raise ConfigError(f"TrainConfig.seed: {cfg.seed}, but the stage was given seed={seed}; set one of them")
    return cfg.replace(seed=seed)


def run(cfg: TrainConfig, out: str | Path, *, seed: int | None = None, jobs: int = 1, data, resume: bool = False,
        stop_after: int | None = None, progress: bool | None = None) -> dict:
    """The ``train`` stage: :func:`train` on ``data`` (dataset folders or opened datasets) under
    ``out/train/train-<hash of cfg, data>``. Returns the CLI's metrics. ``seed``, every stage's keyword, is the
    training seed: it sets ``cfg.seed`` (None: ``cfg.seed`` as it is), and a ``cfg`` whose own seed is another
    non-zero value is an error rather than silently replaced. ``jobs`` is every stage's signature; one training is
    one process (its threads are torch's, ``torchrun`` runs several). (The CLI's ``--dagger-rounds`` is
    :func:`ntp_lite.dagger.run_stage`: DAgger builds on this module, not the reverse.)"""
    cfg = with_seed(cfg, seed)
    datasets = open_data(data)
    workdir = stage_dir(out, "train", "train", cfg, data_id(datasets))
    return train(cfg, datasets, workdir, resume=resume, stop_after=stop_after, progress=progress).to_dict()


__all__ = ["TrainConfig", "TrainResult", "TrainError", "ModelError", "run", "train", "train_step", "make_optimizer",
           "validation_error", "learning_rate", "split_episodes", "with_seed", "check_dims"]
