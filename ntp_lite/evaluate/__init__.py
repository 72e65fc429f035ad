"""Closed-loop evaluation: the paper's tracking-error protocol and the scenarios beyond it, for any policy.

Protocol (paper §Experiments): each episode starts at rest (the ``stand`` keyframe) with one constant command —
heading velocity U[0.35, 0.70] m/s, yaw rate U[-0.4, 0.4] rad/s, lateral 0 — for 10 s. The desired planar
trajectory x*(t) integrates the command from the start pose (heading ψ*(t) = ψ0 + ω·t). The tracking error of an
episode is (1/T)·Σ_t ‖x(t) - x*(t)‖ over the planar base position. A fallen robot stays where it fell, so a fall
keeps accumulating error. We report the mean over N = 245 episodes, a bootstrap 95 % CI and the fall rate, and
beside them the mean achieved velocities and the speed response (:func:`speed_response`: how the achieved forward
speed follows the commanded one).

Scenarios (:data:`SCENARIOS`; each a table of cases, one episode per row, the same for every policy compared):

* ``protocol`` — the above;
* ``yaw`` — trajectory adherence at 0.5 m/s with the yaw rates {0, ±0.05, ±0.1, ±0.2, ±0.3, ±0.4} rad/s (the
  paper's figure of desired and actual paths);
* ``gait`` — straight walking at 0.5 m/s: the left knee's phase portrait and its regularity (``ntp_lite.gait``);
* ``command`` — commands the action-labelled data does not hold (backward to -0.5 m/s) or holds at its edge
  (lateral ±0.15 m/s);
* ``push`` / ``friction`` / ``payload`` / ``legs`` — a push of each force in four directions, the floor's
  friction, a mass on the torso, longer or shorter legs, each while walking straight at 0.5 m/s.

Outside the protocol every scenario runs ``repeats`` episodes per cell, each from the stand pose with its own
seeded joint offset (``start_jitter``, σ 0.01 rad): the simulation is deterministic, so without it repeats would
be copies. Falls are counted, never dropped.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from ntp_lite.config import (
    ConfigError,
    add_set_flag,
    atomic_write_text,
    cli_config,
    config_hash,
    for_preset,
    parse_floats,
    stage_dir,
    to_dict,
)

# the evaluation in four modules: scenarios (settings and case tables), policies (the policy interface, the
# command-feedback loop, factories; the teacher's adapter re-exported from ntp_lite.teacher), runner (batched
# episodes), metrics (tracking error and summaries); this package is the ``evaluate`` stage and re-exports their API
from ntp_lite.evaluate.metrics import (  # noqa: F401
    EvalResult,
    bootstrap_ci,
    reference_path,
    speed_response,
)
from ntp_lite.evaluate.policies import (  # noqa: F401
    FEEDBACK_RULE,
    CommandFeedback,
    FeedbackPolicy,
    Policy,
    StudentFactory,
    TeacherPolicy,
    TeacherStatePolicy,
    bind,
    ramp,
    teacher_factory,
)
from ntp_lite.evaluate.runner import (  # noqa: F401
    GROUP,
    clip,
    evaluate,
    run_batch,
    run_cases,
    world_model,
)
from ntp_lite.evaluate.scenarios import (  # noqa: F401
    CASE_COLUMNS,
    SCENARIOS,
    EvalConfig,
    cases_table,
    command_cases,
    friction_cases,
    gait_cases,
    legs_cases,
    payload_cases,
    protocol_cases,
    push_cases,
    sample_commands,
    yaw_cases,
)
from ntp_lite.sim import MIN_POLICY_BATCH  # noqa: F401


def add_cli_arguments(parser) -> None:
    parser.add_argument("--policy", required=True,
                        help="'teacher', 'pretrained' (the shipped default student) or a student checkpoint path")
    parser.add_argument("--scenario", default="protocol", choices=tuple(SCENARIOS),
                        help="which evaluation (module docstring of ntp_lite.evaluate); default: the paper's protocol")
    parser.add_argument("--episodes", type=int, default=None,
                        help="protocol: episodes (default 245); other scenarios: episodes per cell (default 5)")
    parser.add_argument("--command", default=None, metavar="VX,VY,WZ",
                        help="the command of the command/gait/push/friction/payload/legs scenarios; write negatives "
                             "as --command=-0.5,0,0")
    parser.add_argument("--push", default=None, metavar="FORCE_N@TIME_S", help="push scenario: one force and time")
    parser.add_argument("--friction", type=float, default=None, metavar="MU", help="friction scenario: one μ")
    parser.add_argument("--payload", type=float, default=None, metavar="KG", help="payload scenario: one mass")
    parser.add_argument("--leg-scale", type=float, default=None, metavar="S", help="legs scenario: one scale")
    parser.add_argument("--symmetric", action="store_true",
                        help="student only, opt-in, not the paper's: run it mirror-symmetrised (StudentPolicy "
                             "symmetric=True: the mean of its action and its mirror image's)")
    parser.add_argument("--command-feedback", action="store_true",
                        help="student only, opt-in, not the paper's: correct the command it sees by its measured "
                             "error to the commanded path (CommandFeedback's gains and limits)")
    add_set_flag(parser)


def _scenario_options(args, cfg: EvalConfig) -> dict:
    """The CLI's scenario flags as :func:`evaluate` options; a flag the scenario does not take is an error."""
    takes = {"command": ("command", "gait", "push", "friction", "payload", "legs"), "push": ("push",),
             "friction": ("friction",), "payload": ("payload",), "leg_scale": ("legs",)}
    opts = {}
    for name, scenarios in takes.items():
        value = getattr(args, name)
        if value is None:
            continue
        flag = "--" + name.replace("_", "-")
        if args.scenario not in scenarios:
            raise ConfigError(f"{flag}: not used by --scenario {args.scenario}; it applies to {', '.join(scenarios)}")
        if name == "command":
            value = parse_floats(flag, value, 3)
        elif name == "push":
            value = parse_floats(flag, value, 2, "@")
            if value[0] < 0 or not 0 < value[1] < cfg.seconds:
                raise ConfigError(f"{flag}: {args.push!r}; expected FORCE_N >= 0 @ TIME_S in (0, {cfg.seconds})")
        elif not np.isfinite(value) or value < 0 or (name == "leg_scale" and not 0.8 <= value <= 1.2):
            raise ConfigError(f"{flag}: {value!r}; expected " + ("[0.8, 1.2]" if name == "leg_scale" else ">= 0"))
        opts[name] = value
    return opts


