"""Benchmark `mpreg report --format json` on a large ledger against a raw sqlite3 GROUP BY.

    .venv/bin/python bench/bench_report.py [--trials 1000000] [--db PATH] [--keep]
                                           [--metrics N] [--corrections N] [--repeat 3]

Builds a SQLite ledger of N trials (default 1,000,000) over the five settings x four conditions,
two checkpoints per setting, with N metric columns filled on every trial (default 1) and a
few corrections (default 100: exclusions and relabels). Rows are inserted through the ledger's
own ``Ledger._insert_trials`` inside ``Ledger._write()`` in batches of 100,000: the same code
path as ``append_trials`` (hash chain computed by ``mpreg.ledger.chain.trial_hash``, one
transaction per batch) minus per-row validation, which is skipped because the rows are built
valid here.

Then, in the same run, it times (best of --repeat):
- ``report``: `mpreg report --format json --ledger URL` as a subprocess (stdout discarded);
- ``raw``: the `sqlite3` command-line tool running
  ``SELECT setting, condition, COUNT(*), SUM(success) FROM trials GROUP BY setting, condition``
  over the same file (falls back to Python's sqlite3 module when the CLI is absent);
- ``startup``: `python -c pass`;
- ``imports``: `python -c "import <the libraries the report needs>"` (numpy, pandas, scipy,
  statsmodels, sqlalchemy, mpreg.analysis), i.e. the fixed cost any Python implementation pays.

With ``--baseline-src DIR`` the same report is timed with another checkout's code (e.g. a
worktree of the commit before a change), once, under an address-space cap. Peak resident
memory (``ru_maxrss`` of each child) is printed for both.

Target: report <= 2 x (raw + startup). The ratio with the import floor included is also
printed, since the statistics libraries' import alone exceeds a 10^6-row GROUP BY.

``--v3`` instead times `mpreg report --out DIR` (every table and figure) on study v3's
reconstructed ledger (docs/results/reconstruct_ledger.py) in CPU seconds (user + system of the
child), this code against ``--baseline-src DIR`` or ``--baseline-rev REV`` (that commit's files,
exported with `git archive` into a temporary folder), the runs interleaved (this, baseline,
this, ...) so that the machine's load falls on both; it prints each run and the ratio of the
medians. ``--format json`` (no figures) is timed beside it, and this code's report with
``--figure-formats png,pdf,svg`` (the files every figure was written in before the default
became SVG only). Target: <= 5 s CPU.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SETTINGS = ("full", "jerk_only", "curvature_only", "neither", "generic")
CONDITIONS = ("seen", "geometry", "pose", "lighting")
RATES = {"full": 0.87, "jerk_only": 0.87, "curvature_only": 0.86, "neither": 0.82, "generic": 0.84}
RAW_SQL = (
    "SELECT setting, condition, COUNT(*), SUM(success) FROM trials GROUP BY setting, condition;"
)
IMPORTS = (
    "import numpy, pandas, scipy.stats, sqlalchemy, statsmodels.stats.proportion, "
    "statsmodels.stats.multitest, statsmodels.genmod.generalized_linear_model, "
    "mpreg.analysis.report, mpreg.cli.main"
)


def build(path: Path, n: int, n_metrics: int, n_corrections: int, batch: int = 100_000) -> None:
    import numpy as np

    from mpreg.ledger.store import Ledger, software_version
    from mpreg.ledger.vocabulary import METRICS

    metrics = list(METRICS)[:n_metrics]
    rng = np.random.default_rng(12)
    ledger = Ledger.init(f"sqlite:///{path}")
    ckpt = {}
    for s in SETTINGS:
        for c in range(2):
            sha = hashlib.sha256(f"bench-{s}-{c}".encode()).hexdigest()
            ckpt[(s, c)] = ledger.register_checkpoint(sha, s, training_seed=c)
    version = software_version()
    t0 = time.perf_counter()
    done = 0
    while done < n:
        m = min(batch, n - done)
        idx = np.arange(done, done + m)
        s_idx = idx % len(SETTINGS)
        c_idx = (idx // len(SETTINGS)) % len(CONDITIONS)
        k_idx = (idx // (len(SETTINGS) * len(CONDITIONS))) % 2
        u = rng.random(m)
        vals = rng.gamma(4.0, 0.5, size=(m, max(1, n_metrics)))
        rows = []
        for i in range(m):
            s = SETTINGS[s_idx[i]]
            ok = bool(u[i] < RATES[s])
            rec = {
                "setting": s, "condition": CONDITIONS[c_idx[i]], "seed": int(idx[i]),
                "runner": "sim", "operator": None, "started_at": None, "ended_at": None,
                "success": ok, "aborted": False, "abort_reason": None, "note": None,
                "phase_reached": None, "run_params": None, "software_version": version,
                "protocol_id": None, "slot_id": None, "_checkpoint_ref": ckpt[(s, int(k_idx[i]))],
            }  # fmt: skip
            for name in METRICS:
                rec[name] = None
            for j, name in enumerate(metrics):
                rec[name] = float(vals[i, j])
            rows.append(rec)
        with ledger._write() as conn:
            ledger._insert_trials(conn, rows)
        done += m
        print(f"  inserted {done:,} trials ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    step = max(1, n // max(1, n_corrections))
    for j in range(n_corrections):
        tid = 1 + j * step
        if j % 2 == 0:
            ledger.correct(tid, "exclude", "bench: simulated camera fault", "bench")
        else:
            ledger.correct(tid, "relabel", "bench: relabel on review", "bench", new_success=False)
    ledger.close()


def best(cmd: list[str], repeat: int, env: dict | None = None, limit_gb: float = 0) -> float:
    """Best wall time of ``cmd`` over ``repeat`` runs (peak RSS in ``best.peak_mb``)."""
    import os
    import resource

    def cap() -> None:  # an address-space cap, so a runaway baseline cannot take the machine
        if limit_gb:
            b = int(limit_gb * 2**30)
            resource.setrlimit(resource.RLIMIT_AS, (b, b))

    times, peak = [], 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, env=env, preexec_fn=cap)
        _, status, usage = os.wait4(proc.pid, 0)
        times.append(time.perf_counter() - t0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode != 0:
            raise SystemExit(f"{cmd[:4]}... exited {proc.returncode}")
        peak = max(peak, usage.ru_maxrss // 1024)
    best.peak_mb = peak
    return min(times)


def cpu_run(cmd: list[str], env: dict | None = None, cwd: Path | None = None) -> dict:
    """One run of ``cmd``: wall seconds, CPU seconds (user + system) and peak RSS (MB)."""
    import os

    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, env=env, cwd=cwd)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{cmd[:4]}... exited {os.waitstatus_to_exitcode(status)}")
    return {"wall_s": round(wall, 3), "cpu_s": round(usage.ru_utime + usage.ru_stime, 3),
            "user_s": round(usage.ru_utime, 3), "peak_rss_mb": usage.ru_maxrss // 1024}  # fmt: skip


def exported_rev(rev: str) -> Path:
    """A temporary folder holding commit ``rev``'s files (`git archive`), for ``baseline_env``."""
    root = Path(__file__).resolve().parents[1]
    dest = Path(tempfile.mkdtemp(prefix="mpreg-rev-"))
    archive = subprocess.run(["git", "-C", str(root), "archive", rev], check=True,
                             capture_output=True).stdout  # fmt: skip
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    return dest


