"""Reference kernels: the environment under which numpy and torch compute the same bits on
every x86-64 machine with AVX2.

numpy and torch pick their SIMD kernels at import from what the CPU offers. On an AVX-512
machine (AMD family 26, say) they round differently from an AVX2-only one (family 23): a
smoke training's weights and a mixed model's estimates move in the last digits (up to
5e-6 relative, where an optimiser's stopping point moves). Capping both at AVX2 makes the
two families give the same bytes (measured: the pinned smoke checkpoint and study v3's
golden report). MuJoCo's physics does not depend on it (the shipped demonstrations record
bit for bit on both). Nothing here changes what is computed, only which kernels compute it.

Usage: ``apply_reference_kernels()`` before numpy or torch is imported (the test suite's
conftest does), or ``eval "$(python -m mpreg.runner.kernels --export)"`` in a shell.
"""

from __future__ import annotations

import os
import sys
from collections.abc import MutableMapping
from typing import Any

# read once, at import, by numpy / ATen / oneDNN / MKL respectively; each is a ceiling, so a
# machine without AVX-512 (or without the named numpy targets) runs exactly as before
REFERENCE_KERNELS: dict[str, str] = {
    "NPY_DISABLE_CPU_FEATURES": "X86_V4,AVX512_ICL,AVX512_SPR",
    "ATEN_CPU_CAPABILITY": "avx2",
    "ONEDNN_MAX_CPU_ISA": "AVX2",
    "MKL_ENABLE_INSTRUCTIONS": "AVX2",
}


def apply_reference_kernels(environ: MutableMapping[str, str] | None = None) -> None:
    """Set the reference-kernel variables (those not already set) in ``environ``.

    Raises RuntimeError when one must be set, ``environ`` is this process's and numpy or
    torch is already imported: they read the variables at import, so setting them later
    would claim kernels that are not in use (nothing is set then).
    """
    env = os.environ if environ is None else environ
    missing = [k for k in REFERENCE_KERNELS if k not in env]
    if missing and env is os.environ:
        late = [m for m in ("numpy", "torch") if m in sys.modules]
        if late:
            raise RuntimeError(
                f"reference kernels must be set before {' and '.join(late)} is imported"
            )
    for key in missing:
        env[key] = REFERENCE_KERNELS[key]


def kernels_in_use() -> dict[str, Any]:
    """What this process computes with: torch's ATen capability, numpy's enabled x86 targets
    (as `sim.demos.machine_family` reads them) and the reference-kernel variables as set."""
    import torch

    from mpreg.sim.demos import machine_family

    return {
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "numpy_simd": machine_family()["numpy_simd"],
        "env": {k: os.environ[k] for k in REFERENCE_KERNELS if k in os.environ},
    }


def main(argv: list[str] | None = None) -> int:
    """``--export``: print the variables as shell ``export`` lines; ``--show``: kernels_in_use
    as JSON (run it under the variables to see that they hold)."""
    import json
    import shlex

    args = sys.argv[1:] if argv is None else argv
    if args == ["--export"]:
        for key, value in REFERENCE_KERNELS.items():
            print(f"export {key}={shlex.quote(value)}")
        return 0
    if args == ["--show"]:
        print(json.dumps(kernels_in_use(), sort_keys=True))
        return 0
    print("usage: python -m mpreg.runner.kernels --export | --show", file=sys.stderr)
    return 2


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
