"""Figures (matplotlib, Agg backend; imported inside each function so the CLI stays fast).

Each builder returns the matplotlib Figure, so tests can read its text; ``save`` writes PNG,
PDF and SVG; ``svg_text`` gives the SVG markup for the self-contained HTML report.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from decimal import ROUND_HALF_UP, Decimal
from fractions import Fraction
from pathlib import Path
from typing import Any

FIG2_CAPTION = (
    "Points: success rates; bars: two-sided Wilson {conf:g}% confidence intervals. Overlapping "
    "intervals are not a test of a difference, and a tie is not equivalence; these marginal "
    "intervals are not confidence intervals for pairwise differences."
)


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


def _xlim(rows: Sequence[Mapping[str, Any]], paper: bool) -> tuple[float, float]:
    if paper:
        return 65.0, 100.0
    lo = min(100 * r["wilson_low"] for r in rows)
    hi = max(100 * r["wilson_high"] for r in rows)
    lo = max(0.0, 5 * math.floor((lo - 2) / 5))
    hi = min(100.0, 5 * math.ceil((hi + 2) / 5))
    if hi - lo < 10:
        lo, hi = max(0.0, lo - 5), min(100.0, hi + 5)
    return lo, hi


def _interval_panel(ax, rows, xlim, label_size=9.0, show_labels=True) -> None:
    n = len(rows)
    ys = list(range(n))[::-1]  # first row at the top
    for y, r in zip(ys, rows, strict=True):
        rate, lo, hi = 100 * r["rate"], 100 * r["wilson_low"], 100 * r["wilson_high"]
        ax.errorbar(
            rate, y, xerr=[[rate - lo], [hi - rate]], fmt="o", color="#1f4e79",
            ecolor="#1f4e79", elinewidth=1.6, capsize=4, markersize=6,
        )  # fmt: skip
        if show_labels:
            ax.annotate(
                rate_label(r["successes"], r["trials"]),
                xy=(min(hi, xlim[1]), y), xytext=(6, 0), textcoords="offset points",
                va="center", ha="left", fontsize=label_size,
            )  # fmt: skip
    ax.set_yticks(ys)
    ax.set_yticklabels([r.get("label") or r["setting"] for r in rows])
    ax.set_xlim(*xlim)
    ax.set_ylim(-0.6, n - 0.4)
    ax.grid(axis="x", color="#dddddd", linewidth=0.8)
    ax.set_axisbelow(True)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)


def fig2(
    rows: Sequence[Mapping[str, Any]],
    confidence: float = 0.95,
    paper: bool = False,
    title: str | None = None,
):
    """Fig. 2: one row per setting (report order), rate with Wilson bars, labelled."""
    plt = _plt()
    xlim = _xlim(rows, paper)
    # Leave room on the right for the labels: widen the axis by a fraction when fitted.
    if not paper:
        xlim = (xlim[0], min(100.0, xlim[1] + 0.18 * (xlim[1] - xlim[0])))
    fig, ax = plt.subplots(figsize=(7.5, 0.55 * len(rows) + 2.0))
    _interval_panel(ax, rows, xlim)
    ax.set_xlabel("Insertion success rate (%)")
    ax.set_title(title or "Pooled insertion success by regularization setting", fontsize=11)
    caption = FIG2_CAPTION.format(conf=100 * confidence)
    if paper:
        caption += " Axis spans 65-100% for readability."
    fig.text(0.01, 0.01, caption, fontsize=7.5, wrap=True, ha="left", va="bottom")
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    fig._mpreg_caption = caption  # for tests and the HTML report
    return fig


def condition_figure(condition_rows: Sequence[Mapping[str, Any]], confidence: float = 0.95):
    """Small multiples: one panel per condition, settings as rows, Wilson bars."""
    plt = _plt()
    conds = list(dict.fromkeys(r["condition"] for r in condition_rows))
    settings = list(dict.fromkeys(r["setting"] for r in condition_rows))
    ncol = min(2, len(conds))
    nrow = math.ceil(len(conds) / ncol)
    fig, axes = plt.subplots(
        nrow, ncol, figsize=(6.0 * ncol, (0.45 * len(settings) + 1.4) * nrow), squeeze=False
    )
    for ax in axes.flat[len(conds) :]:
        ax.set_visible(False)
    for ax, cond in zip(axes.flat, conds, strict=False):
        rows = [r for r in condition_rows if r["condition"] == cond]
        rows.sort(key=lambda r: settings.index(r["setting"]))
        _interval_panel(ax, rows, (0.0, 125.0), label_size=7.5)
        ax.set_xticks([0, 25, 50, 75, 100])
        ax.set_title(cond, fontsize=10)
        ax.set_xlabel("Success rate (%)", fontsize=8)
    fig.suptitle(
        f"Success by condition (Wilson {100 * confidence:g}% intervals). Per-condition "
        "samples are small; pooled results say nothing per condition.",
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return fig


def metrics_figure(motion: Mapping[str, Any]):
    """Per metric: median and IQR (q1-q3) per setting."""
    plt = _plt()
    metrics = list(dict.fromkeys(r["metric"] for r in motion["per_setting"]))
    fig, axes = plt.subplots(
        len(metrics), 1, figsize=(7.0, 1.9 * len(metrics) + 0.8), squeeze=False
    )
    from mpreg.ledger.vocabulary import setting_label

    for ax, m in zip(axes[:, 0], metrics, strict=True):
        rows = [r for r in motion["per_setting"] if r["metric"] == m]
        ys = list(range(len(rows)))[::-1]
        for y, r in zip(ys, rows, strict=True):
            ax.errorbar(
                r["median"], y, xerr=[[r["median"] - r["q1"]], [r["q3"] - r["median"]]],
                fmt="s", color="#7a3b00", capsize=3, markersize=5,
            )  # fmt: skip
        ax.set_yticks(ys)
        ax.set_yticklabels([setting_label(r["setting"]) for r in rows], fontsize=8)
        ax.set_title(f"{m} ({rows[0]['unit']})", fontsize=9)
        ax.grid(axis="x", color="#dddddd", linewidth=0.8)
        for side in ("top", "right"):
            ax.spines[side].set_visible(False)
    fig.suptitle("Executed-motion metrics: median and interquartile range", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return fig


ORIGINAL_STYLE = {"color": "#8c8c8c", "fmt": "s", "mfc": "white", "label": "original"}
REPLICATION_STYLE = {"color": "#1f4e79", "fmt": "o", "mfc": "#1f4e79", "label": "replication"}
ORIGINAL_CAPTION = (
    "Grey squares: the original study's published counts; blue circles: this replication's "
    "analysed trials. Left: preregistered differences (treatment - control, percentage "
    "points) with each hypothesis's declared interval ({methods}); right: success rates with "
    "Wilson {conf:g}% intervals. Overlapping intervals are not a test: the between-studies "
    "test is in the report's table."
)


def _pair_point(ax, y: float, est: float, low: float, high: float, style: dict, text: str,
                xmax: float) -> None:  # fmt: skip
    ax.errorbar(
        est, y, xerr=[[est - low], [high - est]], fmt=style["fmt"], color=style["color"],
        ecolor=style["color"], mfc=style["mfc"], elinewidth=1.5, capsize=3, markersize=6,
    )  # fmt: skip
    ax.annotate(
        text, xy=(min(high, xmax), y), xytext=(5, 0), textcoords="offset points", va="center",
        ha="left", fontsize=7.5, color=style["color"],
    )  # fmt: skip


def original_figure(comp: Mapping[str, Any]):
    """Original beside replication: a forest plot of the preregistered differences and the
    per-setting rates of both studies on one axis (the report's ``original_comparison``)."""
    plt = _plt()
    from matplotlib.lines import Line2D

    hyps = comp["hypotheses"]
    rates = comp["settings"]
    rows = max(len(hyps), len(rates), 1)
    fig, (ax_d, ax_r) = plt.subplots(
        1, 2, figsize=(12.0, 0.62 * rows + 2.6), gridspec_kw={"width_ratios": [1.15, 1.0]}
    )
    studies = (("original", ORIGINAL_STYLE, 0.17), ("replication", REPLICATION_STYLE, -0.17))
    bounds = [0.0]
    for h in hyps:
        for key, _, _ in studies:
            if h[key] is not None:
                bounds += [100 * h[key]["low"], 100 * h[key]["high"]]
    lo, hi = min(bounds), max(bounds)
    pad = 0.08 * (hi - lo or 10.0)
    xlim_d = (lo - pad, hi + 4 * pad)
    ys = list(range(len(hyps)))[::-1]
    for y, h in zip(ys, hyps, strict=True):
        for key, style, dy in studies:
            e = h[key]
            if e is None:
                continue
            est, low, high = 100 * e["estimate"], 100 * e["low"], 100 * e["high"]
            _pair_point(ax_d, y + dy, est, low, high, style, f"{est:+.1f}", xlim_d[1])
    ax_d.axvline(0.0, color="#444444", linewidth=0.9)
    ax_d.set_yticks(ys)
    ax_d.set_yticklabels([f"{h['name']}\n{h['treatment']} - {h['control']}" for h in hyps],
                         fontsize=8)  # fmt: skip
    ax_d.set_xlim(*xlim_d)
    ax_d.set_ylim(-0.6, len(hyps) - 0.4)
    ax_d.set_xlabel("Difference in success rate (percentage points)")
    ax_d.set_title("Preregistered differences", fontsize=10)
    ys = list(range(len(rates)))[::-1]
    for y, r in zip(ys, rates, strict=True):
        for key, style, dy in studies:
            e = r[key]
            if e is None:
                continue
            _pair_point(
                ax_r, y + dy, 100 * e["rate"], 100 * e["wilson_low"], 100 * e["wilson_high"],
                style, rate_label(e["successes"], e["trials"]), 100.0,
            )  # fmt: skip
    ax_r.set_yticks(ys)
    ax_r.set_yticklabels([r["label"] for r in rates], fontsize=8)
    ax_r.set_xlim(0.0, 128.0)
    ax_r.set_xticks([0, 25, 50, 75, 100])
    ax_r.set_ylim(-0.6, len(rates) - 0.4)
    ax_r.set_xlabel("Insertion success rate (%)")
    ax_r.set_title("Success per setting, both studies", fontsize=10)
    for ax in (ax_d, ax_r):
        ax.grid(axis="x", color="#dddddd", linewidth=0.8)
        ax.set_axisbelow(True)
        for side in ("top", "right"):
            ax.spines[side].set_visible(False)
    handles = [
        Line2D([], [], color=st["color"], marker=st["fmt"], mfc=st["mfc"], linestyle="-",
               label=st["label"])
        for _, st, _ in studies
    ]  # fmt: skip
    fig.legend(handles=handles, loc="upper right", ncol=2, fontsize=8, frameon=False)
    fig.suptitle("Original beside replication", fontsize=11, x=0.01, ha="left")
    methods = sorted({f"{h['interval_method']}, {100 * h['confidence']:g}%" for h in hyps})
    caption = ORIGINAL_CAPTION.format(methods="; ".join(methods) or "none",
                                      conf=100 * comp["confidence"])  # fmt: skip
    fig.text(0.01, 0.01, caption, fontsize=7.5, wrap=True, ha="left", va="bottom")
    fig.tight_layout(rect=(0, 0.1, 1, 0.95))
    fig._mpreg_caption = caption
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
    start = text.find("<svg")
    return paths, text[start:] if start >= 0 else text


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
    """The figure as SVG markup (XML prolog and DOCTYPE stripped, for inlining in HTML)."""
    import matplotlib

    buf = io.StringIO()
    with matplotlib.rc_context(_REPRODUCIBLE):
        fig.savefig(buf, format="svg", metadata={"Date": None})
    text = buf.getvalue()
    start = text.find("<svg")
    return text[start:] if start >= 0 else text


def close(fig) -> None:
    """Release a figure."""
    _plt().close(fig)


def figure_texts(fig) -> list[str]:
    """Every text string drawn on a figure (tick labels, annotations, titles, captions)."""
    from matplotlib.text import Text

    return [t.get_text() for t in fig.findobj(Text) if t.get_text()]
