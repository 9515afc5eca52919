"""Trial throughput of `mpreg run` in the sim cell: serial vs a 2-worker process pool.

Uses a checkpoint with the cpu preset's architecture (``--checkpoint``, or one trained for a
single iteration here: same inference cost as a trained one, and its episodes run to the full
task budget, so the figure is a worst case). Prints trials per minute and the projected wall
time of the paper-sized evaluation (5 settings x 4 conditions x 20 = 400 trials).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def _checkpoint(tmp: Path) -> str:
    from mpreg.policy.config import preset
    from mpreg.policy.train import train
    from mpreg.sim.demos import record_demos

    record_demos(tmp / "demos", n=2, seed=0)
    return str(train(preset("cpu", iterations=1), tmp / "demos", tmp / "ck", "neither", 0,
                     progress=False).checkpoint)  # fmt: skip


def _specs(path: str, n: int):
    from mpreg.policy.checkpoint import checkpoint_sha256
    from mpreg.runner.plan import TrialSpec

    sha = checkpoint_sha256(path)
    conds = ("seen", "geometry", "pose", "lighting")
    return [TrialSpec(index=i, setting="neither", condition=conds[i % 4], seed=1000 + i,
                      checkpoint_path=path, checkpoint_sha256=sha, checkpoint_id=1,
                      env={"condition": conds[i % 4]}) for i in range(n)]  # fmt: skip


def _rate(executor, specs) -> tuple[float, float]:
    from mpreg.runner.sim_trial import run_sim_trial

    t0 = time.perf_counter()
    records = [r for _, r in executor.run(specs, run_sim_trial)]
    executor.close()
    dt = time.perf_counter() - t0
    mean_dur = sum(r["duration_s"] or 0 for r in records) / len(records)
    return len(records) / dt * 60, mean_dur


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--checkpoint", help="cpu-preset checkpoint (default: build one)")
    ap.add_argument("--trials", type=int, default=16)
    args = ap.parse_args()
    import torch

    from mpreg.runner.executors import ProcessExecutor, SerialExecutor

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        path = args.checkpoint or _checkpoint(Path(tmp))
        specs = _specs(path, args.trials)
        serial, dur = _rate(SerialExecutor(), specs)
        pool, _ = _rate(ProcessExecutor(2), specs)
    print(f"sim trials, cpu-preset policy (mean simulated episode {dur:.1f} s):")
    print(f"  serial     {serial:6.1f} trials/min -> 400 trials in {400 / serial:5.1f} min")
    print(
        f"  2 workers  {pool:6.1f} trials/min -> 400 trials in {400 / pool:5.1f} min "
        f"(speed-up {pool / serial:.2f}x; target: 400 trials <= 20 min)"
    )


if __name__ == "__main__":
    main()
