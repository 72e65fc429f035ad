"""``python -m ntp_lite STAGE``: the JSON-last-line contract. This part: the ``robot`` stage."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import mujoco
import pytest

REPO = Path(__file__).resolve().parents[1]


def _run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ntp_lite", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=300)


def test_robot_stage_prints_json_and_writes_a_loadable_xml(tmp_path):
    out = _run_cli("robot", "--out", str(tmp_path))
    assert out.returncode == 0, out.stderr
    metrics = json.loads(out.stdout.strip().splitlines()[-1])
    assert {"nq", "nv", "nu", "mass_kg", "com_height_m", "xml"} <= metrics.keys()
    assert (metrics["nq"], metrics["nv"], metrics["nu"]) == (29, 28, 20)
    assert 46.0 <= metrics["mass_kg"] <= 48.5 and 0.90 <= metrics["com_height_m"] <= 0.97
    xml = Path(metrics["xml"])
    assert xml.is_file() and xml.is_relative_to(tmp_path)
    model = mujoco.MjModel.from_xml_path(str(xml))
    assert (model.nq, model.nv, model.nu, model.nkey) == (29, 28, 20, 1)
    assert model.body_subtreemass[0] == pytest.approx(metrics["mass_kg"], abs=1e-9)
    config = json.loads((xml.parent / "config.json").read_text())
    assert config["robot"]["variant"] == "default" and len(config["config_hash"]) == 12


def test_robot_stage_rejects_bad_options(tmp_path):
    out = _run_cli("robot", "--out", str(tmp_path), "--leg-scale", "-1")
    assert out.returncode != 0
    assert "leg_scale" in out.stderr
    assert not list(tmp_path.rglob("digit.xml"))  # nothing half-written


def test_every_pipeline_stage_has_one_run_signature(tmp_path):
    import importlib
    import inspect

    from ntp_lite.config import ConfigError, stage_dir

    for name in ("robot", "rollouts", "retarget.stage", "train", "evaluate"):
        module = importlib.import_module(f"ntp_lite.{name}")
        params = list(inspect.signature(module.run).parameters.values())
        assert [p.name for p in params[:2]] == ["cfg", "out"], module.__name__
        kinds = {p.name: p.kind for p in params}
        assert kinds["seed"] == kinds["jobs"] == inspect.Parameter.KEYWORD_ONLY, module.__name__
    # one place names folders: stage folder / name-hash of the key
    a = stage_dir(tmp_path, "rollout", "teacher", {"x": 1}, 0)
    assert a.parent == tmp_path / "datasets" and a.name.startswith("teacher-")
    assert a == stage_dir(tmp_path, "rollout", "teacher", {"x": 1}, 0) != stage_dir(tmp_path, "rollout", "teacher",
                                                                                    {"x": 1}, 1)
    with pytest.raises(ConfigError, match="unknown stage 'shipping'"):
        stage_dir(tmp_path, "shipping", "x")
