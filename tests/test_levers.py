"""The student lever rows: grouping by spec without seeds, the reliability table, and the rows the repo ships."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from ntp_lite.benchmarks.student_lever import lever_of, reliability_table

ROWS = Path(__file__).resolve().parents[1] / "docs" / "results" / "levers.jsonl"


def _row(falls, tracking, train_seed=0, data_seed=0, **spec):
    spec = {**spec, "seed": data_seed, "train": {"action_input_noise": 0.3, "seed": train_seed}}
    return {"spec": spec, "falls": falls, "episodes": 245, "tracking_error_mean": tracking,
            "speed_response_slope": 0.6}


def test_lever_of_drops_only_the_seeds():
    a = lever_of({"warmups": [0], "seed": 1, "train": {"seed": 2, "action_input_noise": 0.3}})
    b = lever_of({"train": {"action_input_noise": 0.3}, "warmups": [0]})
    assert (a[0], a[1], a[2]) == (b[0], 1, 2) and b[1:] == (0, 0)
    assert lever_of({"train": {"seed": 3}}) == ("{}", 0, 3)  # a train block of seeds only is no lever
    assert lever_of({"warmups": [0]})[0] != lever_of({"warmups": [0, 1]})[0]


def test_reliability_table_groups_seeds_and_gives_min_median_max():
    rows = [_row(5, 0.40, 0), _row(33, 0.50, 1), _row(18, 0.45, 2), _row(0, 0.52, 0, warmups=[0])]
    lines = reliability_table(rows, teacher_tracking=0.25).splitlines()
    assert len(lines) == 4  # header, rule, two levers
    base = next(line for line in lines if "0/1: 33/245" in line)
    assert "0/0: 5/245, 0.400, 1.60×" in base and "| 5 / 18 / 33 |" in base and "| 1.60 / 1.80 / 2.00 |" in base
    assert "warmups" in lines[3] and "| 0 / 0 / 0 |" in lines[3]


def test_table_flag_needs_a_teacher_tracking(tmp_path):
    rows = tmp_path / "rows.jsonl"
    rows.write_text(json.dumps(_row(1, 0.3)) + "\n")
    cmd = [sys.executable, "-m", "ntp_lite.benchmarks.student_lever", "--table", str(rows)]
    bad = subprocess.run(cmd, capture_output=True, text=True)
    assert bad.returncode == 2 and "--teacher-tracking" in bad.stderr
    ok = subprocess.run([*cmd, "--teacher-tracking", "0.25"], capture_output=True, text=True, check=True)
    assert "1.20×" in ok.stdout


@pytest.mark.skipif(not ROWS.is_file(), reason="no shipped lever rows")
def test_shipped_lever_rows_carry_their_command_commit_and_machine():
    rows = [json.loads(line) for line in ROWS.read_text().splitlines() if line.strip()]
    assert rows
    for r in rows:
        assert {"row", "command", "commit", "machine", "spec"} <= r.keys(), r.get("row")
        assert r["command"].startswith("python -m ntp_lite.benchmarks.student_lever --out ")
        assert json.loads(r["command"].split("--spec ", 1)[1].strip("'")) == r["spec"]
        if "falls" in r:
            assert 0 <= r["falls"] <= r["episodes"] and r["tracking_error_mean"] > 0
    reliability_table([r for r in rows if "falls" in r], 0.263)  # every row renders


def test_feedback_of_reads_the_loop_and_its_envelope_from_a_spec():
    from ntp_lite.benchmarks.student_lever import feedback_of
    from ntp_lite.evaluate import CommandFeedback

    assert feedback_of({"episodes": 600}) is None
    assert feedback_of({"feedback": {}}) == CommandFeedback()
    v1 = feedback_of({"feedback": {"start_s": 0, "ramp_s": 0,
                                   "envelope": {"lo": [-9, -9, -9], "hi": [9, 9, 9], "yaw_limit_fast": 9}}})
    assert (v1.start_s, v1.ramp_s, v1.envelope.lo, v1.envelope.yaw_limit_fast) == (0, 0, (-9, -9, -9), 9)
    assert v1.envelope.std == CommandFeedback().envelope.std  # the fields not given keep their defaults


def test_a_row_can_protocol_the_weights_selection_chooses_in_its_loop(tmp_path, monkeypatch):
    from ntp_lite.benchmarks import student_lever
    from ntp_lite.config import ConfigError
    from ntp_lite.evaluate import EvalConfig
    from ntp_lite.rollouts import RolloutConfig
    from ntp_lite.selection import SelectConfig
    from ntp_lite.train import TrainConfig

    for cls in (RolloutConfig, TrainConfig, EvalConfig, SelectConfig):  # the tiny preset in place of the default
        monkeypatch.setattr(cls, "default", classmethod(lambda c: c.tiny()))
    spec = {"episodes": 3, "eval_episodes": 2, "train": {"keep_checkpoints": 1}, "feedback": {},
            "select": {"episodes": 2}}
    row = student_lever.run(spec, tmp_path, jobs=1)
    sel = row["selection"]
    assert [c["step"] for c in sel["candidates"]] == [30, 60] and sel["validation_episodes"] == 2
    chosen = next(c for c in sel["candidates"] if c["step"] == sel["step"])
    assert row["checkpoint"] == chosen["checkpoint"] and row["episodes"] == 2
    with pytest.raises(ConfigError, match='spec "select": needs "train": {"keep_checkpoints": N}'):
        student_lever.run({**spec, "train": {}}, tmp_path / "bad", jobs=1)
    assert not (tmp_path / "bad").exists()
