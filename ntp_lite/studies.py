"""The paper's studies, re-measured: ablations, scaling, action-free data, seed variance and the
prediction-vs-tracking correlation (``python -m ntp_lite study NAME``).

A study is a list of :class:`Row` (which data, which model, which training). A row runs the pipeline's own stages —
``rollouts.run`` / ``retarget.run`` for its data, ``train.run`` for its model, ``selection.run`` for the kit's
recipe, ``evaluate.run`` for each scenario —
and every one of them caches its output by config hash (datasets and finished trainings are reused, an evaluation
already in its folder is returned as it is). So a study killed mid-way resumes where it stopped, a rerun costs only
the cache look-ups, and two studies that share a row (every study's ``baseline``) train it once.

A row's difference means something only against the spread between training seeds, so ``seeds`` (``--seeds 0,1,2``)
runs every row at each of them (:func:`plan`). Finished rows can ship with the kit (``--ship``:
``ntp_lite/results/study_rows.jsonl``, each with its config hash, commit, uncommitted-changes flag, machine and wall
time); a study takes a shipped row instead of training it again, so a study longer than one sitting finishes across
several, and
:func:`stale_rows` lists the shipped rows the current code would no longer produce. Rows run here one after another
(``--executor local``) or as jobs of submitit's local or Slurm executor (``--executor slurm --partition P``).

Rows, as in the paper (§Experiments), each on the kit's recipe (``reproduce.STUDENT``: the main job's training, the
weights chosen by closed-loop selection and every scenario evaluated inside the command-feedback loop, as the shipped
student walks) with one thing changed, so that a difference is one lever's on the student the kit ships:

* ``ablations``: concatenated vs separate tokens; aligned vs non-aligned prediction; joint vs staged training on
  the teacher's episodes (pre-trained on their observations for half the steps, then fine-tuned with actions; the
  paper's own joint-vs-staged comparison is on data with and without actions, ``action_free``'s pair);
  state-action vs action-only loss; continuous vs discretised (binned) predictions with a cross-entropy loss, which
  the paper names and does not try (each against ``baseline``: concat, aligned, joint, state-action, regression);
* ``scaling``: training trajectories (¼, ½, 1 and 2 × the preset's teacher episodes), context 16 / 32 / 48, model
  small / medium / large (paper 1M / 2M / 8M; in the tiny preset width 16 / 32 / 64);
* ``action_free``: complete (teacher) episodes only vs complete + observation-only (model-based, synthetic gait
  and DeepMimic retargeted, emulated video), trained jointly and staged (pre-trained on every episode's
  observations for the first quarter of the steps, then fine-tuned with actions on the complete ones), on the
  protocol and on unseen (backward) commands; the joint row trained for as many action-labelled windows as
  complete episodes alone get (× 6,750 / 4,000 steps, ``Row.steps_scale``); and the paper's own recipe on all of
  that data (its training, its final weights, no loop);
* ``seeds``: ``baseline`` at training seeds 0, 1, 2, so every difference can be read against seed noise;
* ``correlation``: every model of the others (rows that resolve to the same model count once), tracking error vs
  held-out prediction error, Pearson r with a bootstrap 95 % CI over the models (paper: r = 0.87 over 14 models;
  the action-only model has no state prediction, hence no prediction error, as in the paper). The prediction error
  is that of the weights the row tracks with (in the loop, the ones selection chose among its last ones), on teacher
  episodes no row trained on, the same for every row (:data:`HELDOUT_SEED`: each run's own ``val_prediction_error``,
  its final weights' on the episodes its training seed held out, differs by seed in episodes and units).
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ntp_lite.config import ConfigError, atomic_write_text, config_hash, for_preset, override, preset_name
from ntp_lite.motion import SOURCES as MOTION_SOURCES
from ntp_lite.reproduce import STUDENT

DATA_SOURCES = ("teacher", "model_based", "synthetic", "deepmimic", "video")  # complete first, then obs-only


@dataclass(frozen=True)
class Row:
    """One (data, model, training) config of a study and the scenarios it is evaluated on."""

    name: str
    model: dict = field(default_factory=dict)  # ModelConfig overrides; "size": small | medium | large
    train: dict = field(default_factory=dict)  # TrainConfig overrides
    sources: tuple[str, ...] = ("teacher",)  # from DATA_SOURCES
    # a source's data config changed from the preset's, in :func:`ntp_lite.config.override`'s dialect:
    # ``{"model_based": {"randomize": False}}`` (keys: sources of the row); applied last, so an ``episodes`` here
    # replaces the count ``data_scale`` gives
    data: dict = field(default_factory=dict)
    data_scale: float = 1.0  # teacher episodes, as a multiple of the preset's
    # optimizer steps (the preset's, after ``train``) times this, rounded up to whole ``ckpt_interval``s so the
    # final and the kept weights stay on one grid; both stages when staged. So a row whose windows are partly
    # observation-only can give the action loss as many labelled windows as a row on complete episodes alone
    steps_scale: float = 1.0
    seed: int = 0  # training seed
    scenarios: tuple[str, ...] = ("protocol",)
    # the kit's deployment: the weights closed-loop selection chooses among the run's kept ones and its final ones
    # (``TrainConfig.keep_checkpoints``), that selection and every scenario inside the command-feedback loop
    loop: bool = False


KIT = STUDENT[1]  #: the kit's training (``reproduce.STUDENT``'s ``TrainConfig`` overrides)
BASELINE = Row("baseline", train=dict(KIT), loop=True)
PAPER = Row("the paper's recipe")  # the paper's training, its final weights, evaluated alone


def _kit(**train) -> dict:
    """The kit's training with ``train`` changed."""
    return {**KIT, **train}


