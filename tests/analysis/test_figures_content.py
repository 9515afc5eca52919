"""What the figures show, read from the figure objects and the SVG: each says what it is of,
success rates on one 0-100 % axis with a design-effect interval and every training run as a
dot, the 2 x 2 visible, metrics labelled in words with the right LDJ sign and the -1/3 line,
the original figure's one-sided H1 bound and between-studies panel; the HTML page's order."""

from __future__ import annotations

import html as H
import re

import numpy as np
import pytest

from mpreg.analysis import figures as F
from mpreg.analysis import report as R
from mpreg.analysis.counts import from_ledger


@pytest.fixture(scope="module")
def v3(v3_url):
    """Study v3's report document and its figures (built once)."""
    ds = from_ledger(v3_url)
    doc = R.build(ds)
    ds.ledger.close()
    figs = {stem: (cap, fig) for stem, cap, fig in R.build_figures(doc)}
    yield doc, figs
    for _, fig in figs.values():
        F.close(fig)


def _bars(ax):
    """(x low, x high, y) of every horizontal error bar on an axis."""
    out = []
    for c in ax.containers:
        for seg in c.lines[2][0].get_segments():
            (x0, y0), (x1, _) = seg
            out.append((min(x0, x1), max(x0, x1), y0))
    return out


def test_every_figure_says_what_it_is_of(v3):
    doc, figs = v3
    assert set(figs) == {"fig2_success", "fig_conditions", "fig_metrics",
                         "fig_original_vs_replication"}  # fmt: skip
    head = doc["source"]["ledger_head"]
    count, _, digest = head.partition(":")
    for stem, (_, fig) in figs.items():
        text = " ".join(F.figure_texts(fig))
        assert "protocol v3.0.0" in text, stem
        assert f"head {count}:{digest[:12]}" in text, stem
        assert (
            "n = 960 trials in 15 training runs; the protocol's unit of inference: the trial"
            in text
        ), stem


def test_fig2_runs_as_dots_and_a_design_effect_interval(v3):
    doc, figs = v3
    caption, fig = figs["fig2_success"]
    ax = fig.axes[0]
    assert ax.get_xlim() == (0.0, 100.0)
    runs = doc["training_runs"]["runs"]
    dots = [ln for ln in ax.lines if ln.get_marker() == "o"]
    assert len(dots) == len(runs) == 15
    assert sorted(float(d.get_xdata()[0]) for d in dots) == pytest.approx(
        sorted(100 * r["rate"] for r in runs)
    )
    # the bar: Wilson on n/D, D = 1 + (m - 1) ICC, from the report's own pooled ICC
    from statsmodels.stats.proportion import proportion_confint

    icc = doc["training_runs"]["icc"]["pooled"]["icc"]
    top = next(r for r in doc["settings"] if r["setting"] == "full")
    m = top["trials"] / sum(1 for r in runs if r["setting"] == "full")
    d = 1 + (m - 1) * icc
    lo, hi = proportion_confint(top["successes"] / d, top["trials"] / d, method="wilson")
    y_top = max(b[2] for b in _bars(ax))
    x0, x1, _ = next(b for b in _bars(ax) if b[2] == y_top)
    assert (x0, x1) == pytest.approx((100 * lo, 100 * hi))
    assert x1 - x0 > 100 * (top["wilson_high"] - top["wilson_low"]) * 1.5  # D is about 3
    assert "design effect" in caption and f"{d:.2f} for every setting" in caption
    labels = [t.get_text() for t in ax.get_yticklabels()]
    assert labels[0] == "Full\njerk on · curvature on"
    assert labels[3] == "Neither\njerk off · curvature off"
    assert "outside the 2 × 2" in labels[4]


def test_conditions_share_the_axis_and_the_2x2(v3):
    _, figs = v3
    _, fig = figs["fig_conditions"]
    panels = [ax for ax in fig.axes if ax.get_visible()]
    assert len(panels) == 4
    for ax in panels:
        assert ax.get_xlim() == (0.0, 100.0)
        assert ax.get_yticklabels()[1].get_text() == "Jerk only\njerk on · curvature off"


def test_metrics_labels_sign_reference_line_and_outcomes_apart(v3):
    doc, figs = v3
    _, fig = figs["fig_metrics"]
    texts = F.figure_texts(fig)
    assert not any(re.search(r"\b[a-z]+_[a-z_0-9]+\b", t) for t in texts)  # no column names
    panels = {ax.get_title(): ax for ax in fig.axes if ax.get_visible()}
    # sim/metrics.py: LDJ = ln(T^3 / v_peak^2 * int |jerk|^2): positive, larger is jerkier
    ldj = [r["median"] for r in doc["motion"]["per_setting"]
           if r["metric"] == "log_dimensionless_jerk"]  # fmt: skip
    assert min(ldj) > 0
    assert "Log dimensionless jerk (lower is smoother)" in panels
    assert not any("more negative" in t for t in texts)
    sc = panels["Speed-curvature exponent β (two-thirds law: −1/3)"]
    vlines = [ln for ln in sc.lines if len(set(ln.get_xdata())) == 1 and ln.get_linestyle() == ":"]
    assert [float(v.get_xdata()[0]) for v in vlines] == pytest.approx([-1 / 3])
    dur = panels["Trial duration (s; a failure can run to the time budget)"]
    assoc = {a["setting"]: a for a in doc["motion"]["association"] if a["metric"] == "duration_s"}
    labels = [t.get_text() for t in dur.get_yticklabels()]
    a = assoc["full"]
    assert labels[0] == f"Full\nn = {a['n_success']} succ. / {a['n_failure']} fail."
    xs = sorted(float(np.asarray(c.lines[0].get_xdata())[0]) for c in dur.containers[:2])
    assert xs == pytest.approx(sorted([a["median_success"], a["median_failure"]]))
    assert a["median_failure"] > a["median_success"]  # failures run to the budget


