"""The main job's driver: every stage of the tiny preset end to end, with its report."""

import json
from pathlib import Path

from ntp_lite import reproduce
from ntp_lite.checkpoint import load_checkpoint


def test_tiny_reproduce_runs_every_stage(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    report = reproduce.reproduce("tiny", 0, tmp_path / "run")
    results = json.loads((tmp_path / "run" / "results.json").read_text())
    assert set(results) == {step.key for step in reproduce.plan("tiny")}
    assert results["robot"]["nu"] == 20
    assert results["teacher_rollouts"]["falls"] == 0
    assert results["train"]["steps"] > 0 and results["train"]["val_prediction_error"] > 0
    # one student, the kit's recipe: teacher data, input-action noise (the paper's recipe is a study row)
    kit = load_checkpoint(results["train"]["checkpoint"])[2]
    assert kit["train_config"]["action_input_noise"] == 0.3 and len(kit["data"]) == 1
    assert kit["train_config"]["min_lr_ratio"] == 0.0
    # the student evaluated is the one selection chose inside the loop, among the run's kept and final weights
    sel = results["select"]
    assert len(sel["candidates"]) == len(results["train"]["kept"]) + 1 >= 2
    assert sel["checkpoint"] in [c["checkpoint"] for c in sel["candidates"]]
    assert results["evaluate_student"]["policy"] == sel["checkpoint"]
    assert results["evaluate_student"]["episodes"] == results["evaluate_teacher"]["episodes"] > 0
    # the same student inside the command-feedback loop, on the same commands, labelled as such
    fb = results["evaluate_student_feedback"]
    assert fb["episodes"] == results["evaluate_student"]["episodes"] and fb["command_feedback"]["gain_yaw"] > 0
    md = (tmp_path / "run" / "results.md").read_text()
    assert "teacher tracking error" in md and "with command feedback" in md
    for sc in reproduce.SCENARIOS:  # every scenario's cells, teacher beside student
        assert f"| {sc} | " in md, sc
        assert [c["cell"] for c in results[f"scenario_{sc}_teacher"]["cells"]] == [
            c["cell"] for c in results[f"scenario_{sc}_student"]["cells"]]
    figures = sorted(Path(f).name for f in report["figures"])
    # the training curves, the protocol histogram and the protocol by commanded yaw rate
    assert figures == ["tracking_by_yaw.png", "tracking_error.png", "training.png"]
    assert all(Path(f).is_file() and Path(f).stat().st_size > 1000 for f in report["figures"])
    for f in figures:  # the report shows each
        assert f"figures/{f}" in md, f


def test_the_main_jobs_plan_is_the_recipe_the_shipped_weights_were_made_by():
    """``make reproduce`` remakes the shipped student: its training config is the one the shipped checkpoint
    records and its teacher data the generator config the checkpoint's data came from. A change to a preset, a
    default or the recipe fails here until the weights are remade (``python -m ntp_lite ship``) or the change is
    made opt-in (an added field at its default changes no hash)."""
    from ntp_lite.config import config_hash, to_dict
    from ntp_lite.policy import PRETRAINED_WEIGHTS

    _, _, meta = load_checkpoint(PRETRAINED_WEIGHTS)
    steps = {s.key: s for s in reproduce.plan("default")}
    assert to_dict(steps["train"].cfg) == meta["train_config"]
    assert [config_hash(steps["teacher_rollouts"].cfg)] == [d["generator_config_hash"] for d in meta["data"]]