def _rows() -> dict[str, list[Row]]:
    r = dataclasses.replace
    return {
        "ablations": [BASELINE,
                      r(BASELINE, name="separate tokens", model={"token_layout": "separate"}),
                      r(BASELINE, name="non-aligned prediction",
                        model={"token_layout": "separate", "alignment": "nonaligned"}),
                      r(BASELINE, name="staged training", train=_kit(staged=True)),
                      r(BASELINE, name="action-only loss", model={"loss": "action_only"}),
                      r(BASELINE, name="binned predictions", model={"head": "binned"})],
        "scaling": [*(r(BASELINE, name=f"data ×{s:g}", data_scale=s) for s in (0.25, 0.5, 1.0, 2.0)),
                    *(r(BASELINE, name=f"context {k}", model={"context": k}) for k in (16, 32, 48)),
                    *(r(BASELINE, name=f"model {s}", model={"size": s}) for s in ("small", "medium", "large"))],
        "action_free": [r(BASELINE, name="complete only", scenarios=("protocol", "command")),
                        r(BASELINE, name="complete + observation-only", sources=DATA_SOURCES,
                          scenarios=("protocol", "command")),
                        # the paper's other way to train on both (its "Joint vs staged"): the observation-only
                        # episodes shape the pre-training only, the action head is fine-tuned on complete ones
                        r(BASELINE, name="complete + observation-only, staged", sources=DATA_SOURCES,
                          train=_kit(staged=True, pretrain_fraction=0.25), scenarios=("protocol", "command")),
                        # the joint row with as many action-labelled windows as "complete only": on the default
                        # preset the complete episodes hold 0.594 of the full mix's training frames, and 4,000 steps
                        # / 0.594 -> 6,750 (on other presets the same factor; research log, "As many labelled
                        # windows")
                        r(BASELINE, name="complete + observation-only, labelled windows matched", sources=DATA_SOURCES,
                          steps_scale=6750 / 4000, scenarios=("protocol", "command")),
                        # that row with the observation-only windows weighing 0 in the loss (a departure): they stay in
                        # the batches and the normaliser; what it changes is their state loss (research log, "The
                        # observation-only windows out of the loss")
                        r(BASELINE, name="complete + observation-only, their windows out of the loss",
                          sources=DATA_SOURCES, train=_kit(observation_only_weight=0.0), steps_scale=6750 / 4000,
                          scenarios=("protocol", "command")),
                        # the observation-only episodes in the normaliser alone (a departure): the batches are the
                        # complete episodes', as in "complete only", at its 4,000 steps; what it changes is the
                        # statistics (research log, "What w = 0 takes from the action-free data")
                        r(BASELINE, name="complete + observation-only, their statistics only", sources=DATA_SOURCES,
                          train=_kit(observation_only_use="statistics"), scenarios=("protocol", "command")),
                        r(PAPER, name="the paper's recipe (complete + observation-only)", sources=DATA_SOURCES,
                          scenarios=("protocol", "command"))],
        "seeds": [r(BASELINE, name=f"baseline, seed {s}", seed=s) for s in (0, 1, 2)],
    }


STUDIES = (*_rows(), "correlation")

#: The paper's ablation tables (tracking error [m] / prediction error), beside the row that re-measures each.
#: Its aligned-vs-non-aligned table uses separate tokens, so "separate tokens" is also the aligned row.
PAPER_ABLATIONS = {"baseline": "concat 0.310 / 0.88 · state-action 0.305 / 0.97",
                   "separate tokens": "separate 0.299 / 0.98 · aligned 0.299 / 0.98",
                   "non-aligned prediction": "0.338 / 1.05",
                   "staged training": "— (the paper's 0.311 is on data with and without actions: study action_free)",
                   "action-only loss": "0.335 / —", "binned predictions": "not tried (named as an alternative)"}
#: The same tables' tracking errors [m] as numbers, for figures (the baseline's: its concat table's 0.310; its
#: state-action vs action-only table has 0.305 for the same model)
PAPER_TRACKING = {"baseline": 0.310, "separate tokens": 0.299, "non-aligned prediction": 0.338,
                  "action-only loss": 0.335}