def bench_v3(args: argparse.Namespace) -> dict:
    """`mpreg report --out` on study v3, CPU seconds, this code vs the baseline, interleaved."""
    from statistics import median

    root = Path(__file__).resolve().parents[1]
    tmp = Path(tempfile.mkdtemp(prefix="mpreg-bench-v3-"))
    db = tmp / "v3.db"
    subprocess.run([sys.executable, str(root / "docs/results/reconstruct_ledger.py"), str(db)],
                   check=True, stdout=subprocess.DEVNULL)  # fmt: skip
    src = args.baseline_src
    if src is None and args.baseline_rev:
        src = exported_rev(args.baseline_rev)
    mpreg = [sys.executable, "-c", "from mpreg.cli.main import main; main()"]
    url = f"sqlite:///{db}"
    codes = {"this": None} if src is None else {"this": None, "baseline": baseline_env(src)}
    runs: dict[str, list[dict]] = {f"{k}_{m}": [] for k in codes for m in ("out", "json")}
    runs["this_out_all_formats"] = []
    for i in range(args.repeat):
        for key, env in codes.items():
            out = tmp / f"{key}-{i}"
            runs[f"{key}_out"].append(cpu_run([*mpreg, "report", "-q", "--ledger", url,
                                               "--out", str(out)], env))  # fmt: skip
            if key == "this":  # the files the baseline's default wrote (PNG, PDF and SVG)
                runs["this_out_all_formats"].append(cpu_run(
                    [*mpreg, "report", "-q", "--ledger", url, "--out", str(tmp / f"all-{i}"),
                     "--figure-formats", "png,pdf,svg"], env))  # fmt: skip
            runs[f"{key}_json"].append(cpu_run([*mpreg, "report", "-q", "--format", "json",
                                                "--ledger", url], env))  # fmt: skip
    med = {k: median(r["cpu_s"] for r in v) for k, v in runs.items()}
    result: dict = {"ledger": "study v3, reconstructed (960 trials, 15 runs)",
                    "baseline": None if src is None else str(args.baseline_rev or src),
                    "runs": runs, "median_cpu_s": med, "target_cpu_s": 5.0}  # fmt: skip
    if src is not None:
        result["ratio_out_this_vs_baseline"] = round(med["this_out"] / med["baseline_out"], 3)
        result["ratio_json_this_vs_baseline"] = round(med["this_json"] / med["baseline_json"], 3)
    same = all((tmp / "this-0" / f.name).read_bytes() == f.read_bytes()
               for f in sorted((tmp / "this-0").iterdir()))  # fmt: skip
    result["files_equal_across_runs"] = same and all(
        (tmp / f"this-{i}" / f.name).read_bytes() == f.read_bytes()
        for i in range(1, args.repeat) for f in sorted((tmp / "this-0").iterdir())
    )  # fmt: skip
    shutil.rmtree(tmp)
    if src is not None and args.baseline_src is None:
        shutil.rmtree(src)
    return result


