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


# the libraries whose versions decide a recording's or a training's bytes (docs/sim.md)
LIBRARIES = ("mpreg", "numpy", "mujoco", "torch", "scipy")


def library_versions() -> dict[str, str]:
    """Python's, the C library's (its CPU-dispatched libm changes sim trajectories) and the
    deciding libraries' installed versions, read from package metadata (nothing is imported),
    for checkpoints, datasets and results."""
    import platform
    from importlib.metadata import PackageNotFoundError, version

    libc = " ".join(platform.libc_ver()).strip() or "unknown"
    out = {"python": platform.python_version(), "libc": libc}
    for pkg in LIBRARIES:
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "unknown"
    return out
