"""Original beside replication: the paper's counts against a synthetic replication ledger
locked under the paper-replication protocol (real SQLite, real statsmodels, real figures)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
from statsmodels.stats.proportion import confint_proportions_2indep, proportion_confint

from mpreg.analysis.original import comparison
from mpreg.data import data_path
from mpreg.ledger.protocol import load_protocol

sys.path.insert(0, str(Path(__file__).parents[1] / "replicate"))
from replicate_synth import Study  # noqa: E402

PAPER = {"full": (70, 80), "jerk_only": (70, 80), "curvature_only": (69, 80),
         "neither": (66, 80), "generic": (67, 80)}  # fmt: skip
# The synthetic replication: successes per setting (80 trials each).
REPLICATION = {"full": 60, "jerk_only": 72, "curvature_only": 50, "neither": 40, "generic": 55}
PAIRS = {"H1_jerk_beats_neither": ("jerk_only", "neither"),
         "H2_full_vs_neither": ("full", "neither"), "H3_full_vs_jerk": ("full", "jerk_only"),
         "H4_curvature_vs_neither": ("curvature_only", "neither"),
         "H5_jerk_vs_generic": ("jerk_only", "generic")}  # fmt: skip


def _protocol():
    return load_protocol(data_path("protocols", "paper-replication.toml"))


def _rows(k: dict[str, int]) -> list[dict]:
    return [{"setting": s, "successes": v, "trials": 80} for s, v in k.items()]


def _mover(rep, orig, conf=0.95):
    """d_rep - d_orig and its MOVER interval from the four Wilson intervals, by hand (the
    between-studies method since issue 26; the Wald z-test collapsed at 0/n)."""
    arms = [(rep[0], rep[1], 1), (rep[2], rep[3], -1), (orig[0], orig[1], -1),
            (orig[2], orig[3], 1)]  # fmt: skip
    d = lo_sq = hi_sq = 0.0
    for k, n, sign in arms:
        lo, hi = proportion_confint(k, n, alpha=1 - conf, method="wilson")
        a, b = sorted((sign * lo, sign * hi))
        d += sign * k / n
        lo_sq += (sign * k / n - a) ** 2
        hi_sq += (b - sign * k / n) ** 2
    return d, d - math.sqrt(lo_sq), d + math.sqrt(hi_sq)


def test_comparison_on_the_papers_counts():
    oc = comparison(_protocol(), _rows(REPLICATION))
    assert [h["name"] for h in oc["hypotheses"]] == list(PAIRS)
    assert oc["original_counts"] == "paper/fig2_counts.csv" and "Hu" in oc["replicates"]
    for h in oc["hypotheses"]:
        t, c = PAIRS[h["name"]]
        (kt, nt), (kc, nc) = PAPER[t], PAPER[c]
        o, r = h["original"], h["replication"]
        assert o["estimate"] == pytest.approx(kt / nt - kc / nc)
        lo, hi = confint_proportions_2indep(kt, nt, kc, nc, method="newcomb", compare="diff")
        assert (o["low"], o["high"]) == pytest.approx((lo, hi))
        rt, rc = REPLICATION[t], REPLICATION[c]
        assert r["estimate"] == pytest.approx((rt - rc) / 80)
        lo, hi = confint_proportions_2indep(rt, 80, rc, 80, method="newcomb", compare="diff")
        assert (r["low"], r["high"]) == pytest.approx((lo, hi))
        delta, lo_b, hi_b = _mover((rt, 80, rc, 80), (kt, nt, kc, nc))
        b = h["between_studies"]
        assert b["difference"] == pytest.approx(delta)
        assert (b["low"], b["high"]) == (pytest.approx(lo_b), pytest.approx(hi_b))
        if b["p_value"] > 1e-9:  # p inverts the interval: at 1 - p one end touches 0
            ends = _mover((rt, 80, rc, 80), (kt, nt, kc, nc), 1 - b["p_value"])[1:]
            assert min(abs(x) for x in ends) == pytest.approx(0, abs=1e-6)
        inside = r["low"] <= o["estimate"] <= r["high"]
        rejects = not (lo_b <= 0 <= hi_b)
        assert h["original_in_interval"] == inside
        assert h["consistent"] == (inside and not rejects)
        if rejects and not inside:
            assert h["reading"] == "inconsistent"
    # the paper's headline: jerk only 70/80 vs neither 66/80 is +5 points
    h1 = oc["hypotheses"][0]
    assert h1["original"]["estimate"] == 0.05 and h1["role"] == "primary"
    assert h1["original"]["bound_side"] == "lower"  # one-sided primary: its 95% bound too
    # this replication's +40 points is far from the paper's +5: the studies differ
    assert h1["consistent"] is False and h1["original_in_interval"] is False
    # a replication at the paper's own counts is consistent with it
    same = comparison(_protocol(), [{"setting": s, "successes": k, "trials": n}
                                    for s, (k, n) in PAPER.items()])  # fmt: skip
    assert all(h["consistent"] and h["between_studies"]["difference"] == 0
               for h in same["hypotheses"])  # fmt: skip
    # per setting: both studies' Wilson intervals
    by = {r["setting"]: r for r in oc["settings"]}
    assert list(by) == list(PAPER)
    lo, hi = proportion_confint(66, 80, method="wilson")
    assert (by["neither"]["original"]["wilson_low"], by["neither"]["original"]["wilson_high"]) \
        == pytest.approx((lo, hi))  # fmt: skip
    assert by["neither"]["replication"]["rate"] == 0.5


def test_comparison_needs_a_named_original_and_both_arms():
    import dataclasses

    p = _protocol()
    unnamed = dataclasses.replace(p, identity=dataclasses.replace(p.identity, replicates=""))
    assert comparison(unnamed, _rows(REPLICATION)) is None
    # a replication missing an arm: that hypothesis has no replication estimate and no test
    rows = [r for r in _rows(REPLICATION) if r["setting"] != "generic"]
    h5 = comparison(p, rows)["hypotheses"][4]
    assert h5["replication"] is None and h5["between_studies"] is None
    assert h5["original"]["estimate"] == pytest.approx(0.0375)
    # an original without an arm
    h5 = comparison(p, _rows(REPLICATION), original={s: PAPER[s] for s in PAPER if s != "generic"})
    assert h5["hypotheses"][4]["original"] is None


@pytest.fixture(scope="module")
def replication(tmp_path_factory):
    """A ledger locked under the paper-replication protocol with one trial per slot."""
    d = tmp_path_factory.mktemp("rep")
    st = Study(d, data_path("protocols", "paper-replication.toml").read_text())
    st.append(st.records(REPLICATION))
    st.ledger.close()
    return st


@pytest.mark.slow
def test_report_puts_the_original_beside_the_replication(replication, tmp_path):
    from mpreg.analysis import counts as C
    from mpreg.analysis import figures as F
    from mpreg.analysis import report as R
    from mpreg.analysis.verdict import verdict
    from mpreg.ledger.store import Ledger

    ds = C.from_ledger(replication.url)
    try:
        doc = R.build(ds)
    finally:
        ds.ledger.close()
    oc = doc["original_comparison"]
    assert oc == comparison(_protocol(), _rows(REPLICATION))
    # the verdict, from the same ledger, gives the same numbers
    with Ledger.open(replication.url) as lg:
        v = verdict(lg, allow_deviations=True)
    for h, vh in zip(oc["hypotheses"], v["hypotheses"], strict=True):
        assert h["replication"]["estimate"] == vh["estimate"]
        assert (h["replication"]["low"], h["replication"]["high"]) == (vh["low"], vh["high"])
        assert h["original"]["estimate"] == vh["original"]["estimate"]
        assert h["between_studies"] == vh["consistency"]["between_studies"]
    # the figure: every hypothesis, both studies' values, both panels
    figs = {stem: fig for stem, _, fig in R.build_figures(doc)}
    texts = F.figure_texts(figs["fig_original_vs_replication"])
    for name in PAIRS:  # rows by hypothesis in words, not the protocol's identifiers
        assert any(t.startswith(name.split("_", 1)[0] + " (") for t in texts), name
        assert name not in texts
    ax_d = figs["fig_original_vs_replication"].axes[0]
    xs = {round(float(x), 6) for ln in ax_d.lines for x in ln.get_xdata()}
    assert {5.0, 40.0} <= xs  # H1: the paper's and the replication's estimates
    assert "82.5% (66/80)" in texts and "50.0% (40/80)" in texts  # neither, both studies
    assert "original (published)" in texts and "replication" in texts
    for fig in figs.values():
        F.close(fig)
    written = {p.name for p in R.write(doc, tmp_path / "out")}
    for ext in ("png", "pdf", "svg"):
        assert f"fig_original_vs_replication.{ext}" in written
    assert "original_comparison.csv" in written
    page = (tmp_path / "out" / "report.html").read_text()
    assert page.count("<svg") == len(figs) and "Grey squares: the original" in page
    md = (tmp_path / "out" / "report.md").read_text()
    assert "## Original beside replication: preregistered differences" in md
    assert "fig_original_vs_replication.png" in md
    csv = (tmp_path / "out" / "original_comparison.csv").read_text().splitlines()
    assert csv[0].startswith("name,role,treatment") and len(csv) == 6


@pytest.mark.slow
def test_original_figure_bytes_are_identical_across_runs(replication, tmp_path):
    import subprocess

    outs = []
    for k in range(2):
        out = tmp_path / f"r{k}"
        subprocess.run(
            [sys.executable, "-m", "mpreg.cli", "report", "--ledger", replication.url,
             "--out", str(out), "--format", "json", "--figure-formats", "png,pdf,svg"],
            check=True, capture_output=True,
        )  # fmt: skip
        outs.append(out)
    for ext in ("png", "pdf", "svg"):
        name = f"fig_original_vs_replication.{ext}"
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes(), name
    assert (outs[0] / "report.html").read_bytes() == (outs[1] / "report.html").read_bytes()


def test_no_original_without_a_protocol(ledger_path):
    from mpreg.analysis import counts as C
    from mpreg.analysis import report as R

    ds = C.from_ledger(f"sqlite:///{ledger_path}")
    try:
        doc = R.build(ds)
    finally:
        ds.ledger.close()
    assert doc["original_comparison"] is None and R.original_table(doc) is None
    assert R.build(C.from_paper())["original_comparison"] is None


def test_report_with_unshipped_original_counts_says_why(tmp_path):
    """A protocol naming original counts that mpreg does not ship: the report is still
    written, without the comparison, and says why in its notes."""
    from replicate_synth import protocol_text

    from mpreg.analysis import counts as C
    from mpreg.analysis import report as R

    st = Study(tmp_path, protocol_text(**{"analysis.original_counts": "paper/absent.csv"}))
    st.append(st.records())
    st.ledger.close()
    ds = C.from_ledger(st.url)
    try:
        doc = R.build(ds)
    finally:
        ds.ledger.close()
    assert doc["original_comparison"] is None
    assert any("Original beside replication not shown" in n and "absent.csv" in n
               for n in doc["notes"])  # fmt: skip
    # the smoke protocol's own (shipped) counts: the comparison is there
    ok = tmp_path / "ok"
    ok.mkdir()
    st2 = Study(ok)
    st2.append(st2.records())
    st2.ledger.close()
    ds = C.from_ledger(st2.url)
    try:
        oc = R.build(ds)["original_comparison"]
    finally:
        ds.ledger.close()
    assert oc is not None and oc["hypotheses"][0]["original"]["estimate"] == 0.05
