"""The trial schedule of a locked protocol: randomised blocks, balanced training runs, blinding.

Design (deterministic from ``randomisation.seed``; numpy ``default_rng`` on independent
``SeedSequence`` streams, so changing one aspect never reshuffles another):

* **Blocks.** One block = every setting once, for one condition, in shuffled order. Blocks
  are grouped in rounds: round *r* holds one block per condition (replicate *r* of every
  cell), conditions in shuffled order. So time trends are spread over settings (within a
  block) and over conditions and replicates (across rounds).
* **Training runs.** Within each setting × condition cell the replicates are assigned to the
  setting's independent training runs as evenly as possible (counts differ by at most one),
  in random order; cells rotate the starting run so that the per-setting totals are also as
  even as possible. Run *r* means the checkpoint trained with seed
  ``design.training_seeds[r]`` (``Protocol.training_seed``).
* **Blinding.** One random code per setting (``code_length`` characters from an alphabet
  without look-alikes), unique within the protocol; with blinding disabled the code is the
  setting name.
* **Trial seeds.** One distinct random seed in ``[0, 2**31)`` per slot: the environment seed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from mpreg.ledger.errors import MpregError
from mpreg.ledger.protocol import Protocol

CODE_ALPHABET = "ACDEFHJKLMNPRTUVWXY34679"  # no 0/O, 1/I, 2/Z, 5/S, 8/B look-alikes
_STREAMS = {"order": 0, "runs": 1, "codes": 2, "seeds": 3}
SLOT_FIELDS = (
    "position", "block", "setting", "condition", "replicate", "training_run", "blind_code",
    "trial_seed",
)  # fmt: skip


@dataclass(frozen=True)
class Slot:
    """One scheduled trial. ``position`` is the run order (0-based), ``block`` its block."""

    position: int
    block: int
    setting: str
    condition: str
    replicate: int
    training_run: int
    blind_code: str
    trial_seed: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _rng(protocol: Protocol, stream: str) -> np.random.Generator:
    return np.random.default_rng([protocol.randomisation.seed, _STREAMS[stream]])


def blinding_codes(protocol: Protocol) -> dict[str, str]:
    """Setting -> blinding code (the setting's own name when blinding is disabled)."""
    if not protocol.blinding.enabled:
        return {s: s for s in protocol.setting_names}
    rng = _rng(protocol, "codes")
    codes: dict[str, str] = {}
    used: set[str] = set()
    for s in protocol.setting_names:
        while True:
            idx = rng.integers(0, len(CODE_ALPHABET), protocol.blinding.code_length)
            code = "".join(CODE_ALPHABET[i] for i in idx)
            if code not in used:
                break
        used.add(code)
        codes[s] = code
    return codes


def build_schedule(protocol: Protocol) -> list[Slot]:
    """Every setting × condition × replicate, in randomised blocks (see the module doc)."""
    settings = list(protocol.setting_names)
    conditions = list(protocol.condition_names)
    n = protocol.design.trials_per_cell
    runs = protocol.design.training_runs_per_setting
    codes = blinding_codes(protocol)

    run_rng = _rng(protocol, "runs")
    run_of: dict[tuple[str, str], list[int]] = {}
    for si, s in enumerate(settings):
        for ci, c in enumerate(conditions):
            start = (si + ci * n) % runs
            assign = np.array([(start + j) % runs for j in range(n)])
            run_of[(s, c)] = [int(x) for x in run_rng.permutation(assign)]

    order_rng = _rng(protocol, "order")
    total = len(settings) * len(conditions) * n
    seeds = _rng(protocol, "seeds").choice(2**31, size=total, replace=False)
    slots: list[Slot] = []
    block = 0
    for r in range(n):
        for ci in order_rng.permutation(len(conditions)):
            c = conditions[int(ci)]
            for si in order_rng.permutation(len(settings)):
                s = settings[int(si)]
                pos = len(slots)
                slots.append(
                    Slot(
                        position=pos, block=block, setting=s, condition=c, replicate=r,
                        training_run=run_of[(s, c)][r], blind_code=codes[s],
                        trial_seed=int(seeds[pos]),
                    )
                )  # fmt: skip
            block += 1
    return slots


def schedule_rows(protocol: Protocol) -> list[dict[str, Any]]:
    """The schedule as rows for ``Ledger.add_slots``."""
    return [s.to_dict() for s in build_schedule(protocol)]


def same_schedule(stored: Sequence[Mapping[str, Any]], protocol: Protocol) -> list[int]:
    """Positions where a stored schedule differs from the protocol's (empty: identical)."""
    expected = build_schedule(protocol)
    bad = []
    for i in range(max(len(expected), len(stored))):
        if i >= len(expected) or i >= len(stored):
            bad.append(i)
            continue
        e, s = expected[i].to_dict(), stored[i]
        if any(e[k] != s.get(k) for k in SLOT_FIELDS):
            bad.append(i)
    return bad


def store_schedule(ledger: Any, protocol_id: int, protocol: Protocol) -> list[dict[str, Any]]:
    """Build and store the schedule of a locked protocol (refused if it already has one)."""
    if ledger.slots(protocol_id):
        raise MpregError(f"protocol {protocol_id} already has a schedule")
    ledger.add_slots(protocol_id, schedule_rows(protocol))
    return ledger.slots(protocol_id)


def balance(slots: Sequence[Mapping[str, Any]]) -> dict[str, dict[Any, int]]:
    """Counts per cell, per setting × training run, and per block size (for tests/reports)."""
    cells: dict[Any, int] = {}
    runs: dict[Any, int] = {}
    blocks: dict[Any, int] = {}
    for s in slots:
        cells[(s["setting"], s["condition"])] = cells.get((s["setting"], s["condition"]), 0) + 1
        runs[(s["setting"], s["training_run"])] = runs.get((s["setting"], s["training_run"]), 0) + 1
        blocks[s["block"]] = blocks.get(s["block"], 0) + 1
    return {"cells": cells, "runs": runs, "blocks": blocks}
