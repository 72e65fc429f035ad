"""``python -m ntp_lite STAGE``: one subcommand per pipeline stage (one JSON object on the last stdout line).

Each stage lives in its own module, which provides ``add_cli_arguments(parser)`` and ``run_cli(args) -> dict``; a
pipeline stage's ``run_cli`` builds its config from the flags and calls the module's ``run(cfg, out, *, seed, jobs,
…inputs) -> dict``, the function ``reproduce`` and users' scripts call too. This file only adds the common flags
(``--preset``, ``--seed``, ``--out``, and ``--jobs`` for the stages that split their work), dispatches, and prints the
stage's metrics as one JSON object on the last line of stdout.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys

from ntp_lite.config import NtpLiteError, add_common_flags

# subcommand -> (the module with its add_cli_arguments / run_cli, one-line help); the pipeline's stages
# (config.STAGES) first, in pipeline order, then the commands built on them
COMMANDS: dict[str, tuple[str, str]] = {
    "robot": ("ntp_lite.robot", "build the Digit-like MJCF and print its key numbers"),
    "rollout": ("ntp_lite.rollouts", "roll out the teacher or the model-based variant into a dataset"),
    "retarget": ("ntp_lite.retarget", "retarget human motion to the robot into an obs-only dataset"),
    # ``train`` may run DAgger rounds, so its command line lives in ``dagger``, which builds on ``ntp_lite.train``
    "train": ("ntp_lite.dagger", "train the causal transformer by masked next-token prediction"),
    "select": ("ntp_lite.selection", "choose among a run's kept checkpoints by closed-loop validation"),
    "evaluate": ("ntp_lite.evaluate", "closed-loop tracking-error evaluation of a policy"),
    "study": ("ntp_lite.studies", "the paper's studies (ablations, scaling, action-free data, seeds, correlation)"),
    "ship": ("ntp_lite.ship", "ship a trained checkpoint inside the package as the default student"),
    "reproduce": ("ntp_lite.reproduce", "run every built stage of a preset end to end"),
    "demo": ("ntp_lite.demo", "the teacher and the shipped student on one command: a GIF and their tracking errors"),
    "bench": ("ntp_lite.bench", "benchmarks, each printed as a ratio to a reference from the same run"),
}


#: the stages whose work splits over worker processes (``--jobs``; the ``jobs`` of every stage's ``run``)
PARALLEL = ("rollout", "retarget", "train", "select", "evaluate", "study")


def load_stage(name: str):
    return importlib.import_module(COMMANDS[name][0])


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m ntp_lite", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="stage", required=True, metavar="STAGE")
    for name, (_, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add_common_flags(p, preset=True, seed=0, out="runs", out_help="output folder for artifacts (default runs/)",
                         jobs=1 if name in PARALLEL else None)
        load_stage(name).add_cli_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    metrics = load_stage(args.stage).run_cli(args)
    if os.environ.get("RANK", "0") == "0":  # under torchrun only rank 0 prints: two ranks' lines could interleave
        print(json.dumps(metrics, sort_keys=True, default=str))
    return 0


def console(argv: list[str] | None = None) -> int:
    """``python -m ntp_lite``: ``main`` with the kit's bad-input errors as one line on stderr and exit status 2."""
    try:
        return main(argv)
    except NtpLiteError as e:  # ConfigError, DatasetError, CheckpointError, ...: the message names the flag/field/file
        print(f"ntp_lite: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(console())
