"""Closed-loop checkpoint selection: of the weights training kept, the ones that track best on validation commands.

Why. The weights one training run passes through differ in closed loop as much as training seeds do, at equal
held-out prediction error (docs/research_log.md, "Nearby weights differ as much as training seeds": one run's
weights at steps 3,000, 3,500 and 4,000 fall in 0, 45 and 5 of 245 protocol episodes, prediction errors 0.090,
0.090 and 0.091), while a given set of weights falls at about the same rate on other commands. The prediction
error cannot tell such weights apart; a closed-loop evaluation on commands of their own can.

What. ``TrainConfig.keep_checkpoints`` keeps a run's weights at its last checkpoint steps beside the final ones;
:func:`select` evaluates each candidate on ``episodes`` validation episodes of the paper's protocol and returns the
one that tracks best among those that fall in at most ``max_fall_rate`` of them (the kit's target, 2 %), or, when
none does, the one that falls least (ties: the lower mean tracking error, then the later step). Falls come first
because the mean tracking error alone barely sees them: a fallen robot keeps accumulating error, yet one run's
final weights fell in 10 of 100 validation episodes at 0.41 m while its weights 250 steps earlier fell in none at
0.64 m (walking 0.09 m/s too fast). Validation commands are the protocol's distribution drawn with seed
``VALIDATION_SEED + seed``, never the commands a protocol evaluation at seed 0 … 999,999 uses, so the protocol
numbers of the chosen weights are measured on commands the choice did not see.

In the main job's recipe (``reproduce.STUDENT``: the last 4 checkpoints and the final weights, each candidate
evaluated inside the command-feedback loop the student walks in), a departure: the paper does not say how its
checkpoint was chosen. The recipe pairs it with the learning rate decayed to zero; each alone missed a target at
some runs (research log, "Checkpoint selection", "The recipe at every seed"). Also a measuring instrument: every
candidate's validation numbers, and each episode's achieved velocities in its evaluation folder, show how much
weights a few hundred steps apart differ.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
from dataclasses import dataclass, field
from pathlib import Path

from ntp_lite.checkpoint import KEPT_NAME
from ntp_lite.config import (
    ConfigError,
    Presets,
    add_set_flag,
    atomic_write_text,
    cli_config,
    for_preset,
    param,
    stage_dir,
    write_config_json,
)
from ntp_lite.evaluate import CommandFeedback, EvalConfig

VALIDATION_SEED = 1_000_000  # validation commands: the protocol's distribution, seed VALIDATION_SEED + run seed


@dataclass(frozen=True)
class SelectConfig(Presets):
    episodes: int = param(100, ge=1, integer=True)  # validation episodes per candidate
    max_fall_rate: float = param(0.02, ge=0, le=1)  # candidates falling more often are chosen only if all do
    eval: EvalConfig = field(default_factory=EvalConfig.default)  # episode length, command ranges, batching
    # the candidates evaluated inside the command-feedback loop (``evaluate --command-feedback``; None: alone), for
    # weights that will walk inside it: the loop changes which weights fall least and track best
    feedback: CommandFeedback | None = field(default=None, metadata={"added": True})

    def _cross_checks(self) -> None:
        if not isinstance(self.eval, EvalConfig):
            raise ConfigError(f"SelectConfig.eval: expected an EvalConfig, got {type(self.eval).__name__}")
        if self.feedback is not None and not isinstance(self.feedback, CommandFeedback):
            raise ConfigError(f"SelectConfig.feedback: expected a CommandFeedback or None, got "
                              f"{type(self.feedback).__name__}")

    @classmethod
    def tiny(cls) -> SelectConfig:
        return cls(episodes=2, eval=EvalConfig.tiny())

    def validation(self) -> EvalConfig:
        """The evaluation config of the validation episodes (the protocol's, with ``episodes`` of them)."""
        return dataclasses.replace(self.eval, episodes=self.episodes)


def in_the_loop(preset: str | None = None) -> SelectConfig:
    """The kit's recipe's selection (``reproduce.plan``, ``studies.BASELINE``): the preset's, every candidate
    evaluated inside the command-feedback loop with its defaults, where the chosen weights will walk."""
    return dataclasses.replace(for_preset(SelectConfig, preset), feedback=CommandFeedback())


def candidates(paths) -> list[Path]:
    """Checkpoint files from ``paths``: a file is itself; a training run folder gives its kept weights
    (``model_step<S>.safetensors``) by step, then its final ``model.safetensors``."""
    out = []
    for p in map(Path, paths):
        if p.is_file():
            out.append(p)
        elif p.is_dir():
            if not (p / "model.safetensors").is_file():
                raise ConfigError(f"--checkpoints: {str(p)!r} is a folder without model.safetensors (not a "
                                  "training run)")
            kept = sorted((int(m.group(1)), f) for f in p.iterdir() if (m := KEPT_NAME.fullmatch(f.name)))
            out += [f for _, f in kept] + [p / "model.safetensors"]
        else:
            raise ConfigError(f"--checkpoints: {str(p)!r} does not exist")
    if not out:
        raise ConfigError("--checkpoints: no checkpoint given")
    return out


def select(checkpoints, cfg: SelectConfig | None = None, out: str | Path = "runs", *, seed: int = 0,
           jobs: int = 1) -> dict:
    """Evaluate each checkpoint on the validation commands (cached under ``out/eval/`` like any evaluation) and
    return the chosen one with every candidate's numbers."""
    from ntp_lite.checkpoint import load_checkpoint

    evaluate = importlib.import_module("ntp_lite.evaluate")  # looked up at call time: tests stand in for its run

    cfg = cfg or SelectConfig.default()
    vcfg, vseed = cfg.validation(), VALIDATION_SEED + seed
    rows = []
    for ck in candidates(checkpoints):
        step = load_checkpoint(ck)[2].get("step")  # a corrupt file fails here, naming it
        m = evaluate.run(vcfg, out, seed=vseed, jobs=jobs, policy=ck, feedback=cfg.feedback)
        rows.append({"checkpoint": str(ck), "step": step, "tracking_error_mean": m["tracking_error_mean"],
                     "tracking_error_ci95": m["tracking_error_ci95"], "falls": m["falls"],
                     "episodes": m["episodes"]})

    def rank(r):  # within the fall limit: by tracking error; beyond it (all candidates): by falls first
        over = r["falls"] > cfg.max_fall_rate * r["episodes"]
        return over, r["falls"] if over else 0, r["tracking_error_mean"], -(r["step"] or 0)

    best = min(rows, key=rank)
    return {"checkpoint": best["checkpoint"], "step": best["step"], "validation_seed": vseed,
            "validation_episodes": vcfg.episodes, "validation_tracking_error": best["tracking_error_mean"],
            "validation_falls": best["falls"], "candidates": rows}


def run(cfg: SelectConfig, out: str | Path, *, seed: int = 0, jobs: int = 1, checkpoints) -> dict:
    """The ``select`` stage: :func:`select`, its result and config written to ``out/select/select-<hash>/``
    (hash of the config, seed and the candidates' bytes). Returns the CLI's metrics."""
    import hashlib

    files = candidates(checkpoints)
    ids = [hashlib.sha256(f.read_bytes()).hexdigest() for f in files]
    folder = stage_dir(out, "select", "select", cfg, seed, ids)
    result = select(files, cfg, out, seed=seed, jobs=jobs)  # each evaluation is reused when done
    folder.mkdir(parents=True, exist_ok=True)
    write_config_json(folder / "config.json", select=cfg, seed=seed, candidates=[str(f) for f in files])
    atomic_write_text(folder / "selection.json", json.dumps(result, indent=2, sort_keys=True) + "\n")
    return {**result, "selection": str(folder / "selection.json")}


def add_cli_arguments(parser) -> None:
    parser.add_argument("--checkpoints", nargs="+", required=True, metavar="PATH",
                        help="checkpoint files or training run folders (a folder: its kept weights and its final "
                             "ones; keep them with TrainConfig.keep_checkpoints)")
    parser.add_argument("--episodes", type=int, default=None,
                        help="validation episodes per candidate (default: the preset's, 100)")
    parser.add_argument("--command-feedback", action="store_true",
                        help="evaluate the candidates inside the command-feedback loop (its defaults; a departure "
                             "from the paper, as in `evaluate --command-feedback`)")
    add_set_flag(parser)


#: the named flags that set a field of SelectConfig (argparse dest -> field path)
CONFIG_FLAGS = {"episodes": "episodes"}


def config_from_args(args) -> SelectConfig:
    if args.episodes is not None and args.episodes < 1:
        raise ConfigError(f"--episodes: {args.episodes!r}; expected >= 1")
    cfg = for_preset(SelectConfig, args.preset)
    if args.command_feedback:
        cfg = dataclasses.replace(cfg, feedback=CommandFeedback())
    return cli_config(cfg, args, CONFIG_FLAGS)


def run_cli(args) -> dict:
    return run(config_from_args(args), args.out, seed=args.seed, jobs=args.jobs, checkpoints=args.checkpoints)


__all__ = ["SelectConfig", "VALIDATION_SEED", "candidates", "select", "run"]
