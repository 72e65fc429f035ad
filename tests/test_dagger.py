"""DAgger (opt-in): rounds of student rollouts labelled by the teacher, retraining on the aggregate, its CLI."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ntp_lite import cli, dagger
from ntp_lite.dataset import open_dataset
from ntp_lite.rollouts import RolloutConfig, rollout
from ntp_lite.train import TrainConfig, split_episodes


@pytest.fixture(scope="module")
def teacher_data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("dagger") / "teacher"
    rollout(dataclasses.replace(RolloutConfig.tiny(), episodes=3), root, seed=0, progress=False)
    return root


def test_rounds_add_student_episodes_labelled_by_the_teacher(tmp_path, teacher_data):
    cfg = TrainConfig.tiny()
    dcfg = dataclasses.replace(dagger.DaggerConfig.tiny(), rounds=2)
    result, rows = dagger.run(cfg, [teacher_data], tmp_path / "d", dcfg, seed=0)
    assert [r["round"] for r in rows] == [0, 1, 2]
    assert result.checkpoint == rows[-1]["checkpoint"]
    for r in (1, 2):
        ds = open_dataset(tmp_path / "d" / f"round{r}" / "data")
        assert len(ds) + rows[r]["student_falls"] >= 1 and rows[r]["episodes"] == dcfg.episodes
        sha = hashlib.sha256(Path(rows[r - 1]["checkpoint"]).read_bytes()).hexdigest()
        for ep in ds.episodes:  # each round rolls out the previous round's student
            assert ep.meta["origin"] == "dagger:student" and ep.meta["student_sha256"] == sha
            assert bool(np.all(ep.has_action)) and np.isfinite(ep.action).all()
    # the validation set stays the teacher's held-out episodes in every round
    base = split_episodes([open_dataset(teacher_data)], cfg)[1]
    agg = split_episodes([open_dataset(teacher_data)] + [open_dataset(tmp_path / "d" / f"round{r}" / "data")
                                                         for r in (1, 2)], cfg)[1]
    assert [e.meta["seed"] for e in agg] == [e.meta["seed"] for e in base]
    # a rerun reuses everything
    again, rows2 = dagger.run(cfg, [teacher_data], tmp_path / "d", dcfg, seed=0)
    assert again.reused and [r["checkpoint"] for r in rows2] == [r["checkpoint"] for r in rows]


def test_a_fallen_student_episode_is_kept_without_its_last_moments(tmp_path, teacher_data):
    dcfg = dagger.DaggerConfig(rounds=0, episodes=1, rollout=RolloutConfig.tiny())
    result, _ = dagger.run(TrainConfig.tiny(), [teacher_data], tmp_path / "d", dcfg, seed=0)
    maker = dagger.StudentEpisodeMaker(result.checkpoint, RolloutConfig.tiny(), trim_before_fall=0.1)
    maker(0)  # builds the env and the student

    class Limp:  # zero targets: the robot collapses
        def reset(self, n):
            pass

        def act(self, obs):
            return np.zeros((1, 20))

    maker._student = Limp()
    ep = maker(0)
    assert ep.meta["fell"] and ep.meta["origin"] == "dagger:student"
    fall_step = round(ep.meta["fall_time_s"] / 0.02)
    assert len(ep.obs) == fall_step - 5


def test_cli_dagger_rounds(tmp_path, teacher_data, capsys):
    cli.main(["train", "--preset", "tiny", "--data", str(teacher_data), "--dagger-rounds", "1", "--out",
              str(tmp_path)])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [r["round"] for r in out["dagger_rounds"]] == [0, 1]
    assert Path(out["checkpoint"]).is_file() and "/round1/train/" in out["checkpoint"]
    bad = subprocess.run([sys.executable, "-m", "ntp_lite", "train", "--preset", "tiny", "--data", str(teacher_data),
                          "--dagger-rounds", "-1", "--out", str(tmp_path / "bad")], capture_output=True, text=True)
    assert bad.returncode == 2 and "--dagger-rounds" in bad.stderr and "Traceback" not in bad.stderr