def baseline_env(src: Path) -> dict:
    """An environment whose ``mpreg`` is the checkout at ``src`` (another commit's code):
    a temporary package dir with links to its rooms, first on PYTHONPATH."""
    import os

    pkg = Path(tempfile.mkdtemp(prefix="mpreg-baseline-")) / "mpreg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    for room in ("ledger", "cli", "analysis", "policy", "sim", "runner", "data"):
        (pkg / room).symlink_to(Path(src).resolve() / room)
    return {**os.environ, "PYTHONPATH": str(pkg.parent)}


def raw_query(path: Path, repeat: int) -> tuple[float, str]:
    cli = shutil.which("sqlite3")
    if cli:
        return best([cli, str(path), RAW_SQL], repeat), "sqlite3 CLI (process, incl. its start)"
    import sqlite3

    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        con = sqlite3.connect(path)
        con.execute(RAW_SQL).fetchall()
        con.close()
        times.append(time.perf_counter() - t0)
    return min(times), "Python sqlite3 module (in process)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=1_000_000)
    ap.add_argument("--db", type=Path, default=None, help="reuse/keep this ledger file")
    ap.add_argument("--keep", action="store_true", help="keep the temporary ledger")
    ap.add_argument("--metrics", type=int, default=1, help="metric columns filled per trial")
    ap.add_argument("--corrections", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument(
        "--baseline-src",
        type=Path,
        default=None,
        help="also time this checkout's `mpreg report` (e.g. a worktree of the "
        "commit before a change), capped at --baseline-limit-gb of address space",
    )
    ap.add_argument("--baseline-limit-gb", type=float, default=8.0)
    ap.add_argument(
        "--baseline-rev",
        default=None,
        help="with --v3: time this commit's code (git archive) beside this code",
    )
    ap.add_argument(
        "--v3",
        action="store_true",
        help="time `mpreg report --out` on study v3 (CPU s), not the big ledger",
    )
    args = ap.parse_args()
    if args.v3:
        print(json.dumps(bench_v3(args), indent=2))
        return

    tmp = None
    if args.db is None:
        tmp = Path(tempfile.mkdtemp(prefix="mpreg-bench-"))
        path = tmp / "bench.db"
    else:
        path = args.db
    if not path.exists():
        t0 = time.perf_counter()
        build(path, args.trials, args.metrics, args.corrections)
        print(f"built {args.trials:,}-trial ledger in {time.perf_counter() - t0:.1f} s",
              file=sys.stderr)  # fmt: skip
    url = f"sqlite:///{path}"
    py = sys.executable
    mpreg = [py, "-c", "from mpreg.cli.main import main; main()"]
    report = best([*mpreg, "report", "--format", "json", "--ledger", url], args.repeat)
    report_peak = best.peak_mb
    baseline = baseline_peak = None
    if args.baseline_src is not None:
        try:
            baseline = best([*mpreg, "report", "--format", "json", "--ledger", url], 1,
                            env=baseline_env(args.baseline_src),
                            limit_gb=args.baseline_limit_gb)  # fmt: skip
            baseline_peak = best.peak_mb
        except SystemExit as exc:
            baseline = f"failed: {exc} (address space capped at {args.baseline_limit_gb} GB)"
    raw, raw_how = raw_query(path, args.repeat)
    startup = best([py, "-c", "pass"], args.repeat)
    imports = best([py, "-c", IMPORTS], args.repeat)
    out = subprocess.run(
        [*mpreg, "report", "--format", "json", "--ledger", url],
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    doc = json.loads(out.stdout)
    result = {
        "trials_recorded": doc["corrections"]["recorded"],
        "trials_analysed": sum(r["trials"] for r in doc["settings"]),
        "metric_columns": args.metrics,
        "corrections": len(doc["corrections"]["listed"]),
        "report_s": round(report, 3),
        "report_peak_rss_mb": report_peak,
        "baseline_src": None if args.baseline_src is None else str(args.baseline_src),
        "baseline_report_s": round(baseline, 3) if isinstance(baseline, float) else baseline,
        "baseline_peak_rss_mb": baseline_peak,
        "raw_groupby_s": round(raw, 3),
        "raw_how": raw_how,
        "python_startup_s": round(startup, 3),
        "library_imports_s": round(imports, 3),
        "ratio_vs_raw_plus_startup": round(report / (raw + startup), 2),
        "ratio_vs_raw_plus_startup_plus_imports": round(report / (raw + imports), 2),
        "target": "report <= 2 x (raw + startup)",
    }
    print(json.dumps(result, indent=2))
    if tmp is not None and not args.keep:
        shutil.rmtree(tmp)
    elif tmp is not None:
        print(f"kept {path}", file=sys.stderr)


if __name__ == "__main__":
    main()
