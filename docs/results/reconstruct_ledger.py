"""Rebuild a study v3 ledger from what survives in docs/results/ (a RECONSTRUCTION).

Study v3's SQLite ledger is lost; docs/results/ keeps its exported trials (trials.csv, 960
rows), the locked protocol (data/protocols/sim-replication-v3.toml, whose sha256 is quoted in
protocol_sha256.txt) and the 15 registered checkpoints (status.json: setting, training run,
seed and sha256 of each). This script writes a NEW ledger in which those trials belong to the
locked protocol again, so that `mpreg report` and `mpreg replicate verdict` can read them:

1. lock the protocol (its canonical sha256 must equal the quoted one, or nothing is written),
   stamped with the original lock time from status.json (the trials ran after it; the ledger's
   clock, `mpreg.ledger.store.utcnow`, is pinned to the quoted time for this one write);
2. store its schedule (deterministic from the protocol's seed: the same 960 slots);
3. register the 15 checkpoints by the sha256 in status.json with the protocol's weights,
   training seed, demonstrations hash and preset (their training config is not in the CSV),
   each stamped with its quoted registration time;
4. append each CSV trial to its slot, matched by (setting, condition, trial seed, training
   run of its checkpoint), in the schedule's order, with the run parameters the runner stores
   (`protocol.run_params`); outcomes, metrics and times come from the CSV unchanged, and the
   trials' recorded time (one batch) is the latest ``ended_at`` in the CSV.

The ledger's clock is pinned for every write (the ledger's creation and the schedule: the lock
time), so the same trials.csv always gives the same ledger and the same heads (the golden
tests, tests/analysis/test_golden_report.py, rebuild it and compare today's outputs with the
committed ones). It is not the original ledger: the chains are new and their heads differ
from those quoted in ledger_head.txt / ledger_heads.txt (trial ids follow the schedule order,
the recorded times are derived as above). The analysis reads only outcomes, settings,
conditions and checkpoints, which the CSV carries exactly. Usage (from the repository root):

    .venv/bin/python docs/results/reconstruct_ledger.py OUT.db
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent
PROTOCOL = RESULTS.parent.parent / "data" / "protocols" / "sim-replication-v3.toml"


def reconstruct(
    db_path: str | Path, results: Path = RESULTS, protocol_path: Path = PROTOCOL
) -> str:
    """Write the reconstructed ledger at ``db_path`` (must not exist); returns its URL."""
    from mpreg.ledger.csvio import read_trial_csv
    from mpreg.ledger.errors import MpregError
    from mpreg.ledger.protocol import load_protocol, protocol_sha256

    db_path = Path(db_path)
    if db_path.exists():
        raise MpregError(f"{db_path} exists: the reconstruction writes a new ledger")
    protocol = load_protocol(protocol_path)
    quoted = (results / "protocol_sha256.txt").read_text().split()[0].strip()
    if protocol_sha256(protocol) != quoted:
        raise MpregError(f"{protocol_path}'s sha256 is not the quoted {quoted}")
    status = json.loads((results / "status.json").read_text())
    runs = status["trainings"]["runs"]
    rows = read_trial_csv(results / "trials.csv")

    from unittest import mock

    clock = [status["protocol"]["locked_at"]]  # what the ledger's clock reads, pinned
    with mock.patch("mpreg.ledger.store.utcnow", lambda: clock[0]):
        return _write(db_path, protocol, runs, rows, clock)


def _write(
    db_path: Path,
    protocol: Any,
    runs: list[dict[str, Any]],
    rows: list[dict[str, Any]],
    clock: list[str],
) -> str:
    """Write the ledger under the pinned clock (``clock[0]`` is what ``utcnow`` returns)."""
    from mpreg.ledger.errors import MpregError
    from mpreg.ledger.protocol import lock
    from mpreg.ledger.schedule import store_schedule
    from mpreg.ledger.store import Ledger

    url = f"sqlite:///{db_path}"
    ledger = Ledger.init(url)
    try:
        locked = lock(ledger, protocol)
        slots = store_schedule(ledger, locked.id, protocol)
        run_of: dict[str, int] = {}
        for r in sorted(runs, key=lambda r: r["checkpoint_id"]):
            s = protocol.setting(r["setting"])
            clock[0] = r["registered_at"]
            ledger.register_checkpoint(
                r["sha256"], r["setting"], training_seed=int(r["training_seed"]),
                demos_sha256=protocol.design.demos_sha256, weights=dict(s.weights),
                config={"preset": protocol.design.policy_preset,
                        "policy": {"obs_mode": protocol.design.observation},
                        "reconstructed": "docs/results/reconstruct_ledger.py"},
            )  # fmt: skip
            run_of[r["sha256"]] = int(r["training_run"])
        by_key: dict[tuple[str, str, int, int], dict[str, Any]] = {}
        for row in rows:
            key = (row["setting"], row["condition"], int(row["seed"]), run_of[row["checkpoint"]])
            if key in by_key:
                raise MpregError(f"two trials for one slot: {key}")
            by_key[key] = row
        records = []
        for slot in slots:
            key = (slot["setting"], slot["condition"], int(slot["trial_seed"]),
                   int(slot["training_run"]))  # fmt: skip
            row = by_key.pop(key, None)
            if row is None:
                raise MpregError(f"no trial in trials.csv for slot {slot['position']}: {key}")
            params = protocol.run_params(slot["condition"], locked.sha256)
            records.append(
                {**row, "protocol_id": locked.id, "slot_id": slot["id"], "run_params": params}
            )
        if by_key:
            raise MpregError(f"{len(by_key)} trials in trials.csv match no slot")
        clock[0] = max(row["ended_at"] for row in rows)
        ledger.append_trials(records)
    except BaseException:
        ledger.engine.dispose()
        db_path.unlink(missing_ok=True)
        raise
    ledger.engine.dispose()
    return url


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: reconstruct_ledger.py OUT.db")
    try:
        print(reconstruct(sys.argv[1]))
    except Exception as exc:  # one line, no traceback
        sys.exit(f"error: {exc}")
