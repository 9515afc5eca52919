"""Train what a locked protocol calls for: every setting x training seed, with its weights.

This is the step between `replicate schedule` and `run`: each checkpoint is trained with the
protocol's exact loss weights on the given demonstrations and registered in the ledger, so
`run` can resolve every slot's checkpoint and `replicate check` can audit it.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from mpreg.ledger.errors import MpregError


def train_protocol(
    ledger_url: str,
    demos_dir: str | Path | None,
    out_root: str | Path,
    preset_name: str | None = None,
    iterations: int | None = None,
    progress: bool = True,
    on_done: Callable[[str, int, Any], None] | None = None,
    workers: int = 1,
) -> list[int]:
    """Train and register one checkpoint per setting and training seed of the locked protocol.

    Checkpoints already registered for a (setting, seed) with the protocol's weights are kept:
    rerunning after an interruption trains only what is missing (and resumes a partial run).
    ``demos_dir`` None: the shipped copy of the protocol's pinned demonstrations (data/demos/).
    """
    from mpreg.ledger.protocol import locked_protocol
    from mpreg.ledger.store import Ledger
    from mpreg.policy.config import preset
    from mpreg.policy.train import register

    with Ledger.open(ledger_url) as lg:
        locked = locked_protocol(lg)
        have = [c for c in lg.checkpoints() if not c["external"]]
    protocol = locked.protocol
    from mpreg.sim.demos import demos_for_protocol

    demos_dir = demos_for_protocol(protocol.design.demos_sha256, demos_dir)
    name = preset_name or protocol.design.policy_preset
    cfg = preset(name, **({"iterations": iterations} if iterations else {}))
    if cfg.policy.obs_mode != protocol.design.observation:
        raise MpregError(
            f"preset {name!r} uses {cfg.policy.obs_mode} observations, the protocol "
            f"declares {protocol.design.observation}"
        )
    todo: list[tuple[str, int, dict[str, float]]] = []
    ids: dict[tuple[str, int], int] = {}
    # run-major order: every setting's first run before any second run, so a study stopped
    # part-way has trained its settings evenly
    for run in range(protocol.design.training_runs_per_setting):
        for s in protocol.settings:
            seed = protocol.training_seed(run)
            done = registered_checkpoint(have, s.name, seed, dict(s.weights))
            if done is not None:
                ids[(s.name, seed)] = int(done["id"])
            else:
                todo.append((s.name, seed, dict(s.weights)))
    jobs = [(cfg, str(demos_dir), str(Path(out_root) / name / f"seed{seed}"), name, seed, w,
             progress and workers <= 1) for name, seed, w in todo]  # fmt: skip
    for (name, seed, _), result in zip(todo, _map(jobs, workers), strict=True):
        ids[(name, seed)] = register(result, ledger_url)
        if on_done:
            on_done(name, seed, result)
    return [ids[(s.name, protocol.training_seed(r))] for s in protocol.settings
            for r in range(protocol.design.training_runs_per_setting)]  # fmt: skip


def registered_checkpoint(
    checkpoints: list[dict[str, Any]], setting: str, seed: int, weights: dict[str, float]
) -> dict[str, Any] | None:
    """The latest registered checkpoint of (setting, training seed) with these weights."""
    from mpreg.runner.plan import _weights_match

    done = [c for c in checkpoints if c["setting"] == setting and c["training_seed"] == seed
            and not c["external"] and _weights_match(weights, c["weights"])]  # fmt: skip
    return done[-1] if done else None


def study_status(ledger: Any) -> dict[str, Any]:
    """How far the locked study has got, from the ledger alone: its protocol, which trainings
    are registered, the schedule, and how many slots have a trial. No outcome is shown (the
    protocols forbid interim looks), so the evaluator may run it at any time."""
    from mpreg.ledger.protocol import locked_protocol

    lp = locked_protocol(ledger)
    protocol = lp.protocol
    have = ledger.checkpoints()
    rows = []
    for run in range(protocol.design.training_runs_per_setting):
        seed = protocol.training_seed(run)
        for s in protocol.settings:
            ck = registered_checkpoint(have, s.name, seed, dict(s.weights))
            rows.append({
                "setting": s.name, "training_run": run, "training_seed": seed,
                "checkpoint_id": None if ck is None else int(ck["id"]),
                "sha256": None if ck is None else ck["sha256"],
                "registered_at": None if ck is None else ck["registered_at"],
            })  # fmt: skip
    registered = sum(r["checkpoint_id"] is not None for r in rows)
    slots = ledger.slots(lp.id)
    pending = len(ledger.pending_slots(lp.id)) if slots else 0
    expected_slots = (
        len(protocol.settings) * len(protocol.condition_names) * protocol.design.trials_per_cell
    )
    if registered < len(rows):
        step = "train what is missing: mpreg train --locked --demos DIR --ledger URL"
    elif not slots:
        step = "store the schedule: mpreg replicate schedule --ledger URL"
    elif pending:
        step = "run the pending slots: mpreg run --runner sim --ledger URL"
    else:
        step = "every slot has a trial: mpreg replicate check, report, verdict"
    return {
        "protocol": {
            "id": lp.id,
            "title": protocol.identity.title,
            "version": protocol.identity.version,
            "sha256": lp.sha256,
            "locked_at": lp.locked_at,
        },  # fmt: skip
        "trainings": {"expected": len(rows), "registered": registered, "runs": rows},
        "schedule": {"slots": len(slots), "expected": expected_slots},
        "trials": {"logged": len(slots) - pending, "pending": pending},
        "next": step,
    }


def _train_job(job: tuple) -> Any:
    """Worker: one training run (one torch thread per worker when running in parallel)."""
    from mpreg.policy.config import LossWeights
    from mpreg.policy.train import train

    cfg, demos, out, name, seed, weights, progress = job
    return train(
        cfg, demos, out, name, seed, weights=LossWeights.from_dict(weights), progress=progress
    )


def _map(jobs: list[tuple], workers: int):
    """Run training jobs serially or in a spawned process pool, yielding results in order."""
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            yield _train_job(job)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(
        max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_one_thread
    ) as pool:
        yield from pool.map(_train_job, jobs)


def _one_thread() -> None:
    import torch

    torch.set_num_threads(1)
