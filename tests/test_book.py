"""The book: notebooks as HTML pages whose math is MathML (readable offline, no MathJax)."""

import json

import nbformat
import pytest

from ntp_lite import book


def test_math_becomes_mathml_outside_code_only():
    md = "The servo law $$\\tau = k_p (q^* - q)$$ holds; $\\ell = \\sqrt{g/H}$ is a rate. `echo $HOME $PATH` and\n" \
         "```\nprice = $5 and $6\n```\ncost $3 or more"
    out = book.math_to_mathml(md)
    assert out.count('display="block"') == 1 and out.count('display="inline"') == 1
    assert "<msqrt>" in out and "$$" not in out and "$\\ell" not in out
    assert "`echo $HOME $PATH`" in out and "price = $5 and $6" in out  # code keeps its dollars
    assert out.endswith("cost $3 or more")  # a lone dollar is not math


def test_render_writes_a_page_without_mathjax(tmp_path):
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_markdown_cell("# Title\n\nThe rate $\\omega = 2\\pi f$."),
                                         nbformat.v4.new_code_cell("print(6 * 7)")])
    path = tmp_path / "00_demo.ipynb"
    nbformat.write(nb, path)
    page = book.render(path, tmp_path / "out", execute=True, timeout=120)
    html = page.read_text()
    assert page.name == "00_demo.html" and "<math" in html and "<mi>ω</mi>" in html
    assert "mathjax" not in html.lower() and "42" in html  # executed, and no script that needs the network


def test_bad_notebook_is_one_line_naming_it(tmp_path, capsys):
    bad = tmp_path / "broken.ipynb"
    bad.write_text("{not json")
    with pytest.raises(SystemExit) as e:
        book.main(["--no-execute", "--out", str(tmp_path / "out"), str(bad)])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "broken.ipynb" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_cli_prints_its_pages_and_writes_what_made_them(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("NTP_LITE_TINY", "1")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "book.json").write_text("{}")  # an earlier build's manifest is replaced
    path = tmp_path / "01_x.ipynb"
    nbformat.write(nbformat.v4.new_notebook(cells=[nbformat.v4.new_markdown_cell("# The <robot>\n\n$x^2$")]), path)
    book.main(["--no-execute", "--out", str(tmp_path / "out"), str(path)])
    row = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert row["pages"] == [str(tmp_path / "out" / "01_x.html")] and row["preset"] == "tiny"
    manifest = json.loads((tmp_path / "out" / "book.json").read_text())
    assert manifest["executed"] is False and manifest["preset"] == "tiny" and "cores" in manifest["machine"]
    assert manifest["commit"] == row["commit"] and manifest["dirty"] in (True, False, None)
    assert isinstance(manifest["pages"][0]["seconds"], float)
    assert [(p["page"], p["title"]) for p in manifest["pages"]] == [("01_x.html", "The <robot>")]
    index = (tmp_path / "out" / "index.html").read_text()
    assert '<a href="01_x.html">The &lt;robot&gt;</a>' in index and "tiny preset (not executed" in index


def test_provenance_tells_a_changed_checkout(tmp_path):
    import subprocess

    from ntp_lite.studies import provenance

    assert provenance(tmp_path)["dirty"] is None  # not a checkout
    git = ["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "init", "-q"], check=True)
    (tmp_path / "a.txt").write_text("1")
    subprocess.run([*git, "add", "a.txt"], check=True)
    subprocess.run([*git, "commit", "-qm", "a"], check=True)
    assert provenance(tmp_path)["dirty"] is False
    (tmp_path / "a.txt").write_text("2")
    assert provenance(tmp_path)["dirty"] is True