#: The paper's findings, each a comparison of one row with its reference row: (study, row, reference, what the paper
#: found for the row against the reference — +1 worse (higher tracking error), -1 better, 0 level —, its numbers).
PAPER_FINDINGS = (
    ("ablations", "separate tokens", "baseline", 0, "separate 0.299 m vs concat 0.310 m: about level"),
    ("ablations", "non-aligned prediction", "separate tokens", 1, "non-aligned 0.338 m vs aligned 0.299 m: worse"),
    ("ablations", "action-only loss", "baseline", 1, "action-only 0.335 m vs state-action 0.305 m: worse"),
    ("action_free", "complete + observation-only", "complete only", -1,
     "with the observation-only trajectories better, and walking backward unseen in actions"),
    # the paper's joint-vs-staged table is on data with and without actions: this study's pair, not the ablations'
    # "staged training", which pre-trains on the teacher's own episodes (the kit's question, no paper number)
    ("action_free", "complete + observation-only, staged", "complete + observation-only", 0,
     "staged 0.311 m vs joint 0.310 m on data with and without actions: level"),
    # the scaling figure's three panels, each read at its ends (the paper gives curves, not a table)
    ("scaling", "data ×2", "data ×0.25", -1, "more trajectories, lower tracking error"),
    ("scaling", "context 48", "context 16", -1, "context 48 better than 16 (larger context windows, better policies)"),
    ("scaling", "model large", "model small", -1, "8M better than 1M parameters (error falls monotonically with size)"),
)
#: The teacher episodes every row's model is scored on for the correlation (the preset's teacher rollouts at this
#: data seed, never trained on: each run holds out other episodes for its own ``val_prediction_error``, by seed)
HELDOUT_SEED = 1_000_000
HELDOUT_EPISODES = {"tiny": 2, "default": 60, "paper": 60}
HELDOUT_WINDOWS = 2048  # windows of them each model is scored on (``analysis.heldout_error``)
TINY_WIDTHS = {"small": 16, "medium": 32, "large": 64}  # the tiny preset's stand-ins for the paper's sizes
TINY_TEACHER_EPISODES = 4  # the tiny preset's teacher episodes at data scale 1 (its rollouts have 2)


def rows(study: str) -> list[Row]:
    """The rows of ``study`` (``correlation``: every other study's, each config once)."""
    table = _rows()
    if study == "correlation":
        seen, out = set(), []
        for row in (x for rs in table.values() for x in rs):
            key = json.dumps(dataclasses.asdict(dataclasses.replace(row, name="", scenarios=())), sort_keys=True)
            if key not in seen:
                seen.add(key)
                out.append(row)
        return out
    if study not in table:
        raise ConfigError(f"study: unknown study {study!r}; expected one of {STUDIES} or 'all'")
    return table[study]


def data_configs(row: Row, preset: str) -> list[tuple[str, object]]:
    """The row's data as (stage, config) pairs: ``rollout`` with a ``RolloutConfig`` or ``retarget`` with a
    ``RetargetRunConfig``, one per source, resolved from the preset."""
    from ntp_lite import rollouts  # the stages load torch / MuJoCo: imported when a row runs
    from ntp_lite.retarget import stage as retarget

    unknown = sorted(set(row.data) - set(row.sources))
    if unknown:
        raise ConfigError(f"Row.data: {unknown} changes a source the row does not use; its sources: {row.sources}")
    for src, changes in row.data.items():
        if not isinstance(changes, dict) or "source" in changes:
            raise ConfigError(f"Row.data[{src!r}]: expected a dict of the source's config changes (its key names the "
                              f"source, not a 'source' field), got {changes!r}")
    out = []
    for src in row.sources:
        if src in ("teacher", "model_based"):
            cfg = rollouts.RolloutConfig.for_source(src, preset)
            base = TINY_TEACHER_EPISODES if preset == "tiny" and src == "teacher" else cfg.episodes
            # at least 2 teacher episodes: training holds whole episodes out for its prediction error
            n = max(2, int(round(base * (row.data_scale if src == "teacher" else 1.0))))
            stage, cfg = "rollout", dataclasses.replace(cfg, episodes=n)
        elif src in MOTION_SOURCES:  # any registered motion source, retargeted
            stage, cfg = "retarget", dataclasses.replace(for_preset(retarget.RetargetRunConfig, preset), source=src)
        else:
            raise ConfigError(f"Row.sources: unknown source {src!r}; expected 'teacher', 'model_based' or one of "
                              f"{tuple(MOTION_SOURCES)}")
        out.append((stage, override(cfg, row.data.get(src), where=f"Row.data[{src!r}]: ")))
    return out


def data_steps(row: Row, preset: str) -> list:
    """The row's data as pipeline steps (:mod:`ntp_lite.pipeline`), one per source, keyed by the source."""
    from ntp_lite.pipeline import Step

    pairs = zip(row.sources, data_configs(row, preset), strict=True)
    return [Step(src, stage, cfg, {"progress": False}) for src, (stage, cfg) in pairs]


def datasets(row: Row, preset: str, seed: int, out: Path, jobs: int = 1) -> list[str]:
    """The row's dataset folders, built by the rollout / retarget stages where missing."""
    from ntp_lite import pipeline

    return [r["dataset"] for r in pipeline.run(data_steps(row, preset), out, seed=seed, jobs=jobs).values()]


def heldout(preset: str, out: Path, jobs: int = 1) -> str:
    """The held-out teacher episodes' dataset folder (:func:`heldout_step`), built where missing."""
    from ntp_lite import pipeline

    return pipeline.run([heldout_step(preset)], out, jobs=jobs)["heldout"]["dataset"]


