"""Figures carry the expected text; the cell-level model equals the trial-level fit (the cells
against the raw corrections: tests/ledger/test_readout.py)."""

from __future__ import annotations

import numpy as np
import pytest

from mpreg.analysis import figures as F
from mpreg.analysis import report as R
from mpreg.analysis.counts import from_ledger, from_paper
from mpreg.analysis.model import logistic_model
from mpreg.ledger.store import Ledger


def test_fig2_paper_labels_axis_and_caption(tmp_path):
    doc = R.build(from_paper())
    fig = F.fig2(doc["settings"], paper=True, context=F.context_line(doc))
    texts = F.figure_texts(fig)
    for label in ("87.5% (70/80)", "86.3% (69/80)", "82.5% (66/80)", "83.8% (67/80)"):
        assert label in texts
    assert texts.count("87.5% (70/80)") == 2
    ax = fig.axes[0]
    assert ax.get_xlim() == (0.0, 100.0)  # one axis convention for every success rate
    ticks = [t.get_text().split("\n")[0] for t in ax.get_yticklabels()]
    assert ticks == ["Full", "Jerk only", "Speed-curvature only", "Neither", "Generic smoothness"]
    # Table I order top to bottom: the first setting has the largest y.
    ys = [t.get_position()[1] for t in ax.get_yticklabels()]
    assert ys == sorted(ys, reverse=True)
    assert any("not a test" in t for t in texts)
    assert any("published counts" in t and "n = 400 trials" in t for t in texts)
    paths = F.save(fig, tmp_path, "fig2")
    assert [p.suffix for p in paths] == [".png", ".pdf", ".svg"]
    assert all(p.stat().st_size > 1000 for p in paths)
    F.close(fig)


def test_each_file_is_one_render_and_no_pyplot(tmp_path):
    """A built figure keeps no layout engine (savefig would draw it twice: once to lay it out,
    once to write it) and is not pyplot's; PNG, PDF and SVG with the inline SVG: 3 draws."""
    import sys

    doc = R.build(from_paper())
    fig = F.fig2(doc["settings"], paper=True, context=F.context_line(doc))
    assert fig.get_layout_engine() is None
    draws = []
    original = fig.draw

    def counting(renderer):
        draws.append(type(renderer).__name__)
        return original(renderer)

    fig.draw = counting
    paths, svg = F.save_with_svg(fig, tmp_path, "fig2")
    assert len(draws) == 3 and len(paths) == 3 and svg.startswith("<svg")
    import matplotlib.pyplot  # noqa: F401 (imported here, after the figure: it lists none)

    assert sys.modules["matplotlib.pyplot"].get_fignums() == []
    F.close(fig)


def test_fig2_same_axis_for_other_data():
    rows = [R._with_interval({"setting": s, "successes": k, "trials": 40}, 0.95)
            for s, k in (("a", 10), ("b", 30))]  # fmt: skip
    fig = F.fig2(rows)
    assert fig.axes[0].get_xlim() == (0.0, 100.0)
    assert "25.0% (10/40)" in F.figure_texts(fig)
    F.close(fig)


def test_condition_and_metrics_figures(ledger_path):
    ds = from_ledger(f"sqlite:///{ledger_path}")
    doc = R.build(ds)
    ds.ledger.close()
    figs = {stem: fig for stem, _, fig in R.build_figures(doc)}
    assert set(figs) == {"fig2_success", "fig_conditions", "fig_metrics"}
    ctexts = F.figure_texts(figs["fig_conditions"])
    for cond in ("seen", "geometry", "pose", "lighting"):
        assert f"condition: {cond}" in ctexts
    r0 = doc["conditions"][0]
    assert F.rate_label(r0["successes"], r0["trials"]) in ctexts
    mtexts = F.figure_texts(figs["fig_metrics"])
    assert "RMS jerk of the executed path (m/s³)" in mtexts
    assert not any("executed_jerk_rms" in t for t in mtexts)  # no raw column names
    for fig in figs.values():
        F.close(fig)


def test_cell_model_equals_trial_level_logit(ledger_path):
    import statsmodels.api as sm

    from mpreg.ledger.vocabulary import FACTORIAL

    ds = from_ledger(f"sqlite:///{ledger_path}")
    trials = [t for t in ds.ledger.trials(include_excluded=False) if t["setting"] in FACTORIAL]
    ds.ledger.close()
    m = logistic_model(ds.cells)
    assert m["fitted"]
    conds = ["seen", "geometry", "pose", "lighting"]
    x = np.array(
        [
            [
                1,
                FACTORIAL[t["setting"]][0],
                FACTORIAL[t["setting"]][1],
                FACTORIAL[t["setting"]][0] * FACTORIAL[t["setting"]][1],
                *(t["condition"] == c for c in conds[1:]),
            ]
            for t in trials
        ],
        dtype=float,
    )
    y = np.array([t["effective_success"] for t in trials], dtype=float)
    g = np.array([t["checkpoint_id"] for t in trials])
    res = sm.Logit(y, x).fit(disp=0, cov_type="cluster", cov_kwds={"groups": g})
    est = [c["estimate"] for c in m["coefficients"]]
    se = [c["se"] for c in m["coefficients"]]
    assert est == pytest.approx(list(res.params), abs=1e-6)
    assert se == pytest.approx(list(res.bse), rel=1e-5)


