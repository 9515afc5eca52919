"""What every figure shares: a figure without pyplot, the 2 x 2 row order, the margin text,
the title/context/caption bands and their layout, and what a figure is of (`context_line`).

Heavy imports (matplotlib) are inside the functions, so importing this module costs nothing.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Mapping, Sequence
from decimal import ROUND_HALF_UP, Decimal
from fractions import Fraction
from typing import Any

CAPTION_GID = "mpreg-caption"  # the caption's SVG group id (the files have it, the page not)


def rate_label(successes: int, trials: int) -> str:
    """``87.5% (70/80)``: the rate to one decimal (half up, exact), then the counts."""
    pct = Decimal(Fraction(100 * successes, trials).numerator) / Decimal(
        Fraction(100 * successes, trials).denominator
    )
    return f"{pct.quantize(Decimal('0.1'), rounding=ROUND_HALF_UP)}% ({successes}/{trials})"


def new_figure(figsize: tuple[float, float], nrows: int = 1, ncols: int = 1, **kw: Any):
    """(Figure, axes) on an Agg canvas of its own, without pyplot: no figure manager, no
    global state to close, and pyplot's import is not paid (the files are the same bytes)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols, **kw)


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
    kept out of the layout: its band is top_in). The engine is run once and not kept on the
    figure: a figure with a layout engine (even the placeholder `Figure.tight_layout` leaves)
    is drawn twice by every `savefig`, once to lay it out and once to write it."""
    from matplotlib.layout_engine import TightLayoutEngine

    h = fig.get_figheight()
    fig._mpreg_caption_band_in = bottom_in  # what the page's inline copy crops (no caption)
    if fig._suptitle is not None:
        fig._suptitle.set_in_layout(False)
    with _measured_once():
        TightLayoutEngine(rect=(0, bottom_in / h, 1, 1 - top_in / h), w_pad=w_pad).execute(fig)


@contextlib.contextmanager
def _measured_once():
    """Within one layout, measure each artist's layout box once. With a ``rect``, matplotlib's
    tight layout runs its adjustment twice over the same, unmoved axes (so the same boxes);
    measuring them is most of a figure's cost (text extents). The cache is keyed on the
    artist and renderer, lives only inside the ``with``, and changes no output byte
    (test_figures_content). Without the (private) hook it does nothing."""
    from matplotlib import artist as martist

    original = getattr(martist, "_get_tightbbox_for_layout_only", None)
    if original is None:
        yield
        return
    seen: dict[tuple[int, int], Any] = {}

    def once(obj, *args, **kwargs):
        if kwargs or len(args) != 1:
            return original(obj, *args, **kwargs)
        key = (id(obj), id(args[0]))
        if key not in seen:
            seen[key] = (obj, original(obj, *args))
        return seen[key][1]

    martist._get_tightbbox_for_layout_only = once
    try:
        yield
    finally:
        martist._get_tightbbox_for_layout_only = original
