"""Training benchmark: runs per core-hour, solo against ensembles of K runs, side by side.

    nice python bench/bench_train.py [--preset cpu-object] [--setting neither] [--ks 1,2,5]
        [--iters 30] [--rounds 2] [--device cpu] [--profile] [--out FILE]

Each round measures, in a rotated order so no configuration always runs first on a loaded
machine, one solo training (`policy.train.train`) and one ensemble of K runs
(`policy.ensemble.train_ensemble`) for every K, each for ``--iters`` iterations of the
preset on the shipped demonstrations, with one torch thread (one core). A configuration's
seconds per iteration is the training loop's wall time over its iterations; runs per
core-hour = K × 3600 / (seconds per iteration × the preset's iteration budget). Each round's
ratio divides by the solo run measured in that same round, and the reported ratio is the
median over rounds. ``--profile`` adds where the time goes: the top operators by self CPU
time over a few iterations, solo and the largest ensemble (torch.profiler). Prints one JSON
document on stdout (and writes it to ``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path


def _machine() -> dict:
    """What the numbers were measured on."""
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "load_average": list(os.getloadavg()),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


def _demos():
    from mpreg.sim.demos import shipped_demos

    shipped = shipped_demos()
    if not shipped:
        sys.exit("bench_train: no shipped demonstrations (data/demos/) to train on")
    from mpreg.policy.data import load_demo_set

    return load_demo_set(shipped[0].path)


def _measure(cfg, demos, setting: str, k: int, root: Path) -> float:
    """Seconds per iteration of one configuration (k = 0: solo)."""
    from mpreg.policy.ensemble import Member, train_ensemble
    from mpreg.policy.train import train

    out = Path(tempfile.mkdtemp(dir=root))
    if k == 0:
        res = train(cfg, demos, out / "solo", setting, 0, progress=False)
        return res.seconds / cfg.iterations
    members = [Member(setting, i, out / f"m{i}") for i in range(k)]
    res = train_ensemble(cfg, demos, members, progress=False)
    return res[0].seconds / cfg.iterations


def _profile(cfg, demos, setting: str, k: int, root: Path, top: int = 8) -> list[dict]:
    """The top operators by self CPU time over a short training (k = 0: solo)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        _measure(cfg, demos, setting, k, root)
    rows = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in rows) or 1.0
    return [{"op": e.key, "self_cpu_ms": round(e.self_cpu_time_total / 1000, 1),
             "share": round(e.self_cpu_time_total / total, 3)} for e in rows[:top]]  # fmt: skip


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark; returns (and prints) its JSON document."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu-object")
    ap.add_argument("--setting", default="neither")
    ap.add_argument("--ks", default="1,2,5", help="ensemble sizes, comma-separated")
    ap.add_argument("--iters", type=int, default=30, help="iterations per measurement")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    import torch

    from mpreg.policy.config import preset

    torch.set_num_threads(1)
    budget = preset(a.preset).iterations
    cfg = preset(a.preset, iterations=a.iters, checkpoint_every=10**9, log_every=a.iters,
                 device=a.device, num_threads=1)  # fmt: skip
    demos = _demos()
    ks = [int(x) for x in a.ks.split(",") if x.strip()]
    configs = [0, *ks]
    name = {k: "solo" if k == 0 else f"ensemble_{k}" for k in configs}
    runs = {k: (1 if k == 0 else k) for k in configs}
    doc: dict = {"machine": _machine(), "preset": a.preset, "setting": a.setting,
                 "iteration_budget": budget, "iterations_measured": a.iters,
                 "device": a.device, "threads": 1, "rounds": []}  # fmt: skip
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="mpreg-bench-train-") as tmp:
        root = Path(tmp)
        for r in range(a.rounds):
            order = configs[r % len(configs) :] + configs[: r % len(configs)]
            spi = {k: _measure(cfg, demos, a.setting, k, root) for k in order}
            doc["rounds"].append({
                "order": [name[k] for k in order],
                "s_per_iteration": {name[k]: round(spi[k], 5) for k in configs},
                "ratio_to_solo": {name[k]: round(runs[k] * spi[0] / spi[k], 3) for k in ks},
            })  # fmt: skip
            times = ", ".join(f"{name[k]} {spi[k] * 1000:.1f} ms/it" for k in configs)
            print(f"round {r + 1}/{a.rounds}: {times}", file=sys.stderr)
        if a.profile:
            pcfg = cfg.replace(iterations=max(5, a.iters // 3))
            doc["profile"] = {name[k]: _profile(pcfg, demos, a.setting, k, root)
                              for k in (0, max(ks))}  # fmt: skip
    summary = {}
    for k in configs:
        s = statistics.median(rd["s_per_iteration"][name[k]] for rd in doc["rounds"])
        summary[name[k]] = {
            "runs": runs[k],
            "s_per_iteration_median": round(s, 5),
            "runs_per_core_hour": round(runs[k] * 3600 / (s * budget), 3),
        }
        if k:
            summary[name[k]]["ratio_to_solo_median"] = statistics.median(
                rd["ratio_to_solo"][name[k]] for rd in doc["rounds"]
            )
    doc["summary"] = summary
    doc["wall_s"] = round(time.perf_counter() - t0, 1)
    doc["machine"]["load_average_end"] = list(os.getloadavg())
    text = json.dumps(doc, indent=2)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")
    return doc


if __name__ == "__main__":
    main()
