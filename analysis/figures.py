"""Figures (matplotlib, Agg backend; imported inside each function so the CLI stays fast).

Each builder returns the matplotlib Figure, so tests can read its text; ``save`` writes PNG,
PDF and SVG; ``svg_text`` gives the SVG markup for the self-contained HTML report.
"""

from __future__ import annotations

import io
import math
import re
from collections.abc import Mapping, Sequence
from decimal import ROUND_HALF_UP, Decimal
from fractions import Fraction
from pathlib import Path
from typing import Any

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
CAPTION_GID = "mpreg-caption"  # the caption's SVG group id (the files have it, the page not)


def rate_label(successes: int, trials: int) -> str:
    """``87.5% (70/80)``: the rate to one decimal (half up, exact), then the counts."""
    pct = Decimal(Fraction(100 * successes, trials).numerator) / Decimal(
        Fraction(100 * successes, trials).denominator
    )
    return f"{pct.quantize(Decimal('0.1'), rounding=ROUND_HALF_UP)}% ({successes}/{trials})"


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _basename(url: str) -> str:
    """The last path part of a ledger URL or path (a reader has no file at the full path)."""
    tail = re.sub(r"^[a-z0-9+]+://", "", url.strip(), flags=re.I).rstrip("/")
    tail = tail.split("?", 1)[0]
    return tail.rsplit("/", 1)[-1] or tail


def context_line(doc: Mapping[str, Any]) -> str:
    """What a figure is of: the study (protocol title and version) or the paper's published
    counts, the ledger head, and n with its unit, so a figure pasted alone still says it."""
    src = doc.get("source") or {}
    settings = doc.get("settings") or []
    n = sum(int(r["trials"]) for r in settings)
    if src.get("kind") == "paper":
        return (
            f"Seed paper's published counts (Fig. 2 / Table I), not this software's trials; "
            f"n = {n} trials, unit: trial (no training-run structure published)"
        )
    parts = []
    proto = ((doc.get("scope") or {}).get("protocol")) or None
    if proto:
        parts.append(f"{proto.get('title', 'study')} — protocol v{proto.get('version', '?')}")
    head = src.get("ledger_head")
    name = src.get("ledger_name")
    if head:
        count, _, digest = str(head).partition(":")
        short = f"{count}:{digest[:12]}" if digest else str(head)
        parts.append(f"ledger {name + ', ' if name else ''}head {short}")
    elif name:
        parts.append(f"ledger {name}")
    elif src.get("kind") == "counts":
        parts.append("counts file")
    runs = ((doc.get("training_runs") or {}).get("runs")) or []
    unit = f"n = {n} trials"
    if runs:
        unit += f" in {len(runs)} training runs"
        if proto:
            declared = (doc.get("run_level") or {}).get("unit") == "run"
            unit += "; the protocol's unit of inference: " + (
                "the training run" if declared else "the trial")  # fmt: skip
    parts.append(unit)
    return "; ".join(parts)


def _wrap(text: str, width: int) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, width)) if text else ""


def _margin_text(ax, y: float, text: str, **kw: Any) -> None:
    """Text just right of the axes at data height y (inside the layout, unlike an annotation
    in axes-fraction coordinates, so tight_layout leaves room for it)."""
    from matplotlib.transforms import blended_transform_factory

    ax.text(1.01, y, text, transform=blended_transform_factory(ax.transAxes, ax.transData),
            va="center", ha="left", **kw)  # fmt: skip


def _style_axis(ax) -> None:
    ax.grid(axis="x", color="#dddddd", linewidth=0.8)
    ax.set_axisbelow(True)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)


def _factorial_label(setting: str, label: str) -> str:
    """A setting's label with its place in the 2 x 2 (jerk x curvature) on a second line."""
    from mpreg.ledger.vocabulary import FACTORIAL

    if setting not in FACTORIAL:
        return f"{label}\n(outside the 2 × 2)" if setting == "generic" else label
    j, c = FACTORIAL[setting]
    return f"{label}\njerk {'on' if j else 'off'} · curvature {'on' if c else 'off'}"


