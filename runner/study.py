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
) -> list[int]:
    """Train and register one checkpoint per setting and training seed of the locked protocol.

    Checkpoints already registered for a (setting, seed) with the protocol's weights are kept:
    rerunning after an interruption trains only what is missing (and resumes a partial run).
    """
    from mpreg.ledger.protocol import locked_protocol
    from mpreg.ledger.store import Ledger
    from mpreg.policy.config import LossWeights, preset
    from mpreg.policy.train import register, train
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
    ids: list[int] = []
    for s in protocol.settings:
        for run in range(protocol.design.training_runs_per_setting):
            seed = protocol.training_seed(run)
            done = [
                c
                for c in have
                if c["setting"] == s.name
                and c["training_seed"] == seed
                and _weights_match(dict(s.weights), c["weights"])
            ]
            if done:
                ids.append(int(done[-1]["id"]))
                continue
            out = Path(out_root) / s.name / f"seed{seed}"
            result = train(
                cfg,
                demos_dir,
                out,
                s.name,
                seed,
                weights=LossWeights.from_dict(dict(s.weights)),
                progress=progress,
            )
            ids.append(register(result, ledger_url))
            if on_done:
                on_done(s.name, seed, result)
    return ids
