"""Competence of one checkpoint: N rollouts per condition class, outside any ledger.

This measures a preset (docs/policy.md), it is not a study: trials run on fixed env seeds
(``seed0 + i``, the same for every condition and checkpoint) with the success criteria and
condition magnitudes of a protocol file, and nothing is written to a ledger.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mpreg.runner.plan import _env_kwargs

EVAL_SEED0 = 500_000


@dataclass
class ConditionResult:
    condition: str
    n: int
    successes: int
    wilson: tuple[float, float]
    phases: dict[str, int] = field(default_factory=dict)
    aborts: dict[str, int] = field(default_factory=dict)


# Inference-time settings an evaluation may change on the same weights (ablations).
INFERENCE_KEYS = ("ddim_clipped_eps", "action_horizon", "num_inference_steps")


def _apply_inference(policy: Any, inference: dict[str, Any]) -> None:
    from mpreg.ledger.errors import MpregError

    for k, v in inference.items():
        if k not in INFERENCE_KEYS:
            raise MpregError(
                f"not an inference setting: {k!r} (one of {', '.join(INFERENCE_KEYS)})"
            )
        if k == "ddim_clipped_eps":
            policy.model.cfg.ddim_clipped_eps = bool(v)
        elif k == "action_horizon":
            if not 1 <= int(v) <= policy.cfg.pred_horizon:
                raise MpregError("action_horizon must be in [1, pred_horizon]")
            policy.cfg.action_horizon = int(v)
        else:
            policy.num_inference_steps = int(v)


def _rollout(
    job: tuple[str, dict[str, Any], int, dict[str, Any]],
) -> tuple[str, bool, str, str | None]:
    """One episode in a worker (the policy and env are cached per process)."""
    from mpreg.runner.sim_trial import _env_for, rollout

    path, env_kwargs, seed, inference = job
    out = rollout(_cached_policy(path, inference), _env_for(env_kwargs), seed)
    return env_kwargs["condition"], bool(out.success), out.phase_reached, out.abort_reason


_CACHE: dict[tuple[str, str], Any] = {}


def _cached_policy(path: str, inference: dict[str, Any] | None = None) -> Any:
    """The policy at ``path`` with these inference settings, loaded once per process (one
    entry per distinct setting, so an ablation never leaks into a later evaluation)."""
    from mpreg.policy.checkpoint import load_policy

    key = (path, json.dumps(inference or {}, sort_keys=True))
    if key not in _CACHE:
        policy = load_policy(path)
        _apply_inference(policy, inference or {})
        _CACHE[key] = policy
    return _CACHE[key]


def evaluate_checkpoint(
    checkpoint: str | Path,
    protocol: str | Path,
    conditions: list[str] | None = None,
    n: int = 40,
    seed0: int = EVAL_SEED0,
    workers: int = 1,
    inference: dict[str, Any] | None = None,
) -> list[ConditionResult]:
    """Success per condition of a checkpoint, ``n`` rollouts each, under a protocol's criteria.

    ``inference`` overrides inference-time settings (`INFERENCE_KEYS`: the DDIM variant, the
    executed part of each chunk, the DDIM steps) on the same weights, for ablations.
    """
    from mpreg.analysis.intervals import wilson
    from mpreg.ledger.protocol import load_protocol

    proto = load_protocol(Path(protocol))
    names = conditions or list(proto.condition_names)
    meta = _cached_policy(str(checkpoint), inference).meta  # also refuses bad settings early
    obs_mode = meta.get("obs_mode", "state")  # the policy's sensing, not the protocol's
    jobs = []
    for c in names:
        cond = proto.condition(c)
        env = _env_kwargs(proto.env_criteria(), c, cond.magnitudes, obs_mode)
        if obs_mode == "image":
            env["image_size"] = int(meta["config"]["policy"]["image_size"][0])
        jobs += [(str(checkpoint), env, seed0 + i, dict(inference or {})) for i in range(n)]
    if workers > 1:
        import multiprocessing as mp

        from mpreg.runner.sim_trial import init_worker

        with mp.get_context("spawn").Pool(workers, initializer=init_worker) as pool:
            rows = pool.map(_rollout, jobs, chunksize=4)
    else:
        rows = [_rollout(j) for j in jobs]
    out = []
    for c in names:
        mine = [r for r in rows if r[0] == c]
        k = sum(r[1] for r in mine)
        lo, hi = wilson(k, len(mine))
        out.append(
            ConditionResult(
                c,
                len(mine),
                k,
                (lo, hi),
                dict(Counter(r[2] for r in mine if not r[1])),
                dict(Counter(r[3] for r in mine if r[3])),
            )
        )
    return out


def main() -> None:  # pragma: no cover - a measurement script's entry point
    import argparse

    import torch

    torch.set_num_threads(1)  # one core per rollout process (workers are set the same way)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--protocol", default="data/protocols/sim-replication-cpu.toml")
    ap.add_argument("--conditions", default="")
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument("--seed0", type=int, default=EVAL_SEED0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--inference", action="append", default=[], help="key=value (JSON value)")
    a = ap.parse_args()
    inference = {k: json.loads(v) for k, v in (kv.split("=", 1) for kv in a.inference)}
    res = evaluate_checkpoint(
        a.checkpoint,
        a.protocol,
        [c for c in a.conditions.split(",") if c] or None,
        a.n,
        a.seed0,
        a.workers,
        inference,
    )
    print(json.dumps([r.__dict__ for r in res]))


if __name__ == "__main__":  # pragma: no cover
    main()
