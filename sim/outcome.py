"""The per-trial outcome record (no MuJoCo: a real-robot backend fills the same record)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from mpreg.ledger.vocabulary import METRICS, PHASES

ABORT_REASONS: tuple[str, ...] = (
    "force_limit",
    "joint_limit",
    "collision_table",
    "collision_strip",
    "workspace",
    "invalid_action",
)


@dataclass
class TrialOutcome:
    """How one trial ended. ``metrics`` has exactly the ``METRICS`` keys."""

    success: bool
    aborted: bool
    abort_reason: str | None
    phase_reached: str
    metrics: dict[str, float | None]
    condition_params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.phase_reached not in PHASES:
            raise ValueError(f"unknown phase {self.phase_reached!r}")
        if set(self.metrics) != set(METRICS):
            raise ValueError("metrics keys must be exactly ledger.vocabulary.METRICS")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