def policy_factory(policy: str | Path, symmetric: bool = False, feedback: CommandFeedback | None = None):
    """``policy`` ("teacher", "pretrained" or a checkpoint) -> (picklable factory, name, id for the output folder).
    A missing or corrupt checkpoint fails here, naming it, before any worker starts. ``symmetric``: the student
    mirror-symmetrised (``StudentPolicy(symmetric=True)``); ``feedback``: its command corrected by
    :class:`CommandFeedback`."""
    if str(policy) == "teacher":
        for flag, on in (("--symmetric", symmetric), ("--command-feedback", feedback is not None)):
            if on:
                raise ConfigError(f"{flag}: applies to a student policy, not to 'teacher'")
        return teacher_factory, "teacher", "teacher"
    import hashlib

    from ntp_lite.policy import load_checkpoint, pretrained_path

    if str(policy) == "pretrained":
        ckpt, name = pretrained_path(), "student-pretrained"
    else:
        ckpt = Path(policy)
        if not ckpt.exists():
            raise ConfigError(f"--policy: {str(policy)!r} is neither 'teacher', 'pretrained' nor an existing "
                              "checkpoint")
        name = f"student-{ckpt.parent.name if ckpt.is_file() else ckpt.name}"
    load_checkpoint(ckpt)
    weights = ckpt if ckpt.is_file() else ckpt / "model.safetensors"
    digest = hashlib.sha256(weights.read_bytes()).hexdigest()
    if symmetric:
        name, digest = name + "-symmetric", digest + ":symmetric"
    if feedback is not None:
        name, digest = name + "-feedback", f"{digest}:feedback:{config_hash(feedback)}:rule{FEEDBACK_RULE}"
    return StudentFactory(ckpt, symmetric, feedback), name, digest


def run(cfg: EvalConfig, out: str | Path, *, seed: int = 0, jobs: int = 1, policy: str | Path = "teacher",
        scenario: str = "protocol", symmetric: bool = False, feedback: CommandFeedback | None = None,
        **options) -> dict:
    """The ``evaluate`` stage: one scenario for one policy ("teacher", "pretrained" or a checkpoint), written under
    ``out/eval/<policy>-<scenario>-<hash of cfg, scenario, options, seed, policy weights>/``: ``episodes.csv`` (one
    row per episode; gait numbers for ``gait``), ``metrics.json`` and, for the protocol, ``errors.npz``. Returns the
    CLI's metrics; an evaluation already in its folder is returned as it is (``"reused": True``)."""
    factory, name, policy_id = policy_factory(policy, symmetric, feedback)
    folder = stage_dir(out, "evaluate", f"{name}-{scenario}", cfg, scenario, options, seed, policy_id)
    if (folder / "metrics.json").is_file():  # this exact evaluation is done: a rerun is free
        return {**json.loads((folder / "metrics.json").read_text()), "reused": True}
    res = evaluate(factory, cfg, seed=seed, jobs=jobs, scenario=scenario, **options)
    folder.mkdir(parents=True, exist_ok=True)
    metrics = {**res.summary(cfg.bootstrap, seed), "policy": str(policy), "scenario": scenario,
               **({"symmetric": True} if symmetric else {}),
               **({"command_feedback": to_dict(feedback)} if feedback is not None else {})}
    if scenario == "protocol":
        np.savez(folder / "errors.npz", commands=res.commands, errors=res.errors, fell=res.fell)
        metrics["errors"] = str(folder / "errors.npz")
    table = res.table()
    gait = res.gait().drop(columns="cell") if scenario == "gait" else None
    (table if gait is None else pd.concat([table, gait], axis=1)).to_csv(folder / "episodes.csv", index=False)
    metrics["table"] = str(folder / "episodes.csv")
    if scenario != "protocol":
        metrics["cells"] = res.cells(cfg.bootstrap, seed).to_dict(orient="records")
    if gait is not None:
        metrics["gait"] = {k: (None if pd.isna(v) else float(v)) for k, v in gait.mean(numeric_only=True).items()}
    plain = json.dumps(metrics, sort_keys=True, default=lambda v: v.item() if hasattr(v, "item") else str(v))
    atomic_write_text(folder / "metrics.json", plain + "\n")
    return metrics


def config_from_args(args) -> EvalConfig:
    """The preset's EvalConfig, ``--episodes`` (protocol episodes, or episodes per cell of another scenario), then
    every ``--set``."""
    flags = {"episodes": "episodes" if args.scenario == "protocol" else "repeats"}
    return cli_config(for_preset(EvalConfig, args.preset), args, flags)


def run_cli(args) -> dict:
    cfg = config_from_args(args)
    options = _scenario_options(args, cfg)
    return run(cfg, args.out, seed=args.seed, jobs=args.jobs, policy=args.policy, scenario=args.scenario,
               symmetric=args.symmetric, feedback=CommandFeedback() if args.command_feedback else None, **options)
