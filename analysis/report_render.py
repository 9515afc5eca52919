"""The report document rendered: Markdown and a self-contained HTML page (figures inline as
SVG), the verdict first, each figure after its first table, then the text blocks.
"""

from __future__ import annotations

import html
from collections.abc import Mapping, Sequence
from typing import Any

from mpreg.analysis.report_tables import sections
from mpreg.analysis.report_text import _text_blocks, scope_lines, source_line, verdict_lines

FIGURE_AFTER = {
    "fig2_success": "Success by setting",
    "fig_original_vs_replication": "Original beside replication: preregistered differences",
    "fig_conditions": "Success by setting and condition",
    "fig_metrics": "Executed-motion metrics",
}


def _placed(doc: Mapping[str, Any], stems: Sequence[str]) -> dict[str, list[str]]:
    """Section title -> the figures drawn after that section's table (a figure whose table
    is absent follows the last table)."""
    shown = [t for t, table in sections(doc) if table is not None]
    out: dict[str, list[str]] = {}
    for stem in stems:
        title = FIGURE_AFTER.get(stem)
        out.setdefault(title if title in shown else (shown[-1] if shown else ""), []).append(stem)
    return out


def _md_table(cols: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    esc = [[str(c).replace("|", "\\|") for c in r] for r in rows]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(r) + " |" for r in esc]
    return "\n".join(lines)


def markdown(doc: Mapping[str, Any], figures: Sequence[str] = ()) -> str:
    """The report as Markdown (the verdict first; each figure after its first table)."""
    parts = ["# mpreg report", "", f"Source: {source_line(doc)}.", ""]
    if verdict_lines(doc):
        parts += ["## Verdict", ""] + [f"- {ln}" for ln in verdict_lines(doc)] + [""]
    if scope_lines(doc):
        parts += [f"- {ln}" for ln in scope_lines(doc)] + [""]
    placed = _placed(doc, [f.rsplit(".", 1)[0] for f in figures])
    by_stem = {f.rsplit(".", 1)[0]: f for f in figures}
    for f in placed.get("", []):
        parts += [f"![{by_stem[f]}]({by_stem[f]})", ""]
    for title, table in sections(doc):
        if table is None:
            continue
        parts += [f"## {title}", "", _md_table(*table), ""]
        for f in placed.get(title, []):
            parts += [f"![{by_stem[f]}]({by_stem[f]})", ""]
    for title, lines in _text_blocks(doc):
        parts += [f"## {title}", ""] + [f"- {ln}" for ln in lines] + [""]
    return "\n".join(parts)


def html_report(doc: Mapping[str, Any], svgs: Sequence[tuple[str, str]] = (),
                stems: Sequence[str] = ()) -> str:  # fmt: skip
    """A self-contained HTML page: the verdict first, then tables, each figure (inline SVG,
    its caption once, as text) after its first table, then methods and caveats. ``stems``:
    the figures' names, in ``svgs`` order (without them the figures follow the tables)."""
    e = html.escape
    body = [f"<h1>mpreg report</h1><p>Source: {e(source_line(doc))}.</p>"]
    if verdict_lines(doc):
        lis = "".join(f"<li>{e(ln)}</li>" for ln in verdict_lines(doc))
        body.append(f"<section id='verdict'><h2>Verdict</h2><ul>{lis}</ul></section>")
    if scope_lines(doc):
        body.append("<ul>" + "".join(f"<li>{e(ln)}</li>" for ln in scope_lines(doc)) + "</ul>")
    stems = list(stems) or [f"figure{i}" for i in range(len(svgs))]
    figs = dict(zip(stems, svgs, strict=True))
    placed = _placed(doc, stems)

    def fig_html(stem: str) -> str:
        caption, svg = figs[stem]
        return f"<figure id='{e(stem)}'>{svg}<figcaption>{e(caption)}</figcaption></figure>"

    body += [fig_html(s) for s in placed.get("", [])]
    for title, table in sections(doc):
        if table is None:
            continue
        cols, rows = table
        head = "".join(f"<th>{e(c)}</th>" for c in cols)
        trs = "".join("<tr>" + "".join(f"<td>{e(str(c))}</td>" for c in r) + "</tr>" for r in rows)
        body.append(f"<h2>{e(title)}</h2><div class='tw'><table><tr>{head}</tr>{trs}</table></div>")
        body += [fig_html(s) for s in placed.get(title, [])]
    for title, lines in _text_blocks(doc):
        lis = "".join(f"<li>{e(ln)}</li>" for ln in lines)
        body.append(f"<h2>{e(title)}</h2><ul>{lis}</ul>")
    style = (
        "body{font-family:system-ui,sans-serif;max-width:60rem;margin:2rem auto;padding:0 1rem}"
        "table{border-collapse:collapse;margin:.5rem 0}td,th{border:1px solid #ccc;"
        "padding:.2rem .5rem;text-align:left;overflow-wrap:break-word}figure{margin:1rem 0}"
        "figure svg{max-width:100%;height:auto}figcaption{font-size:.9rem;color:#444}"
        ".tw{max-width:100%;overflow-x:auto}li,p{overflow-wrap:anywhere}"
        "#verdict{border-left:4px solid #1f4e79;padding-left:.8rem}"
    )
    return (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>mpreg report</title>"
        f"<style>{style}</style></head><body>{''.join(body)}</body></html>\n"
    )
