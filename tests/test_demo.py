"""The one-minute demo: teacher and shipped student on one command, a GIF and the protocol's metric per episode."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ntp_lite import cli
from ntp_lite.demo import demo
from ntp_lite.evaluate import EvalConfig, clip, command_cases, run_cases, teacher_factory
from ntp_lite.sim import EnvConfig

COMMAND = (0.4, 0.0, 0.3)


def test_clip_tracking_error_is_the_protocol_metric_of_that_episode():
    """The clip's tracking error equals the evaluation's for the same command from the same unperturbed start."""
    cfg = dataclasses.replace(EvalConfig.tiny(), seconds=1.5, start_jitter=0.0)
    res = run_cases(teacher_factory, command_cases(cfg, 0, COMMAND), cfg)
    _, what = clip(teacher_factory, COMMAND, seconds=1.5, env_cfg=EnvConfig(render_width=32, render_height=24),
                   every=25)
    assert not what["fell"] and not res.fell[0]
    assert what["tracking_error"] == pytest.approx(float(res.errors[0]), rel=1e-9)
    assert what["tracking_error"] > 0


def test_demo_writes_the_gif_and_both_policies_numbers(tmp_path):
    out = demo(tmp_path / "d" / "walk.gif", COMMAND, seconds=0.4, fps=10, width=48, height=32)
    gif = tmp_path / "d" / "walk.gif"
    assert out["video"] == str(gif) and gif.read_bytes()[:3] == b"GIF"
    for who in ("teacher", "student"):
        assert np.isfinite(out[who]["tracking_error"]) and out[who]["fell"] in (True, False)
    assert out["command"] == list(COMMAND)


@pytest.mark.parametrize("flag, value", [("--seconds", "0"), ("--fps", "100"), ("--command", "0.5,0"),
                                         ("--policy", "no/such.safetensors")])
def test_demo_bad_flags_are_one_line_and_write_nothing(tmp_path, capsys, flag, value):
    assert cli.console(["demo", "--out", str(tmp_path), f"{flag}={value}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flag in err[0]
    assert not (tmp_path / "demo").exists()
