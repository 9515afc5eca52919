"""The cost-competence curve, and ensemble members against solo runs, on held-out env seeds.

    nice python bench/cost_competence.py --preset cpu-object --seeds 0 1 --keep-every 4000 \\
        --n 40 --out runs/curve [--compare-ensemble] [--workers 2]

For each training seed, train `neither` (the protocol's weights) on the demonstrations,
keeping an evaluable checkpoint every ``--keep-every`` iterations (`policy.train.train`'s
``keep_every``; resumable), then roll out every kept checkpoint and the final one ``--n``
times per condition class under the protocol's criteria on env seeds ``--seed0`` + i
(default 1 000 000: a range no other script, calibration or protocol choice in this
repository uses, fixed before any curve was measured). One JSON line per (seed, iterations)
and one line per iterations pooled over seeds.

``--compare-ensemble`` also trains the same seeds as one ensemble (`policy.ensemble`) and
rolls out its members' final checkpoints on the same env seeds: per-mode success, the
difference ensemble − solo in pooled success with its Newcombe (hybrid Wilson) 95 % interval,
and the per-run rates (the unit of inference is the run: with 2 runs per mode, a difference
within run-to-run spread is the expectation). Hours of CPU at the real sizes; the tests run
it at the smoke size.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

CURVE_SEED0 = 1_000_000


def newcombe(k1: int, n1: int, k2: int, n2: int) -> tuple[float, float, float]:
    """p1 − p2 and its Newcombe hybrid score 95 % interval (method 10, from Wilson bounds)."""
    from mpreg.analysis.intervals import wilson

    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson(k1, n1)
    l2, u2 = wilson(k2, n2)
    d = p1 - p2
    lo = d - ((p1 - l1) ** 2 + (u2 - p2) ** 2) ** 0.5
    hi = d + ((u1 - p1) ** 2 + (p2 - l2) ** 2) ** 0.5
    return d, lo, hi


def _evaluate(path: Path, a: argparse.Namespace) -> dict[str, list[int]]:
    from mpreg.runner.evaluate import evaluate_checkpoint

    conds = [c for c in a.conditions.split(",") if c] or None
    evals = evaluate_checkpoint(path, a.protocol, conds, a.n, a.seed0, workers=a.workers)
    return {r.condition: [r.successes, r.n] for r in evals}


def _coarse_first(path: Path, final: Path, keep_every: int) -> tuple[int, int]:
    """Roll-out order: the final checkpoint, then every second kept one, then the rest, so
    that an interrupted curve already spans the whole budget (``--log`` resumes the rest)."""
    if path == final:
        return (0, 0)
    its = int(path.stem.split("it")[1])
    return (1 + (its // keep_every) % 2, its)


def _total(success: dict[str, list[int]]) -> list[int]:
    return [sum(v[0] for v in success.values()), sum(v[1] for v in success.values())]


def summarize(logs: list[Path]) -> str:
    """The curve in the logs as a Markdown table: per iterations, each seed's k/n per class and
    pooled, and the pooled k/n over seeds with its Wilson 95 % interval (the unit is the run:
    the seeds' spread is shown beside the pooled figure, not folded into it)."""
    from mpreg.analysis.intervals import wilson

    rows: dict[int, dict[int, dict]] = {}
    for log in logs:
        if not log.is_file():
            sys.exit(f"cost_competence: no such log: {log}")
        for line in log.read_text().splitlines():
            r = json.loads(line)
            if "seed" in r:
                rows.setdefault(r["iterations"], {})[r["seed"]] = r
    seeds = sorted({s for v in rows.values() for s in v})
    classes = sorted({c for v in rows.values() for r in v.values() for c in r["success"]})
    head = ["iterations", *(f"seed {s}" for s in seeds), "pooled over seeds [Wilson 95 %]"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for its in sorted(rows):
        cells = [f"{its:,}".replace(",", " ")]
        k_all = n_all = 0
        for s in seeds:
            r = rows[its].get(s)
            if r is None:
                cells.append("–")
                continue
            k, n = r["total"]
            k_all, n_all = k_all + k, n_all + n
            per = ", ".join(f"{c} {r['success'][c][0]}/{r['success'][c][1]}" for c in classes)
            cells.append(f"{k}/{n} ({per})")
        lo, hi = wilson(k_all, n_all)
        cells.append(
            f"{k_all}/{n_all} = {100 * k_all / n_all:.1f} % [{100 * lo:.0f}–{100 * hi:.0f}]"
        )
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> list[dict]:
    """Train, keep, roll out; returns (and prints) the JSON lines."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu-object")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--keep-every", type=int, default=4000)
    ap.add_argument("--iterations", type=int, default=None, help="default: the preset's")
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument(
        "--protocol",
        default="data/protocols/walkthrough-cpu.toml",
        help="its `neither` weights, criteria and conditions (default: the protocol that pins "
        "the shipped demonstrations, seen-n15-seed0)",
    )
    ap.add_argument("--demos", default=None, help="default: the shipped pinned dataset")
    ap.add_argument("--out", default="runs/curve")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--seed0", type=int, default=CURVE_SEED0)
    ap.add_argument("--conditions", default="", help="comma-separated (default: all)")
    ap.add_argument("--compare-ensemble", action="store_true")
    ap.add_argument(
        "--log",
        default=None,
        help="JSON-lines file of measured points: those in it are reused, new ones appended "
        "(an interrupted curve resumes without rolling anything out twice)",
    )
    ap.add_argument(
        "--summarize",
        nargs="+",
        metavar="LOG",
        default=None,
        help="train nothing: print the curve measured in these logs as a Markdown table",
    )
    a = ap.parse_args(argv)
    if a.summarize:
        text = summarize([Path(x) for x in a.summarize])
        print(text, end="")
        return [{"summary": text}]

    import torch

    from mpreg.ledger.protocol import load_protocol
    from mpreg.policy.config import LossWeights, preset
    from mpreg.policy.ensemble import Member, train_ensemble
    from mpreg.policy.train import KEPT, train
    from mpreg.sim.demos import demos_for_protocol

    torch.set_num_threads(1)
    proto = load_protocol(Path(a.protocol))
    demos = demos_for_protocol(proto.design.demos_sha256, a.demos)
    weights = LossWeights.from_dict(dict(proto.setting("neither").weights))
    cfg = preset(a.preset, **({"iterations": a.iterations} if a.iterations else {}))
    out = Path(a.out) / a.preset
    lines: list[dict] = []

    done: dict[tuple[int, int], dict] = {}
    if a.log and Path(a.log).exists():
        for line in Path(a.log).read_text().splitlines():
            row = json.loads(line)
            if "seed" in row and row.get("env_seed0") == a.seed0:
                done[(row["seed"], row["iterations"])] = row

    def emit(row: dict, log: bool = True) -> None:
        lines.append(row)
        print(json.dumps(row), flush=True)
        if a.log and log:
            with open(a.log, "a") as f:
                f.write(json.dumps(row) + "\n")

    curve: dict[int, list[int]] = {}
    solo_final: dict[int, dict[str, list[int]]] = {}
    for seed in a.seeds:
        res = train(cfg, demos, out / f"seed{seed}", "neither", seed, weights, progress=False,
                    keep_every=a.keep_every)  # fmt: skip
        kept = sorted((out / f"seed{seed}" / KEPT).glob("policy-it*.pt"))
        for path in sorted(
            [*kept, res.checkpoint], key=lambda p: _coarse_first(p, res.checkpoint, a.keep_every)
        ):
            its = cfg.iterations if path == res.checkpoint else int(path.stem.split("it")[1])
            if (seed, its) in done:
                success = done[(seed, its)]["success"]
                emit(done[(seed, its)], log=False)
            else:
                success = _evaluate(path, a)
                emit({"seed": seed, "iterations": its, "env_seed0": a.seed0,
                      "success": success, "total": _total(success),
                      "checkpoint": str(path)})  # fmt: skip
            if path == res.checkpoint:
                solo_final[seed] = success
            tot = curve.setdefault(its, [0, 0])
            tot[0] += _total(success)[0]
            tot[1] += _total(success)[1]
    from mpreg.analysis.intervals import wilson

    for its in sorted(curve):
        k, n = curve[its]
        emit({"iterations": its, "pooled_over_seeds": [k, n, *(round(x, 3)
              for x in wilson(k, n))]}, log=False)  # fmt: skip
    if a.compare_ensemble:
        members = [Member("neither", s, out / f"ensemble-seed{s}", weights) for s in a.seeds]
        ens = train_ensemble(cfg, demos, members, progress=False)
        runs = {"solo": {}, "ensemble": {}}
        for s in a.seeds:
            runs["solo"][s] = _total(solo_final[s])
        for s, r in zip(a.seeds, ens, strict=True):
            runs["ensemble"][s] = _total(_evaluate(r.checkpoint, a))
        ke = sum(v[0] for v in runs["ensemble"].values())
        ne = sum(v[1] for v in runs["ensemble"].values())
        ks = sum(v[0] for v in runs["solo"].values())
        ns = sum(v[1] for v in runs["solo"].values())
        d, lo, hi = newcombe(ke, ne, ks, ns)
        emit({"compare": "ensemble - solo", "ensemble": [ke, ne], "solo": [ks, ns],
              "difference": round(d, 3), "newcombe95": [round(lo, 3), round(hi, 3)],
              "run_rates": {m: {str(s): round(k / n, 3) for s, (k, n) in v.items()}
                            for m, v in runs.items()}})  # fmt: skip
    sys.stdout.flush()
    return lines


if __name__ == "__main__":
    main()
