"""The paper's studies, re-measured: ablations, scaling, action-free data, seed variance and the
prediction-vs-tracking correlation (``python -m ntp_lite study NAME``).

A study is a list of :class:`Row` (which data, which model, which training). A row runs the pipeline's own stages —
``rollouts.run`` / ``retarget.run`` for its data, ``train.run`` for its model, ``evaluate.run`` for each scenario —
and every one of them caches its output by config hash (datasets and finished trainings are reused, an evaluation
already in its folder is returned as it is). So a study killed mid-way resumes where it stopped, a rerun costs only
the cache look-ups, and two studies that share a row (every study's ``baseline``) train it once.

Rows, as in the paper (§Experiments):

* ``ablations``: concatenated vs separate tokens; aligned vs non-aligned prediction; joint vs staged training;
  state-action vs action-only loss (each against ``baseline``: concat, aligned, joint, state-action);
* ``scaling``: training trajectories (¼, ½, 1 and 2 × the preset's teacher episodes), context 16 / 32 / 48, model
  small / medium / large (paper 1M / 2M / 8M; in the tiny preset width 16 / 32 / 64);
* ``action_free``: complete (teacher) episodes only vs complete + observation-only (model-based, synthetic gait
  and DeepMimic retargeted, emulated video), on the protocol and on unseen (backward) commands;
* ``seeds``: ``baseline`` at training seeds 0, 1, 2, so every difference can be read against seed noise;
* ``correlation``: every model of the others (rows that resolve to the same model count once), tracking error vs
  held-out prediction error, Pearson r with a bootstrap 95 % CI over the models (paper: r = 0.87 over 14 models;
  the action-only model has no state prediction, hence no prediction error, as in the paper).

Not built: discretised (binned) tokens with a cross-entropy loss, which the paper names but does not try.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ntp_lite.config import ConfigError, atomic_write_text, for_preset, preset_name
from ntp_lite.motion import SOURCES as MOTION_SOURCES

DATA_SOURCES = ("teacher", "model_based", "synthetic", "deepmimic", "video")  # complete first, then obs-only


@dataclass(frozen=True)
class Row:
    """One (data, model, training) config of a study and the scenarios it is evaluated on."""

    name: str
    model: dict = field(default_factory=dict)  # ModelConfig overrides; "size": small | medium | large
    train: dict = field(default_factory=dict)  # TrainConfig overrides
    sources: tuple[str, ...] = ("teacher",)  # from DATA_SOURCES
    data_scale: float = 1.0  # teacher episodes, as a multiple of the preset's
    seed: int = 0  # training seed
    scenarios: tuple[str, ...] = ("protocol",)


BASELINE = Row("baseline")


def _rows() -> dict[str, list[Row]]:
    r = dataclasses.replace
    return {
        "ablations": [BASELINE,
                      r(BASELINE, name="separate tokens", model={"token_layout": "separate"}),
                      r(BASELINE, name="non-aligned prediction",
                        model={"token_layout": "separate", "alignment": "nonaligned"}),
                      r(BASELINE, name="staged training", train={"staged": True}),
                      r(BASELINE, name="action-only loss", model={"loss": "action_only"})],
        "scaling": [*(r(BASELINE, name=f"data ×{s:g}", data_scale=s) for s in (0.25, 0.5, 1.0, 2.0)),
                    *(r(BASELINE, name=f"context {k}", model={"context": k}) for k in (16, 32, 48)),
                    *(r(BASELINE, name=f"model {s}", model={"size": s}) for s in ("small", "medium", "large"))],
        "action_free": [r(BASELINE, name="complete only", scenarios=("protocol", "command")),
                        r(BASELINE, name="complete + observation-only", sources=DATA_SOURCES,
                          scenarios=("protocol", "command"))],
        "seeds": [r(BASELINE, name=f"baseline, seed {s}", seed=s) for s in (0, 1, 2)],
    }


STUDIES = (*_rows(), "correlation")

#: The paper's ablation tables (tracking error [m] / prediction error), beside the row that re-measures each.
#: Its aligned-vs-non-aligned table uses separate tokens, so "separate tokens" is also the aligned row.
PAPER_ABLATIONS = {"baseline": "concat 0.310 / 0.88 · joint 0.310 / 0.88 · state-action 0.305 / 0.97",
                   "separate tokens": "separate 0.299 / 0.98 · aligned 0.299 / 0.98",
                   "non-aligned prediction": "0.338 / 1.05", "staged training": "0.311 / —",
                   "action-only loss": "0.335 / —"}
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


def datasets(row: Row, preset: str, seed: int, out: Path, jobs: int = 1) -> list[str]:
    """The row's dataset folders, built by the rollout / retarget stages where missing."""
    from ntp_lite import rollouts  # the stages load torch / MuJoCo: imported when a row runs
    from ntp_lite.retarget import stage as retarget

    paths = []
    for src in row.sources:
        if src in ("teacher", "model_based"):
            cfg = rollouts.RolloutConfig.for_source(src, preset)
            base = TINY_TEACHER_EPISODES if preset == "tiny" and src == "teacher" else cfg.episodes
            # at least 2 teacher episodes: training holds whole episodes out for its prediction error
            n = max(2, int(round(base * (row.data_scale if src == "teacher" else 1.0))))
            paths.append(rollouts.run(dataclasses.replace(cfg, episodes=n), out, seed=seed, jobs=jobs,
                                      progress=False)["dataset"])
        elif src in MOTION_SOURCES:  # any registered motion source, retargeted
            cfg = dataclasses.replace(for_preset(retarget.RetargetRunConfig, preset), source=src)
            paths.append(retarget.run(cfg, out, seed=seed, jobs=jobs)["dataset"])
        else:
            raise ConfigError(f"Row.sources: unknown source {src!r}; expected 'teacher', 'model_based' or one of "
                              f"{tuple(MOTION_SOURCES)}")
    return paths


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
    return cfg.replace(model=mcfg.replace(**model), **row.train)


