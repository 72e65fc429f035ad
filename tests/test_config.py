"""Declared config validation (``ntp_lite.config.param`` / ``Check``): every declared field refuses a bad value
with one message naming the class and the field, and accepts its default."""

from __future__ import annotations

import dataclasses
import math

import pytest

from ntp_lite.config import Check, ConfigError, Validated
from ntp_lite.dagger import DaggerConfig
from ntp_lite.evaluate import EvalConfig
from ntp_lite.model import ModelConfig
from ntp_lite.motion import GaitConfig, VideoNoiseConfig
from ntp_lite.retarget import RetargetConfig, RetargetRunConfig
from ntp_lite.robot import RobotConfig
from ntp_lite.rollouts import CommandRange, RolloutConfig
from ntp_lite.sim import EnvConfig
from ntp_lite.teacher import TeacherConfig
from ntp_lite.train import TrainConfig

CONFIGS = (ModelConfig, TeacherConfig, RobotConfig, EnvConfig, EvalConfig, TrainConfig, CommandRange,
           RolloutConfig, GaitConfig, VideoNoiseConfig, RetargetConfig, RetargetRunConfig, DaggerConfig)


def _bad_values(check: Check, good):
    """Values the check must refuse, derived from the check itself."""
    if check.length is not None:
        seq = list(good) if good is not None else [1.0] * check.length  # an optional sequence left at None
        yield []  # too few (or none)
        yield [*seq, *seq] if check.length != -1 else None
        yield [_bad_scalar(check, seq[0])] * len(seq)
        return
    yield _bad_scalar(check, good)
    if not check.optional:
        yield None
    if check.choices is None:
        yield "text"
        yield math.nan


def _bad_scalar(check: Check, good):
    if check.choices is not None:
        return "not-a-choice"
    for bound, delta in ((check.ge, -1e-3), (check.gt, 0.0), (check.le, 1e-3), (check.lt, 0.0)):
        if bound is not None:
            return bound + delta
    return math.inf


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_every_declared_field_names_itself_when_refused(cls):
    assert issubclass(cls, Validated)
    base = cls()
    declared = [f for f in dataclasses.fields(cls) if "check" in f.metadata]
    assert declared, f"{cls.__name__} declares no checked field"
    for f in declared:
        check = f.metadata["check"]
        good = getattr(base, f.name)
        assert check.ok(good), (cls.__name__, f.name, good)
        for bad in _bad_values(check, good):
            if bad is None and check.length is not None:
                continue
            with pytest.raises(ConfigError, match=rf"^{cls.__name__}\.{f.name}: expected "):
                dataclasses.replace(base, **{f.name: bad})


def test_check_describes_what_it_wants():
    assert Check(gt=0, unit="s").describe() == "a finite number > 0 s"
    assert Check(ge=0, le=1).describe() == "a finite number in [0, 1]"
    assert Check(ge=1, integer=True).describe() == "an int >= 1"
    assert Check(ge=0, lt=1, length=2).describe() == "2 values, each a finite number in [0, 1)"
    assert Check(choices=("a", "b")).describe() == "one of ('a', 'b')"
    assert Check(length=5, optional=True).describe() == "5 values, each a finite number (or None)"
    assert not Check(ge=1, integer=True).ok(True) and not Check(ge=1, integer=True).ok(2.0)
    with pytest.raises(ConfigError, match=r"TrainConfig\.steps: expected an int >= 1, got 0"):
        TrainConfig(steps=0)
    with pytest.raises(ConfigError, match="d_model: 190 is not divisible"):  # a cross-field check
        ModelConfig(d_model=190)


def test_override_is_one_dialect_for_paths_nested_dicts_and_json():
    from ntp_lite.config import ConfigError, config_hash, override, parse_set
    from ntp_lite.evaluate import CommandFeedback
    from ntp_lite.rollouts import RolloutConfig

    base = RolloutConfig.default()
    by_path = override(base, {"teacher.hurry_after_steps": 0, "commands.hi": [0.7, 0.15, 0.5]})
    by_dict = override(base, {"teacher": {"hurry_after_steps": 0}, "commands": {"hi": (0.7, 0.15, 0.5)}})
    assert by_path == by_dict and by_path.commands.hi == (0.7, 0.15, 0.5) and override(base, {}) is base
    json_fb = override(CommandFeedback(), parse_set(["turn_in_s=2", "envelope.hi=[0.7, 0.15, 0.5]"]))
    py_fb = override(CommandFeedback(), {"turn_in_s": 2.0, "envelope": {"hi": (0.7, 0.15, 0.5)}})
    assert json_fb == py_fb and config_hash(json_fb) == config_hash(py_fb)  # 2 and 2.0 are one recipe
    # ints inside tuples of floats too, whatever the tuple's length (the rollouts' noise levels, a command mean)
    ints = override(base, {"action_noise_levels": [0, 0.01, 1], "commands": {"mean": [0.45, 0, 0]}})
    floats = override(base, {"action_noise_levels": [0.0, 0.01, 1.0], "commands": {"mean": [0.45, 0.0, 0.0]}})
    assert config_hash(ints) == config_hash(floats) and ints.action_noise_levels == (0.0, 0.01, 1.0)
    assert all(type(v) is float for v in (*ints.action_noise_levels, *ints.commands.mean))
    from ntp_lite.evaluate import EvalConfig

    cmds = override(EvalConfig(), {"unseen_commands": [[-1, 0, 0]]})  # a tuple of tuples, another length
    assert config_hash(cmds) == config_hash(override(EvalConfig(), {"unseen_commands": [[-1.0, 0.0, 0.0]]}))
    for bad, says in (({"teacher.nope": 1}, "RolloutConfig.teacher.nope: no such field"),
                      ({"episodes.x": 1}, "RolloutConfig.episodes: not a nested config"),
                      ({"episodes": 0}, "where: RolloutConfig.episodes: expected an int >= 1")):
        with pytest.raises(ConfigError, match=says):
            override(base, bad, where="where: ")


def test_an_added_field_at_its_default_changes_no_config_hash():
    import dataclasses as dc

    from ntp_lite.config import config_hash, param

    @dc.dataclass(frozen=True)
    class Old:
        a: float = 1.0

    @dc.dataclass(frozen=True)
    class New:
        a: float = 1.0
        b: str = param("off", added=True)

    assert config_hash(Old()) == config_hash(New()) != config_hash(New(b="on"))