def heldout_set(preset: str) -> str:
    """What a row's ``heldout_prediction_error`` was scored on (the held-out rollout's config and seed, the windows):
    the correlation compares only rows scored on the current set."""
    step = heldout_step(preset)
    return config_hash(step.cfg, step.seed, HELDOUT_WINDOWS)


def train_config(row: Row, preset: str):
    from ntp_lite import train

    cfg = for_preset(train.TrainConfig, preset)
    model = dict(row.model)
    size = model.pop("size", None)
    mcfg = cfg.model
    if size is not None:
        if preset == "tiny":
            mcfg = mcfg.replace(d_model=TINY_WIDTHS[size])
        else:
            mcfg = type(mcfg).sized(size, context=mcfg.context)
    cfg = override(cfg.replace(model=mcfg), {"model": model, **row.train})
    if row.steps_scale != 1.0:
        if not (np.isfinite(row.steps_scale) and row.steps_scale > 0):
            raise ConfigError(f"study row {row.name!r}: steps_scale {row.steps_scale!r}; expected a finite number "
                              f"above 0")
        # rounded to 9 places first, so that 3000 × 1.1 / 300 = 11.000000000000002 is 11 intervals, not 12
        n = int(np.ceil(round(cfg.steps * row.steps_scale / cfg.ckpt_interval, 9)))
        cfg = cfg.replace(steps=n * cfg.ckpt_interval)
    return cfg


def steps(row: Row, preset: str) -> list:
    """The row as a recipe (:mod:`ntp_lite.pipeline`): its data, the held-out teacher episodes its model is scored
    on (:func:`heldout_step`), its training at its own training seed (``Row.seed``), with ``Row.loop`` the selection
    among its kept weights inside the command-feedback loop, and one evaluation per scenario of the student it trains
    (inside the loop with ``Row.loop``)."""
    from ntp_lite import evaluate, selection
    from ntp_lite.pipeline import Result, Step

    ecfg = for_preset(evaluate.EvalConfig, preset)
    data = data_steps(row, preset)
    # a training stopped mid-way (a killed study, a session's end) goes on from its last checkpoint, to the same weights
    train = Step("train", "train", train_config(row, preset),
                 {"data": [Result(d.key, "dataset") for d in data], "progress": False, "resume": True}, seed=row.seed)
    if not row.loop:
        return [*data, heldout_step(preset), train,
                *(Step(sc, "evaluate", ecfg, {"policy": Result("train", "checkpoint"), "scenario": sc})
                  for sc in row.scenarios)]
    loop = evaluate.CommandFeedback()
    select = Step("select", "select", selection.in_the_loop(preset), {"checkpoints": [Result("train", "workdir")]})
    return [*data, heldout_step(preset), train, select,
            *(Step(sc, "evaluate", ecfg, {"policy": Result("select", "checkpoint"), "scenario": sc, "feedback": loop})
              for sc in row.scenarios)]


def heldout_step(preset: str):
    """The rollout of the held-out teacher episodes (:data:`HELDOUT_SEED`), the same for every row and data seed."""
    from ntp_lite import rollouts
    from ntp_lite.pipeline import Step

    cfg = rollouts.RolloutConfig.for_source("teacher", preset)
    return Step("heldout", "rollout", dataclasses.replace(cfg, episodes=HELDOUT_EPISODES.get(preset, 60)),
                {"progress": False}, seed=HELDOUT_SEED)


def run_row(row: Row, preset: str, seed: int, out: Path, jobs: int = 1) -> dict:
    """Data -> training -> evaluation of one row (:func:`steps`); every step cached by its stage."""
    from ntp_lite import pipeline

    t0 = time.perf_counter()
    res = pipeline.run(steps(row, preset), out, seed=seed, jobs=jobs)
    tr, evals, chosen = res["train"], {sc: res[sc] for sc in row.scenarios}, res.get("select")
    from ntp_lite.analysis import heldout_error

    # the weights the row tracks with (the selected ones in the loop), as its tracking error is theirs
    heldout = heldout_error((chosen or tr)["checkpoint"], res["heldout"]["dataset"],
                            HELDOUT_WINDOWS)["heldout_prediction_error"]
    return {"row": row.name, "model": row.model, "train": row.train, "sources": list(row.sources),
            "data_scale": row.data_scale, **({"data": row.data} if row.data else {}),
            **({"steps_scale": row.steps_scale} if row.steps_scale != 1.0 else {}), "training_seed": row.seed,
            "loop": row.loop,
            "checkpoint": (chosen or tr)["checkpoint"], "selected_step": chosen["step"] if chosen else None,
            "n_params": tr["n_params"], "val_prediction_error": tr["val_prediction_error"],
            "heldout_prediction_error": heldout, "heldout_set": heldout_set(preset),
            "trained": not tr.get("reused", False),
            **{f"{sc}_{k}": evals[sc].get(k) for sc in row.scenarios
               for k in ("tracking_error_mean", "tracking_error_ci95", "fall_rate", "falls", "episodes")},
            "evaluated": [sc for sc, m in evals.items() if not m.get("reused", False)],
            "wall_s": round(time.perf_counter() - t0, 2)}


