"""Closed-loop checkpoint selection: the candidates of a run, validation commands of their own, the choice, errors."""

from __future__ import annotations

import dataclasses
import importlib
import json
from pathlib import Path

import numpy as np
import pytest

from ntp_lite import cli, selection
from ntp_lite.checkpoint import CheckpointError
from ntp_lite.config import ConfigError
from ntp_lite.rollouts import RolloutConfig, rollout
from ntp_lite.train import TrainConfig, train

evaluate = importlib.import_module("ntp_lite.evaluate")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("select")
    rollout(dataclasses.replace(RolloutConfig.tiny(), episodes=3), tmp / "teacher", seed=0, progress=False)
    cfg = TrainConfig.tiny().replace(keep_checkpoints=1)  # 60 steps, checkpoints every 30: step 30 is kept
    return Path(train(cfg, [tmp / "teacher"], tmp / "run", progress=False).workdir)


def test_candidates_of_a_run_folder_are_its_kept_weights_then_its_final_ones(run_dir, tmp_path):
    assert selection.candidates([run_dir]) == [run_dir / "model_step30.safetensors", run_dir / "model.safetensors"]
    assert selection.candidates([run_dir / "model.safetensors"]) == [run_dir / "model.safetensors"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="without model.safetensors"):
        selection.candidates([tmp_path / "empty"])
    with pytest.raises(ConfigError, match="does not exist"):
        selection.candidates([tmp_path / "missing.safetensors"])


def test_selection_evaluates_each_candidate_on_validation_commands_and_keeps_the_best(run_dir, tmp_path):
    cfg = selection.SelectConfig.tiny()
    r = selection.run(cfg, tmp_path / "out", seed=0, checkpoints=[run_dir])
    assert [c["step"] for c in r["candidates"]] == [30, 60]
    for c in r["candidates"]:  # each number is that checkpoint's evaluation on the validation commands
        m = evaluate.run(cfg.validation(), tmp_path / "out", seed=selection.VALIDATION_SEED, policy=c["checkpoint"])
        assert m["reused"] and m["tracking_error_mean"] == c["tracking_error_mean"] and m["episodes"] == 2
    best = min(r["candidates"], key=lambda c: c["tracking_error_mean"])
    assert r["checkpoint"] == best["checkpoint"] and r["validation_tracking_error"] == best["tracking_error_mean"]
    assert json.loads(Path(r["selection"]).read_text())["checkpoint"] == r["checkpoint"]
    # validation commands are not the protocol's
    v, p = (evaluate.sample_commands(cfg.validation(), s) for s in (selection.VALIDATION_SEED, 0))
    assert not np.isin(v[:, [0, 2]], p[:, [0, 2]]).any()


def test_the_best_tracker_within_the_fall_limit_wins_else_the_fewest_falls(run_dir, tmp_path, monkeypatch):
    numbers = {}  # file name -> (tracking error, falls) out of 100 episodes

    def fake_run(cfg, out, *, seed, jobs, policy, feedback):
        assert feedback is None  # alone unless the config asks for the loop
        err, falls = numbers[Path(policy).name]
        return {"tracking_error_mean": err, "tracking_error_ci95": [0, 1], "falls": falls, "episodes": 100}

    monkeypatch.setattr(evaluate, "run", fake_run)

    def chosen(kept, final):
        numbers.update({"model_step30.safetensors": kept, "model.safetensors": final})
        return selection.select([run_dir], out=tmp_path)["step"]

    assert chosen((0.3, 0), (0.5, 0)) == 30  # both within 2 %: the lower tracking error
    assert chosen((0.5, 2), (0.5, 0)) == 60  # a tie: the later step
    assert chosen((0.64, 0), (0.41, 10)) == 30  # falls beyond the limit lose to a worse tracker that does not fall
    assert chosen((0.3, 9), (0.9, 5)) == 60  # none within the limit: the fewest falls
    assert chosen((0.3, 5), (0.9, 5)) == 30


def test_selection_inside_the_command_feedback_loop(run_dir, tmp_path):
    from ntp_lite.config import config_hash, to_dict

    alone = selection.SelectConfig.tiny()
    looped = dataclasses.replace(alone, feedback=evaluate.CommandFeedback())
    assert "feedback" not in to_dict(alone) and config_hash(looped) != config_hash(alone)  # old hashes stay valid
    r = selection.run(looped, tmp_path / "out", seed=0, checkpoints=[run_dir])
    for c in r["candidates"]:  # each number is that checkpoint's evaluation inside the loop
        m = evaluate.run(looped.validation(), tmp_path / "out", seed=selection.VALIDATION_SEED, policy=c["checkpoint"],
                         feedback=looped.feedback)
        assert m["reused"] and m["tracking_error_mean"] == c["tracking_error_mean"]
        assert m["command_feedback"] == to_dict(looped.feedback)
    args = cli.build_parser().parse_args(["select", "--checkpoints", str(run_dir), "--command-feedback"])
    assert selection.config_from_args(args).feedback == evaluate.CommandFeedback()
    with pytest.raises(ConfigError, match="SelectConfig.feedback: expected a CommandFeedback or None"):
        dataclasses.replace(alone, feedback={"gain_yaw": 1.0})


def test_bad_input_names_the_flag_or_the_file(run_dir, tmp_path):
    with pytest.raises(ConfigError, match="--episodes"):
        cli.main(["select", "--checkpoints", str(run_dir), "--episodes", "0", "--out", str(tmp_path)])
    (tmp_path / "junk.safetensors").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.safetensors"):
        selection.select([tmp_path / "junk.safetensors"], out=tmp_path)
