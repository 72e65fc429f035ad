"""DAgger (Ross et al. 2011): the student drives, the teacher labels the states it visits. Opt-in, not the paper.

The paper trains on offline data only; this module departs from it and is reached only through
``python -m ntp_lite train --dagger-rounds N`` (or :func:`run`). It also holds the ``train`` stage's command line
(:func:`add_cli_arguments`, :func:`run_cli`), because that command may run DAgger: this module builds on
``ntp_lite.train``, which knows nothing of DAgger. Round 0 is the ordinary training run. Each later
round rolls the latest student out on the teacher's command distribution with a shadow teacher beside it: the
student's targets drive the servos, the teacher's targets for the same states (its gait clock and integrators
following the student's motion) are recorded as the actions. The new episodes join the data, and the student is
trained again from scratch on the aggregate, with the same training config.

A student that falls still yields data: the states on its way down are the ones it needs labels for. Fallen
episodes are kept, minus their last ``trim_before_fall`` seconds (states past saving), and counted: the
``student_fall_rate`` of each round is the fall rate of the student it rolled out, on that round's commands.
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass, field
from pathlib import Path

from ntp_lite.config import ConfigError, Presets, config_hash, for_preset, param, stage_dir, to_dict
from ntp_lite.dataset import Episode, generate, open_dataset
from ntp_lite.rollouts import RolloutConfig, run_episode
from ntp_lite.sim import DigitEnv
from ntp_lite.train import (
    TrainConfig,
    TrainResult,
    config_from_args,
    data_id,
    generator_config,
    open_data,
    train,
    with_seed,
)
from ntp_lite.train import add_cli_arguments as add_training_arguments
from ntp_lite.train import run as run_training


def _student_rollouts() -> RolloutConfig:
    # the teacher's commands and starts; no injected noise, no pushes: the student's own errors are the perturbation
    return dataclasses.replace(RolloutConfig.default(), action_noise_levels=(0.0,), push_probability=0.0,
                               perturbed_start_fraction=0.0)


@dataclass(frozen=True)
class DaggerConfig(Presets):
    rounds: int = param(1, ge=0, integer=True)  # student-rollout rounds after the first training run
    episodes: int = param(200, ge=1, integer=True)  # student episodes per round
    trim_before_fall: float = 0.5  # seconds dropped before a fall [s]
    rollout: RolloutConfig = field(default_factory=_student_rollouts)  # commands, starts, episode length

    def _cross_checks(self):
        if not (0 <= self.trim_before_fall < self.rollout.env.episode_seconds):
            raise ConfigError(f"DaggerConfig.trim_before_fall: {self.trim_before_fall!r} s; expected [0, "
                              f"{self.rollout.env.episode_seconds})")

    @classmethod
    def tiny(cls) -> DaggerConfig:
        return cls(episodes=2, trim_before_fall=0.1,
                   rollout=dataclasses.replace(RolloutConfig.tiny(), action_noise_levels=(0.0,)))


class StudentEpisodeMaker:
    """Picklable ``make_episode(seed) -> Episode | None``: a student episode labelled by the shadow teacher."""

    def __init__(self, checkpoint: str | Path, cfg: RolloutConfig, trim_before_fall: float):
        self.checkpoint, self.cfg, self.trim = str(checkpoint), cfg, trim_before_fall
        self.sha256 = hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest()
        self._env = self._student = None

    def __getstate__(self):
        return {**self.__dict__, "_env": None, "_student": None}

    def __call__(self, seed: int) -> Episode | None:
        if self._env is None:
            import torch

            from ntp_lite.policy import StudentPolicy

            torch.set_num_threads(1)  # batch-1 steps are overhead-bound; one thread each is fastest
            self._env, self._student = DigitEnv(self.cfg.env), StudentPolicy.from_checkpoint(self.checkpoint)
        res, _ = run_episode(self._env, self.cfg, seed, student=self._student)
        ep = res.episode
        meta = {**ep.meta, "origin": "dagger:student", "student_sha256": self.sha256,
                "generator_config_hash": config_hash(self.cfg, self.sha256, seed)}
        n = len(ep.obs)
        if res.fell:
            n -= int(round(self.trim / self.cfg.env.control_dt))
            if n < 2:
                return None
        return Episode(ep.obs[:n], ep.action[:n], ep.has_action[:n], ep.task, meta)


def run(cfg: TrainConfig, datasets, workdir: str | Path, dcfg: DaggerConfig | None = None, *, seed: int = 0,
        jobs: int = 1, progress: bool | None = None) -> tuple[TrainResult, list[dict]]:
    """Train, then ``dcfg.rounds`` times: roll the student out, relabel by the teacher, retrain on the aggregate.

    Everything lives under ``workdir`` (``round0/train``, ``round1/data``, ``round1/train``, …); a rerun resumes (the
    datasets and finished training runs are reused). Returns the last round's :class:`TrainResult` and one row
    per round: its checkpoint, the student's fall rate while collecting, and the frames it added.
    """
    dcfg = dcfg or DaggerConfig()
    workdir = Path(workdir)
    data = list(open_data(datasets))
    for ds in data:  # its student rollouts would show the student the plain command it was not trained on
        if generator_config(ds).get("command_channel") == "effective":
            raise ConfigError(f"{ds.root}: command_channel 'effective' data (the teacher's hidden state in the command "
                              "field) cannot seed DAgger")
    result = train(cfg, data, workdir / "round0" / "train", progress=progress)
    rows = [{"round": 0, "checkpoint": result.checkpoint, "val_prediction_error": result.val_prediction_error}]
    for r in range(1, dcfg.rounds + 1):
        maker = StudentEpisodeMaker(result.checkpoint, dcfg.rollout, dcfg.trim_before_fall)
        root = workdir / f"round{r}" / "data"
        g = generate(root, maker, dcfg.episodes, seed=seed * 1000 + r, keep_falls=True, jobs=jobs,
                     shard_size=dcfg.rollout.shard_size, progress=bool(progress),
                     config={"dagger": to_dict(dcfg), "round": r, "student_sha256": maker.sha256})
        collected = open_dataset(root)
        data.append(collected)
        result = train(cfg, data, workdir / f"round{r}" / "train", progress=progress)
        rows.append({"round": r, "checkpoint": result.checkpoint, "val_prediction_error": result.val_prediction_error,
                     "student_fall_rate": g.fall_rate, "student_falls": g.falls, "episodes": g.attempted,
                     "frames_added": int(collected.num_frames)})
    return result, rows


def run_stage(cfg: TrainConfig, out: str | Path, *, dagger: DaggerConfig, seed: int = 0, jobs: int = 1, data,
              progress: bool | None = None) -> dict:
    """The ``train`` stage with DAgger rounds (``dagger``): :func:`run` under ``out/train/dagger-<hash>``, the student
    rollouts on ``jobs`` processes. Returns the CLI's metrics (the last round's training metrics and one row per
    round)."""
    cfg = with_seed(cfg, seed)
    datasets = open_data(data)
    workdir = stage_dir(out, "train", "dagger", cfg, dagger, data_id(datasets), seed)
    r, rounds = run(cfg, datasets, workdir, dagger, seed=seed, jobs=jobs, progress=progress)
    return {**r.to_dict(), "dagger_rounds": rounds}


# --- the ``train`` stage's command line ---------------------------------------------------------------------
def add_cli_arguments(parser) -> None:
    add_training_arguments(parser)
    parser.add_argument("--dagger-rounds", type=int, default=0, metavar="N",
                        help="departs from the paper: N rounds of student rollouts relabelled by the teacher, each "
                             "followed by retraining on the aggregate (ntp_lite.dagger); 0 = off")
    parser.add_argument("--dagger-episodes", type=int, default=None, metavar="M",
                        help="student episodes per DAgger round (default: 200; tiny preset 2)")


def run_cli(args) -> dict:
    cfg = config_from_args(args)
    if not args.dagger_rounds:
        return run_training(cfg, args.out, seed=args.seed, data=args.data, resume=args.resume,
                            stop_after=args.stop_after)
    if args.dagger_rounds < 0:
        raise ConfigError(f"--dagger-rounds: {args.dagger_rounds!r}; expected an int >= 0")
    if args.resume or args.stop_after is not None:
        raise ConfigError("--dagger-rounds: resumes by itself (rerun the same command); drop --resume/--stop-after")
    dcfg = for_preset(DaggerConfig, args.preset)
    dcfg = dataclasses.replace(dcfg, rounds=args.dagger_rounds,
                               episodes=args.dagger_episodes if args.dagger_episodes is not None else dcfg.episodes)
    return run_stage(cfg, args.out, dagger=dcfg, seed=args.seed, jobs=args.jobs, data=args.data)
