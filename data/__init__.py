"""Shipped data: the paper's published counts, protocols, and synthetic sample trials."""

from __future__ import annotations

from pathlib import Path

DATA_DIR = Path(__file__).resolve().parent


def data_path(*parts: str) -> Path:
    """Path of a shipped data file, e.g. data_path("paper", "fig2_counts.csv")."""
    return DATA_DIR.joinpath(*parts)
