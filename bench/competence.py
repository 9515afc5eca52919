"""Measure a preset's competence: train `neither` on the pinned demonstrations, then roll out.

    python bench/competence.py --preset cpu-object --seeds 0 1 --n 40 --out runs/competence

For each training seed: train (resumable, one torch thread) with the protocol's `neither`
weights (λ_eqv from ``--eqv`` when given), then ``--n`` rollouts per condition class on env
seeds ``--seed0`` + i (default 800 000: the seeds of docs/policy.md's final measurement)
under the protocol's criteria and magnitudes. Prints one JSON line per
seed (training seconds, iterations/s, success per class with Wilson 95 % intervals) and a
pooled line; docs/policy.md quotes these lines. ``--override key=value`` changes top-level
TrainConfig fields (``iterations=24000``) for ablations.

Issue 23 (`bench/competence_recovery.sh`): ``--demos`` may name a shipped dataset
(``seen-recovery-n15-seed0``); ``--jsonl FILE`` appends each seed's line to FILE and skips a
(tag, seed, env seeds, n, conditions) already there, so an interrupted measurement resumes
(training resumes from its ``last.pt``); ``--summarize FILE`` prints, per tag, the pooled
success per class over seeds with Wilson 95 %, every seed's pooled rate, the worst seed and
the between-seed spread (Pearson χ² across seeds, scipy).
"""

from __future__ import annotations

import argparse
import fcntl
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


def _key(row: dict) -> tuple:
    """What identifies one measurement in a JSONL file (for resuming)."""
    return (row["tag"], row["seed"], row["env_seed0"], row["n"], tuple(sorted(row["success"])))


def _done(path: Path) -> set[tuple]:
    """Keys of the measurements already in ``path`` (none when it does not exist)."""
    if not path.is_file():
        return set()
    rows = [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]
    return {_key(r) for r in rows if "seed" in r and "n" in r}


