"""Golden pins: study v3's reconstructed ledger gives, byte for byte, the report, tables,
verdict, check and power output committed in docs/results (what the code wrote when they were
regenerated; refactors must leave every byte as it is).

The expectation is the committed files, never something this test writes itself. The ledger
is rebuilt by docs/results/reconstruct_ledger.py (deterministic: the same trials.csv gives the
same heads) at the relative path the committed files name, so no byte is substituted. The
figures are left out for speed (they are pinned by tests/analysis/test_figures_*.py): the
pages are compared with the committed ones less their figures, and the Markdown also whole,
with the figure names the committed report links.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mpreg.cli.main import app
from tests.analysis.conftest import v3_reconstruct

RESULTS = Path(__file__).resolve().parents[2] / "docs" / "results"
REL_DB = Path("runs") / "study-v3-reconstructed" / "ledger.db"  # as the committed files name it
URL = f"sqlite:///{REL_DB.as_posix()}"
FIGURES = ["fig2_success", "fig_conditions", "fig_original_vs_replication", "fig_metrics"]
# docs/results' CSV files that are not the report's (the original run's trial export)
NOT_REPORT_CSV = {"trials.csv"}


@pytest.fixture(scope="module")
def v3_cwd(tmp_path_factory):
    """A working directory holding the reconstructed ledger at ``REL_DB`` (the tests run in it)."""
    root = tmp_path_factory.mktemp("golden")
    (root / REL_DB).parent.mkdir(parents=True)
    v3_reconstruct(root / REL_DB)
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)
        yield root


@pytest.fixture(scope="module")
def v3_doc(v3_cwd):
    """The report document of the reconstructed ledger, as `mpreg report` builds it."""
    from mpreg.analysis import counts as C
    from mpreg.analysis import report as R

    ds = C.from_ledger(URL)
    try:
        return R.build(ds, 0.95)
    finally:
        ds.ledger.close()


def _committed(name: str) -> str:
    return (RESULTS / name).read_text(encoding="utf-8")


def test_reconstruction_is_deterministic(v3_cwd, tmp_path):
    """Two rebuilds of the ledger reach the same heads (so the pinned head lines hold)."""
    from mpreg.ledger.store import Ledger

    other = tmp_path / "again.db"
    v3_reconstruct(other)
    heads = []
    for url in (URL, f"sqlite:///{other}"):
        ledger = Ledger.open(url, read_only=True)
        try:
            heads.append(ledger.heads())
        finally:
            ledger.close()
    assert heads[0] == heads[1]
    assert json.loads(_committed("report.json"))["source"]["ledger_head"] == "{}:{}".format(
        *heads[0]["trials"]
    )


def test_report_files_are_the_committed_ones(v3_doc, tmp_path):
    """report.json and every CSV table the writer writes equal docs/results' bytes, and the
    writer writes every report CSV docs/results holds."""
    from mpreg.analysis import report as R

    written = R.write(v3_doc, tmp_path, figures=False)
    names = {p.name for p in written}
    committed_csv = {p.name for p in RESULTS.glob("*.csv")} - NOT_REPORT_CSV
    assert {n for n in names if n.endswith(".csv")} == committed_csv
    for name in sorted(committed_csv | {"report.json"}):
        assert (tmp_path / name).read_bytes() == (RESULTS / name).read_bytes(), name


def test_report_pages_are_the_committed_ones(v3_doc, tmp_path):
    """report.md (whole, and as written without figures) and report.html (less its inline
    figures) equal the committed pages."""
    from mpreg.analysis import report as R

    md = _committed("report.md")
    assert R.markdown(v3_doc, [f"{s}.png" for s in FIGURES]) == md
    R.write(v3_doc, tmp_path, figures=False)
    links = re.compile(r"^!\[[^\]]*\]\([^)]*\)\n\n", re.M)
    assert len(links.findall(md)) == len(FIGURES)
    assert (tmp_path / "report.md").read_text(encoding="utf-8") == links.sub("", md)
    html = _committed("report.html")
    figures = re.compile(r"<figure id='([^']*)'>.*?</figure>", re.S)
    assert sorted(figures.findall(html)) == sorted(FIGURES)
    assert (tmp_path / "report.html").read_text(encoding="utf-8") == figures.sub("", html)


def test_verdict_check_power_are_the_committed_ones(v3_cwd):
    """`replicate verdict` (JSON, and the table at 160 columns), `replicate check` and
    `replicate power` (as regenerate_from_reconstruction.sh runs it) print what docs/results
    holds."""
    v3 = str(RESULTS.parents[1] / "data" / "protocols" / "sim-replication-v3.toml")
    runner = CliRunner()
    got = {}
    for name, args, env in (
        ("verdict.json", ["verdict", "--format", "json"], {}),
        ("verdict.txt", ["verdict"], {"COLUMNS": "160"}),
        ("check.json", ["check", "--format", "json"], {}),
        (
            "power.json",
            [
                "power",
                "--protocol",
                v3,
                "--icc-from-ledger",
                "--simulate",
                "4000",
                "--format",
                "json",
            ],
            {},
        ),
    ):
        r = runner.invoke(app, ["replicate", *args, "--ledger", URL], env=env)
        assert r.exit_code == 0, r.output
        got[name] = r.stdout
    for name, text in got.items():
        assert text == _committed(name), name
