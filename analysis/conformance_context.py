"""What every conformance check shares: the severities, a ``Deviation``, the collector
that groups findings, the ``_Context`` a check reads (the protocol, its schedule, the trials
sorted by attachment) and small readers of a trial's run parameters."""

from __future__ import annotations

import functools
import json
import math
from collections import defaultdict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from mpreg.ledger.vocabulary import INTERRUPTED  # noqa: F401 - re-exported (rule "record")

VIOLATION = "violation"
WARNING = "warning"
# Correction reasons that say nothing (the ledger refuses empty ones; these slip through).
PLACEHOLDER_REASONS = frozenset(
    {"n/a", "na", "none", "null", "nil", "tbd", "todo", "fixme", "fix", "fixed", "-", "--", "...",
     "?", "??", "x", "xx", "xxx", "asdf", "test", "reason", "no reason", "correction", "changed",
     "update", "updated", "see above", "whatever", "."}
)  # fmt: skip


@dataclass(frozen=True)
class Deviation:
    """One departure from the locked protocol."""

    kind: str
    severity: str  # "violation" | "warning"
    message: str
    trials: tuple[int, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "severity": self.severity,
            "message": self.message,
            "trials": list(self.trials),
        }


def is_placeholder_reason(reason: str | None) -> bool:
    """True for a correction reason that is blank, too short, or a placeholder."""
    r = (reason or "").strip().lower()
    return len(r) < 3 or r in PLACEHOLDER_REASONS or not any(ch.isalpha() for ch in r)


def violations(devs: Iterable[Deviation]) -> list[Deviation]:
    return [d for d in devs if d.severity == VIOLATION]


class _Collector:
    """Groups identical (kind, severity, message) findings into one deviation with trials."""

    def __init__(self) -> None:
        self._items: dict[tuple[str, str, str], list[int]] = {}

    def add(self, kind: str, severity: str, message: str, trials: Iterable[int] = ()) -> None:
        self._items.setdefault((kind, severity, message), []).extend(int(t) for t in trials)

    def result(self) -> list[Deviation]:
        out = [Deviation(k, s, m, tuple(sorted(set(ts)))) for (k, s, m), ts in self._items.items()]
        rank = {VIOLATION: 0, WARNING: 1}
        return sorted(out, key=lambda d: (rank[d.severity], d.kind, d.message))


def _close(a: Any, b: Any) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b or a == b
    if isinstance(a, int | float) and isinstance(b, int | float):
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def _ids(trials: Iterable[Mapping[str, Any]]) -> list[int]:
    return [int(t["id"]) for t in trials]


@dataclass
class _Context:
    """What every check reads: the protocol, its schedule, and the trials attached to it."""

    ledger: Any
    rows: list[dict[str, Any]]  # every locked protocol, oldest first
    row: dict[str, Any]  # the checked protocol's row
    lp: Any  # its LockedProtocol
    trials: list[dict[str, Any]]
    slots: list[dict[str, Any]]
    checkpoints: dict[int, dict[str, Any]]
    attached: list[dict[str, Any]] = field(default_factory=list)
    superseded: list[dict[str, Any]] = field(default_factory=list)
    pre_lock_free: list[dict[str, Any]] = field(default_factory=list)
    unattached: list[dict[str, Any]] = field(default_factory=list)
    rehearsal: list[dict[str, Any]] = field(default_factory=list)  # against the simulator

    @property
    def p(self) -> Any:
        return self.lp.protocol

    @property
    def pid(self) -> int:
        return int(self.row["id"])

    @functools.cached_property
    def slot_by_id(self) -> dict[int, dict[str, Any]]:
        return {int(s["id"]): s for s in self.slots}

    @functools.cached_property
    def by_id(self) -> dict[int, dict[str, Any]]:
        return {int(t["id"]): t for t in self.trials}

    @functools.cached_property
    def used(self) -> dict[int, list[int]]:
        """checkpoint id -> the attached trials that ran it."""
        used: dict[int, list[int]] = defaultdict(list)
        for t in self.attached:
            used[int(t["checkpoint_id"])].append(int(t["id"]))
        return used

    def label(self, cid: int) -> str:
        ck = self.checkpoints[cid]
        return f"checkpoint {ck['sha256'][:12]} ({ck['setting']})"

    def slot_of(self, t: Mapping[str, Any]) -> dict[str, Any] | None:
        return self.slot_by_id.get(t["slot_id"]) if t["slot_id"] is not None else None


def _observation_of(t: Mapping[str, Any], ck: Mapping[str, Any]) -> str | None:
    params = _params(t)
    if isinstance(params, dict) and params.get("observation") in ("state", "image"):
        return params["observation"]
    cfg = ck.get("config") or {}
    pol = cfg.get("policy") if isinstance(cfg, dict) else None
    if isinstance(pol, dict) and pol.get("obs_mode") in ("state", "image"):
        return pol["obs_mode"]
    return None


def _params(t: Mapping[str, Any]) -> Any:
    raw = t.get("run_params")
    if not raw:
        return None
    try:
        return json.loads(raw)
    except (TypeError, json.JSONDecodeError):
        return "invalid"
