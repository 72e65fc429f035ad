"""The notebooks as a book a reader opens without running anything or reaching the network.

Rule: each notebook is executed and exported to HTML with its outputs; the math of its markdown cells (``$…$`` and
``$$…$$``, outside code) is turned into MathML by ``latex2mathml`` first, which every current browser draws
natively, and the page carries no MathJax script. Why: nbconvert's pages load MathJax from a CDN, so offline they
show raw ``$…$``. Beside the pages: ``index.html`` (the contents, each page's title and build time) and
``book.json`` (the preset, commit and whether it had uncommitted changes, machine and seconds per page), so a kept
book says what made it. ``make book`` (tiny preset, ``runs/book``) and ``make book BOOK_TINY=0 BOOK_OUT=docs/book``
(the default preset's book the repository keeps) call it.

    .venv/bin/python -m ntp_lite.book --out runs/book notebooks/0*.ipynb
"""

from __future__ import annotations

import argparse
import html
import json
import re
import sys
import time
from pathlib import Path
from urllib.parse import quote

from ntp_lite.config import ConfigError, atomic_write_text, preset_name

_CODE = re.compile(r"(```.*?```|`[^`\n]*`)", re.S)  # fenced blocks and inline code spans keep their dollars
_DISPLAY = re.compile(r"\$\$(.+?)\$\$", re.S)
_INLINE = re.compile(r"(?<![\\$])\$(?!\s)([^$\n]+?)(?<!\s)\$(?!\$)")


#: what the index says of the checkout's state (``studies.provenance``'s ``dirty``)
DIRTY = {True: " (uncommitted changes)", False: "", None: " (uncommitted changes unknown)"}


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
    page, _ = exporter.from_notebook_node(nb)
    return atomic_write_text(out_dir / f"{notebook.stem}.html", page)


def title_of(notebook: Path) -> str:
    """The notebook's first markdown heading (its file name if it has none)."""
    import nbformat

    for cell in nbformat.read(notebook, as_version=4).cells:
        if cell.cell_type == "markdown":
            for line in cell.source.splitlines():
                if line.startswith("#"):
                    return line.lstrip("#").strip()
    return notebook.stem


def write_index(out_dir: Path, manifest: dict) -> Path:
    """``out_dir/book.json`` (``manifest``) and ``out_dir/index.html``: each page linked under its title, with the
    preset, commit and machine that built it and the seconds each page took."""
    atomic_write_text(out_dir / "book.json", json.dumps(manifest, indent=1) + "\n")
    rows = "\n".join(f'<li><a href="{html.escape(quote(p["page"]))}">{html.escape(p["title"])}</a> '
                      f'<small>({p["seconds"]:.0f} s)</small></li>' for p in manifest["pages"])
    saved = "" if manifest["executed"] else " (not executed: the outputs saved in the notebooks)"
    made = html.escape(f"{manifest['preset']} preset{saved}, commit {manifest['commit'] or 'unknown'}"
                       f"{DIRTY[manifest['dirty']] if manifest['commit'] else ''}, built {manifest['built']} on "
                       f"{manifest['machine']}")
    page = (f"<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>ntp_lite notebooks</title></head>"
            f"<body style=\"font-family: sans-serif; max-width: 46em; margin: 2em auto\">\n"
            f"<h1>ntp_lite: the notebooks with their outputs</h1>\n<p>{made}.</p>\n<ol>\n{rows}\n</ol>\n"
            f"</body></html>\n")
    return atomic_write_text(out_dir / "index.html", page)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m ntp_lite.book", description=__doc__.split("\n\n")[0])
    p.add_argument("notebooks", nargs="+", type=Path, help="notebooks to render, in order")
    p.add_argument("--out", type=Path, default=Path("runs/book"), help="output folder (default runs/book)")
    p.add_argument("--no-execute", action="store_true", help="render the notebooks as they are saved")
    p.add_argument("--timeout", type=int, default=3600, help="seconds a cell may run (default 3600)")
    args = p.parse_args(argv)
    from ntp_lite.studies import provenance

    made, pages = provenance(), []  # before any page is written
    for stale in ("index.html", "book.json"):  # a build that stops part-way leaves no manifest of another build
        (args.out / stale).unlink(missing_ok=True)
    try:
        for nb in args.notebooks:
            t0 = time.perf_counter()
            page = render(nb, args.out, execute=not args.no_execute, timeout=args.timeout)
            pages.append({"notebook": nb.name, "page": page.name, "title": title_of(nb),
                          "seconds": round(time.perf_counter() - t0, 1)})
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    manifest = {"preset": preset_name(None), "executed": not args.no_execute, **made,
                "built": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "pages": pages}
    write_index(args.out, manifest)
    print(json.dumps({"pages": [str(args.out / p["page"]) for p in pages], "index": str(args.out / "index.html"),
                      "commit": made["commit"], "preset": manifest["preset"]}))


if __name__ == "__main__":
    main()