def _append(path: Path, row: dict) -> None:
    """Append one JSON line under an exclusive lock (two seeds may run side by side)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        f.write(json.dumps(row) + "\n")
        f.flush()
        fcntl.flock(f, fcntl.LOCK_UN)


def summarize(path: Path, classes: list[str] | None = None) -> list[dict]:
    """Per tag: pooled success per class over seeds (Wilson 95 %), per-seed pooled rates, the
    worst seed and the between-seed spread (Pearson χ² of seeds x success, scipy), over the
    condition classes ``classes`` (default: every class in the lines)."""
    from scipy.stats import chi2_contingency

    from mpreg.analysis.intervals import wilson

    rows = [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]
    out = []
    for tag in sorted({r["tag"] for r in rows if "seed" in r}):
        mine = [r for r in rows if r.get("tag") == tag and "seed" in r]
        per_class: dict[str, list[int]] = {}
        seeds = []
        for r in sorted(mine, key=lambda r: r["seed"]):
            got = {c: v for c, v in r["success"].items() if classes is None or c in classes}
            if classes is not None and set(got) != set(classes):
                missing = ", ".join(sorted(set(classes) - set(got)))
                raise SystemExit(f"competence: {tag} seed {r['seed']} has no {missing}")
            k = sum(v[0] for v in got.values())
            n = sum(v[1] for v in got.values())
            seeds.append({"seed": r["seed"], "k": k, "n": n, "rate": round(k / n, 3)})
            for c, v in got.items():
                acc = per_class.setdefault(c, [0, 0])
                acc[0], acc[1] = acc[0] + v[0], acc[1] + v[1]
        tot = [sum(s["k"] for s in seeds), sum(s["n"] for s in seeds)]
        row = {
            "tag": tag,
            "seeds": len(seeds),
            "per_class": {
                c: [k, n, *(round(x, 3) for x in wilson(k, n))] for c, (k, n) in per_class.items()
            },
            "pooled": [*tot, *(round(x, 3) for x in wilson(*tot))],
            "per_seed": seeds,
            "worst_seed_rate": min(s["rate"] for s in seeds),
            "spread": round(max(s["rate"] for s in seeds) - min(s["rate"] for s in seeds), 3),
            "its_per_s": [r["its_per_s"] for r in sorted(mine, key=lambda r: r["seed"])],
        }
        table = [[s["k"], s["n"] - s["k"]] for s in seeds]
        if len(seeds) > 1 and all(sum(col) > 0 for col in zip(*table, strict=True)):
            chi2, p, dof, _ = chi2_contingency(table, correction=False)
            row["between_seeds_chi2"] = [round(float(chi2), 2), int(dof), float(f"{p:.3g}")]
        out.append(row)
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def markdown_table(rows: list[dict]) -> str:
    """The summary as docs/policy.md's table: per class and pooled k/n = % (Wilson 95 %), each
    seed's pooled rate, the worst seed, and the between-seed χ²."""
    classes = list(rows[0]["per_class"]) if rows else []
    head = ["configuration", *classes, "pooled", "per seed (pooled)", "worst seed", "between seeds"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [f"`{r['tag']}` ({r['seeds']} seed{'s' if r['seeds'] != 1 else ''})"]
        for c in classes:
            k, n, lo, hi = r["per_class"][c]
            cells.append(f"{k}/{n} = {_pct(k / n)} % ({_pct(lo)}–{_pct(hi)})")
        k, n, lo, hi = r["pooled"]
        cells.append(f"**{k}/{n} = {_pct(k / n)} %** ({_pct(lo)}–{_pct(hi)})")
        cells.append(", ".join(f"{_pct(s['rate'])} %" for s in r["per_seed"]))
        cells.append(f"{_pct(r['worst_seed_rate'])} %")
        chi = r.get("between_seeds_chi2")
        cells.append(f"χ² {chi[0]}, {chi[1]} df, p {chi[2]:.2g}" if chi else "–")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _demos_dir(name: str) -> Path:
    """A path, or the name of a dataset mpreg ships (``data/demos/NAME``)."""
    p = Path(name)
    if p.exists():
        return p
    from mpreg.sim.demos import shipped_demos

    for s in shipped_demos():
        if s.name == name:
            return s.path
    return p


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
    ap.add_argument("--jsonl", default="", help="append lines here; skip measurements in it")
    ap.add_argument("--summarize", default="", help="summarize a JSONL file and exit")
    ap.add_argument("--classes", default="", help="summary over these classes (default: all)")
    ap.add_argument("--table", action="store_true", help="the summary as a markdown table")
    a = ap.parse_args()
    if a.summarize:
        rows = summarize(Path(a.summarize), [c for c in a.classes.split(",") if c] or None)
        if a.table:
            print(markdown_table(rows))
        else:
            for row in rows:
                print(json.dumps(row), flush=True)
        return

    import torch

    from mpreg.ledger.protocol import load_protocol
    from mpreg.policy.config import LossWeights, preset
    from mpreg.policy.train import train
    from mpreg.runner.evaluate import evaluate_checkpoint
    from mpreg.runner.kernels import kernels_in_use
    from mpreg.sim.demos import machine_family

    torch.set_num_threads(1)
    proto = load_protocol(Path(a.protocol))
    demos = _demos_dir(a.demos)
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
    jsonl = Path(a.jsonl) if a.jsonl else None
    conds = [c for c in a.conditions.split(",") if c] or list(proto.condition_names)
    for seed in a.seeds:
        key = (tag, seed, a.seed0, a.n, tuple(sorted(conds)))
        if jsonl is not None and key in _done(jsonl):
            print(f"competence: {tag} seed {seed} already in {jsonl}", file=sys.stderr)
            continue
        out = Path(a.out) / tag / f"seed{seed}"
        t0 = time.perf_counter()
        res = train(cfg, demos, out, "neither", seed, weights, progress=False)
        # (a finished run directory returns at once: train() resumes from last.pt at the end)
        secs = res.seconds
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
            "n": a.n,
            "demos": str(a.demos),
            "demos_sha256": res.meta.get("demos_sha256"),
            "protocol": a.protocol,
            "train_seconds": round(secs, 1),
            "its_per_s": round((res.iterations - res.resumed_from) / max(secs, 1e-9), 2),
            "resumed_from": res.resumed_from,
            "wall_seconds": round(time.perf_counter() - t0, 1),
            "sha256": res.sha256,
            # bit-identical training holds per kernel set (docs/sim.md): say which
            "machine": {**machine_family(), "kernels": kernels_in_use()},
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
        if jsonl is not None:
            _append(jsonl, row)
    if not pooled:
        return
    from mpreg.analysis.intervals import wilson

    tot = [sum(v[0] for v in pooled.values()), sum(v[1] for v in pooled.values())]
    summary = {c: [k, n, *map(lambda x: round(x, 3), wilson(k, n))] for c, (k, n) in pooled.items()}
    summary["pooled"] = [*tot, *map(lambda x: round(x, 3), wilson(*tot))]
    print(json.dumps({"tag": tag, "pooled_over_seeds": summary}), flush=True)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
