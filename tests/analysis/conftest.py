"""Fixtures: a small trial-level SQLite ledger with two checkpoints per setting and corrections."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from mpreg.ledger.store import Ledger
from mpreg.ledger.vocabulary import CONDITIONS, SETTINGS

RATES = {"full": 0.85, "jerk_only": 0.8, "curvature_only": 0.75, "neither": 0.65, "generic": 0.7}


def build_ledger(path, per_cell: int = 10, seed: int = 7, checkpoints: int = 2) -> Ledger:
    """Trials for every setting x condition x checkpoint, with metrics on each trial."""
    rng = np.random.default_rng(seed)
    ledger = Ledger.init(f"sqlite:///{path}")
    records = []
    s = 0
    for setting in SETTINGS:
        for c in range(checkpoints):
            sha = hashlib.sha256(f"{setting}-{c}".encode()).hexdigest()
            cid = ledger.register_checkpoint(sha, setting, training_seed=c)
            for cond in CONDITIONS:
                for _ in range(per_cell):
                    s += 1
                    ok = bool(rng.random() < RATES[setting])
                    records.append(
                        {
                            "setting": setting, "condition": cond, "seed": s,
                            "checkpoint": cid, "success": ok, "abort": False,
                            "runner": "sim",
                            "executed_jerk_rms": float(rng.gamma(4, 0.5) + (0 if ok else 1)),
                            "duration_s": float(rng.normal(15, 2)),
                        }
                    )  # fmt: skip
    ledger.append_trials(records)
    return ledger


@pytest.fixture
def ledger_path(tmp_path):
    path = tmp_path / "l.db"
    ledger = build_ledger(path)
    ledger.close()
    return path


def v3_reconstruct(db_path):
    """Run docs/results/reconstruct_ledger.py's ``reconstruct`` (loaded by path: docs/ is no
    package) and return its URL: study v3's trials in a ledger with their locked protocol."""
    import importlib.util
    from pathlib import Path

    src = Path(__file__).resolve().parents[2] / "docs" / "results" / "reconstruct_ledger.py"
    spec = importlib.util.spec_from_file_location("mpreg_v3_reconstruct", src)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.reconstruct(db_path)


@pytest.fixture(scope="session")
def v3_url(tmp_path_factory):
    """A reconstructed study v3 ledger (960 trials, 15 runs, the locked v3 protocol)."""
    return v3_reconstruct(tmp_path_factory.mktemp("v3") / "v3.db")
