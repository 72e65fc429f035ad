"""The package's import graph has no cycle, counting imports inside functions (lazy ones) too."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "ntp_lite"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _resolve(name: str, modules: set[str]) -> str | None:
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def import_graph() -> dict[str, set[str]]:
    """module -> the package modules it imports anywhere in its body (``from a import b`` counts ``a.b`` when
    ``b`` is a module). The root ``ntp_lite/__init__.py`` is left out: it only re-exports, lazily by name."""
    files = {_module_name(p): p for p in PKG.rglob("*.py")}
    modules = set(files)
    graph: dict[str, set[str]] = {}
    for mod, path in files.items():
        if mod == "ntp_lite":
            continue
        deps = set()
        base = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                root = node.module or ""
                if node.level:
                    up = base.split(".")[: len(base.split(".")) - (node.level - 1)]
                    root = ".".join(up + ([root] if root else []))
                names = [f"{root}.{a.name}" if f"{root}.{a.name}" in modules else root for a in node.names]
            else:
                continue
            for n in names:
                target = _resolve(n, modules) if n.startswith("ntp_lite") else None
                if target and target not in (mod, "ntp_lite"):
                    deps.add(target)
        graph[mod] = deps
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                return stack[stack.index(d):] + [d]
            if d not in state and (c := visit(d)):
                return c
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (c := visit(m)):
            return c
    return None


def test_find_cycle_sees_a_lazy_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_import_graph_reads_function_level_imports():
    g = import_graph()
    assert "ntp_lite.train" in g["ntp_lite.dagger"]  # a top-level import
    assert "ntp_lite.policy" in g["ntp_lite.dagger"]  # imported inside StudentEpisodeMaker.__call__


def test_package_has_no_import_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def private_imports(source: str) -> list[str]:
    """``module.name`` for every underscore name a module imports from a package module (``from x import _y``)."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and ((node.module or "").startswith("ntp_lite") or node.level):
            found += [f"{node.module}.{a.name}" for a in node.names
                      if a.name.startswith("_") and not (a.name.startswith("__") and a.name.endswith("__"))]
    return found


def test_private_imports_are_seen():
    assert private_imports("from ntp_lite.dataset.read import _read_json, load\nfrom .x import _y") == [
        "ntp_lite.dataset.read._read_json", "x._y"]
    assert private_imports("from ntp_lite import __version__\nfrom os import _exit") == []


def test_no_module_imports_another_modules_private_name():
    """A name another module needs is that module's API: no underscore names cross a module boundary (the tests
    included: what a test needs, a user may too)."""
    files = [*sorted(PKG.rglob("*.py")), *sorted((PKG.parent / "tests").glob("*.py"))]
    leaks = [f"{p.relative_to(PKG.parent)}: {n}" for p in files for n in private_imports(p.read_text())]
    assert not leaks, leaks


# Where an env may be stepped: the one episode runner (sim.run_lockstep), standing under pure PD (sim.stand) and the
# physics benchmark's raw step rate. Every rollout, evaluation and clip goes through run_lockstep.
ENV_STEP_ALLOWED = {("sim.py", "run_lockstep"), ("sim.py", "stand"), ("benchmarks/physics.py", "env_steps")}


def env_step_calls(tree: ast.AST, name: str) -> set[tuple[str, str]]:
    """(file, enclosing top-level function) of every ``X.step(...)`` call in one module but an optimiser's or a
    learning-rate schedule's."""
    found = set()
    for top in tree.body:
        for node in ast.walk(top):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "step"
                    and not any(w in ast.unparse(node.func.value).lower() for w in ("opt", "sched"))):
                found.add((name, getattr(top, "name", "<module>")))
    return found


def test_env_step_calls_are_seen():
    tree = ast.parse("def loop(envs):\n    for e in envs:\n        e.step(a)\n        optimizer.step()\n")
    assert env_step_calls(tree, "x.py") == {("x.py", "loop")}


def test_every_episode_goes_through_the_one_runner():
    calls = set()
    for p in PKG.rglob("*.py"):
        calls |= env_step_calls(ast.parse(p.read_text()), str(p.relative_to(PKG)))
    assert calls <= ENV_STEP_ALLOWED, f"env.step outside the one episode runner: {sorted(calls - ENV_STEP_ALLOWED)}"
    assert ("sim.py", "run_lockstep") in calls