def correlation(results: list[dict], *, bootstrap: int = 2000, seed: int = 0) -> dict:
    """Pearson r between the prediction error on the common held-out teacher episodes (``heldout_prediction_error``,
    :data:`HELDOUT_SEED`) and protocol tracking error over the rows, with a bootstrap 95 % CI (resampling models). A
    row without it (shipped before it was measured, or action-only) or scored on another held-out set than the
    current one (:func:`heldout_set` of its preset) is left out of ``models``."""
    results = [r for r in results if "preset" not in r or r.get("heldout_set") == heldout_set(r["preset"])]
    pairs = np.array([(r["heldout_prediction_error"], r["protocol_tracking_error_mean"]) for r in results
                      if r.get("heldout_prediction_error") is not None and r.get("protocol_tracking_error_mean")
                      is not None], float)
    if len(pairs) < 3:
        return {"pearson_r": None, "pearson_r_ci95": None, "models": len(pairs)}

    def r_of(p):
        return float(np.corrcoef(p[:, 0], p[:, 1])[0, 1]) if p[:, 0].std() > 0 and p[:, 1].std() > 0 else np.nan

    rng = np.random.default_rng(seed)
    boot = np.array([r_of(pairs[rng.integers(0, len(pairs), len(pairs))]) for _ in range(bootstrap)])
    boot = boot[np.isfinite(boot)]
    ci = [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))] if len(boot) else None
    return {"pearson_r": r_of(pairs), "pearson_r_ci95": ci, "models": len(pairs)}


def plan(study: str, seeds: tuple[int, ...] | None = None, names: tuple[str, ...] | None = None) -> list[Row]:
    """The rows of ``study``, each at every training seed of ``seeds`` (None: at its own ``Row.seed``), rows that
    resolve to the same config once (``seeds`` of the ``seeds`` study, e.g., are its rows already). ``names``: only
    the rows of those names (``--row``), in the study's order; a name the study does not have is an error."""
    chosen = rows(study)
    if names is not None:
        unknown = [n for n in names if n not in {r.name for r in chosen}]
        if unknown or not names:
            raise ConfigError((f"--row: {unknown[0]!r} is not a row of study {study!r}" if unknown else
                               "--row: no row named") + "; its rows: " + ", ".join(repr(r.name) for r in chosen))
        chosen = [r for r in chosen if r.name in names]
    out, seen = [], set()
    for row in chosen:
        for s in (row.seed,) if seeds is None else seeds:
            r = dataclasses.replace(row, seed=int(s))
            key = (r.name, _config_key(r))
            if key not in seen:
                seen.add(key)
                out.append(r)
    return out


def _config_key(row: Row) -> str:
    return json.dumps(dataclasses.asdict(dataclasses.replace(row, name="")), sort_keys=True)


def row_hash(row: Row, preset: str, seed: int) -> str:
    """The hash of what makes a row's numbers: the preset, its resolved data, training and evaluation configs, its
    scenarios, the data seed and the training seed (not its name). A shipped row whose hash the code no longer
    produces is stale (:func:`stale_rows`)."""
    from ntp_lite import evaluate

    return config_hash({"preset": preset, "data": data_configs(row, preset), "train": train_config(row, preset),
                        "eval": for_preset(evaluate.EvalConfig, preset), "scenarios": list(row.scenarios),
                        "seed": seed, "training_seed": row.seed, **_loop_key(row, preset)})


def _loop_key(row: Row, preset: str) -> dict:
    """What ``Row.loop`` adds to a row's hash: the selection and the loop (nothing for a row without it)."""
    from ntp_lite import selection

    if not row.loop:
        return {}
    return {"select": selection.in_the_loop(preset)}


# --- rows shipped with the kit ---------------------------------------------------------------------------------
#: finished rows of the studies, one JSON object per line, with the hash, commit (and whether it had uncommitted
#: changes), machine and wall time that made them
SHIPPED_ROWS = Path(__file__).resolve().parent / "results" / "study_rows.jsonl"


def shipped_rows(path: str | Path | None = None) -> list[dict]:
    """The shipped rows (``SHIPPED_ROWS`` unless ``path``); an unreadable line is an error naming the file and line."""
    path = Path(path or SHIPPED_ROWS)
    if not path.is_file():
        return []
    out = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise ConfigError(f"{path}: line {i}: not a JSON row ({e})") from None
    return out


def stale_rows(path: str | Path | None = None) -> list[dict]:
    """The shipped rows the current code would not reproduce: their study or row is gone, or the row's config hash
    (:func:`row_hash`) at their preset, data seed and training seed differs from the one they were made with."""
    stale = []
    for r in shipped_rows(path):
        match = [x for x in rows(r["study"]) if x.name == r.get("row")] if r.get("study") in STUDIES else []
        current = (row_hash(dataclasses.replace(match[0], seed=r["training_seed"]), r["preset"], r["seed"])
                   if match else None)
        if current != r.get("config_hash"):
            stale.append({**r, "current_hash": current})
    return stale


