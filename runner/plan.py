"""What to run: trial specs from the locked schedule's pending slots, or an ad-hoc sweep.

A spec carries everything a worker needs (checkpoint file and hash, seed, condition, criteria)
so that a trial can run in another process or on another machine and come back as a record.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from mpreg.ledger.claims import Claimant
from mpreg.ledger.errors import MpregError
from mpreg.ledger.store import Ledger


@dataclass(frozen=True)
class TrialSpec:
    """One trial to execute."""

    index: int  # position in this run's plan (results are logged in this order)
    setting: str
    condition: str
    seed: int
    checkpoint_path: str
    checkpoint_sha256: str
    checkpoint_id: int
    blind_code: str | None = None
    slot_id: int | None = None
    protocol_id: int | None = None
    env: dict[str, Any] = field(default_factory=dict)  # EnvConfig keyword arguments
    run_params: dict[str, Any] = field(default_factory=dict)
    policy: str | None = None  # a foreign policy's factory (`runner.policy_api`); None: mpreg's

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Plan:
    """The specs to run now, and what the run is part of."""

    specs: list[TrialSpec]
    protocol_id: int | None = None
    interruption_rule: str = "rerun"
    interrupted: list[TrialSpec] = field(default_factory=list)  # started, never logged
    total_slots: int = 0
    blinded: bool = False
    claimant: Claimant | None = None  # who claims the slots (None: this process, at run time)
    reclaim: bool = False  # take over claims of runners on other hosts (stated gone)
    held: int = 0  # pending slots left out because another live runner holds them
    other_policy: int = 0  # pending slots left out: their checkpoint runs under another policy


def _env_kwargs(
    criteria: dict[str, Any], condition: str, magnitudes: dict[str, Any], observation: str
) -> dict[str, Any]:
    env = {k: (tuple(v) if isinstance(v, list) else v) for k, v in criteria.items()}
    env.update(condition=condition, condition_overrides=dict(magnitudes), obs_mode=observation)
    return env


def _weights_match(declared: dict[str, float], stored: dict[str, float] | None) -> bool:
    if stored is None:
        return False
    return all(
        math.isclose(float(stored.get(k, math.nan)), float(v), rel_tol=0, abs_tol=1e-12)
        for k, v in declared.items()
    )


def _policy_of(ck: dict[str, Any]) -> str | None:
    """The foreign policy factory a checkpoint was registered to run under (None: mpreg's)."""
    from mpreg.runner.policy_api import checkpoint_policy

    return checkpoint_policy(ck)


def _latest_policies(ledger: Ledger, protocol) -> dict[tuple[str, int], str | None]:
    """(setting, training run) -> the policy factory of the checkpoint the cell would run."""
    cks = [c for c in ledger.checkpoints() if not c["external"]]
    out: dict[tuple[str, int], str | None] = {}
    for s in protocol.settings:
        for run in range(protocol.design.training_runs_per_setting):
            seed = protocol.training_seed(run)
            found = [c for c in cks if c["setting"] == s.name and c["training_seed"] == seed]
            out[(s.name, run)] = _policy_of(found[-1]) if found else None
    return out


def train_hint(protocol) -> str:
    """The command that trains a locked protocol's missing checkpoints: ``train --locked``
    (the protocol's preset, weights and budget), with ``--demos`` only when mpreg does not
    ship the pinned demonstrations (or nothing is pinned), so that following it trains what
    the protocol declares, never the default preset."""
    from mpreg.sim.demos import shipped_for_sha

    design = protocol.design
    if design.demos_pinned and shipped_for_sha(design.demos_sha256) is not None:
        return "mpreg train --locked --ledger URL"
    if design.demos_pinned:
        return (
            "mpreg train --locked --demos DIR --ledger URL, DIR holding the pinned "
            f"demonstrations {design.demos_sha256[:12]}..."
        )
    return "mpreg train --locked --demos DIR --ledger URL"


def resolve_checkpoints(
    ledger: Ledger, protocol, cells: set[tuple[str, int]] | None = None
) -> dict[tuple[str, int], dict[str, Any]]:
    """Map (setting, training run) to the registered checkpoint the protocol calls for.

    A slot's checkpoint is the one registered for its setting with the training seed of its
    training run; its weights (and demonstration hash, when the protocol pins one) must be the
    protocol's. Anything else is refused before a single trial runs. ``cells`` limits the
    mapping to the cells a run needs (None: every cell).
    """
    by_key: dict[tuple[str, int], dict[str, Any]] = {}
    cks = [c for c in ledger.checkpoints() if not c["external"]]
    for s in protocol.settings:
        for run in range(protocol.design.training_runs_per_setting):
            if cells is not None and (s.name, run) not in cells:
                continue
            seed = protocol.training_seed(run)
            found = [c for c in cks if c["setting"] == s.name and c["training_seed"] == seed]
            if not found:
                raise MpregError(
                    f"no checkpoint for setting {s.name!r}, training seed {seed} in the ledger "
                    f"(train it: {train_hint(protocol)})"
                )
            ck = found[-1]
            if not _weights_match(dict(s.weights), ck["weights"]):
                raise MpregError(
                    f"checkpoint {ck['sha256'][:12]} ({s.name}, seed {seed}) was trained with "
                    f"weights {ck['weights']}, the protocol declares {dict(s.weights)}"
                )
            if protocol.design.demos_pinned and ck["demos_sha256"] != protocol.design.demos_sha256:
                raise MpregError(
                    f"checkpoint {ck['sha256'][:12]} was trained on demonstrations "
                    f"{str(ck['demos_sha256'])[:12]}, the protocol pins "
                    f"{protocol.design.demos_sha256[:12]}"
                )
            if not ck.get("path"):
                raise MpregError(f"checkpoint {ck['sha256'][:12]} has no file path in the ledger")
            by_key[(s.name, run)] = ck
    return by_key


def plan_schedule(
    ledger: Ledger,
    limit: int | None = None,
    claimant: Claimant | None = None,
    reclaim: bool = False,
    policy: str | None = None,
) -> Plan:
    """Specs for the pending slots of the locked protocol's schedule, in run order.

    Slots another live runner holds are left out (``ledger.claims``); the session claims each
    planned slot before running it and skips any that another runner took in the meantime.
    ``policy`` (a foreign policy factory, ``runner.policy_api``): the slots whose checkpoint
    was registered to run under it are planned too (their specs carry the factory), in
    schedule order with mpreg's own; without it, such slots are left out. Slots of a
    checkpoint registered under another factory are left out (``Plan.other_policy``).
    """
    from mpreg.ledger.protocol import load_protocol

    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 0):
        raise MpregError(f"--limit must be a whole number of slots, 0 or more, got {limit!r}")
    row = ledger.latest_protocol()
    if row is None:
        raise MpregError("no locked protocol in the ledger (mpreg replicate init PROTOCOL.toml)")
    pid = int(row["id"])
    slots = ledger.slots(pid)
    if not slots:
        raise MpregError("the locked protocol has no schedule (mpreg replicate schedule)")
    protocol = load_protocol(row["text"])
    rule = protocol.interruption.rule
    me = claimant or Claimant.current()
    interrupted = set(ledger.interrupted_slots(pid, me, reclaim)) if rule == "record" else set()
    held = ledger.held_slots(pid, me, reclaim)
    pending = [s for s in ledger.pending_slots(pid) if s["id"] not in held]
    policies = _latest_policies(ledger, protocol) if pending else {}
    runs_under = {k: v for k, v in policies.items() if v in (None, policy)}
    mine = [s for s in pending if (s["setting"], int(s["training_run"])) in runs_under]
    other_policy = len(pending) - len(mine)
    pending = mine
    if limit is not None:  # the limit counts slots to run; interrupted ones are only recorded
        runnable = [s for s in pending if s["id"] not in interrupted][:limit]
        pending = [s for s in pending if s["id"] in interrupted] + runnable
        pending.sort(key=lambda s: s["position"])
    cells = {(s["setting"], int(s["training_run"])) for s in pending}
    cks = resolve_checkpoints(ledger, protocol, cells) if pending else {}
    specs: list[TrialSpec] = []
    lost: list[TrialSpec] = []
    for slot in pending:
        ck = cks[(slot["setting"], int(slot["training_run"]))]
        cond = protocol.condition(slot["condition"])
        target = lost if slot["id"] in interrupted else specs
        target.append(TrialSpec(
            index=len(target), setting=slot["setting"], condition=slot["condition"],
            seed=int(slot["trial_seed"]), checkpoint_path=str(ck["path"]),
            checkpoint_sha256=ck["sha256"], checkpoint_id=int(ck["id"]),
            blind_code=slot["blind_code"], slot_id=int(slot["id"]), protocol_id=pid,
            env=_env_kwargs(protocol.env_criteria(), cond.name, cond.magnitudes,
                            protocol.design.observation),
            run_params=protocol.run_params(cond.name, row["sha256"]),
            policy=runs_under[(slot["setting"], int(slot["training_run"]))],
        ))  # fmt: skip
    return Plan(specs, pid, rule, lost, len(slots), protocol.blinding.enabled, me, reclaim,
                held=len(held), other_policy=other_policy)  # fmt: skip