def run_row(row: Row, preset: str, seed: int, out: Path, jobs: int = 1) -> dict:
    """Data -> training -> evaluation of one row; every step cached by its stage."""
    from ntp_lite import evaluate, train

    t0 = time.perf_counter()
    data = datasets(row, preset, seed, out, jobs)
    tr = train.run(train_config(row, preset), out, seed=row.seed, data=data, progress=False)
    ecfg = for_preset(evaluate.EvalConfig, preset)
    evals = {sc: evaluate.run(ecfg, out, seed=seed, jobs=jobs, policy=tr["checkpoint"], scenario=sc)
             for sc in row.scenarios}
    return {"row": row.name, "model": row.model, "train": row.train, "sources": list(row.sources),
            "data_scale": row.data_scale, "training_seed": row.seed, "checkpoint": tr["checkpoint"],
            "n_params": tr["n_params"], "val_prediction_error": tr["val_prediction_error"],
            "trained": not tr.get("reused", False),
            **{f"{sc}_{k}": evals[sc].get(k) for sc in row.scenarios
               for k in ("tracking_error_mean", "tracking_error_ci95", "fall_rate", "falls", "episodes")},
            "evaluated": [sc for sc, m in evals.items() if not m.get("reused", False)],
            "wall_s": round(time.perf_counter() - t0, 2)}


def correlation(results: list[dict], *, bootstrap: int = 2000, seed: int = 0) -> dict:
    """Pearson r between held-out prediction error and protocol tracking error over the rows, with a bootstrap
    95 % CI (resampling models)."""
    pairs = np.array([(r["val_prediction_error"], r["protocol_tracking_error_mean"]) for r in results
                      if r.get("val_prediction_error") is not None and r.get("protocol_tracking_error_mean")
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


def run(study: str, out: str | Path, *, preset: str | None = None, seed: int = 0, jobs: int = 1,
        limit: int | None = None) -> dict:
    """Run ``study`` (or ``all``) under ``out``; writes ``out/studies/<study>.json`` and returns its rows.
    ``limit``: only the first ``limit`` rows (a deliberate stop, to resume later)."""
    preset = preset_name(preset)
    out = Path(out)
    if study == "all":
        return {s: run(s, out, preset=preset, seed=seed, jobs=jobs) for s in STUDIES}
    t0 = time.perf_counter()
    todo = rows(study)[:limit]
    results = [run_row(row, preset, seed, out, jobs) for row in todo]
    if study == "correlation":  # rows that resolve to the same model (e.g. "model medium" = baseline) count once
        seen: set[str] = set()
        results = [r for r in results if not (r["checkpoint"] in seen or seen.add(r["checkpoint"]))]
    summary = {"study": study, "preset": preset, "seed": seed, "rows": results,
               "complete": len(todo) == len(rows(study)), "wall_s": round(time.perf_counter() - t0, 2)}
    if study == "correlation":
        summary["correlation"] = correlation(results, seed=seed)
    atomic_write_text(out / "studies" / f"{study}.json", json.dumps(summary, indent=1, default=str) + "\n")
    return summary


def table(summary: dict):
    """A study's rows as a ``pandas.DataFrame`` (protocol error, CI, falls, prediction error)."""
    import pandas as pd

    cols = ["row", "protocol_tracking_error_mean", "protocol_tracking_error_ci95", "protocol_falls",
            "protocol_episodes", "val_prediction_error", "n_params"]
    extra = [c for c in ("command_tracking_error_mean", "command_falls") if any(c in r for r in summary["rows"])]
    df = pd.DataFrame(summary["rows"])[cols + extra].set_index("row")
    if summary["study"] == "ablations":
        df["paper: tracking / prediction"] = [PAPER_ABLATIONS.get(name, "") for name in df.index]
    return df


# ---------------------------------------------------------------------------------------------------------------
def add_cli_arguments(parser) -> None:
    parser.add_argument("name", choices=(*STUDIES, "all"), help="which study")
    parser.add_argument("--jobs", type=int, default=1, help="parallel processes for data and evaluation")


def run_cli(args) -> dict:
    res = run(args.name, args.out, preset=args.preset, seed=args.seed, jobs=args.jobs)
    studies = res if args.name == "all" else {args.name: res}
    return {name: {"rows": [{k: r[k] for k in ("row", "protocol_tracking_error_mean", "protocol_falls",
                                               "val_prediction_error")} for r in s["rows"]],
                   **({"correlation": s["correlation"]} if "correlation" in s else {}),
                   "wall_s": s["wall_s"], "results": str(Path(args.out) / "studies" / f"{name}.json")}
            for name, s in studies.items()}
