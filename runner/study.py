"""Train what a locked protocol calls for: every setting x training seed, with its weights.

This is the step between `replicate schedule` and `run`: each checkpoint is trained with the
protocol's exact loss weights on the given demonstrations and registered in the ledger, so
`run` can resolve every slot's checkpoint and `replicate check` can audit it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mpreg.ledger.errors import MpregError, display_url


@dataclass
class TrainingJob:
    """One unit of work for an executor: a solo run, or an ensemble of runs trained together.

    ``runs`` holds (setting, training seed, weights, output folder); the claim hook drops the
    runs another trainer holds before the job is handed out.
    """

    cfg: Any  # TrainConfig
    demos: str
    runs: list[tuple[str, int, dict[str, float], str]]
    ensemble: bool
    progress: bool
    deviations: tuple[str, ...] = ()


def run_training_job(job: TrainingJob) -> list[Any]:
    """Train a job's runs (solo: `policy.train.train`; ensemble: `train_ensemble`); returns
    one `TrainResult` per run, in order. Runs in the trainer, a pool worker or a Ray task."""
    from mpreg.policy.config import LossWeights

    dev = list(job.deviations) or None
    if not job.ensemble:
        from mpreg.policy.train import train

        ((name, seed, weights, out),) = job.runs
        return [train(job.cfg, job.demos, out, name, seed, weights=LossWeights.from_dict(weights),
                      progress=job.progress, deviations=dev)]  # fmt: skip
    from mpreg.policy.ensemble import Member, train_ensemble

    members = [Member(name, seed, Path(out), LossWeights.from_dict(w))
               for name, seed, w, out in job.runs]  # fmt: skip
    return train_ensemble(job.cfg, job.demos, members, progress=job.progress, deviations=dev)


def mode_name(size: int) -> str:
    """A training mode as the protocol and the messages name it: solo, or ensemble K."""
    return "solo" if size <= 1 else f"ensemble {size}"


def locked_ensemble(
    protocol: Any, ensemble: int | None, deviation: str | None, deviations: list[str]
) -> int:
    """The ensemble size to train a locked protocol with: its declared ``design.training_mode``
    (solo when it declares none) unless ``ensemble`` asks for another, which is refused
    without ``deviation`` and otherwise appended to ``deviations`` (recorded per checkpoint)."""
    design = protocol.design
    declared = int(design.ensemble_size or 1) if design.mode == "ensemble" else 1
    if ensemble is None or ensemble == declared:
        return declared
    if not deviation:
        raise MpregError(
            f"the locked protocol trains {mode_name(declared)}, not {mode_name(ensemble)}: "
            "drop --ensemble, or give --deviation REASON (recorded in each checkpoint; "
            "replicate check reports it)"
        )
    deviations.append(f"{mode_name(ensemble)} instead of {mode_name(declared)}: {deviation}")
    return ensemble


def locked_config(
    protocol: Any,
    demos_dir: str | Path | None,
    preset_name: str | None = None,
    iterations: int | None = None,
    device: str | None = None,
    deviation: str | None = None,
) -> tuple[Any, list[str], Path]:
    """The TrainConfig a locked protocol fixes, its deviations and the demonstrations to use,
    checked against what was asked for before any training: the demonstrations' sha256
    against the protocol's pin (`sim.demos.demos_for_protocol`; None: the shipped copy),
    the preset and its iteration budget (another is refused unless ``deviation`` gives the
    reason, then recorded), the observation mode, and the device (an override is honoured
    and recorded as a deviation; CUDA asked for on a machine without it is refused, saying
    who asked and what to do)."""
    from mpreg.policy.config import preset
    from mpreg.policy.train import check_device
    from mpreg.sim.demos import demos_for_protocol

    design = protocol.design
    deviations: list[str] = []
    demos = demos_for_protocol(design.demos_sha256, demos_dir)  # the pin, checked
    name = design.policy_preset
    if preset_name and preset_name != name:
        if not deviation:
            raise MpregError(
                f"the locked protocol names preset {name!r}, not {preset_name!r}: drop --preset, "
                "or give --deviation REASON to train another preset (recorded in each checkpoint)"
            )
        deviations.append(f"preset {preset_name!r} instead of {name!r}: {deviation}")
        name = preset_name
    cfg = preset(name)
    if iterations is not None and iterations != cfg.iterations:
        if not deviation:
            raise MpregError(
                f"the locked protocol's preset {name!r} trains {cfg.iterations} iterations, not "
                f"{iterations}: drop --iterations, or give --deviation REASON (recorded in each "
                "checkpoint; replicate check reports it)"
            )
        deviations.append(f"iterations {iterations} instead of {cfg.iterations}: {deviation}")
        cfg = cfg.replace(iterations=iterations)
    if cfg.policy.obs_mode != design.observation:
        raise MpregError(
            f"preset {name!r} uses {cfg.policy.obs_mode} observations, the protocol "
            f"declares {design.observation}"
        )
    if device is not None and device != cfg.device:
        deviations.append(f"device {device!r} instead of the preset's {cfg.device!r}")
        cfg = cfg.replace(device=device)
    try:
        check_device(cfg.device)
    except MpregError:
        who = "--device" if device is not None else f"the locked protocol's preset {name!r}"
        raise MpregError(
            f"device {cfg.device!r} requested by {who} but CUDA is not available: train on a "
            "machine with a GPU (--executor ray --num-gpus 1 for a cluster), or pass --device "
            "cpu (honoured and recorded in each checkpoint as a deviation)"
        ) from None
    return cfg, deviations, demos


def train_protocol(
    ledger_url: str,
    demos_dir: str | Path | None,
    out_root: str | Path,
    preset_name: str | None = None,
    iterations: int | None = None,
    progress: bool = True,
    on_done: Callable[[str, int, Any], None] | None = None,
    workers: int = 1,
    ensemble: int | None = None,
    executor: str = "process",
    ray_address: str | None = None,
    num_cpus: float = 1,
    num_gpus: float = 0,
    device: str | None = None,
    deviation: str | None = None,
    reclaim: bool = False,
    claimant: Any = None,
) -> list[int]:
    """Train and register one checkpoint per setting and training seed of the locked protocol.

    Checkpoints already registered for a (setting, seed) with the protocol's weights are kept:
    rerunning after an interruption trains only what is missing (and resumes a partial run).
    Each run is claimed first (`ledger.training_claims`), so several trainers on one ledger
    share the work and train each run once; runs another live trainer holds are left to it.
    ``ensemble`` > 1 trains up to that many runs with the same loss terms as one batched
    computation (`policy.ensemble`); None: the protocol's ``design.training_mode`` (solo when
    undeclared), and another is refused unless ``deviation`` (then recorded). ``executor``:
    ``process`` (a pool of ``workers``, serial when 1), ``serial`` or ``ray`` (Ray tasks with
    ``num_cpus``/``num_gpus`` each, on a local Ray instance or the cluster at
    ``ray_address``). Returns the registered ids in
    protocol order (settings, then runs), leaving out runs others still hold.
    ``demos_dir`` None: the shipped copy of the protocol's pinned demonstrations (data/demos/).
    """
    from mpreg.ledger.claims import Claimant
    from mpreg.ledger.protocol import locked_protocol
    from mpreg.ledger.store import Ledger
    from mpreg.ledger.training_claims import claim_training
    from mpreg.policy.train import register

    if ensemble is not None and ensemble < 1:
        raise MpregError("--ensemble must be at least 1")
    with Ledger.open(ledger_url) as lg:
        locked = locked_protocol(lg)
    protocol = locked.protocol
    cfg, deviations, demos_dir = locked_config(protocol, demos_dir, preset_name, iterations,
                                               device, deviation)  # fmt: skip
    ensemble = locked_ensemble(protocol, ensemble, deviation, deviations)
    me = claimant or Claimant.current()
    runs = [(s.name, protocol.training_seed(run), dict(s.weights))
            for run in range(protocol.design.training_runs_per_setting)
            for s in protocol.settings]  # fmt: skip

    def claim(job: TrainingJob) -> bool:
        with Ledger.open(ledger_url) as lg:
            job.runs = [r for r in job.runs if claim_training(lg, locked.id, *r[:3], me, reclaim)]
        return bool(job.runs)

    ex = _training_executor(executor, workers, ray_address, num_cpus, num_gpus)
    try:
        while True:
            with Ledger.open(ledger_url) as lg:
                have = [c for c in lg.checkpoints() if not c["external"]]
            # run-major order: every setting's first run before any second run, so a study
            # stopped part-way has trained its settings evenly
            todo = [(name, seed, w) for name, seed, w in runs
                    if registered_checkpoint(have, name, seed, w) is None]  # fmt: skip
            jobs = _jobs(todo, cfg, demos_dir, out_root, ensemble, deviations,
                         progress and (workers <= 1 or executor == "serial"))  # fmt: skip
            trained = 0
            for job, results in ex.run(jobs, run_training_job, submit_hook=claim):
                for (name, seed, _, _), result in zip(job.runs, results, strict=True):
                    register(result, ledger_url)
                    trained += 1
                    if on_done:
                        on_done(name, seed, result)
            if not trained:  # nothing left that this trainer may claim
                break
    except BaseException:
        ex.terminate()
        raise
    else:
        ex.close()
    with Ledger.open(ledger_url) as lg:
        have = [c for c in lg.checkpoints() if not c["external"]]
    ids = {(n, s): registered_checkpoint(have, n, s, w) for n, s, w in runs}
    return [int(ids[(s.name, protocol.training_seed(r))]["id"]) for s in protocol.settings
            for r in range(protocol.design.training_runs_per_setting)
            if ids[(s.name, protocol.training_seed(r))] is not None]  # fmt: skip


def _jobs(
    todo: list[tuple[str, int, dict[str, float]]],
    cfg: Any,
    demos_dir: str | Path,
    out_root: str | Path,
    ensemble: int,
    deviations: list[str],
    progress: bool,
) -> list[TrainingJob]:
    """Group the runs still to train into jobs: solo runs, or ensembles of up to ``ensemble``
    runs that train the same loss terms (in the protocol's run-major order)."""
    from mpreg.policy.config import LossWeights

    def out(name: str, seed: int) -> str:
        return str(Path(out_root) / name / f"seed{seed}")

    if ensemble <= 1:
        return [TrainingJob(cfg, str(demos_dir), [(n, s, w, out(n, s))], False, progress,
                            tuple(deviations)) for n, s, w in todo]  # fmt: skip
    groups: dict[tuple[str, ...], list[TrainingJob]] = {}
    jobs: list[TrainingJob] = []
    for n, s, w in todo:
        key = LossWeights.from_dict(w).active()
        open_jobs = groups.setdefault(key, [])
        if not open_jobs or len(open_jobs[-1].runs) >= ensemble:
            job = TrainingJob(cfg, str(demos_dir), [], True, progress, tuple(deviations))
            open_jobs.append(job)
            jobs.append(job)
        open_jobs[-1].runs.append((n, s, w, out(n, s)))
    return jobs


def _training_executor(
    kind: str, workers: int, address: str | None, num_cpus: float, num_gpus: float
) -> Any:
    """The executor trainings run on (the trial executors of `runner.executors`)."""
    from mpreg.runner.executors import RayExecutor, make_executor

    if kind == "ray":
        return RayExecutor(address, workers if workers > 1 else None, num_cpus=num_cpus,
                           num_gpus=num_gpus)  # fmt: skip
    if address is not None:
        raise MpregError("--ray-address needs --executor ray")
    return make_executor(kind, workers)


def training_progress(ledger_url: str, registered: int) -> str:
    """One stderr line after `train --locked`: how many trainings are registered, and how many
    another live trainer still holds (they finish there; --reclaim for a trainer that is gone)."""
    from mpreg.ledger.claims import Claimant
    from mpreg.ledger.protocol import locked_protocol
    from mpreg.ledger.store import Ledger
    from mpreg.ledger.training_claims import held_trainings

    with Ledger.open(ledger_url) as lg:
        lp = locked_protocol(lg)
        have = [c for c in lg.checkpoints() if not c["external"]]
        held = held_trainings(lg, lp.id, Claimant.current())
    p = lp.protocol
    runs = [(s.name, p.training_seed(r), dict(s.weights))
            for r in range(p.design.training_runs_per_setting) for s in p.settings]  # fmt: skip
    missing = [(n, s) for n, s, w in runs if registered_checkpoint(have, n, s, w) is None]
    line = f"{registered} of {len(runs)} trainings registered in {display_url(ledger_url)}"
    if missing:
        line += (f"; {len(missing)} not: {len(held & set(missing))} held by other live trainers "
                 "(they register them; --reclaim takes over those of trainers on other hosts "
                 "that are gone)")  # fmt: skip
    return line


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
        from mpreg.runner.plan import train_hint  # --demos only where mpreg lacks the pin

        step = f"train what is missing: {train_hint(protocol)}"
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
