"""Tests for ntp_lite.studies: rows, caching and resume through the stages, the correlation, the CLI."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from ntp_lite import cli, studies
from ntp_lite.config import ConfigError


def test_study_rows_cover_the_paper():
    assert {r.name for r in studies.rows("ablations")} == {"baseline", "separate tokens", "non-aligned prediction",
                                                            "staged training", "action-only loss",
                                                            "binned predictions"}
    scaling = studies.rows("scaling")
    assert len([r for r in scaling if r.name.startswith("data")]) >= 4
    assert {r.model.get("context") for r in scaling} >= {16, 32, 48}
    assert {r.model.get("size") for r in scaling} >= {"small", "medium", "large"}
    corr = studies.rows("correlation")  # every other study's rows, each config once
    assert len(corr) >= 14 and len(corr) < sum(len(studies.rows(s)) for s in studies.STUDIES if s != "correlation")
    with pytest.raises(ConfigError, match="unknown study 'nope'"):
        studies.rows("nope")


def test_a_row_changes_a_sources_data_config_in_the_override_dialect():
    import dataclasses

    base = dataclasses.replace(studies.BASELINE, sources=("teacher", "model_based"))
    row = dataclasses.replace(base, data={"model_based": {"randomize": False, "teacher.hurry_after_steps": 4}})
    (_, t0), (_, m0) = studies.data_configs(base, "default")
    (_, t1), (_, m1) = studies.data_configs(row, "default")
    assert t1 == t0 and m0.randomize and not m1.randomize and m1.teacher.hurry_after_steps == 4
    assert m1.teacher.integrator_step_limit == m0.teacher.integrator_step_limit  # only what was named
    assert studies.row_hash(row, "default", 0) != studies.row_hash(base, "default", 0)
    with pytest.raises(ConfigError, match=r"Row.data: \['video'\] changes a source the row does not use"):
        studies.data_configs(dataclasses.replace(base, data={"video": {"clips": 2}}), "default")
    with pytest.raises(ConfigError, match=r"Row.data\['model_based'\]: RolloutConfig.randomise: no such field"):
        studies.data_configs(dataclasses.replace(base, data={"model_based": {"randomise": False}}), "default")
    for bad in (3, {"source": "teacher"}):
        with pytest.raises(ConfigError, match=r"Row.data\['model_based'\]: expected a dict"):
            studies.data_configs(dataclasses.replace(base, data={"model_based": bad}), "default")


def test_correlation_with_bootstrap():
    rows = [{"heldout_prediction_error": x, "protocol_tracking_error_mean": 2 * x + 1} for x in np.linspace(0, 1, 8)]
    c = studies.correlation(rows, bootstrap=200)
    assert c["pearson_r"] == pytest.approx(1.0) and c["models"] == 8 and c["pearson_r_ci95"][0] > 0.99
    rng = np.random.default_rng(0)
    noisy = [{"heldout_prediction_error": float(x), "protocol_tracking_error_mean": float(y)}
             for x, y in rng.normal(size=(30, 2))]
    c = studies.correlation(noisy, bootstrap=500)
    assert abs(c["pearson_r"]) < 0.5 and c["pearson_r_ci95"][0] < c["pearson_r"] < c["pearson_r_ci95"][1]
    assert studies.correlation(rows[:2])["pearson_r"] is None  # too few models


def test_a_stopped_study_resumes_and_a_rerun_redoes_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv("NTP_LITE_TINY", "1")
    first = studies.run("seeds", tmp_path, limit=1)  # a deliberate stop after one row
    assert not first["complete"] and [r["trained"] for r in first["rows"]] == [True]
    full = studies.run("seeds", tmp_path)
    assert full["complete"] and [r["trained"] for r in full["rows"]] == [False, True, True]  # only the missing rows
    assert full["rows"][0]["evaluated"] == [] and full["rows"][1]["evaluated"] == ["protocol"]
    again = studies.run("seeds", tmp_path)
    assert not any(r["trained"] or r["evaluated"] for r in again["rows"])
    assert [r["protocol_tracking_error_mean"] for r in again["rows"]] == [
        r["protocol_tracking_error_mean"] for r in full["rows"]]
    saved = json.loads((tmp_path / "studies" / "seeds.json").read_text())
    assert len(saved["rows"]) == 3 and len({r["checkpoint"] for r in saved["rows"]}) == 3  # three seeds, 3 models
    assert list(studies.table(saved).index) == [r.name for r in studies.rows("seeds")]


def test_study_cli(tmp_path, capsys):
    assert cli.main(["study", "action_free", "--preset", "tiny", "--out", str(tmp_path)]) == 0
    m = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rows = m["action_free"]["rows"]
    assert [r["row"] for r in rows] == ["complete only", "complete + observation-only",
                                        "complete + observation-only, staged",
                                        "complete + observation-only, labelled windows matched",
                                        "complete + observation-only, their windows out of the loss",
                                        "complete + observation-only, their statistics only",
                                        "the paper's recipe (complete + observation-only)"]
    assert [r["loop"] for r in rows] == [True, True, True, True, True, True, False]  # the paper's alone
    assert rows[0]["selected_step"] is not None and rows[6]["selected_step"] is None
    saved = json.loads((tmp_path / "studies" / "action_free.json").read_text())["rows"]  # every field run_row gives
    assert saved[3]["steps_scale"] == 6750 / 4000 and "steps_scale" not in saved[1]
    assert saved[4]["train"]["observation_only_weight"] == 0 and "observation_only_weight" not in saved[3]["train"]
    assert rows[4]["val_prediction_error"] != rows[3]["val_prediction_error"]  # the weight trains another model
    assert saved[5]["train"]["observation_only_use"] == "statistics" and "steps_scale" not in saved[5]
    assert rows[5]["val_prediction_error"] != rows[0]["val_prediction_error"]  # their statistics: another model
    assert rows[2]["val_prediction_error"] != rows[1]["val_prediction_error"]  # the staged row is its own model
    assert studies.rows("action_free")[2].train["staged"] and not studies.rows("action_free")[1].train.get("staged")
    assert all(np.isfinite(r["protocol_tracking_error_mean"]) for r in rows)
    with pytest.raises(SystemExit):
        cli.main(["study", "everything", "--out", str(tmp_path)])


def test_plan_runs_every_row_at_every_seed_once():
    ablations = studies.plan("ablations", (0, 1, 2))
    assert len(ablations) == 3 * len(studies.rows("ablations"))
    assert [r.seed for r in ablations[:3]] == [0, 1, 2] and len({(r.name, r.seed) for r in ablations}) == 18
    assert [r.seed for r in studies.plan("seeds")] == [0, 1, 2]  # None: each row at its own seed
    a, b = studies.plan("ablations", (0, 1))[:2]
    assert studies.row_hash(a, "tiny", 0) != studies.row_hash(b, "tiny", 0)  # the training seed is in the hash
    assert studies.row_hash(a, "tiny", 0) != studies.row_hash(a, "tiny", 1)  # and the data seed
    assert studies.row_hash(a, "tiny", 0) == studies.row_hash(studies.plan("scaling", (0,))[2], "tiny", 0)  # ×1


def test_study_rows_run_the_same_by_submitit_and_resume_from_shipped_rows(tmp_path, monkeypatch):
    monkeypatch.setenv("NTP_LITE_TINY", "1")
    monkeypatch.setattr(studies, "SHIPPED_ROWS", tmp_path / "shipped.jsonl")
    here = studies.run("seeds", tmp_path / "here", limit=2)
    jobs = studies.run("seeds", tmp_path / "jobs", limit=2, executor="submitit-local", use_shipped=False)
    keys = ("row", "training_seed", "protocol_tracking_error_mean", "protocol_falls", "val_prediction_error")
    assert [[r[k] for k in keys] for r in here["rows"]] == [[r[k] for k in keys] for r in jobs["rows"]]
    assert all(r["trained"] for r in jobs["rows"]) and list((tmp_path / "jobs" / "studies" / "jobs").iterdir())
    studies.ship_rows(here)
    shipped = studies.shipped_rows()
    assert len(shipped) == 2 and all(r["config_hash"] and "machine" in r and "commit" in r for r in shipped)
    again = studies.run("seeds", tmp_path / "elsewhere", limit=2)  # a fresh folder: the shipped rows stand
    assert [r["source"] for r in again["rows"]] == ["shipped", "shipped"]
    assert [r["protocol_tracking_error_mean"] for r in again["rows"]] == [
        r["protocol_tracking_error_mean"] for r in here["rows"]]
    assert not (tmp_path / "elsewhere" / "train").exists()  # nothing was trained
    assert studies.stale_rows() == []
    lines = (tmp_path / "shipped.jsonl").read_text().splitlines()
    (tmp_path / "shipped.jsonl").write_text("\n".join([lines[0].replace('"seed": 0', '"seed": 5'), lines[1]]) + "\n")
    assert [r["row"] for r in studies.stale_rows()] == ["baseline, seed 0"]  # its hash is no longer the code's


def test_every_shipped_study_row_is_one_the_code_still_produces():
    stale = studies.stale_rows()
    assert not stale, [(r["study"], r["row"], r["config_hash"], r["current_hash"]) for r in stale]


def test_study_cli_rejects_bad_seeds_and_executors(tmp_path, capsys):
    for argv, flag in ((["--seeds", "0,x"], "--seeds"), (["--seeds", "-1"], "--seeds"),
                       (["--executor", "ray"], "--executor"), (["--executor", "slurm"], "--partition"),
                       (["--row", "baseline, seed 7"], "--row"), (["--shipped-only", "--rerun"], "--rerun"),
                       (["--shipped-only", "--ship"], "--ship")):
        assert cli.console(["study", "seeds", "--preset", "tiny", "--out", str(tmp_path), *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and flag in err[0], err
    assert not any(tmp_path.iterdir())
    assert cli.console(["study", "all", "--row", "baseline", "--preset", "tiny", "--out", str(tmp_path)]) == 2
    assert "--row" in capsys.readouterr().err and not any(tmp_path.iterdir())


def test_a_study_runs_only_the_rows_named(tmp_path, monkeypatch):
    monkeypatch.setenv("NTP_LITE_TINY", "1")
    part = studies.run("seeds", tmp_path, names=("baseline, seed 2", "baseline, seed 0"))
    assert [r["row"] for r in part["rows"]] == ["baseline, seed 0", "baseline, seed 2"]  # the study's order
    assert not part["complete"] and all(r["trained"] for r in part["rows"])
    assert (tmp_path / "studies" / "seeds.rows.json").is_file() and not (tmp_path / "studies" / "seeds.json").exists()
    full = studies.run("seeds", tmp_path)
    assert full["complete"] and [r["trained"] for r in full["rows"]] == [False, True, False]


def test_the_table_leaves_a_withdrawn_measurement_out_of_a_rows_mean():
    """A shipped row whose command cells were withdrawn (None) does not enter the mean over its seeds; a row with
    only withdrawn cells shows none."""
    base = {"protocol_tracking_error_mean": 0.3, "protocol_falls": 0, "protocol_episodes": 245,
            "val_prediction_error": 0.1}
    rows = [{**base, "row": "a", "training_seed": 0, "command_falls": 4, "command_tracking_error_mean": 0.5},
            {**base, "row": "a", "training_seed": 1, "command_falls": None, "command_tracking_error_mean": None},
            {**base, "row": "b", "training_seed": 0, "command_falls": None, "command_tracking_error_mean": None}]
    df = studies.table({"study": "action_free", "rows": rows})
    assert df.loc["a", "command_falls"] == 4 and df.loc["a", "command_tracking_error_mean"] == 0.5
    assert df.loc["b", "command_falls"] is None or np.isnan(df.loc["b", "command_falls"])


def test_every_paper_finding_and_number_names_rows_of_its_study():
    for study, row, ref, direction, _ in studies.PAPER_FINDINGS:
        names = {r.name for r in studies.rows(study)}
        assert {row, ref} <= names and direction in (-1, 0, 1), (study, row, ref)
    ablations = {r.name for r in studies.rows("ablations")}
    assert set(studies.PAPER_TRACKING) <= ablations and set(studies.PAPER_ABLATIONS) <= ablations


def test_a_finding_counts_only_where_the_seeds_do_not_overlap():
    def row(name, seed, err):
        return {"row": name, "training_seed": seed, "protocol_tracking_error_mean": err, "protocol_falls": 0,
                "protocol_episodes": 245, "val_prediction_error": 0.1}

    base = [row("baseline", s, e) for s, e in enumerate((0.25, 0.27, 0.29))]
    worse = [row("action-only loss", s, e) for s, e in enumerate((0.30, 0.33, 0.31))]  # every seed above baseline's
    overlapping = [row("separate tokens", s, e) for s, e in enumerate((0.24, 0.30, 0.26))]
    two_seeds = [row("non-aligned prediction", 0, 0.5), row("non-aligned prediction", 1, 0.6)]
    f = studies.findings({"study": "ablations", "rows": base + worse + overlapping + two_seeds}).set_index("row")
    assert f.loc["action-only loss", "verdict"] == "reproduced" and f.loc["action-only loss", "kit"] == "worse"
    assert f.loc["separate tokens", "verdict"] == "reproduced"  # the paper found them level, and so do the seeds
    assert f.loc["non-aligned prediction", "verdict"] == "not measured"  # a lever counts at three seeds or more
    better = [row("action-only loss", s, e) for s, e in enumerate((0.20, 0.21, 0.22))]
    f = studies.findings({"study": "ablations", "rows": base + better}).set_index("row")
    assert f.loc["action-only loss", "verdict"] == "not reproduced" and f.loc["action-only loss", "kit"] == "better"
    repeated = [row("action-only loss", 0, e) for e in (0.30, 0.33, 0.31)]  # three runs of one seed
    assert studies.findings({"study": "ablations", "rows": base + repeated}).set_index("row").loc[
        "action-only loss", "verdict"] == "not measured"
    unmeasured = base[:1] + [{**r, "protocol_tracking_error_mean": None} for r in base[1:]]
    assert studies.findings({"study": "ablations", "rows": unmeasured + worse}).set_index("row").loc[
        "action-only loss", "verdict"] == "not measured"
    assert studies.findings({"study": "seeds", "rows": base}).empty  # no finding of the paper's in it
    bigger = [row("model large", s, e) for s, e in enumerate((0.20, 0.21, 0.22))]
    smaller = [row("model small", s, e) for s, e in enumerate((0.25, 0.27, 0.29))]
    f = studies.findings({"study": "scaling", "rows": base + bigger + smaller}).set_index("row")
    assert f.loc["model large", "verdict"] == "reproduced" and f.loc["model large", "kit"] == "better"
    assert f.loc["data ×2", "verdict"] == f.loc["context 48", "verdict"] == "not measured"  # rows not run
    close = [row("action-only loss", s, e) for s, e in enumerate((0.28, 0.33, 0.31))]  # overlaps baseline's 0.29
    assert studies.findings({"study": "ablations", "rows": base + close}).set_index("row").loc[
        "action-only loss", "verdict"] == "within noise"


def test_every_row_is_scored_on_the_same_heldout_episodes(tmp_path, monkeypatch):
    """The correlation's prediction error: each model (the weights it tracks with) on one set of teacher episodes no
    row trained on, whatever the training seed held out for its own validation; a row scored on another set, or on
    none, is left out of the correlation."""
    from ntp_lite import pipeline
    from ntp_lite.analysis import heldout_error

    monkeypatch.setenv("NTP_LITE_TINY", "1")
    rows = studies.run("seeds", tmp_path, limit=2)["rows"]
    held = pipeline.run([studies.heldout_step("tiny")], tmp_path, seed=123)["heldout"]  # its own seed, not the run's
    folder = held["dataset"]
    again = [heldout_error(r["checkpoint"], folder, studies.HELDOUT_WINDOWS)["heldout_prediction_error"]
             for r in rows]
    assert again == [r["heldout_prediction_error"] for r in rows] and all(np.isfinite(again))
    assert again[0] != again[1]  # two models, one set of episodes
    assert len(list((tmp_path / "datasets").glob("teacher-*"))) == 2  # the training data and the held-out episodes
    assert {r["heldout_set"] for r in rows} == {studies.heldout_set("tiny")}
    pts = [{**r, "protocol_tracking_error_mean": float(x)} for r in rows for x in (0.1, 0.2)]
    assert studies.correlation(pts)["models"] == 4
    other = [{**pts[0], "heldout_set": "elsewhere"}, {**pts[1], "heldout_prediction_error": None}, *pts[2:]]
    assert studies.correlation(other)["models"] == 2


def test_a_rows_training_stopped_mid_way_goes_on_to_the_same_weights(tmp_path, monkeypatch):
    from safetensors.torch import load_file

    from ntp_lite import pipeline, train

    monkeypatch.setenv("NTP_LITE_TINY", "1")
    row = studies.rows("seeds")[0]
    step = {s.key: s for s in studies.steps(row, "tiny")}
    data = pipeline.run([step["teacher"]], tmp_path, seed=0)["teacher"]["dataset"]
    cfg = step["train"].cfg
    half = train.run(cfg, tmp_path, seed=row.seed, data=[data], stop_after=cfg.steps // 2, progress=False)
    assert not half.get("complete")
    started = []
    load = train.load_train_state
    monkeypatch.setattr(train, "load_train_state", lambda *a: started.append(load(*a)) or started[-1])
    went_on = studies.run_row(row, "tiny", 0, tmp_path)
    assert started == [cfg.steps // 2]  # it went on from the stop, not from step 0
    fresh = studies.run_row(row, "tiny", 0, tmp_path / "fresh")
    assert started[-1] == 0
    a, b = load_file(went_on["checkpoint"]), load_file(fresh["checkpoint"])
    assert a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a)
    assert went_on["protocol_tracking_error_mean"] == fresh["protocol_tracking_error_mean"]


def test_the_cost_benchmark_times_every_row_whose_model_or_batch_differs_from_the_baseline():
    from ntp_lite.benchmarks.study_cost import timed_configs

    timed, same = timed_configs("default")
    assert list(timed)[0] == "baseline"
    assert {"separate tokens", "non-aligned prediction", "binned predictions", "context 16", "context 48",
            "model small", "model large"} <= set(timed)
    # rows that resolve to the baseline's model and batch train at its speed by construction, listed, not timed
    assert {"scaling: data ×2", "scaling: context 32", "scaling: model medium", "ablations: staged training",
            "action_free: complete + observation-only"} <= set(same)
    # a row that trains for more steps says how many times the baseline's training it takes
    assert ("action_free: complete + observation-only, labelled windows matched (6750 steps: 1.69× the baseline's)"
            in same)
    assert not {"context 32", "model medium", "data ×2"} & set(timed)


def test_a_study_read_from_the_shipped_rows_finds_a_row_by_hash_under_any_study_and_trains_nothing(
        tmp_path, monkeypatch):
    base = dataclasses.replace(studies.BASELINE, seed=1)
    path = tmp_path / "rows.jsonl"
    path.write_text(json.dumps({"study": "ablations", "row": "baseline", "training_seed": 1, "preset": "tiny",
                                "config_hash": studies.row_hash(base, "tiny", 0), "checkpoint": "x",
                                "heldout_prediction_error": 0.09, "heldout_set": studies.heldout_set("tiny"),
                                "protocol_tracking_error_mean": 0.25}) + "\n")
    monkeypatch.setattr(studies, "SHIPPED_ROWS", path)
    monkeypatch.setattr(studies, "run_row", lambda *a: pytest.fail("trained a row"))
    s = studies.run("scaling", tmp_path / "out", preset="tiny", seeds=(0, 1), train=False)
    found = [(r["row"], r["training_seed"], r["source"]) for r in s["rows"]]
    assert ("data ×1", 1, "shipped") in found and {seed for _, seed, _ in found} == {1}
    assert all(r["protocol_tracking_error_mean"] == 0.25 for r in s["rows"])  # the baseline's, whatever the name
    assert ("data ×1", 0) in {(m["row"], m["training_seed"]) for m in s["missing"]} and not s["complete"]
    assert len(s["missing"]) + len(found) == len(studies.plan("scaling", (0, 1)))
    every = studies.run("all", tmp_path / "out", preset="tiny", seeds=(0, 1), train=False)
    assert set(every) == set(studies.STUDIES)
    assert [(r["row"], r["study"], r["shipped_as"]) for r in every["ablations"]["rows"]] == [
        ("baseline", "ablations", "ablations")]
    assert every["correlation"]["correlation"]["models"] == 1
    assert not (tmp_path / "out").exists()  # reading writes nothing
    with pytest.raises(ConfigError, match="--shipped-only with --rerun"):
        studies.run("scaling", tmp_path / "out", preset="tiny", train=False, use_shipped=False)


def test_steps_scale_scales_the_presets_steps_to_whole_checkpoint_intervals():
    base = studies.BASELINE
    scaled = dataclasses.replace(base, steps_scale=6750 / 4000)
    assert studies.train_config(scaled, "default").steps == 6750  # the preset's 4,000 × 1.6875
    tiny = studies.train_config(scaled, "tiny")
    assert tiny.steps % tiny.ckpt_interval == 0 and tiny.steps >= studies.train_config(base, "tiny").steps * 1.6875
    # the same training as the steps written out: the same row hash (the name is not in it)
    explicit = dataclasses.replace(base, name="other", train={**base.train, "steps": 6750})
    assert studies.row_hash(scaled, "default", 0) == studies.row_hash(explicit, "default", 0)
    assert studies.train_config(dataclasses.replace(base, steps_scale=1.1), "default").steps == 4500  # 17.6 -> 18
    for bad in (0.0, float("inf"), float("nan")):
        with pytest.raises(ConfigError, match="steps_scale"):
            studies.train_config(dataclasses.replace(base, steps_scale=bad), "default")