def test_original_rows_in_words_one_sided_bound_and_between_studies(v3):
    doc, figs = v3
    caption, fig = figs["fig_original_vs_replication"]
    ax_d, ax_b, ax_r = fig.axes[:3]
    labels = [t.get_text() for t in ax_d.get_yticklabels()]
    assert labels[0].startswith("H1 (primary, one-sided):\nJerk only has a higher success")
    assert labels[1].startswith("H2 (secondary, two-sided):")
    assert not any("_" in t for t in labels)
    h1 = doc["original_comparison"]["hypotheses"][0]
    bound = 100 * h1["replication"]["bound"]
    edge = ax_d.get_xlim()[1]
    segs = [ln for ln in ax_d.lines if len(ln.get_xdata()) == 2]
    assert any(list(ln.get_xdata()) == pytest.approx([bound, edge]) for ln in segs)
    assert "Between studies" in ax_b.get_title()
    rep = {h["name"]: h for h in doc["replication"]["hypotheses"]}
    btexts = [t.get_text() for t in ax_b.texts]
    for h in doc["original_comparison"]["hypotheses"]:
        r = rep[h["name"]]
        assert any(t.startswith(f"{r['trial']['reading']} (trial)") for t in btexts)
        assert any(t.startswith(f"{r['run']['reading']} (run)") for t in btexts)
    mids = sorted(round((b[0] + b[1]) / 2, 6) for b in _bars(ax_b))
    assert len(mids) == 10
    assert ax_r.get_xlim() == (0.0, 100.0)
    assert "one-sided bound" in caption


@pytest.mark.slow
def test_html_verdict_first_caption_once_figures_after_tables(v3, tmp_path):
    doc, _ = v3
    R.write(doc, tmp_path)
    page = (tmp_path / "report.html").read_text()
    heads = re.findall(r"<h2>(.*?)</h2>", page)
    assert heads[0] == "Verdict" and heads[1] == "Success by setting"
    assert page.index("</table>") < page.index("<figure")  # a table before any figure
    fig2_at = page.index("<figure id='fig2_success'>")
    assert page.rindex("<h2>", 0, fig2_at) == page.index("<h2>Success by setting</h2>")
    for stem, cap, fig in R.build_figures(doc):
        F.close(fig)
        assert page.count(H.escape(cap)) == 1, stem
        file_svg = (tmp_path / f"{stem}.svg").read_text()
        assert f'id="{F.CAPTION_GID}"' in file_svg  # the file keeps its caption
    assert f'id="{F.CAPTION_GID}"' not in page  # the page prints each caption once, as text
    assert "sqlite://" not in page and str(tmp_path) not in page
    assert H.escape("the study's ledger (v3.db, head 960:") in page
    assert "sqlite://" not in (tmp_path / "report.md").read_text()


def test_inline_svg_is_the_file_without_its_caption_group(tmp_path):
    """The page's copy is the file's SVG minus the caption group only (balanced cut), and
    the same as rendering the figure with its caption hidden."""
    from mpreg.analysis.counts import from_paper

    doc = R.build(from_paper())
    fig = F.fig2(doc["settings"], paper=True, context=F.context_line(doc))
    _, inline = F.save_with_svg(fig, tmp_path, "f")
    whole = (tmp_path / "f.svg").read_text()
    assert f'id="{F.CAPTION_GID}"' in whole and f'id="{F.CAPTION_GID}"' not in inline
    assert inline.count("<g") == inline.count("</g>")
    assert inline == F.svg_text(fig)
    F.close(fig)


def test_layout_measured_once_writes_the_same_bytes(v3, tmp_path, monkeypatch):
    """`figure_base._measured_once` (each layout box measured once per tight layout) changes
    no byte of any figure file: the figures built without it write the same PNG and SVG; and
    the SVG keeps its text as text (searchable), not glyph outlines."""
    import contextlib

    from mpreg.analysis import figure_base

    doc, _ = v3

    def files(where):
        out = {}
        for stem, _, fig in R.build_figures(doc):
            for p in F.save(fig, tmp_path / where, stem, ("png", "svg")):
                out[p.name] = p.read_bytes()
            F.close(fig)
        return out

    once = files("once")
    monkeypatch.setattr(figure_base, "_measured_once", contextlib.nullcontext)
    assert files("plain") == once and len(once) == 8
    svg = once["fig2_success.svg"].decode()
    assert "<text" in svg and "Insertion success rate (%)" in svg and 'id="glyph' not in svg
