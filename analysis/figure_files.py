"""Writing figures: PNG, PDF and SVG from one Figure, reproducibly (no dates, a fixed SVG id
salt), and the page's inline SVG cut from the file's (its caption group and band removed).
"""

from __future__ import annotations

import io
import re
from pathlib import Path
from typing import Any

from mpreg.analysis.figure_base import CAPTION_GID

FORMATS = ("png", "pdf", "svg")  # every figure file format, in the order they are written
PNG_DPI = 150


def figure_formats(text: str) -> tuple[str, ...]:
    """The formats of a comma list such as "png,pdf,svg" (in FORMATS order, duplicates once);
    ValueError naming the first unknown one."""
    asked = [t.strip().lower() for t in text.split(",") if t.strip()]
    for t in asked:
        if t not in FORMATS:
            raise ValueError(f"unknown figure format {t!r} (choose from {', '.join(FORMATS)})")
    if not asked:
        raise ValueError(f"no figure format given (choose from {', '.join(FORMATS)})")
    return tuple(f for f in FORMATS if f in asked)


def save(fig, out_dir: str | Path, stem: str, formats: tuple[str, ...] = FORMATS) -> list[Path]:
    """Write ``stem``.png/.pdf/.svg (those in ``formats``) into out_dir; returns the paths."""
    return save_with_svg(fig, out_dir, stem, formats)[0]


def save_with_svg(
    fig, out_dir: str | Path, stem: str, formats: tuple[str, ...] = FORMATS
) -> tuple[list[Path], str]:
    """Write ``stem``.<ext> for each of ``formats`` and return the paths and the inline SVG
    (`svg_text`), rendering the SVG once for both (each render of a figure costs as much as a
    file); the SVG is rendered for the page even when no .svg file is asked for."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    import matplotlib

    with matplotlib.rc_context(_REPRODUCIBLE):
        for ext in ("png", "pdf"):
            if ext not in formats:
                continue
            p = out_dir / f"{stem}.{ext}"
            fig.savefig(p, dpi=PNG_DPI if ext == "png" else None, metadata=_metadata(ext))
            paths.append(p)
        buf = io.StringIO()
        fig.savefig(buf, format="svg", metadata=_metadata("svg"))
    text = buf.getvalue()
    if "svg" in formats:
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
_REPRODUCIBLE = {"svg.hashsalt": "mpreg", "svg.fonttype": "none"}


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
    """Release a figure's drawing (no pyplot holds it: see `figure_base.new_figure`)."""
    fig.clear()


def figure_texts(fig) -> list[str]:
    """Every text string drawn on a figure (tick labels, annotations, titles, captions)."""
    from matplotlib.text import Text

    return [t.get_text() for t in fig.findobj(Text) if t.get_text() and t.get_visible()]
