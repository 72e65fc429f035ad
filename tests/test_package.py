"""Package-level contracts: public names, CLI help, committed notebooks, data-card front matter."""

from __future__ import annotations

import importlib
import inspect
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

import ntp_lite
from ntp_lite import cli

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((REPO / "notebooks").glob("*.ipynb"))
CARDS = sorted((REPO / "data_cards").glob("*.md"))


def front_matter(path: Path) -> dict:
    """The YAML block between the leading ``---`` lines of a card; raises ValueError naming the file."""
    text = path.read_text()
    m = re.match(r"---\n(.*?)\n---\n", text, re.S)
    if not m:
        raise ValueError(f"{path}: no YAML front matter (--- ... ---) at the top")
    data = yaml.safe_load(m.group(1))
    if not isinstance(data, dict):
        raise ValueError(f"{path}: front matter is not a mapping")
    return data


@pytest.mark.parametrize("name", ntp_lite.__all__)
def test_every_public_name_is_its_defining_modules_own_and_documented(name):
    obj = getattr(ntp_lite, name)
    if inspect.isclass(obj) or inspect.isfunction(obj):
        assert getattr(importlib.import_module(obj.__module__), obj.__qualname__) is obj
        assert inspect.getdoc(obj), f"ntp_lite.{name} has no docstring"
    elif name != "__version__":  # the data contract's constants, one home
        assert getattr(importlib.import_module("ntp_lite.layout"), name) is obj


@pytest.mark.parametrize("module", ["train", "evaluate", "suite"])
def test_a_submodules_name_on_the_package_is_that_submodule(module):
    """No function is exported under a submodule's name, so ``ntp_lite.train`` means one thing whatever was
    imported first (a fresh interpreter: nothing imported yet, then after the submodule's own import)."""
    code = (f"import importlib, ntp_lite; a = ntp_lite.{module}; importlib.import_module('ntp_lite.{module}'); "
            f"assert a is ntp_lite.{module} is importlib.import_module('ntp_lite.{module}'), a")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


def test_no_package_exports_a_name_of_one_of_its_submodules_for_something_else():
    """The same rule for every subpackage (``ntp_lite.dataset``, ``ntp_lite.retarget``, …): once its modules are
    imported, each submodule's name on the package is that submodule."""
    import pkgutil

    packages = [ntp_lite] + [importlib.import_module(f"ntp_lite.{m.name}")
                             for m in pkgutil.iter_modules(ntp_lite.__path__) if m.ispkg]
    clashes = []
    for pkg in packages:
        for m in pkgutil.iter_modules(pkg.__path__):
            if m.name == "__main__":  # the command line runs on import
                continue
            module = importlib.import_module(f"{pkg.__name__}.{m.name}")
            if getattr(pkg, m.name) is not module:
                clashes.append(f"{pkg.__name__}.{m.name}")
    assert not clashes, clashes


