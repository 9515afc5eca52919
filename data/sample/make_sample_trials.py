"""Regenerate sample_trials.csv: SYNTHETIC example trials for the README's main job.

These are not the paper's data and not a simulation: outcomes are drawn from fixed made-up
rates so that a newcomer has a small ledger to import, verify and summarise.
"""

from __future__ import annotations

import csv
import hashlib
from pathlib import Path

import numpy as np

RATES = {"full": 0.85, "jerk_only": 0.85, "curvature_only": 0.8, "neither": 0.75, "generic": 0.8}
CONDITIONS = ("seen", "geometry", "pose", "lighting")


def main() -> None:
    rng = np.random.default_rng(20261212)
    out = Path(__file__).with_name("sample_trials.csv")
    cols = [
        "setting",
        "condition",
        "seed",
        "checkpoint",
        "success",
        "abort",
        "abort_reason",
        "runner",
        "operator",
        "note",
        "executed_jerk_rms",
        "duration_s",
    ]
    with out.open("w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(cols)
        seed = 1000
        for setting, rate in RATES.items():
            ckpt = hashlib.sha256(f"synthetic-checkpoint-{setting}".encode()).hexdigest()
            for cond in CONDITIONS:
                for _ in range(5):
                    seed += 1
                    ok = bool(rng.random() < rate)
                    abort = (not ok) and bool(rng.random() < 0.3)
                    w.writerow(
                        [
                            setting,
                            cond,
                            seed,
                            ckpt,
                            str(ok).lower(),
                            str(abort).lower(),
                            "force_limit" if abort else "",
                            "import",
                            "synthetic",
                            "SYNTHETIC example data, not the paper's",
                            f"{rng.gamma(4.0, 0.5):.4f}",
                            f"{rng.uniform(8, 20):.3f}",
                        ]
                    )


if __name__ == "__main__":
    main()
