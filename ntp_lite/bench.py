"""``python -m ntp_lite bench NAME``: run ``bench/bench_NAME.py`` from the repository (``all`` runs every one).

Benchmarks print each figure next to a reference measured in the same run (a ratio); they never assert.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent.parent / "bench"


def available() -> list[str]:
    return sorted(p.stem.removeprefix("bench_") for p in BENCH_DIR.glob("bench_*.py"))


def run(name: str) -> dict:
    path = BENCH_DIR / f"bench_{name}.py"
    if not path.exists():
        raise SystemExit(f"bench: no benchmark {name!r} (have: {', '.join(available()) or 'none'})")
    spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.run()


def add_cli_arguments(parser) -> None:
    parser.add_argument("name", help="benchmark name (e.g. physics, rollout, train, policy, retarget) or 'all'")


def run_cli(args) -> dict:
    names = available() if args.name == "all" else [args.name]
    return {n: run(n) for n in names}