def test_model_separation_reports_null():
    cells = [
        {"setting": s, "condition": c, "checkpoint_id": i, "trials": 10,
         "successes": 10 if s == "full" else 5}
        for i, s in enumerate(("full", "jerk_only", "curvature_only", "neither"))
        for c in ("seen", "pose")
    ]  # fmt: skip
    m = logistic_model(cells)
    assert m["fitted"] is False and m["coefficients"] is None and "separation" in m["reason"]
    m = logistic_model([c for c in cells if c["setting"] != "neither"])
    assert m["fitted"] is False and "neither" in m["reason"]


def test_model_drops_a_separated_condition_and_says_so():
    rng = np.random.default_rng(2)
    cells = [
        {"setting": s, "condition": c, "checkpoint_id": i, "trials": 20,
         "successes": 0 if c == "pose" else int(rng.integers(4, 17))}
        for i, s in enumerate(("full", "jerk_only", "curvature_only", "neither"))
        for c in ("seen", "geometry", "pose")
    ]  # fmt: skip
    m = logistic_model(cells)
    assert m["fitted"] is True
    assert m["dropped_conditions"] == [{"condition": "pose", "successes": 0, "trials": 80}]
    assert any("'pose' is left out" in n for n in m["notes"])
    assert [c["term"] for c in m["coefficients"]][4:] == ["condition[geometry]"]
    assert m["n_trials"] == 160
    # The kept coefficients approach the fit with pose included as pose's rate goes to 0.
    import statsmodels.api as sm

    from mpreg.ledger.vocabulary import FACTORIAL

    rows, ys = [], []
    for c in cells:
        j, k = FACTORIAL[c["setting"]]
        succ = c["successes"] if c["condition"] != "pose" else 1e-7 * c["trials"]
        rows.append([1, j, k, j * k, c["condition"] == "geometry", c["condition"] == "pose"])
        ys.append([succ, c["trials"] - succ])
    res = sm.GLM(np.array(ys), np.array(rows, dtype=float), family=sm.families.Binomial()).fit()
    est = [c["estimate"] for c in m["coefficients"]]
    assert est == pytest.approx(list(res.params[:5]), abs=1e-4)
    only_pose = [c for c in cells if c["condition"] == "pose"]
    m = logistic_model(only_pose)
    assert m["fitted"] is False and "pose" in m["reason"]


def test_single_checkpoint_uses_model_based_se():
    rng = np.random.default_rng(1)
    cells = [
        {"setting": s, "condition": c, "checkpoint_id": i, "trials": 20,
         "successes": int(rng.integers(5, 16))}
        for i, s in enumerate(("full", "jerk_only", "curvature_only", "neither"))
        for c in ("seen", "pose")
    ]  # fmt: skip
    m = logistic_model(cells)
    assert m["fitted"] and m["se_type"].startswith("model-based")


def test_motion_summary_matches_trials_with_corrections(ledger_path):
    ledger = Ledger.open(f"sqlite:///{ledger_path}")
    ledger.correct(2, "exclude", "x", "t")
    t3 = ledger.trials(limit=3)[2]
    ledger.correct(3, "relabel", "x", "t", new_success=not t3["success"])
    ledger.close()
    ds = from_ledger(f"sqlite:///{ledger_path}")
    doc = R.build(ds)
    kept = ds.ledger.trials(include_excluded=False)
    ds.ledger.close()
    rows = {(r["setting"], r["metric"]): r for r in doc["motion"]["per_setting"]}
    assoc = {(r["setting"], r["metric"]): r for r in doc["motion"]["association"]}
    for s in ("full", "generic"):
        v = np.array([t["executed_jerk_rms"] for t in kept if t["setting"] == s])
        ok = np.array([t["effective_success"] for t in kept if t["setting"] == s])
        r = rows[(s, "executed_jerk_rms")]
        assert r["n"] == v.size and r["median"] == pytest.approx(float(np.median(v)))
        assert r["q1"] == pytest.approx(float(np.quantile(v, 0.25)))
        a = assoc[(s, "executed_jerk_rms")]
        assert a["n_success"] == int(ok.sum()) and a["n_failure"] == int((~ok).sum())
    pooled = assoc[("(pooled)", "duration_s")]
    assert pooled["n_success"] + pooled["n_failure"] == len(kept)
