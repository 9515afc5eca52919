"""report.html of a real study (study v3, rebuilt from its surviving files) opened in Debian's
chromium at 1400 px: no horizontal overflow, the verdict first, each figure after a table and
captioned once (as text: the inline SVG draws no caption)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mpreg.cli.main import app

CHROMIUM = "/usr/bin/chromium"
# one chromium at a time under pytest-xdist (`make test`): the browser tests share one worker;
# `make test-fast` leaves them out (slow: a browser start per module)
pytestmark = [pytest.mark.xdist_group("chromium"), pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[2]

LAYOUT_JS = """() => {
  const d = document.documentElement;
  const figs = [...document.querySelectorAll('figure')].map(f => {
    let p = f.previousElementSibling, table = false;
    while (p) { if (p.querySelector && (p.matches('table, .tw'))) { table = true; break; }
                p = p.previousElementSibling; }
    return {id: f.id, after_table: table, w: f.getBoundingClientRect().right,
            captions: f.querySelectorAll('figcaption').length,
            drawn_caption: f.querySelectorAll('svg #mpreg-caption').length};
  });
  return {scroll: d.scrollWidth, client: d.clientWidth,
          first_h2: document.querySelector('h2').textContent, figs};
}"""


@pytest.fixture(scope="module")
def v3_report(tmp_path_factory):
    """`mpreg report --out` over the reconstructed study v3 ledger."""
    src = ROOT / "docs" / "results" / "reconstruct_ledger.py"
    spec = importlib.util.spec_from_file_location("mpreg_v3_reconstruct_browse", src)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    root = tmp_path_factory.mktemp("v3-layout")
    url = mod.reconstruct(root / "v3.db")
    res = CliRunner().invoke(app, ["report", "--ledger", url, "--out", str(root / "report")])
    assert res.exit_code == 0, res.output
    return root / "report" / "report.html"


def test_report_fits_1400px_verdict_first_figures_after_tables(v3_report, tmp_path):
    if not Path(CHROMIUM).is_file():
        pytest.fail(f"{CHROMIUM} missing: apt-get install -y -qq chromium (.ci/run does)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True,
                                     args=["--no-sandbox", "--disable-gpu"])  # fmt: skip
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.goto(v3_report.as_uri(), wait_until="load")
            got = page.evaluate(LAYOUT_JS)
        finally:
            browser.close()
    assert got["scroll"] <= got["client"] == 1400, got  # no horizontal overflow
    assert got["first_h2"] == "Verdict"
    assert {f["id"] for f in got["figs"]} == {
        "fig2_success",
        "fig_conditions",
        "fig_metrics",
        "fig_original_vs_replication",
    }
    for f in got["figs"]:
        assert f["after_table"] and f["captions"] == 1 and f["drawn_caption"] == 0, f
        assert f["w"] <= 1400, f