def ship_rows(summary: dict, path: str | Path | None = None) -> Path:
    """Write a study's finished rows into the shipped file (a row with the same config hash is replaced)."""
    path = Path(path or SHIPPED_ROWS)
    new = [r for r in summary["rows"] if r.get("source") != "shipped"]
    hashes = {r["config_hash"] for r in new}
    kept = [r for r in shipped_rows(path) if r.get("config_hash") not in hashes]
    lines = [json.dumps(r, sort_keys=True, default=str) for r in kept + new]
    atomic_write_text(path, "".join(line + "\n" for line in lines))
    return path


def provenance(where: Path | None = None) -> dict:
    """The commit and whether the checkout has uncommitted changes to tracked files (both None outside a git
    checkout; the flag None also where ``git status`` fails), and the machine: what a shipped row or a kept book says
    made it. ``where``: the checkout (default: the one holding the package)."""
    import os
    import platform
    import subprocess

    def git(*args: str) -> str | None:
        try:
            r = subprocess.run(["git", *args], cwd=where or Path(__file__).parent, text=True, capture_output=True,
                               timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return r.stdout.strip() if r.returncode == 0 else None

    commit = git("rev-parse", "--short", "HEAD") or None
    status = git("status", "--porcelain", "--untracked-files=no")
    dirty = None if commit is None or status is None else bool(status)
    cpu = platform.processor() or platform.machine()
    try:  # the model name alone hides the CPU's generation, and another one trains other weights bit for bit
        info = dict(line.split(":", 1) for line in Path("/proc/cpuinfo").read_text().split("\n\n")[0].splitlines()
                    if ":" in line)
        info = {k.strip(): v.strip() for k, v in info.items()}
        cpu = (f"{info['model name']} (family {info.get('cpu family', '?')} model {info.get('model', '?')}, "
               f"{'AVX-512' if 'avx512f' in info.get('flags', '').split() else 'no AVX-512'})")
    except (OSError, KeyError, ValueError):
        pass
    return {"commit": commit, "dirty": dirty, "machine": f"{cpu}, {os.cpu_count()} cores"}


# --- running a study ---------------------------------------------------------------------------------------------
EXECUTORS = ("local", "submitit-local", "slurm")


def _map(fn, calls: list[tuple], executor: str, folder: Path, partition: str | None, timeout_min: int) -> list:
    """``[fn(*c) for c in calls]``, here (``local``) or as jobs of submitit's local or Slurm executor."""
    if executor == "local" or not calls:
        return [fn(*c) for c in calls]
    import submitit

    ex = submitit.AutoExecutor(folder=folder, cluster="local" if executor == "submitit-local" else "slurm")
    ex.update_parameters(timeout_min=timeout_min, name="ntp_lite-study",
                         **({"slurm_partition": partition} if executor == "slurm" else {}))
    return [job.result() for job in ex.map_array(fn, *map(list, zip(*calls, strict=True)))]


def run(study: str, out: str | Path, *, preset: str | None = None, seed: int = 0, jobs: int = 1,
        limit: int | None = None, seeds: tuple[int, ...] | None = None, names: tuple[str, ...] | None = None,
        executor: str = "local", partition: str | None = None, use_shipped: bool = True, train: bool = True,
        timeout_min: int = 240) -> dict:
    """Run ``study`` (or ``all``) under ``out``; writes ``out/studies/<study>.json`` and returns its rows.

    ``seeds``: the training seeds every row runs at (None: each row's own). ``names``: only those rows (not with
    ``all``; written to ``<study>.rows.json``; ``complete``: whether they are the whole study, each measured).
    ``limit``: only the first ``limit`` (row, seed) runs (a deliberate stop, to resume later). ``use_shipped``: a
    run whose config hash is among the shipped rows is taken from there, not rerun (a row shipped under another
    study's name counts: the ablations' baseline is also the scaling study's "data ×1"). ``train=False``: read the
    shipped rows only, in seconds, writing nothing; the (row, seed) runs not shipped are listed under ``missing``
    with their config hash (rows of one config, e.g. "data ×1" and "context 32", share one). ``executor``:
    ``local`` runs the rows here one after another (each stage with ``jobs`` workers); ``submitit-local`` and
    ``slurm`` submit them as jobs (``partition``: the Slurm partition), the datasets first, so that no two jobs
    build the same one; the numbers are the same either way."""
    preset = preset_name(preset)
    out = Path(out)
    if executor not in EXECUTORS:
        raise ConfigError(f"--executor: {executor!r}; expected one of {EXECUTORS}")
    if executor == "slurm" and not partition:
        raise ConfigError("--partition: the Slurm partition is needed with --executor slurm")
    if not (train or use_shipped):
        raise ConfigError("--shipped-only with --rerun: nothing would be read or run")
    if study == "all" and names is not None:
        raise ConfigError("--row: names a row of one study; run a study by name with it, not 'all'")
    if study == "all":
        return {s: run(s, out, preset=preset, seed=seed, jobs=jobs, seeds=seeds, executor=executor,
                       partition=partition, use_shipped=use_shipped, train=train, timeout_min=timeout_min)
                for s in STUDIES}
    t0 = time.perf_counter()
    todo = plan(study, seeds, names)[:limit]
    hashes = [row_hash(r, preset, seed) for r in todo]
    shipped = {r["config_hash"]: r for r in shipped_rows()} if use_shipped else {}
    runs = {h: r for h, r in zip(hashes, todo, strict=True) if h not in shipped}  # one run per distinct config
    missing = []
    if not train:  # read only: every (row, seed) not shipped is listed, none is run
        missing = [{"row": r.name, "training_seed": r.seed, "config_hash": h}
                   for h, r in zip(hashes, todo, strict=True) if h in runs]
        runs = {}
    if executor != "local" and runs:  # every distinct dataset first, each by one job (the held-out set by one more)
        need = {config_hash(data_configs(x, preset)): x for x in runs.values()}
        _map(heldout, [(preset, out, jobs)], executor, out / "studies" / "jobs", partition, timeout_min)
        _map(datasets, [(r, preset, seed, out, jobs) for r in need.values()], executor, out / "studies" / "jobs",
             partition, timeout_min)
    done = _map(run_row, [(r, preset, seed, out, jobs) for r in runs.values()], executor, out / "studies" / "jobs",
                partition, timeout_min)
    made = {h: {**res, "config_hash": h, "study": study, "preset": preset, "seed": seed, "source": "run",
                **provenance()} for h, res in zip(runs, done, strict=True)}
    # a row shipped under another study's name is this study's row here (``shipped_as`` keeps where it came from)
    results = [{**(made[h] if h in made else {**shipped[h], "source": "shipped", "shipped_as": shipped[h]["study"]}),
                "row": r.name, "study": study} for h, r in zip(hashes, todo, strict=True) if h in made or h in shipped]
    if study == "correlation":  # rows that resolve to the same model (e.g. "model medium" = baseline) count once
        seen: set[str] = set()
        results = [r for r in results if not (r["checkpoint"] in seen or seen.add(r["checkpoint"]))]
    summary = {"study": study, "preset": preset, "seed": seed, "rows": results, "by_row": by_row(results),
               "complete": len(todo) == len(plan(study, seeds)) and not missing, "missing": missing,
               "wall_s": round(time.perf_counter() - t0, 2)}
    if study == "correlation":
        summary["correlation"] = correlation(results, seed=seed)
    if not train:
        return summary
    # a run of some rows only (``names``) does not overwrite the whole study's file
    name = f"{study}.json" if names is None else f"{study}.rows.json"
    atomic_write_text(out / "studies" / name, json.dumps(summary, indent=1, default=str) + "\n")
    return summary


def by_row(results: list[dict]) -> list[dict]:
    """One entry per row name over its training seeds: the seeds, the protocol tracking error's mean, min and max,
    the falls at each seed and the means of each run's own validation error and of the common held-out error (the
    spread is what a difference is read against)."""
    groups: dict[str, list[dict]] = {}
    for r in results:
        groups.setdefault(r["row"], []).append(r)
    out = []
    for name, rs in groups.items():
        err = [r["protocol_tracking_error_mean"] for r in rs if r.get("protocol_tracking_error_mean") is not None]
        pred = [r["val_prediction_error"] for r in rs if r.get("val_prediction_error") is not None]
        held = [r["heldout_prediction_error"] for r in rs if r.get("heldout_prediction_error") is not None]
        out.append({"row": name, "training_seeds": [r["training_seed"] for r in rs],
                    "protocol_tracking_error_mean": float(np.mean(err)) if err else None,
                    "protocol_tracking_error_min": min(err) if err else None,
                    "protocol_tracking_error_max": max(err) if err else None,
                    "protocol_falls": [r.get("protocol_falls") for r in rs],
                    "protocol_episodes": rs[0].get("protocol_episodes"),
                    "val_prediction_error": float(np.mean(pred)) if pred else None,
                    "heldout_prediction_error": float(np.mean(held)) if held else None})
    return out


def table(summary: dict):
    """A study's rows as a ``pandas.DataFrame``: one line per row name, its protocol tracking error (the mean over
    its training seeds, with their min and max), the falls at each seed and the prediction error."""
    import pandas as pd

    columns = ["training_seeds", "protocol_tracking_error_mean", "protocol_tracking_error_min",
               "protocol_tracking_error_max", "protocol_falls", "protocol_episodes", "val_prediction_error",
               "heldout_prediction_error"]
    df = pd.DataFrame(by_row(summary["rows"]), columns=["row", *columns]).set_index("row")[columns]
    for col in ("command_tracking_error_mean", "command_falls"):  # a withdrawn measurement (None) is left out
        if any(col in r for r in summary["rows"]):
            vals = [[r[col] for r in summary["rows"] if r["row"] == name and r.get(col) is not None]
                    for name in df.index]
            df[col] = [np.mean(v) if v else None for v in vals]
    if summary["study"] == "ablations":
        df["paper: tracking / prediction"] = [PAPER_ABLATIONS.get(name, "") for name in df.index]
    return df


def findings(summary: dict):
    """The paper's findings (:data:`PAPER_FINDINGS`) read against a study's rows, as a ``pandas.DataFrame``.

    Rule: a row differs from its reference only where the two rows' protocol tracking errors over their training
    seeds do not overlap (the row's worst seed better than the reference's best, or its best seed worse than the
    reference's worst); otherwise the difference lies within the seed spread. A finding is *reproduced* when the
    kit's direction is the paper's (level counts as a direction: a paper "level" is reproduced by overlapping
    seeds), *within noise* when the paper found a difference and the seeds overlap, *not reproduced* when the
    kit finds the opposite or a difference the paper did not. A comparison with a row missing, or with fewer than
    three measured seeds on either side, is *not measured* (the kit's rule for a lever: it holds at three seeds or
    more). The verdict reads the protocol tracking error only (a fall adds to it); falls and the unseen commands
    are shown, not judged."""
    import pandas as pd

    entries = {e["row"]: e for e in by_row(summary["rows"])}
    measured = {name: len({(r.get("seed"), r["training_seed"]) for r in summary["rows"] if r["row"] == name
                           and r.get("protocol_tracking_error_mean") is not None}) for name in entries}
    out = []
    for study, row, ref, paper, paper_text in PAPER_FINDINGS:
        if study != summary["study"]:
            continue
        a, b = entries.get(row), entries.get(ref)
        seeds = min(measured.get(row, 0), measured.get(ref, 0))
        kit, verdict = None, "not measured"
        if seeds >= 3 and None not in (a["protocol_tracking_error_mean"], b["protocol_tracking_error_mean"]):
            kit = (1 if a["protocol_tracking_error_min"] > b["protocol_tracking_error_max"] else
                   -1 if a["protocol_tracking_error_max"] < b["protocol_tracking_error_min"] else 0)
            verdict = ("reproduced" if kit == paper else "within noise" if kit == 0 else "not reproduced")
        out.append({"row": row, "reference": ref, "paper": paper_text, "seeds": seeds,
                    "row_tracking_m": a and a["protocol_tracking_error_mean"],
                    "row_range_m": a and (a["protocol_tracking_error_min"], a["protocol_tracking_error_max"]),
                    "row_falls": a and a["protocol_falls"],
                    "reference_tracking_m": b and b["protocol_tracking_error_mean"],
                    "reference_range_m": b and (b["protocol_tracking_error_min"], b["protocol_tracking_error_max"]),
                    "reference_falls": b and b["protocol_falls"],
                    "kit": {None: None, 1: "worse", -1: "better", 0: "level (seeds overlap)"}[kit],
                    "verdict": verdict})
    return pd.DataFrame(out, columns=["row", "reference", "paper", "seeds", "row_tracking_m", "row_range_m",
                                      "row_falls", "reference_tracking_m", "reference_range_m", "reference_falls",
                                      "kit", "verdict"])


# ---------------------------------------------------------------------------------------------------------------
def add_cli_arguments(parser) -> None:
    parser.add_argument("name", choices=(*STUDIES, "all"), help="which study")
    parser.add_argument("--seeds", default=None, metavar="S,S,…",
                        help="training seeds every row runs at, e.g. 0,1,2 (default: each row's own)")
    parser.add_argument("--row", action="append", default=None, metavar="NAME", dest="rows",
                        help="run only this row of the study (repeat for more; default: every row)")
    parser.add_argument("--executor", default="local", help=f"one of {', '.join(EXECUTORS)} (default local: here)")
    parser.add_argument("--partition", default=None, help="the Slurm partition (with --executor slurm)")
    parser.add_argument("--ship", action="store_true",
                        help="write the finished rows into the package's shipped results (ntp_lite/results)")
    parser.add_argument("--rerun", action="store_true", help="rerun rows that are among the shipped results")
    parser.add_argument("--shipped-only", action="store_true",
                        help="train nothing: the shipped rows' table in seconds, the rows not shipped listed")


def parse_seeds(text: str | None) -> tuple[int, ...] | None:
    """``--seeds``: comma-separated non-negative ints, or None."""
    if text is None:
        return None
    try:
        seeds = tuple(int(v) for v in text.split(","))
    except ValueError:
        seeds = ()
    if not seeds or min(seeds) < 0:
        raise ConfigError(f"--seeds: {text!r}; expected comma-separated training seeds >= 0, e.g. 0,1,2")
    return seeds


def run_cli(args) -> dict:
    if args.shipped_only and args.ship:
        raise ConfigError("--shipped-only with --ship: reading the shipped rows ships nothing new")
    res = run(args.name, args.out, preset=args.preset, seed=args.seed, jobs=args.jobs, seeds=parse_seeds(args.seeds),
              names=None if args.rows is None else tuple(args.rows), executor=args.executor,
              partition=args.partition, use_shipped=not args.rerun, train=not args.shipped_only)
    studies = res if args.name == "all" else {args.name: res}
    if args.ship:
        for s in studies.values():
            ship_rows(s)
    return {name: {"rows": [{k: r.get(k) for k in ("row", "training_seed", "loop", "selected_step",
                                                   "protocol_tracking_error_mean", "protocol_falls",
                                                   "val_prediction_error", "heldout_prediction_error", "source")}
                            for r in s["rows"]],
                   **({"correlation": s["correlation"]} if "correlation" in s else {}),
                   "wall_s": s["wall_s"],
                   **({"missing": s["missing"]} if args.shipped_only else
                      {"results": str(Path(args.out) / "studies" / (name + (".json" if args.rows is None
                                                                             else ".rows.json")))}),
                   **({"shipped": str(SHIPPED_ROWS)} if args.ship else {})}
            for name, s in studies.items()}
