"""The installed mpreg version: one place, recorded with every trial, checkpoint and dataset."""

from __future__ import annotations

import functools


@functools.lru_cache(maxsize=1)
def software_version() -> str:
    """The installed mpreg version ("unknown" when the package metadata is missing)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("mpreg")
    except PackageNotFoundError:  # pragma: no cover - only outside an installed checkout
        return "unknown"
