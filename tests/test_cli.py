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


# --- the config is the CLI: every named flag is one field of the stage's config, the same as --set PATH=VALUE ---
import dataclasses  # noqa: E402

from ntp_lite import cli  # noqa: E402
from ntp_lite.config import ConfigError, check_of, override  # noqa: E402

#: stage -> (its module, the arguments it requires, the flags that are not config fields: inputs, workers, modes)
STAGE_FLAGS = {
    "robot": ("ntp_lite.robot", [], set()),
    "rollout": ("ntp_lite.rollouts", [], {"source", "command", "action_noise", "warmup", "jobs", "shard"}),
    "retarget": ("ntp_lite.retarget.stage", [], {"path", "jobs", "trust_pickle"}),
    "train": ("ntp_lite.train", ["--data", "d", "--layout", "separate"],
              {"data", "resume", "stop_after", "size", "dagger_rounds", "dagger_episodes", "jobs"}),
    "select": ("ntp_lite.selection", ["--checkpoints", "c"], {"checkpoints", "jobs", "command_feedback"}),
}
COMMON = {"help", "preset", "seed", "out", "set"}


def _value_at(cfg, path):
    for part in path.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _field_at(cfg, path):
    *head, last = path.split(".")
    for part in head:
        cfg = getattr(cfg, part)
    return next(f for f in dataclasses.fields(cfg) if f.name == last)


def _another_value(cfg, path, flag_choices):
    """A valid value of the field at ``path`` other than the current one (None: it has no other)."""
    current, field = _value_at(cfg, path), _field_at(cfg, path)
    check = check_of(field)
    if isinstance(current, bool):
        return True
    choices = flag_choices or (check.choices if check is not None else None)
    if isinstance(current, str):
        choices = choices or getattr(cfg, "VARIANTS", ())  # the robot's variants are a class table
    if choices:
        return next((c for c in choices if c != current), None)
    if isinstance(current, int):
        return current + 1
    if isinstance(current, float):
        return round(current * 0.9 + 0.01, 6)
    raise AssertionError(f"{path}: no sample value for {current!r}")


@pytest.mark.parametrize("stage", sorted(STAGE_FLAGS))
def test_every_named_flag_sets_one_config_field_as_set_does(stage):
    import importlib

    name, required, other = STAGE_FLAGS[stage]
    mod = importlib.import_module(name)
    parser = cli.build_parser()
    sub = parser._subparsers._group_actions[0].choices[stage]
    actions = {a.dest: a for a in sub._actions}
    dests = set(actions)
    unmapped = dests - COMMON - other - set(mod.CONFIG_FLAGS)
    assert not unmapped, f"{stage}: flags that set no config field and are not declared as inputs: {unmapped}"
    base = mod.config_from_args(parser.parse_args([stage, *required]))
    for dest, path in mod.CONFIG_FLAGS.items():
        override(base, {path: _value_at(base, path)})  # the path is a field of the config (a rename fails here)
        value = _another_value(base, path, actions[dest].choices)
        if value is None:  # one valid value only (the robot's variant)
            continue
        flag = "--" + dest.replace("_", "-")
        named = [flag] if value is True else [flag, str(value)]
        via_flag = mod.config_from_args(parser.parse_args([stage, *required, *named]))
        via_set = mod.config_from_args(parser.parse_args([stage, *required, "--set", f"{path}={json.dumps(value)}"]))
        assert via_flag == via_set != base, (stage, flag, path)


def test_evaluate_episodes_is_the_protocols_episodes_or_each_cells_repeats():
    from ntp_lite import evaluate

    parser = cli.build_parser()
    for scenario, path in (("protocol", "episodes"), ("yaw", "repeats")):
        base = ["evaluate", "--policy", "teacher", "--scenario", scenario]
        a = evaluate.config_from_args(parser.parse_args([*base, "--episodes", "9"]))
        b = evaluate.config_from_args(parser.parse_args([*base, "--set", f"{path}=9"]))
        assert a == b and getattr(a, path) == 9
        with pytest.raises(ConfigError, match=f"--episodes EvalConfig.{path}: expected an int >= 1, got 0"):
            evaluate.config_from_args(parser.parse_args([*base, "--episodes", "0"]))  # the config's own bound