def plan_adhoc(
    ledger: Ledger,
    setting: str,
    condition: str,
    trials: int,
    checkpoint: str,
    seed: int = 0,
    observation: str = "state",
) -> Plan:
    """An ad-hoc sweep outside any protocol: N trials of one checkpoint in one condition."""
    if trials < 1:
        raise MpregError("--trials must be at least 1")
    ck = ledger.checkpoint(checkpoint)
    if ck is None:
        path = Path(checkpoint)
        if not path.is_file():
            raise MpregError(f"unknown checkpoint {checkpoint!r} (a ledger id, sha256 or file)")
        from mpreg.policy.checkpoint import checkpoint_sha256

        ck = ledger.checkpoint(checkpoint_sha256(path))
        if ck is None:
            raise MpregError(
                f"checkpoint file {path} is not registered in the ledger "
                "(train with --ledger, or register it)"
            )
    if ck["setting"] != setting:
        raise MpregError(
            f"checkpoint {ck['sha256'][:12]} is for setting {ck['setting']!r}, not {setting!r}"
        )
    vocab = ledger.vocabulary()
    if condition not in vocab.conditions:
        raise MpregError(f"unknown condition {condition!r} (valid: {', '.join(vocab.conditions)})")
    from mpreg.sim.env import EnvConfig

    defaults = EnvConfig()
    criteria = {k: getattr(defaults, k) for k in ("task_budget_s", "seat_tolerance_m", "dwell_s",
                                                   "force_limit_n", "workspace_low",
                                                   "workspace_high")}  # fmt: skip
    run_params = {"criteria": {k: list(v) if isinstance(v, tuple) else v
                               for k, v in criteria.items()},
                  "condition": {"name": condition, "magnitudes": {}},
                  "observation": observation}  # fmt: skip
    specs = [
        TrialSpec(index=i, setting=setting, condition=condition, seed=seed + i,
                  checkpoint_path=str(ck["path"]), checkpoint_sha256=ck["sha256"],
                  checkpoint_id=int(ck["id"]),
                  env=_env_kwargs(criteria, condition, {}, observation), run_params=run_params)
        for i in range(trials)
    ]  # fmt: skip
    return Plan(specs, None, "rerun", [], trials, False)
