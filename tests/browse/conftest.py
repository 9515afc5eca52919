"""Small study ledgers for `mpreg serve` and the browser tests: the smoke protocol locked and
scheduled, checkpoints registered, simulated trials appended (no sim or policy needed)."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

DEMOS = hashlib.sha256(b"browse-demos").hexdigest()


def make_study(path: Path, logged: int | None = None, seed: int = 0) -> str:
    """A SQLite ledger at ``path``: smoke protocol (2 trials per cell), every setting's
    checkpoint, and trials for the first ``logged`` slots (None: all). Returns its URL."""
    from mpreg.data import data_path
    from mpreg.ledger.protocol import load_protocol, lock
    from mpreg.ledger.schedule import store_schedule
    from mpreg.ledger.store import Ledger

    text = data_path("protocols", "smoke.toml").read_text()
    text = text.replace("trials_per_cell = 1", "trials_per_cell = 2")
    text = text.replace('demos_sha256 = "any"', f'demos_sha256 = "{DEMOS}"')
    url = f"sqlite:///{path}"
    rng = np.random.default_rng(seed)
    with Ledger.init(url) as lg:
        protocol = load_protocol(text)
        locked = lock(lg, protocol)
        slots = store_schedule(lg, locked.id, protocol)
        ck: dict[str, str] = {}
        for s in protocol.setting_names:
            ck[s] = hashlib.sha256(f"ck-{s}".encode()).hexdigest()
            lg.register_checkpoint(
                ck[s], s, training_seed=protocol.training_seed(0), demos_sha256=DEMOS,
                weights=dict(protocol.setting(s).weights),
                config={"preset": protocol.design.policy_preset,
                        "policy": {"obs_mode": protocol.design.observation}},
            )  # fmt: skip
        p_win = {"full": 0.8, "jerk_only": 0.7, "curvature_only": 0.5, "neither": 0.4,
                 "generic": 0.5}  # fmt: skip
        records: list[dict[str, Any]] = []
        for s in slots[: len(slots) if logged is None else logged]:
            ok = bool(rng.uniform() < p_win[s["setting"]])
            records.append({
                "setting": s["setting"], "condition": s["condition"], "seed": s["trial_seed"],
                "checkpoint": ck[s["setting"]], "runner": "sim", "success": ok,
                "aborted": False, "protocol_id": locked.id, "slot_id": s["id"],
                "phase_reached": "done" if ok else "insert",
                "run_params": protocol.run_params(s["condition"], locked.sha256),
                "executed_jerk_rms": float(rng.uniform(5, 20)),
                "duration_s": float(rng.uniform(8, 25)),
                "path_length": float(rng.uniform(0.4, 0.8)),
                "peak_contact_force": float(rng.uniform(5, 40)),
                "mean_contact_force": float(rng.uniform(2, 10)),
                "log_dimensionless_jerk": float(rng.uniform(-12, -6)),
                "sc_exponent": float(rng.uniform(-0.5, -0.2)),
                "sc_r2": float(rng.uniform(0.3, 0.9)),
            })  # fmt: skip
        if records:
            lg.append_trials(records)
    return url


@pytest.fixture
def finished_study(tmp_path) -> str:
    """Every slot logged: the study is over, the ledger is served as it is."""
    return make_study(tmp_path / "finished.db")


@pytest.fixture
def running_study(tmp_path) -> str:
    """Half the slots logged: a blinded study under way."""
    return make_study(tmp_path / "running.db", logged=20)


@pytest.fixture(scope="session")
def study_factory():
    """`make_study`, for module-scoped fixtures and tests that need their own ledger."""
    return make_study