def _factorial_order(rows: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """The 2 x 2 settings first (jerk on: full, jerk only; jerk off: curvature only,
    neither), then the rest in report order."""
    from mpreg.ledger.vocabulary import FACTORIAL

    order = list(FACTORIAL)
    inside = sorted((r for r in rows if r["setting"] in FACTORIAL),
                    key=lambda r: order.index(r["setting"]))  # fmt: skip
    return inside + [r for r in rows if r["setting"] not in FACTORIAL]


def _group_lines(ax, rows: Sequence[Mapping[str, Any]], ys: Sequence[float]) -> None:
    """Faint lines between the jerk-on pair, the jerk-off pair and the settings outside."""
    from mpreg.ledger.vocabulary import FACTORIAL

    def group(r):
        return FACTORIAL[r["setting"]][0] if r["setting"] in FACTORIAL else None

    for i in range(1, len(rows)):
        if group(rows[i]) != group(rows[i - 1]):
            ax.axhline((ys[i] + ys[i - 1]) / 2, color="#999999", linewidth=0.7,
                       linestyle="--")  # fmt: skip


def design_effects(doc: Mapping[str, Any]) -> tuple[float | None, dict[str, float]]:
    """(pooled between-run ICC, setting -> trials per run) from the report's training runs;
    (None, {}) when there is no run structure (published counts, a counts file)."""
    tr = doc.get("training_runs") or {}
    pooled = (tr.get("icc") or {}).get("pooled") or {}
    runs = tr.get("runs") or []
    if pooled.get("icc") is None or not runs:
        return None, {}
    per: dict[str, list[int]] = {}
    for r in runs:
        per.setdefault(r["setting"], []).append(int(r["trials"]))
    return max(0.0, float(pooled["icc"])), {s: sum(v) / len(v) for s, v in per.items()}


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
        ax.errorbar(
            rate, y, xerr=[[rate - 100 * lo], [100 * hi - rate]], fmt="D", color="#1f4e79",
            ecolor="#1f4e79", elinewidth=1.8, capsize=4, markersize=6, zorder=3,
        )  # fmt: skip
        mine = [x for x in (runs or []) if x["setting"] == r["setting"]]
        for i, x in enumerate(mine):
            dy = 0.22 * ((i + 0.5) / len(mine) - 0.5) - 0.25
            ax.plot(100 * x["rate"], y + dy, "o", color="#d95f02", markersize=4.5, alpha=0.9,
                    zorder=4)  # fmt: skip
        _margin_text(ax, y, rate_label(r["successes"], r["trials"]), fontsize=label_size)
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


def _head(fig, title: str, context: str) -> None:
    """Title and the what-it-is-of line at the top left."""
    fig.suptitle(title, fontsize=11, x=0.01, y=0.995, ha="left", va="top", fontweight="bold")
    if context:
        fig.text(0.01, 0.995 - 0.27 / fig.get_figheight(), _wrap(context, 150), fontsize=7.5,
                 ha="left", va="top", color="#333333")  # fmt: skip


def _caption(fig, text: str, width: int = 160) -> None:
    """The caption under the figure, kept on the figure for tests and the HTML report
    (which draws it once, as HTML text: see `save_with_svg`)."""
    art = fig.text(0.01, 0.005, _wrap(text, width), fontsize=7.5, ha="left", va="bottom",
                   gid=CAPTION_GID)  # fmt: skip
    fig._mpreg_caption = text
    fig._mpreg_caption_artist = art


def _layout(fig, top_in: float, bottom_in: float, w_pad: float = 3.0) -> None:
    """tight_layout inside the band the title, context and caption leave (the suptitle is
    kept out of the layout: its band is top_in)."""
    h = fig.get_figheight()
    fig._mpreg_caption_band_in = bottom_in  # what the page's inline copy crops (no caption)
    if fig._suptitle is not None:
        fig._suptitle.set_in_layout(False)
    fig.tight_layout(rect=(0, bottom_in / h, 1, 1 - top_in / h), w_pad=w_pad)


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
    plt = _plt()
    rows = _factorial_order(rows)
    fig, ax = plt.subplots(figsize=(8.5, 0.62 * len(rows) + 2.6))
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
    plt = _plt()
    conds = list(dict.fromkeys(r["condition"] for r in condition_rows))
    ncol = min(2, len(conds))
    nrow = math.ceil(len(conds) / ncol)
    n_set = len({r["setting"] for r in condition_rows})
    fig, axes = plt.subplots(
        nrow, ncol, figsize=(6.6 * ncol, (0.55 * n_set + 1.2) * nrow + 1.8), squeeze=False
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
    plt = _plt()
    from mpreg.ledger.vocabulary import setting_label

    metrics = list(dict.fromkeys(r["metric"] for r in motion["per_setting"]))
    assoc = {(a["metric"], a["setting"]): a for a in motion.get("association") or []}
    ncol = 2 if len(metrics) > 1 else 1
    nrow = math.ceil(len(metrics) / ncol)
    settings = list(dict.fromkeys(r["setting"] for r in motion["per_setting"]))
    fig, axes = plt.subplots(nrow, ncol, figsize=(6.4 * ncol, (0.62 * len(settings) + 1.1)
                             * nrow + 1.6), squeeze=False)  # fmt: skip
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
        for y, r in zip(ys, rows, strict=True):
            a = assoc.get((m, r["setting"])) or {}
            for key, mk, col, mfc, dy in styles:
                med = a.get(f"median_{key}")
                if med is None:
                    continue
                q1, q3 = a.get(f"q1_{key}", med), a.get(f"q3_{key}", med)
                ax.errorbar(med, y + dy, xerr=[[med - q1], [q3 - med]], fmt=mk, color=col,
                            mfc=mfc, capsize=3, markersize=5, elinewidth=1.4)  # fmt: skip
            labels.append(
                f"{setting_label(r['setting'])}\n"
                f"n = {a.get('n_success', 0)} succ. / {a.get('n_failure', 0)} fail."
            )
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


ORIGINAL_STYLE = {"color": "#8c8c8c", "fmt": "s", "mfc": "white", "label": "original (published)"}
REPLICATION_STYLE = {"color": "#1f4e79", "fmt": "o", "mfc": "#1f4e79", "label": "replication"}
ORIGINAL_CAPTION = (
    "Grey squares: the original study's published counts; blue circles: this replication's "
    "analysed trials. Left: preregistered differences (treatment − control, percentage "
    "points; {methods}); a one-sided hypothesis shows its one-sided bound (the bar runs from "
    "the bound to the arrow: unbounded on that side), a two-sided one its two-sided interval. "
    "Middle: the between-studies difference (replication − original) per hypothesis, "
    "{between}; the reading (consistent / inconsistent / inconclusive) follows the report's "
    "one rule. Right: success rates, Wilson {conf:g}% intervals, every trial independent."
)


def _pair_point(ax, y: float, est: float, low: float, high: float, style: dict) -> None:
    ax.errorbar(
        est, y, xerr=[[est - low], [high - est]], fmt=style["fmt"], color=style["color"],
        ecolor=style["color"], mfc=style["mfc"], elinewidth=1.5, capsize=3, markersize=6,
    )  # fmt: skip


def _one_sided(ax, y: float, est: float, bound: float, side: str, style: dict,
               xlim: tuple[float, float]) -> None:  # fmt: skip
    """A one-sided interval: a capped bar from the bound to the axis edge, an arrow there."""
    edge = xlim[1] if side == "lower" else xlim[0]
    ax.plot([bound, edge], [y, y], color=style["color"], linewidth=1.5)
    ax.plot([bound], [y], marker="|", color=style["color"], markersize=10, mew=1.8)
    ax.plot([edge], [y], marker=">" if side == "lower" else "<", color=style["color"],
            markersize=5)  # fmt: skip
    ax.plot([est], [y], marker=style["fmt"], color=style["color"], mfc=style["mfc"],
            markersize=6, linestyle="none")  # fmt: skip


def _hyp_label(h: Mapping[str, Any]) -> str:
    """``H1 (primary, one-sided): Jerk only has a higher success rate than neither``."""
    from mpreg.ledger.vocabulary import setting_label

    short = str(h["name"]).split("_", 1)[0]
    sided = "two-sided" if h.get("alternative", "two-sided") == "two-sided" else "one-sided"
    words = str(h.get("statement") or "").split(" (", 1)[0].rstrip(".")
    if not words:
        words = f"{setting_label(h['treatment'])} vs {setting_label(h['control'])}"
    return f"{short} ({h.get('role', '')}, {sided}):\n" + _wrap(words, 34)


def original_figure(comp: Mapping[str, Any], replication: Mapping[str, Any] | None = None,
                    context: str = ""):  # fmt: skip
    """Original beside replication: the preregistered differences (one-sided hypotheses with
    their bound), the between-studies difference with its reading, and both studies' rates."""
    plt = _plt()
    from matplotlib.lines import Line2D

    hyps = comp["hypotheses"]
    rates = comp["settings"]
    nrows = max(len(hyps), len(rates), 1)
    fig, (ax_d, ax_b, ax_r) = plt.subplots(
        1, 3, figsize=(15.0, 0.8 * nrows + 3.2), gridspec_kw={"width_ratios": [1.0, 0.8, 0.9]}
    )
    studies = (("original", ORIGINAL_STYLE, 0.17), ("replication", REPLICATION_STYLE, -0.17))
    bounds = [0.0]
    for h in hyps:
        for key, _, _ in studies:
            if h[key] is not None:
                bounds += [100 * h[key]["low"], 100 * h[key]["high"]]
    lo, hi = min(bounds), max(bounds)
    pad = 0.08 * (hi - lo or 10.0)
    xlim_d = (lo - pad, hi + pad)
    ys = list(range(len(hyps)))[::-1]
    for y, h in zip(ys, hyps, strict=True):
        for key, style, dy in studies:
            e = h[key]
            if e is None:
                continue
            est = 100 * e["estimate"]
            if h.get("alternative", "two-sided") != "two-sided" and e.get("bound") is not None:
                _one_sided(ax_d, y + dy, est, 100 * e["bound"], e.get("bound_side", "lower"),
                           style, xlim_d)  # fmt: skip
            else:
                _pair_point(ax_d, y + dy, est, 100 * e["low"], 100 * e["high"], style)
    ax_d.axvline(0.0, color="#444444", linewidth=0.9)
    ax_d.set_yticks(ys)
    ax_d.set_yticklabels([_hyp_label(h) for h in hyps], fontsize=7.5)
    ax_d.set_xlim(*xlim_d)
    ax_d.set_ylim(-0.6, len(hyps) - 0.4)
    ax_d.set_xlabel("Treatment − control (percentage points)")
    ax_d.set_title("Preregistered differences, each study", fontsize=10)
    # between studies: the trial-level MOVER interval and, when the report has it, the run's
    rep = {h["name"]: h for h in (replication or {}).get("hypotheses") or []}
    declared = (replication or {}).get("unit") or "trial"
    b_bounds = [0.0]
    marks = (("trial", "D", "white", 0.15), ("run", "D", "#1f4e79", -0.15))
    drawn_units = set()
    for y, h in zip(ys, hyps, strict=True):
        r = rep.get(h["name"]) or {}
        for unit, mk, mfc, dy in marks:
            block = r.get(unit)
            if block is None and unit == "trial":
                block = {"between_studies": h.get("between_studies"), "reading": h.get("reading")}
            b = (block or {}).get("between_studies")
            if not b or b.get("low") is None:
                continue
            drawn_units.add(unit)
            d, bl, bh = 100 * b["difference"], 100 * b["low"], 100 * b["high"]
            b_bounds += [bl, bh]
            ax_b.errorbar(d, y + dy, xerr=[[d - bl], [bh - d]], fmt=mk, color="#1f4e79",
                          mfc=mfc, capsize=3, markersize=5, elinewidth=1.4)  # fmt: skip
            tag = "run" if unit == "run" else "trial"
            strong = " ◀ declared" if unit == declared else ""
            _margin_text(ax_b, y + dy, f"{block.get('reading') or ''} ({tag}){strong}",
                         fontsize=7, fontweight="bold" if strong else "normal")  # fmt: skip
    blo, bhi = min(b_bounds), max(b_bounds)
    bpad = 0.08 * (bhi - blo or 10.0)
    ax_b.axvline(0.0, color="#444444", linewidth=0.9)
    ax_b.set_xlim(blo - bpad, bhi + bpad)
    ax_b.set_yticks(ys)
    ax_b.set_yticklabels([str(h["name"]).split("_", 1)[0] for h in hyps], fontsize=8)
    ax_b.set_ylim(-0.6, len(hyps) - 0.4)
    ax_b.set_xlabel("Replication − original (percentage points)")
    ax_b.set_title("Between studies (the test this figure is for)", fontsize=10)
    ys = list(range(len(rates)))[::-1]
    for y, r in zip(ys, rates, strict=True):
        for key, style, dy in studies:
            e = r[key]
            if e is None:
                continue
            _pair_point(ax_r, y + dy, 100 * e["rate"], 100 * e["wilson_low"],
                        100 * e["wilson_high"], style)  # fmt: skip
            _margin_text(ax_r, y + dy, rate_label(e["successes"], e["trials"]), fontsize=7,
                         color=style["color"])  # fmt: skip
    ax_r.set_yticks(ys)
    ax_r.set_yticklabels([_factorial_label(r["setting"], r["label"]) for r in rates],
                         fontsize=7.5)  # fmt: skip
    _group_lines(ax_r, rates, ys)
    ax_r.set_xlim(0.0, 100.0)
    ax_r.set_xticks([0, 25, 50, 75, 100])
    ax_r.set_ylim(-0.6, len(rates) - 0.4)
    ax_r.set_xlabel("Insertion success rate (%)")
    ax_r.set_title("Success per setting, both studies", fontsize=10)
    for ax in (ax_d, ax_b, ax_r):
        _style_axis(ax)
    handles = [
        Line2D([], [], color=st["color"], marker=st["fmt"], mfc=st["mfc"], linestyle="-",
               label=st["label"])
        for _, st, _ in studies
    ]  # fmt: skip
    fig.legend(handles=handles, loc="upper right", ncol=2, fontsize=8, frameon=False,
               bbox_to_anchor=(0.99, 1 - 0.62 / fig.get_figheight()))  # fmt: skip
    methods = sorted({f"{h['interval_method']}, {100 * h['confidence']:g}%" for h in hyps})
    units = []
    if "trial" in drawn_units:
        units.append("hollow diamond: every trial independent (MOVER from the four arms' "
                     "Wilson intervals)")  # fmt: skip
    if "run" in drawn_units:
        units.append("filled diamond: the training run as the unit (MOVER from the Welch "
                     "interval on run rates and the original's Newcombe interval)")  # fmt: skip
    between = "; ".join(units) + f"; the protocol's declared unit: {declared}"
    caption = ORIGINAL_CAPTION.format(methods="; ".join(methods) or "none", between=between,
                                      conf=100 * comp["confidence"])  # fmt: skip
    _head(fig, "The original study's published result beside this replication", context)
    _caption(fig, caption, 230)
    _layout(fig, 0.8, 0.7)
    return fig


def save(fig, out_dir: str | Path, stem: str) -> list[Path]:
    """Write ``stem``.png/.pdf/.svg into out_dir; returns the paths."""
    return save_with_svg(fig, out_dir, stem)[0]


def save_with_svg(fig, out_dir: str | Path, stem: str) -> tuple[list[Path], str]:
    """Write ``stem``.png/.pdf/.svg and return the paths and the inline SVG (`svg_text`),
    rendering the SVG once for both (each render of a figure costs as much as a file)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    import matplotlib

    with matplotlib.rc_context(_REPRODUCIBLE):
        for ext in ("png", "pdf"):
            p = out_dir / f"{stem}.{ext}"
            fig.savefig(p, dpi=150 if ext == "png" else None, metadata=_metadata(ext))
            paths.append(p)
        buf = io.StringIO()
        fig.savefig(buf, format="svg", metadata=_metadata("svg"))
    text = buf.getvalue()
    p = out_dir / f"{stem}.svg"
    p.write_bytes(text.encode("utf-8"))
    paths.append(p)
    if getattr(fig, "_mpreg_caption_artist", None) is not None:
        # the HTML report prints the caption once, as text under the figure
        cut = _without_group(text, CAPTION_GID)
        text = _crop_bottom(cut, fig) if cut is not None else svg_text(fig)
    start = text.find("<svg")
    return paths, text[start:] if start >= 0 else text


def _crop_bottom(svg: str, fig) -> str:
    """The inline SVG less the caption's band at the bottom (its height and viewBox cut by
    the band, in points), so the page shows no blank strip where the caption was drawn."""
    band = getattr(fig, "_mpreg_caption_band_in", None)
    m = re.search(r'height="([0-9.]+)pt" viewBox="0 0 ([0-9.]+) ([0-9.]+)"', svg)
    if not band or m is None:
        return svg
    h = float(m.group(1))
    new_h = max(1.0, h - 72.0 * band + 4.0)
    repl = f'height="{new_h:.6g}pt" viewBox="0 0 {m.group(2)} {new_h:.6g}"'
    return svg[: m.start()] + repl + svg[m.end() :]


def _without_group(svg: str, gid: str) -> str | None:
    """The SVG text without the ``<g id="gid">`` element (balanced on its nested groups), so
    the page's inline copy needs no second render; None when it is not found as expected."""
    start = svg.find(f'<g id="{gid}">')
    if start < 0:
        return None
    depth, i = 0, start
    for m in re.finditer(r"<g[\s>]|</g>", svg[start:]):
        depth += -1 if m.group(0) == "</g>" else 1
        if depth == 0:
            i = start + m.end()
            line = svg.rfind("\n", 0, start) + 1
            if not svg[line:start].strip():  # the element's own lines, indentation and all
                start = line
                if svg.startswith("\n", i):
                    i += 1
            return svg[:start] + svg[i:]
    return None


# A fixed salt for the SVG element ids (random per process otherwise), so the same figure
# gives the same bytes on every run and a reviewer's rerun can be compared with `cmp`.
_REPRODUCIBLE = {"svg.hashsalt": "mpreg"}


def _metadata(ext: str) -> dict[str, Any] | None:
    # Reproducible files: no creation date in PDF/SVG.
    if ext == "pdf":
        return {"CreationDate": None}
    if ext == "svg":
        return {"Date": None}
    return None


def svg_text(fig) -> str:
    """The figure as SVG markup for inlining in HTML (XML prolog and DOCTYPE stripped), without
    its caption: the page prints the caption once, as text (the files keep it: see `save`)."""
    import matplotlib

    buf = io.StringIO()
    art = getattr(fig, "_mpreg_caption_artist", None)
    if art is not None:
        art.set_visible(False)
    try:
        with matplotlib.rc_context(_REPRODUCIBLE):
            fig.savefig(buf, format="svg", metadata={"Date": None})
    finally:
        if art is not None:
            art.set_visible(True)
    text = buf.getvalue()
    if art is not None:
        text = _crop_bottom(text, fig)
    start = text.find("<svg")
    return text[start:] if start >= 0 else text


def close(fig) -> None:
    """Release a figure."""
    _plt().close(fig)


def figure_texts(fig) -> list[str]:
    """Every text string drawn on a figure (tick labels, annotations, titles, captions)."""
    from matplotlib.text import Text

    return [t.get_text() for t in fig.findobj(Text) if t.get_text() and t.get_visible()]
