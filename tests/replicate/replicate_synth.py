"""Helpers for `mpreg replicate` tests: protocols as text, locked ledgers, simulated trials.

A simulated study needs no sim or policy: checkpoints are registered with the protocol's
weights, and trials are built straight from the stored schedule with ``append_trials``.
"""

from __future__ import annotations

import hashlib
import sqlite3
import tomllib
from pathlib import Path
from typing import Any

import tomli_w

from mpreg.data import data_path

DEMOS = hashlib.sha256(b"demos").hexdigest()


def protocol_text(**changes: Any) -> str:
    """smoke.toml with dotted-key changes, e.g. {"design.trials_per_cell": 4}."""
    data = tomllib.loads(data_path("protocols", "smoke.toml").read_text())
    base = {
        "design.trials_per_cell": 4,
        "design.training_runs_per_setting": 2,
        "design.training_seeds": [11, 12],
        "design.observation": "image",
        "design.demos_sha256": DEMOS,
        "exclusions.reasons": ["hardware_fault", "software_crash"],
    }
    base.update(changes)
    for key, value in base.items():
        d = data
        *parents, last = key.split(".")
        for p in parents:
            d = d.setdefault(p, {})
        if value is None:
            d.pop(last, None)
        else:
            d[last] = value
    return tomli_w.dumps(data)


class Study:
    """A temp SQLite ledger with a locked protocol, its schedule and registered checkpoints."""

    def __init__(self, tmp_path: Path, text: str | None = None, schedule: bool = True) -> None:
        from mpreg.ledger.protocol import load_protocol, lock
        from mpreg.ledger.schedule import store_schedule
        from mpreg.ledger.store import Ledger

        self.path = tmp_path / "study.db"
        self.url = f"sqlite:///{self.path}"
        self.ledger = Ledger.init(self.url)
        self.protocol = load_protocol(text or protocol_text())
        self.locked = lock(self.ledger, self.protocol)
        self.pid = self.locked.id
        self.slots = store_schedule(self.ledger, self.pid, self.protocol) if schedule else []
        self.ckpt: dict[tuple[str, int], str] = {}

    def register(
        self,
        weights_change: dict | None = None,
        demos: str = DEMOS,
        config: dict | None = None,
        only: tuple[str, int] | None = None,
    ) -> None:
        p = self.protocol
        for s in p.setting_names:
            for run in range(p.design.training_runs_per_setting):
                if only is not None and (s, run) != only:
                    continue
                w = dict(p.setting(s).weights)
                if weights_change and only is not None:
                    w.update(weights_change)
                sha = hashlib.sha256(f"{s}-{run}-{w}-{demos}".encode()).hexdigest()
                cfg = config or {
                    "preset": p.design.policy_preset,
                    "policy": {"obs_mode": p.design.observation},
                    "reg": {
                        "curvature_floor": p.conventions.curvature_floor,
                        "length_unit_m": p.conventions.length_unit_m,
                    },
                }
                self.ledger.register_checkpoint(
                    sha,
                    s,
                    training_seed=p.training_seed(run),
                    demos_sha256=demos,
                    weights=w,
                    config=cfg,
                )
                self.ckpt[(s, run)] = sha

    def records(self, successes: dict[str, int] | None = None) -> list[dict[str, Any]]:
        """One conforming record per slot, in schedule order. ``successes``: per setting, how
        many of its trials succeed (its first ones in schedule order); default: every other."""
        if not self.ckpt:
            self.register()
        seen: dict[str, int] = {}
        out = []
        for s in self.slots:
            i = seen[s["setting"]] = seen.get(s["setting"], -1) + 1
            ok = i < successes[s["setting"]] if successes else i % 2 == 0
            out.append(
                {
                    "setting": s["setting"], "condition": s["condition"],
                    "seed": s["trial_seed"], "checkpoint": self.ckpt[(s["setting"],
                                                                      s["training_run"])],
                    "runner": "sim", "success": ok, "aborted": False,
                    "protocol_id": self.pid, "slot_id": s["id"],
                    "run_params": self.protocol.run_params(s["condition"], self.locked.sha256),
                }
            )  # fmt: skip
        return out

    def append(self, records: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return self.ledger.append_trials(records)

    def check(self):
        from mpreg.analysis.conformance import check

        return check(self.ledger)

    def kinds(self, severity: str | None = None) -> set[str]:
        return {d.kind for d in self.check() if severity is None or d.severity == severity}

    def sql(self, *statements: str) -> None:
        """Run SQL behind the append-only triggers (drops and restores them)."""
        con = sqlite3.connect(self.path)
        trig = con.execute("SELECT sql FROM sqlite_master WHERE type='trigger'").fetchall()
        names = con.execute("SELECT name FROM sqlite_master WHERE type='trigger'").fetchall()
        for (n,) in names:
            con.execute(f"DROP TRIGGER {n}")
        for st in statements:
            con.execute(st)
        for (t,) in trig:
            con.execute(t)
        con.commit()
        con.close()
