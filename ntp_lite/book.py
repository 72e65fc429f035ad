"""The notebooks as a book a reader opens without running anything or reaching the network.

Rule: each notebook is executed and exported to HTML with its outputs; the math of its markdown cells (``$…$`` and
``$$…$$``, outside code) is turned into MathML by ``latex2mathml`` first, which every current browser draws
natively, and the page carries no MathJax script. Why: nbconvert's pages load MathJax from a CDN, so offline they
show raw ``$…$``. ``make book`` (tiny preset) and ``make book BOOK_TINY=0`` (default preset) call it.

    .venv/bin/python -m ntp_lite.book --out runs/book notebooks/0*.ipynb
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from pathlib import Path

from ntp_lite.config import ConfigError, atomic_write_text

_CODE = re.compile(r"(```.*?```|`[^`\n]*`)", re.S)  # fenced blocks and inline code spans keep their dollars
_DISPLAY = re.compile(r"\$\$(.+?)\$\$", re.S)
_INLINE = re.compile(r"(?<![\\$])\$(?!\s)([^$\n]+?)(?<!\s)\$(?!\$)")


def math_to_mathml(markdown: str) -> str:
    """``markdown`` with every ``$$…$$`` (block) and ``$…$`` (inline) outside code replaced by MathML."""
    from latex2mathml.converter import convert

    def text(part: str) -> str:
        part = _DISPLAY.sub(lambda m: convert(m.group(1).strip(), display="block"), part)
        return _INLINE.sub(lambda m: convert(m.group(1)), part)

    return "".join(p if i % 2 else text(p) for i, p in enumerate(_CODE.split(markdown)))


def render(notebook: Path, out_dir: Path, *, execute: bool = True, timeout: int = 3600) -> Path:
    """``out_dir/<name>.html``: ``notebook`` executed in its own folder (``execute``), math as MathML."""
    import nbformat
    from nbconvert import HTMLExporter
    from nbconvert.preprocessors import ExecutePreprocessor
    from traitlets.config import Config

    try:
        nb = nbformat.read(notebook, as_version=4)
    except (OSError, ValueError, json.JSONDecodeError) as e:
        raise ConfigError(f"{notebook}: not a readable notebook ({e})") from None
    if execute:
        ExecutePreprocessor(timeout=timeout, kernel_name="python3").preprocess(
            nb, {"metadata": {"path": str(notebook.parent)}})
    for cell in nb.cells:
        if cell.cell_type == "markdown":
            cell.source = math_to_mathml(cell.source)
    config = Config()
    config.TemplateExporter.extra_template_basedirs = [str(Path(__file__).parent / "book_template")]
    exporter = HTMLExporter(config=config, template_name="book")
    html, _ = exporter.from_notebook_node(nb)
    return atomic_write_text(out_dir / f"{notebook.stem}.html", html)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m ntp_lite.book", description=__doc__.split("\n\n")[0])
    p.add_argument("notebooks", nargs="+", type=Path, help="notebooks to render, in order")
    p.add_argument("--out", type=Path, default=Path("runs/book"), help="output folder (default runs/book)")
    p.add_argument("--no-execute", action="store_true", help="render the notebooks as they are saved")
    p.add_argument("--timeout", type=int, default=3600, help="seconds a cell may run (default 3600)")
    args = p.parse_args(argv)
    try:
        pages = [str(render(nb, args.out, execute=not args.no_execute, timeout=args.timeout)) for nb in args.notebooks]
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    print(json.dumps({"pages": pages, "commit": commit or None}))


if __name__ == "__main__":
    main()
