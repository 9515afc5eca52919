"""The original study's published result beside this replication (`original_figure`): the
preregistered differences, the between-studies difference with its reading, both studies' rates.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from mpreg.analysis.figure_base import (
    _caption,
    _factorial_label,
    _group_lines,
    _head,
    _layout,
    _margin_text,
    _style_axis,
    _wrap,
    new_figure,
    rate_label,
)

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


STUDIES = (("original", ORIGINAL_STYLE, 0.17), ("replication", REPLICATION_STYLE, -0.17))


def original_figure(comp: Mapping[str, Any], replication: Mapping[str, Any] | None = None,
                    context: str = ""):  # fmt: skip
    """Original beside replication: the preregistered differences (one-sided hypotheses with
    their bound), the between-studies difference with its reading, and both studies' rates."""
    from matplotlib.lines import Line2D

    hyps = comp["hypotheses"]
    rates = comp["settings"]
    nrows = max(len(hyps), len(rates), 1)
    fig, (ax_d, ax_b, ax_r) = new_figure(
        (15.0, 0.8 * nrows + 3.2), 1, 3, gridspec_kw={"width_ratios": [1.0, 0.8, 0.9]}
    )
    _differences_panel(ax_d, hyps)
    declared = (replication or {}).get("unit") or "trial"
    drawn_units = _between_panel(ax_b, hyps, replication, declared)
    _rates_panel(ax_r, rates)
    for ax in (ax_d, ax_b, ax_r):
        _style_axis(ax)
    handles = [
        Line2D([], [], color=st["color"], marker=st["fmt"], mfc=st["mfc"], linestyle="-",
               label=st["label"])
        for _, st, _ in STUDIES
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


def _differences_panel(ax_d, hyps) -> None:
    """Left: each study's preregistered difference, a one-sided one from its bound."""
    bounds = [0.0]
    for h in hyps:
        for key, _, _ in STUDIES:
            if h[key] is not None:
                bounds += [100 * h[key]["low"], 100 * h[key]["high"]]
    lo, hi = min(bounds), max(bounds)
    pad = 0.08 * (hi - lo or 10.0)
    xlim_d = (lo - pad, hi + pad)
    ys = list(range(len(hyps)))[::-1]
    for y, h in zip(ys, hyps, strict=True):
        for key, style, dy in STUDIES:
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


def _between_panel(ax_b, hyps, replication, declared: str) -> set[str]:
    """Middle: the between-studies difference at the trial level (the MOVER interval) and,
    when the report has it, the run level, each with its reading; returns the units drawn."""
    rep = {h["name"]: h for h in (replication or {}).get("hypotheses") or []}
    ys = list(range(len(hyps)))[::-1]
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
    return drawn_units


def _rates_panel(ax_r, rates) -> None:
    """Right: both studies' success rates per setting (Wilson), the 2 x 2 first."""
    ys = list(range(len(rates)))[::-1]
    for y, r in zip(ys, rates, strict=True):
        for key, style, dy in STUDIES:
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
