"""Tests for ntp_lite.pipeline: one driver for the main job, the study rows and the notebooks' story data."""

from __future__ import annotations

import dataclasses

import pytest

from ntp_lite import pipeline, reproduce, studies
from ntp_lite.config import ConfigError
from ntp_lite.pipeline import Result, Step


def test_a_recipe_that_cannot_run_fails_before_any_stage(tmp_path):
    from ntp_lite.train import TrainConfig

    cfg = TrainConfig.tiny()
    with pytest.raises(ConfigError, match=r"Step.stage: 'fit' \(step 'a'\)"):
        Step("a", "fit", cfg)
    late = [Step("train", "train", cfg, {"data": [Result("teacher", "dataset")]}), Step("teacher", "rollout", None)]
    with pytest.raises(ConfigError, match=r"Step 'train': input Result\('teacher', 'dataset'\) names a step"):
        pipeline.run(late, tmp_path)
    with pytest.raises(ConfigError, match="Step.key: 'a' is used twice"):
        pipeline.run([Step("a", "robot", None), Step("a", "robot", None)], tmp_path)
    assert not any(tmp_path.iterdir())


def test_every_driver_is_a_recipe_of_steps():
    main = reproduce.plan("tiny")
    pipeline.check(main)
    assert [s.key for s in main][:3] == ["robot", "teacher_rollouts", "retarget_synthetic"]
    assert main[[s.key for s in main].index("train")].inputs["data"] == [Result("teacher_rollouts", "dataset")]
    row = dataclasses.replace(studies.rows("ablations")[0], seed=3)
    steps = studies.steps(row, "tiny")
    pipeline.check(steps)
    train = next(s for s in steps if s.stage == "train")
    assert train.seed == 3 and train.inputs["data"] == [Result(src, "dataset") for src in row.sources]
    assert [s.key for s in steps if s.stage == "evaluate"] == list(row.scenarios)


def test_a_recipe_runs_reads_earlier_results_and_reuses_them(tmp_path):
    from ntp_lite.rollouts import RolloutConfig
    from ntp_lite.train import TrainConfig

    steps = [Step("teacher", "rollout", dataclasses.replace(RolloutConfig.tiny(), episodes=2), {"progress": False}),
             Step("train", "train", TrainConfig.tiny().replace(steps=4), {"data": [Result("teacher", "dataset")],
                                                                          "progress": False}, seed=2)]
    seen = []
    first = pipeline.run(steps, tmp_path, seed=1, done=lambda key, results: seen.append((key, list(results))))
    assert seen == [("teacher", ["teacher"]), ("train", ["teacher", "train"])]
    assert first["teacher"]["dataset"].startswith(str(tmp_path)) and first["train"]["steps"] == 4
    again = pipeline.run(steps, tmp_path, seed=1)
    assert again["train"]["reused"] and again["train"]["checkpoint"] == first["train"]["checkpoint"]
    from ntp_lite.checkpoint import load_checkpoint

    assert load_checkpoint(first["train"]["checkpoint"])[2]["train_config"]["seed"] == 2  # the step's own seed
