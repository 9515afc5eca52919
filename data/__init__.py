"""Shipped data: the paper's published counts, protocols, and synthetic sample trials."""

from __future__ import annotations

from pathlib import Path

DATA_DIR = Path(__file__).resolve().parent


def data_path(*parts: str) -> Path:
    """Path of a shipped data file, e.g. data_path("paper", "fig2_counts.csv")."""
    return DATA_DIR.joinpath(*parts)


def shipped_protocols() -> dict[str, Path]:
    """The protocols mpreg ships (data/protocols/*.toml), by name (the file's stem)."""
    return {p.stem: p for p in sorted(DATA_DIR.joinpath("protocols").glob("*.toml"))}


def resolve_protocol(arg: str | Path) -> Path:
    """A protocol argument as a file: an existing path, else the name of a shipped protocol
    (``smoke``, ``walkthrough-cpu``; ``mpreg replicate protocols`` lists them), so an
    installed mpreg can lock one without a clone; anything else is one-line refused."""
    from mpreg.ledger.errors import MpregError

    path = Path(arg)
    if path.exists():
        return path
    text = str(arg)
    shipped = shipped_protocols()
    looks_like_name = "/" not in text and "\\" not in text and not text.endswith(".toml")
    if looks_like_name and text in shipped:
        return shipped[text]
    if looks_like_name:
        raise MpregError(
            f"no protocol file {text!r} and no shipped protocol of that name (shipped: "
            f"{', '.join(shipped)}; `mpreg replicate protocols` lists them)"
        )
    raise MpregError(
        f"protocol file not found: {text} (or name a shipped protocol: {', '.join(shipped)})"
    )
