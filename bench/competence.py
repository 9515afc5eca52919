"""Measure a preset's competence: train `neither` on the pinned demonstrations, then roll out.

    python bench/competence.py --preset cpu-object --seeds 0 1 --n 40 --out runs/competence

For each training seed: train (resumable, one torch thread) with the protocol's `neither`
weights (λ_eqv from ``--eqv`` when given), then ``--n`` rollouts per condition class on env
seeds ``--seed0`` + i (default 800 000: the seeds of docs/policy.md's final measurement)
under the protocol's criteria and magnitudes. Prints one JSON line per
seed (training seconds, iterations/s, success per class with Wilson 95 % intervals) and a
pooled line; docs/policy.md quotes these lines. ``--override key=value`` changes top-level
TrainConfig fields (``iterations=24000``) for ablations.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


def _pairs(items: list[str]) -> dict:
    """``key=value`` options as a dict; each value read as JSON where it parses as JSON."""
    out = {}
    for kv in items:
        k, v = kv.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument("--protocol", default="data/protocols/sim-replication-cpu.toml")
    ap.add_argument("--demos", default="runs/competence/demos")
    ap.add_argument("--out", default="runs/competence")
    ap.add_argument("--eqv", type=float, default=None, help="λ_eqv (default: the protocol's)")
    ap.add_argument("--override", action="append", default=[], help="TrainConfig key=value")
    ap.add_argument("--policy", action="append", default=[], help="PolicyConfig key=value")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--seed0", type=int, default=800_000, help="first env seed of the rollouts")
    ap.add_argument("--conditions", default="", help="comma-separated (default: all)")
    ap.add_argument("--inference", action="append", default=[], help="key=value at rollout")
    ap.add_argument("--tag", default="")
    a = ap.parse_args()

    import torch

    from mpreg.ledger.protocol import load_protocol
    from mpreg.policy.config import LossWeights, preset
    from mpreg.policy.train import train
    from mpreg.runner.evaluate import evaluate_checkpoint

    torch.set_num_threads(1)
    proto = load_protocol(Path(a.protocol))
    demos = Path(a.demos)
    image = preset(a.preset).policy.obs_mode == "image"
    if not any(demos.glob("*.npz")):
        from mpreg.sim.demos import record_demos

        size = preset(a.preset).policy.image_size[0]
        # the pinned demonstrations (same seeds, same trajectories), rendered once if needed
        record_demos(demos, n=15, seed=0, obs_mode="image" if image else "state", image_size=size)
    w = proto.setting("neither").weights
    weights = LossWeights.from_dict(dict(w))
    if a.eqv is not None:
        weights = LossWeights.from_dict({**weights.to_dict(), "eqv": a.eqv})
    over = _pairs(a.override)
    pol = _pairs(a.policy)
    if pol:
        over["policy"] = pol
    cfg = preset(a.preset, **over)
    tag = a.tag or a.preset
    pooled: dict[str, list[int]] = {}
    for seed in a.seeds:
        out = Path(a.out) / tag / f"seed{seed}"
        t0 = time.perf_counter()
        res = train(cfg, demos, out, "neither", seed, weights, progress=False)
        # (a finished run directory returns at once: train() resumes from last.pt at the end)
        secs = res.seconds
        conds = [c for c in a.conditions.split(",") if c] or None
        inf = _pairs(a.inference)
        evals = evaluate_checkpoint(
            res.checkpoint, a.protocol, conds, a.n, a.seed0, workers=a.workers, inference=inf
        )
        row = {
            "tag": tag,
            "preset": a.preset,
            "seed": seed,
            "overrides": over,
            "inference": inf,
            "weights": weights.to_dict(),
            "iterations": res.iterations,
            "env_seed0": a.seed0,
            "train_seconds": round(secs, 1),
            "its_per_s": round((res.iterations - res.resumed_from) / max(secs, 1e-9), 2),
            "resumed_from": res.resumed_from,
            "wall_seconds": round(time.perf_counter() - t0, 1),
            "sha256": res.sha256,
            "success": {
                r.condition: [r.successes, r.n, round(r.wilson[0], 3), round(r.wilson[1], 3)]
                for r in evals
            },
            "fail_phases": {r.condition: r.phases for r in evals},
        }
        for r in evals:
            k = pooled.setdefault(r.condition, [0, 0])
            k[0] += r.successes
            k[1] += r.n
        print(json.dumps(row), flush=True)
    from mpreg.analysis.intervals import wilson

    tot = [sum(v[0] for v in pooled.values()), sum(v[1] for v in pooled.values())]
    summary = {c: [k, n, *map(lambda x: round(x, 3), wilson(k, n))] for c, (k, n) in pooled.items()}
    summary["pooled"] = [*tot, *map(lambda x: round(x, 3), wilson(*tot))]
    print(json.dumps({"tag": tag, "pooled_over_seeds": summary}), flush=True)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
