"""`mpreg report --out`'s figure files: by default the SVG files only (report.html inlines them,
report.md links them); --figure-formats png,pdf,svg writes all three, with report.md linking
the PNGs as before; an unknown format is one line on stderr with nothing written."""

from __future__ import annotations

import re

from typer.testing import CliRunner

from mpreg.cli.main import app

runner = CliRunner()


def _report(out, *extra: str):
    return runner.invoke(app, ["report", "--paper", "--out", str(out), "-f", "json", *extra])


def _figure_files(out) -> dict[str, set[str]]:
    by: dict[str, set[str]] = {}
    for p in out.iterdir():
        if p.suffix in (".png", ".pdf", ".svg"):
            by.setdefault(p.suffix, set()).add(p.stem)
    return by


def test_default_writes_the_svg_files_the_pages_use(tmp_path):
    out = tmp_path / "r"
    res = _report(out)
    assert res.exit_code == 0, res.output
    files = _figure_files(out)
    assert set(files) == {".svg"} and "fig2_success" in files[".svg"]
    md = (out / "report.md").read_text()
    links = re.findall(r"\]\(([^)]+\.(?:png|svg|pdf))\)", md)
    assert links and all(x.endswith(".svg") and (out / x).is_file() for x in links)
    page = (out / "report.html").read_text()
    assert page.count("<svg") == len(files[".svg"]) and "<img" not in page


def test_all_formats_on_request(tmp_path):
    out = tmp_path / "r"
    res = _report(out, "--figure-formats", "svg, PNG,pdf")
    assert res.exit_code == 0, res.output
    files = _figure_files(out)
    assert set(files) == {".png", ".pdf", ".svg"}
    assert files[".png"] == files[".pdf"] == files[".svg"]
    assert (out / "fig2_success.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "fig2_success.pdf").read_bytes()[:5] == b"%PDF-"
    links = re.findall(r"\]\(([^)]+\.(?:png|svg|pdf))\)", (out / "report.md").read_text())
    assert links and all(x.endswith(".png") for x in links)


def test_png_only_still_inlines_svg_in_the_page(tmp_path):
    out = tmp_path / "r"
    res = _report(out, "--figure-formats", "png")
    assert res.exit_code == 0, res.output
    assert set(_figure_files(out)) == {".png"}
    assert "<svg" in (out / "report.html").read_text()


def test_unknown_format_is_one_line_and_writes_nothing(tmp_path):
    out = tmp_path / "r"
    for bad in ("png,jpeg", ","):
        res = _report(out, "--figure-formats", bad)
        assert res.exit_code != 0
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert (
            len(lines) == 1
            and lines[0].startswith("mpreg: error:")
            and "--figure-formats" in lines[0]
        )
        assert res.stdout == "" and not out.exists()