def test_set_reaches_any_field_and_names_a_wrong_one(tmp_path, capsys):
    from ntp_lite import rollouts

    parser = cli.build_parser()
    cfg = rollouts.config_from_args(parser.parse_args(
        ["rollout", "--set", "teacher.hurry_after_steps=0", "--set", "commands.hi=[0.7, 0.15, 0.5]"]))
    assert cfg.teacher.hurry_after_steps == 0 and cfg.commands.hi == (0.7, 0.15, 0.5)
    for bad, says in (("teacher.nope=1", "--set RolloutConfig.teacher.nope: no such field"),
                      ("episodes=-1", "--set RolloutConfig.episodes: expected an int >= 1"),
                      ("teacher.integrator_step_limit=0",  # the data teacher's limit (default and paper presets)
                       "--set TeacherConfig.integrator_step_limit: expected a finite number > 0 m/s"),
                      ("episodes", "--set: 'episodes'; expected PATH=VALUE")):
        assert cli.console(["rollout", "--out", str(tmp_path), "--set", bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0], err
    assert not any(tmp_path.iterdir())


def test_a_zero_is_a_value_not_a_missing_flag():
    from argparse import Namespace

    from ntp_lite.config import cli_config
    from ntp_lite.train import TrainConfig

    base = TrainConfig.default().replace(action_input_noise=0.3)
    flags = {"action_input_noise": "action_input_noise", "staged": "staged"}
    given = cli_config(base, Namespace(action_input_noise=0, staged=False, set=[]), flags)
    left_out = cli_config(base, Namespace(action_input_noise=None, staged=False, set=[]), flags)
    assert given.action_input_noise == 0.0 and left_out.action_input_noise == 0.3 and not given.staged


def test_the_training_seed_is_set_in_one_place(tmp_path, capsys):
    from ntp_lite.config import ConfigError
    from ntp_lite.train import TrainConfig, with_seed

    cfg = TrainConfig.tiny()
    assert with_seed(cfg, 4).seed == 4 and with_seed(cfg.replace(seed=4), None).seed == 4
    assert with_seed(cfg.replace(seed=4), 4).seed == 4
    with pytest.raises(ConfigError, match="TrainConfig.seed: 4, but the stage was given seed=5"):
        with_seed(cfg.replace(seed=4), 5)
    data = tmp_path / "data"
    data.mkdir()
    assert cli.console(["train", "--data", str(data), "--out", str(tmp_path / "out"), "--set", "seed=3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--set seed: the training seed is the stage's --seed flag" in err[0], err
    assert not (tmp_path / "out").exists()


# the flags and fields of the kit's recipe (input-action noise, the schedule's floor, kept weights, selection, starts)
@pytest.mark.parametrize("argv, says", [
    (["train", "--data", "{data}", "--keep-checkpoints", "-1"], "--keep-checkpoints"),
    (["train", "--data", "{data}", "--action-input-noise", "-0.1"], "--action-input-noise"),
    (["train", "--data", "{data}", "--set", "min_lr_ratio=1.5"], "--set TrainConfig.min_lr_ratio"),
    (["select", "--checkpoints", "{data}", "--episodes", "0"], "--episodes"),
    (["select", "--checkpoints", "{missing}"], "missing"),
    (["rollout", "--warmup", "-1"], "--warmup"),
    (["rollout", "--action-noise", "-0.1"], "--action-noise"),
])
def test_bad_input_to_the_recipes_flags_is_one_line_exit_2_nothing_written(tmp_path, capsys, argv, says):
    data, out = tmp_path / "data", tmp_path / "out"
    data.mkdir()
    argv = [a.format(data=data, missing=tmp_path / "missing") for a in argv]
    assert cli.console([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ntp_lite: error:") and says in err[0], err
    assert not out.exists()


def _bad_fps(root):
    info = json.loads((root / "meta/info.json").read_text())
    (root / "meta/info.json").write_text(json.dumps({**info, "fps": 30}))


def _bad_joint_order(root):  # two joints swapped in the observation's declared names
    info = json.loads((root / "meta/info.json").read_text())
    names = info["features"]["observation.state"]["names"]
    i, j = names.index("pos_left_knee"), names.index("pos_left_hip_pitch")
    names[i], names[j] = names[j], names[i]
    (root / "meta/info.json").write_text(json.dumps(info))


def _bad_actions(root):  # an action-free (mocap) episode that claims actions
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = root / "data/chunk-000/file-000.parquet"
    t = pq.read_table(path)
    has = pa.array([True] * t.num_rows)
    pq.write_table(t.set_column(t.schema.get_field_index("has_action"), "has_action", has), path)


# issue 28's bad action-free data: wrong fps, wrong joint order, actions where none should be
@pytest.mark.parametrize("corrupt, rel, field", [
    (_bad_fps, "meta/info.json", "fps"),
    (_bad_joint_order, "meta/info.json", "features.observation.state.names"),
    (_bad_actions, "data/chunk-000/file-000.parquet", "has_action"),
])
def test_a_bad_action_free_dataset_beside_good_data_is_one_line_naming_file_and_field(tmp_path, capsys, corrupt,
                                                                                       rel, field):
    from ntp_lite.dataset import write_dataset
    from ntp_lite.tokens import toy_gait_episodes

    good, bad, out = tmp_path / "teacher", tmp_path / "mocap", tmp_path / "out"
    write_dataset(good, toy_gait_episodes(2, 20), config={"source": "teacher"})
    write_dataset(bad, toy_gait_episodes(2, 20, seed=1, with_actions=False), config={"source": "mocap"})
    corrupt(bad)
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    assert cli.console(["train", "--data", str(good), str(bad), "--preset", "tiny", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad / rel) in err[0] and repr(field) in err[0], err
    assert not out.exists()
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before  # nothing written or changed


@pytest.mark.parametrize("module", ["ntp_lite.cli", "ntp_lite.benchmarks.rollout", "ntp_lite.benchmarks.teacher_basin"])
def test_jobs_below_one_is_refused_by_every_command_that_takes_it(module, capsys, monkeypatch):
    """Every command spells ``--jobs`` alike (``config.add_common_flags``): 0 workers is a usage error, exit 2,
    naming the flag, before anything runs."""
    import importlib

    mod = importlib.import_module(module)
    monkeypatch.setattr(sys, "argv", ["prog", "--jobs", "0"])
    with pytest.raises(SystemExit) as e:
        mod.main(["evaluate", "--policy", "teacher", "--jobs", "0"]) if module == "ntp_lite.cli" else mod.main()
    assert e.value.code == 2 and "--jobs" in capsys.readouterr().err
