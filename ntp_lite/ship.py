"""The ``ship`` stage: a trained checkpoint becomes the package's default student (``StudentPolicy.pretrained()``).

``python -m ntp_lite ship --checkpoint CKPT [--evaluation EVAL_JSON]`` or ``--results runs/default/results.json``
(a ``reproduce`` run's student with its protocol evaluation). The weights are copied to
``ntp_lite/weights/student_default.safetensors`` beside a JSON record of the recipe that made them and the numbers
measured on them; a file that does not load, or is over 10 MB (the package ships inside a wheel), is refused before
anything already shipped is touched.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from ntp_lite import policy
from ntp_lite.checkpoint import FORMAT, CheckpointError, load_checkpoint
from ntp_lite.config import ConfigError, atomic_write_bytes, atomic_write_text

SHIP_LIMIT_BYTES = 10 * 2**20


def ship(checkpoint: str | Path, evaluation: str | Path | dict | None = None) -> dict:
    """Copy a trained ``model.safetensors`` into the package as the default student, with a JSON record of the
    recipe (model and training config, data) and its measured protocol numbers from ``evaluation``: a file holding
    the last JSON line of ``python -m ntp_lite evaluate`` (or an evaluation's ``metrics.json``), or that dict.
    Refuses a file that does not load or is over 10 MB; nothing already shipped is touched until the new files are
    complete."""
    src = Path(checkpoint)
    if src.is_dir():
        src = src / "model.safetensors"
    _, _, meta = load_checkpoint(src)  # raises CheckpointError naming the file and field
    blob = src.read_bytes()
    if len(blob) > SHIP_LIMIT_BYTES:
        raise CheckpointError(f"{src}: {len(blob) / 2**20:.1f} MB; the shipped student must stay under 10 MB")
    measured = evaluation if isinstance(evaluation, dict) else None
    if evaluation is not None and measured is None:
        try:
            text = Path(evaluation).read_text()
            try:
                measured = json.loads(text)  # a metrics.json
            except json.JSONDecodeError:
                measured = json.loads(text.strip().splitlines()[-1])  # the CLI's output: its last line
        except (OSError, IndexError, json.JSONDecodeError) as e:
            raise CheckpointError(f"{evaluation}: not the JSON output of `ntp_lite evaluate` ({e})") from None
        for key in ("tracking_error_mean", "tracking_error_ci95", "falls", "episodes"):
            if key not in measured:
                raise CheckpointError(f"{evaluation}: field {key!r} is missing (not `ntp_lite evaluate` output?)")
    record = {"format": FORMAT, "sha256": hashlib.sha256(blob).hexdigest(), "bytes": len(blob),
              "config_hash": meta.get("config_hash"), "step": meta.get("step"),
              "model_config": meta["model_config"], "train_config": meta.get("train_config"),
              "data": meta.get("data"), "measured": measured}
    policy.PRETRAINED_WEIGHTS.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(policy.PRETRAINED_WEIGHTS, blob)
    atomic_write_text(policy.PRETRAINED_RECORD, json.dumps(record, indent=1, sort_keys=True) + "\n")
    return {"weights": str(policy.PRETRAINED_WEIGHTS), "record": str(policy.PRETRAINED_RECORD), "bytes": len(blob),
            "config_hash": record["config_hash"], "measured": measured}


def add_cli_arguments(parser) -> None:
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--checkpoint", help="model.safetensors (or its train-* folder) to ship")
    which.add_argument("--results", help="a `reproduce` run's results.json: ship its student (the weights `select` "
                                         "chose) with its protocol evaluation (`evaluate_student`)")
    parser.add_argument("--evaluation", default=None,
                        help="with --checkpoint: file holding the JSON line of `ntp_lite evaluate --policy CKPT`")


def ship_results(results: str | Path) -> dict:
    """:func:`ship` the student of a ``reproduce`` run, from its ``results.json``, with its protocol numbers."""
    try:
        r = json.loads(Path(results).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{results}: not a readable `reproduce` results.json ({e})") from None
    for key, field in (("select", "checkpoint"), ("evaluate_student", "tracking_error_mean")):
        if field not in r.get(key, {}):
            raise CheckpointError(f"{results}: field {key}.{field} is missing (has the run reached that stage?)")
    return ship(r["select"]["checkpoint"], r["evaluate_student"])


def run_cli(args) -> dict:
    if args.results:
        if args.evaluation:
            raise ConfigError("--evaluation: only with --checkpoint (--results carries its own evaluation)")
        return ship_results(args.results)
    return ship(args.checkpoint, args.evaluation)
