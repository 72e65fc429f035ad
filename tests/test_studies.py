"""Tests for ntp_lite.studies: rows, caching and resume through the stages, the correlation, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ntp_lite import cli, studies
from ntp_lite.config import ConfigError


def test_study_rows_cover_the_paper():
    assert {r.name for r in studies.rows("ablations")} == {"baseline", "separate tokens", "non-aligned prediction",
                                                            "staged training", "action-only loss"}
    scaling = studies.rows("scaling")
    assert len([r for r in scaling if r.name.startswith("data")]) >= 4
    assert {r.model.get("context") for r in scaling} >= {16, 32, 48}
    assert {r.model.get("size") for r in scaling} >= {"small", "medium", "large"}
    corr = studies.rows("correlation")  # every other study's rows, each config once
    assert len(corr) >= 14 and len(corr) < sum(len(studies.rows(s)) for s in studies.STUDIES if s != "correlation")
    with pytest.raises(ConfigError, match="unknown study 'nope'"):
        studies.rows("nope")


def test_correlation_with_bootstrap():
    rows = [{"val_prediction_error": x, "protocol_tracking_error_mean": 2 * x + 1} for x in np.linspace(0, 1, 8)]
    c = studies.correlation(rows, bootstrap=200)
    assert c["pearson_r"] == pytest.approx(1.0) and c["models"] == 8 and c["pearson_r_ci95"][0] > 0.99
    rng = np.random.default_rng(0)
    noisy = [{"val_prediction_error": float(x), "protocol_tracking_error_mean": float(y)}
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
    assert [r["row"] for r in rows] == ["complete only", "complete + observation-only"]
    assert all(np.isfinite(r["protocol_tracking_error_mean"]) for r in rows)
    with pytest.raises(SystemExit):
        cli.main(["study", "everything", "--out", str(tmp_path)])
