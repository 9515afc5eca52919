"""Figures (matplotlib on an Agg canvas, no pyplot; imported inside each function so the CLI
stays fast): Fig. 2, per condition, executed motion; the original beside the replication is in
`figure_original`, what they share in `figure_base`, writing the files in `figure_files`.

Each builder returns the matplotlib Figure, so tests can read its text; ``save`` writes PNG,
PDF and SVG; ``svg_text`` gives the SVG markup for the self-contained HTML report.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from mpreg.analysis.figure_base import (  # noqa: F401 (re-exported: the figures' API)
    CAPTION_GID,
    _basename,
    _caption,
    _factorial_label,
    _factorial_order,
    _group_lines,
    _head,
    _layout,
    _margin_text,
    _style_axis,
    _wrap,
    context_line,
    design_effects,
    new_figure,
    rate_label,
)
from mpreg.analysis.figure_files import (  # noqa: F401 (re-exported)
    _REPRODUCIBLE,
    _metadata,
    close,
    figure_texts,
    save,
    save_with_svg,
    svg_text,
)
from mpreg.analysis.figure_original import original_figure  # noqa: F401 (re-exported)

FIG2_CAPTION = (
    "Dots: each training run's success rate; diamonds: the setting's pooled rate; bars: "
    "{interval}. Overlapping intervals are not a test of a difference, and a tie is not "
    "equivalence; these marginal intervals are not confidence intervals for differences."
)
WILSON_TRIAL = "two-sided Wilson {conf:g}% intervals treating every trial as independent ({why})"
WILSON_DEFF = (
    "two-sided Wilson {conf:g}% intervals on the effective sample size n/D, design effect "
    "D = 1 + (m - 1) x ICC per setting (m trials per training run; pooled between-run ICC "
    "{icc:.3f}, ANOVA estimator): D = {deffs}"
)

# Readable metric names for the figures (the ledger's column names are for tables).
# The sign of the log dimensionless jerk follows sim/metrics.py (ln of the dimensionless
# jerk integral, no minus sign): its values are positive and larger means jerkier.
METRIC_LABELS: dict[str, str] = {
    "executed_jerk_rms": "RMS jerk of the executed path (m/s³)",
    "log_dimensionless_jerk": "Log dimensionless jerk (lower is smoother)",
    "sc_exponent": "Speed-curvature exponent β (two-thirds law: −1/3)",
    "sc_r2": "R² of the speed-curvature fit",
    "peak_contact_force": "Peak wrist force during insertion (N)",
    "mean_contact_force": "Mean wrist force during insertion (N)",
    "duration_s": "Trial duration (s; a failure can run to the time budget)",
    "path_length": "Executed end-effector path length (m)",
}
TWO_THIRDS = -1.0 / 3.0


def _wilson_eff(k: float, n: float, confidence: float, deff: float) -> tuple[float, float]:
    """Wilson interval on the effective counts k/D of n/D (statsmodels)."""
    from statsmodels.stats.proportion import proportion_confint

    lo, hi = proportion_confint(k / deff, n / deff, alpha=1 - confidence, method="wilson")
    return float(lo), float(hi)


def _interval_panel(ax, rows, confidence, icc=None, m_per_run=None, runs=None,
                    label_size=8.5) -> dict[str, float]:  # fmt: skip
    """Rows top to bottom on a 0-100 % axis: run dots, pooled diamond, interval, label in the
    right margin. Returns the design effect used per setting (1.0 when none applies)."""
    n = len(rows)
    ys = list(range(n))[::-1]  # first row at the top
    used: dict[str, float] = {}
    bars: list[tuple[float, float, float, float]] = []
    for y, r in zip(ys, rows, strict=True):
        m = (m_per_run or {}).get(r["setting"])
        deff = 1.0
        if icc is not None and m:
            # per-condition rows: the run's trials in this cell (the setting's m scaled)
            m_cell = m if runs is not None else max(1.0, m * r["trials"] / r["_setting_n"])
            deff = 1.0 + (m_cell - 1.0) * icc
        used[r["setting"]] = deff
        if deff > 1.0:
            lo, hi = _wilson_eff(r["successes"], r["trials"], confidence, deff)
        else:
            lo, hi = r["wilson_low"], r["wilson_high"]
        rate = 100 * r["rate"]
        bars.append((rate, y, rate - 100 * lo, 100 * hi - rate))
        mine = [x for x in (runs or []) if x["setting"] == r["setting"]]
        for i, x in enumerate(mine):
            dy = 0.22 * ((i + 0.5) / len(mine) - 0.5) - 0.25
            ax.plot(100 * x["rate"], y + dy, "o", color="#d95f02", markersize=4.5, alpha=0.9,
                    zorder=4)  # fmt: skip
        _margin_text(ax, y, rate_label(r["successes"], r["trials"]), fontsize=label_size)
    if bars:  # one errorbar call for every row (a call per row cost a third of the figure)
        x, yb, el, eh = (list(c) for c in zip(*bars, strict=True))
        ax.errorbar(
            x, yb, xerr=[el, eh], fmt="D", color="#1f4e79", ecolor="#1f4e79",
            elinewidth=1.8, capsize=4, markersize=6, zorder=3,
        )  # fmt: skip
    from mpreg.ledger.vocabulary import setting_label

    ax.set_yticks(ys)
    ax.set_yticklabels(
        [_factorial_label(r["setting"], r.get("label") or setting_label(r["setting"]))
         for r in rows], fontsize=label_size,
    )  # fmt: skip
    _group_lines(ax, rows, ys)
    ax.set_xlim(0.0, 100.0)
    ax.set_xticks([0, 25, 50, 75, 100])
    ax.set_ylim(-0.7, n - 0.4)
    _style_axis(ax)
    return used


def _interval_text(confidence: float, icc: float | None, used: Mapping[str, float],
                   why: str) -> str:  # fmt: skip
    if icc is None or not any(d > 1.0 for d in used.values()):
        return WILSON_TRIAL.format(conf=100 * confidence, why=why)
    vals = {f"{d:.2f}" for d in used.values()}
    if len(vals) == 1:
        deffs = f"{vals.pop()} for every setting"
    else:
        deffs = ", ".join(f"{d:.2f} ({s})" for s, d in used.items())
    return WILSON_DEFF.format(conf=100 * confidence, icc=icc, deffs=deffs)


def fig2(
    rows: Sequence[Mapping[str, Any]],
    confidence: float = 0.95,
    paper: bool = False,
    title: str | None = None,
    context: str = "",
    runs: Sequence[Mapping[str, Any]] | None = None,
    icc: float | None = None,
    m_per_run: Mapping[str, float] | None = None,
):
    """Fig. 2: one row per setting (the 2 x 2 first), each training run's rate as a dot, the
    pooled rate with a design-effect-aware interval (Wilson on n/D), on a 0-100 % axis."""
    rows = _factorial_order(rows)
    fig, ax = new_figure((8.5, 0.62 * len(rows) + 2.6))
    used = _interval_panel(ax, rows, confidence, icc, m_per_run, runs or [])
    ax.set_xlabel("Insertion success rate (%)")
    why = ("published counts carry no run structure" if paper
           else "no between-run ICC estimated")  # fmt: skip
    caption = FIG2_CAPTION.format(interval=_interval_text(confidence, icc, used, why))
    if not runs:
        caption = caption.replace("Dots: each training run's success rate; diamonds", "Diamonds")
    if runs:
        from matplotlib.lines import Line2D

        handles = [Line2D([], [], color="#d95f02", marker="o", linestyle="none",
                          label="one training run"),
                   Line2D([], [], color="#1f4e79", marker="D", linestyle="-",
                          label="pooled rate, design-effect interval")]  # fmt: skip
        fig.legend(handles=handles, loc="upper right", ncol=2, fontsize=8, frameon=False,
                   bbox_to_anchor=(0.99, 1 - 0.62 / fig.get_figheight()))  # fmt: skip
    _head(fig, title or "Insertion success by regularization setting", context)
    _caption(fig, caption)
    _layout(fig, 0.75, 0.75)
    return fig


def condition_figure(
    condition_rows: Sequence[Mapping[str, Any]],
    confidence: float = 0.95,
    context: str = "",
    icc: float | None = None,
    m_per_run: Mapping[str, float] | None = None,
    setting_n: Mapping[str, int] | None = None,
):
    """Small multiples: one panel per condition, settings as rows (the 2 x 2 first), the same
    0-100 % axis and interval as Fig. 2 (the run's trials in the cell set the design effect)."""
    conds = list(dict.fromkeys(r["condition"] for r in condition_rows))
    ncol = min(2, len(conds))
    nrow = math.ceil(len(conds) / ncol)
    n_set = len({r["setting"] for r in condition_rows})
    fig, axes = new_figure(
        (6.6 * ncol, (0.55 * n_set + 1.2) * nrow + 1.8), nrow, ncol, squeeze=False
    )
    for ax in axes.flat[len(conds) :]:
        ax.set_visible(False)
    used: dict[str, float] = {}
    for ax, cond in zip(axes.flat, conds, strict=False):
        rows = [dict(r) for r in condition_rows if r["condition"] == cond]
        for r in rows:
            r["_setting_n"] = (setting_n or {}).get(r["setting"], r["trials"])
        rows = _factorial_order(rows)
        for s, d in _interval_panel(ax, rows, confidence, icc, m_per_run, None, 7.5).items():
            used[s] = max(used.get(s, 1.0), d)
        ax.set_title(f"condition: {cond}", fontsize=10)
        ax.set_xlabel("Success rate (%)", fontsize=8)
    text = _interval_text(confidence, icc, used, "no between-run ICC estimated")
    if "design effect" in text:
        text = text.split(": D =")[0] + " (m: the run's trials in the condition)"
    caption = (
        f"Diamonds: success rate within the condition; bars: {text}. Per-condition samples are "
        "small; the pooled results say nothing per condition."
    )
    _head(fig, "Insertion success by setting within each evaluation condition", context)
    _caption(fig, caption, 200)
    _layout(fig, 0.75, 0.55)
    return fig


def metrics_figure(motion: Mapping[str, Any], context: str = ""):
    """Per metric: successes and failures apart (failures run to the time budget), median
    and IQR per setting, n of each in the row label; the two-thirds law's −1/3 drawn."""
    from mpreg.ledger.vocabulary import setting_label

    metrics = list(dict.fromkeys(r["metric"] for r in motion["per_setting"]))
    assoc = {(a["metric"], a["setting"]): a for a in motion.get("association") or []}
    ncol = 2 if len(metrics) > 1 else 1
    nrow = math.ceil(len(metrics) / ncol)
    settings = list(dict.fromkeys(r["setting"] for r in motion["per_setting"]))
    fig, axes = new_figure((6.4 * ncol, (0.62 * len(settings) + 1.1) * nrow + 1.6), nrow,
                           ncol, squeeze=False)  # fmt: skip
    for ax in axes.flat[len(metrics) :]:
        ax.set_visible(False)
    styles = (("success", "o", "#1b7837", "#1b7837", 0.17),
              ("failure", "s", "#b2182b", "white", -0.17))  # fmt: skip
    for ax, m in zip(axes.flat, metrics, strict=False):
        rows = _factorial_order([{"setting": s} for s in settings
                                 if any(r["metric"] == m and r["setting"] == s
                                        for r in motion["per_setting"])])  # fmt: skip
        ys = list(range(len(rows)))[::-1]
        labels = []
        points: dict[str, list[tuple[float, float, float, float]]] = {k[0]: [] for k in styles}
        for y, r in zip(ys, rows, strict=True):
            a = assoc.get((m, r["setting"])) or {}
            for key, _mk, _col, _mfc, dy in styles:
                med = a.get(f"median_{key}")
                if med is None:
                    continue
                q1, q3 = a.get(f"q1_{key}", med), a.get(f"q3_{key}", med)
                points[key].append((med, y + dy, med - q1, q3 - med))
            labels.append(
                f"{setting_label(r['setting'])}\n"
                f"n = {a.get('n_success', 0)} succ. / {a.get('n_failure', 0)} fail."
            )
        for key, mk, col, mfc, _dy in styles:  # one errorbar call per outcome and panel
            if points[key]:
                x, yb, el, eh = (list(c) for c in zip(*points[key], strict=True))
                ax.errorbar(x, yb, xerr=[el, eh], fmt=mk, color=col, mfc=mfc, capsize=3,
                            markersize=5, elinewidth=1.4)  # fmt: skip
        ax.set_yticks(ys)
        ax.set_yticklabels(labels, fontsize=7.5)
        _group_lines(ax, rows, ys)
        ax.set_ylim(-0.6, len(rows) - 0.4)
        if m == "sc_exponent":
            ax.axvline(TWO_THIRDS, color="#555555", linestyle=":", linewidth=1.2)
            ax.annotate("−1/3 (two-thirds law)", xy=(TWO_THIRDS, 1.0),
                        xycoords=("data", "axes fraction"), xytext=(3, -2),
                        textcoords="offset points", fontsize=7, va="top")  # fmt: skip
        ax.set_title(METRIC_LABELS.get(m, m.replace("_", " ")), fontsize=9)
        _style_axis(ax)
    from matplotlib.lines import Line2D

    names = {"success": "successes", "failure": "failures"}
    handles = [Line2D([], [], color=c, marker=mk, mfc=mfc, linestyle="-", label=names[key])
               for key, mk, c, mfc, _ in styles]  # fmt: skip
    fig.legend(handles=handles, loc="upper right", ncol=2, fontsize=8, frameon=False,
               bbox_to_anchor=(0.99, 1 - 0.62 / fig.get_figheight()))  # fmt: skip
    caption = (
        "Points: median; bars: interquartile range (q1-q3), successes and failures of each "
        "setting apart (a failed trial can run to the time budget, so pooling them would mix "
        "outcome with motion). Metrics are recorded, not randomized: descriptive only."
    )
    if "log_dimensionless_jerk" in metrics:
        caption += (" The log dimensionless jerk is ln(T³ ∫|jerk|² dt / v_peak²) as "
                    "sim/metrics.py computes it (no minus sign): larger is jerkier, lower is "
                    "smoother.")  # fmt: skip
    if "sc_exponent" in metrics:
        caption += " Dotted line: −1/3, the two-thirds law's speed-curvature exponent."
    _head(fig, "Executed motion per setting: successes and failures apart", context)
    _caption(fig, caption, 200)
    _layout(fig, 0.8, 0.55)
    return fig
