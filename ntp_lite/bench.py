"""``python -m ntp_lite bench NAME``: run the benchmark ``ntp_lite.benchmarks.NAME`` (``all`` runs every one).

Benchmarks print each figure next to a reference measured in the same run (a ratio); they never assert. They ship
inside the package, so they run from any install (``python -m ntp_lite.benchmarks.NAME --help`` for their flags).
"""

from __future__ import annotations

import importlib

from ntp_lite.benchmarks import BENCHMARKS


def available() -> list[str]:
    return sorted(BENCHMARKS)


def run(name: str) -> dict:
    if name not in BENCHMARKS:
        raise SystemExit(f"bench: no benchmark {name!r} (have: {', '.join(available())})")
    return importlib.import_module(f"ntp_lite.benchmarks.{name}").run()


def add_cli_arguments(parser) -> None:
    parser.add_argument("name", help=f"benchmark name ({', '.join(sorted(BENCHMARKS))}) or 'all'")


def run_cli(args) -> dict:
    names = available() if args.name == "all" else [args.name]
    return {n: run(n) for n in names}
