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
    demos_dir: str | Path,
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
    """
    from mpreg.ledger.protocol import locked_protocol
    from mpreg.ledger.store import Ledger
    from mpreg.policy.config import preset
    from mpreg.policy.train import register
    from mpreg.runner.plan import _weights_match

    with Ledger.open(ledger_url) as lg:
        locked = locked_protocol(lg)
        have = [c for c in lg.checkpoints() if not c["external"]]
    protocol = locked.protocol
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
            done = [c for c in have if c["setting"] == s.name and c["training_seed"] == seed
                    and _weights_match(dict(s.weights), c["weights"])]  # fmt: skip
            if done:
                ids[(s.name, seed)] = int(done[-1]["id"])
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