def test_module_help():
    out = subprocess.run([sys.executable, "-m", "ntp_lite", "--help"], cwd=REPO, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    for stage in cli.COMMANDS:
        assert stage in out.stdout


def test_every_pipeline_stage_is_a_subcommand_whose_module_runs_it():
    """The pipeline's stage table and the command line agree: each stage (DAgger is ``train --dagger-rounds``) has
    its subcommand, and the function the pipeline calls exists."""
    import importlib

    from ntp_lite.config import STAGES

    assert [s for s in cli.COMMANDS if s in STAGES] == [s for s in STAGES if s != "dagger"]
    for stage in STAGES.values():
        assert callable(getattr(importlib.import_module(stage.module), stage.function))


@pytest.mark.parametrize("stage", list(cli.COMMANDS))
def test_every_subcommand_has_help(stage, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main([stage, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "--preset" in text and "--seed" in text and "--out" in text


MAX_FUNCTION_LINES = 80  # a function longer than a screen is split into named steps


def test_no_function_of_the_package_is_longer_than_a_screen():
    import ast

    long = []
    for path in sorted(Path(ntp_lite.__file__).parent.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long.append(f"{path.name}:{node.lineno} {node.name} ({lines} lines)")
    assert not long, long


def test_notebook_01_exists():
    assert (REPO / "notebooks" / "01_robot.ipynb") in NOTEBOOKS


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_is_committed_stripped(path):
    nb = json.loads(path.read_text())
    cells = nb["cells"]
    for i, cell in enumerate(cells):
        if cell["cell_type"] == "code":
            assert cell.get("outputs") == [], f"{path.name}: cell {i} has outputs"
            assert cell.get("execution_count") is None, f"{path.name}: cell {i} has an execution count"
    title = "".join(cells[0]["source"]).lstrip()
    assert cells[0]["cell_type"] == "markdown" and title.startswith("# "), f"{path.name}: no title in cell 1"
    assert title.splitlines()[0].rstrip().endswith("?"), f"{path.name}: the title is not a question"
    params = cells[1]
    assert params["cell_type"] == "code" and "parameters" in params.get("metadata", {}).get("tags", []), \
        f"{path.name}: cell 2 is not tagged 'parameters'"


@pytest.mark.parametrize("path", CARDS, ids=lambda p: p.name)
def test_data_card_front_matter_parses(path):
    if path.name == "README.md" and not path.read_text().startswith("---"):
        return  # the index may go without front matter
    assert front_matter(path)


def test_data_card_index_lists_every_card():
    index = (REPO / "data_cards" / "README.md").read_text()
    for card in ("robot", "teacher_rollouts", "model_based_rollouts", "retargeted_motion", "model_card",
                 "dataset_format"):
        assert f"{card}.md" in index, card


def test_robot_card_matches_the_built_model():
    from ntp_lite import robot

    card = front_matter(REPO / "data_cards" / "robot.md")
    model = robot.build_model()
    s = robot.summary(model)
    assert (card["nq"], card["nv"], card["nu"]) == (s["nq"], s["nv"], s["nu"])
    assert card["mass_kg"] == pytest.approx(s["mass_kg"], abs=5e-4)
    assert card["com_height_m"] == pytest.approx(s["com_height_m"], abs=5e-4)
    assert card["actuators"] == list(robot.ACTUATED_JOINTS)
    assert card["independent_dof"] == s["independent_dof"]
    assert card["timestep_s"] == model.opt.timestep
    assert card["generator"] == "ntp_lite.robot.build_model"
    from ntp_lite.config import config_hash

    assert card["config_hash"] == config_hash(robot.RobotConfig.default())


def test_front_matter_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.md"
    bad.write_text("no front matter here\n")
    with pytest.raises(ValueError, match="bad.md"):
        front_matter(bad)


def test_every_kit_error_shares_one_base():
    import importlib
    import inspect
    import pkgutil

    import ntp_lite
    from ntp_lite.config import NtpLiteError

    errors = []
    for mod in pkgutil.walk_packages(ntp_lite.__path__, "ntp_lite."):
        if mod.name in ("ntp_lite.suite", "ntp_lite.__main__"):
            continue
        m = importlib.import_module(mod.name)
        errors += [c for _, c in inspect.getmembers(m, inspect.isclass)
                   if issubclass(c, Exception) and c.__module__ == m.__name__]
    assert len(errors) >= 9, errors
    stray = [c.__name__ for c in errors if not issubclass(c, NtpLiteError)]
    assert not stray, f"kit errors without the NtpLiteError base: {stray}"


def test_benchmarks_ship_inside_the_package():
    import importlib
    import tomllib
    from pathlib import Path

    from ntp_lite import bench
    from ntp_lite.benchmarks import BENCHMARKS

    root = Path(__file__).resolve().parents[1]
    packages = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    assert "ntp_lite.benchmarks" in packages  # so a non-editable install carries them
    for name in BENCHMARKS:
        mod = importlib.import_module(f"ntp_lite.benchmarks.{name}")
        assert callable(mod.run) and callable(mod.main), name
    assert bench.available() == sorted(BENCHMARKS)
    with pytest.raises(SystemExit, match="no benchmark 'nope'"):
        bench.run("nope")
