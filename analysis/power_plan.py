"""The power plan `mpreg replicate power` shows: the defaults and rules that turn a protocol
(or none) and the user's figures into one result of ``analysis.power`` (trials), with the
design effect of training runs (``power.clustered``) and the run-level t-test's power
(``power_runs``) when a between-run term is given, else, for a protocol with several runs,
power by planning ICC. The CLI only resolves the protocol and prints (``cli/replicate_power_cmd``).
"""

from __future__ import annotations

import math
from typing import Any

from mpreg.ledger.errors import MpregError

# between-run ICCs at which a protocol with training runs is shown when none is given (0: as if
# runs did not differ; pilots of this project measured 0.06 and 0.12, docs/policy.md)
PLANNING_ICCS = (0.0, 0.02, 0.05, 0.1, 0.2)
DEFAULT_ALPHA = 0.05
DEFAULT_N = 80  # trials per arm without a protocol


def plan(
    proto: Any = None,
    *,
    p0: float | None = None,
    p1: float | None = None,
    alpha: float | None = None,
    n: int | None = None,
    icc: float | None = None,
    between_run_variance: float | None = None,
    icc_from_ledger: str | None = None,
    runs: int | None = None,
    grid_runs: str | None = None,
    grid_trials: str | None = None,
    independent: bool = False,
    simulate: int = 0,
) -> dict[str, Any]:
    """The power result for a protocol (None: the defaults) and the given figures.

    ``icc_from_ledger``: a ledger URL to estimate the ICC from (its analysed trials). The
    result has ``clustering`` (a between-run term given), ``clustering_by_icc`` (none given,
    the protocol declares several runs, not ``independent``), or neither (trials only)."""
    res = _trials(proto, p0, p1, alpha, n)
    for name, value in (("--p0", p0), ("--p1", p1), ("--alpha", alpha), ("--icc", icc),
                        ("--between-run-variance", between_run_variance)):  # fmt: skip
        if value is not None and not math.isfinite(value):  # nan read as 0, NaN in the JSON
            raise MpregError(f"{name} must be a finite number, got {value!r}")
    given = [x is not None for x in (icc, between_run_variance, icc_from_ledger)]
    if sum(given) > 1:
        raise MpregError("give one of --icc, --between-run-variance, --icc-from-ledger")
    if not any(given):
        if runs is not None or grid_runs is not None or grid_trials is not None:
            raise MpregError(
                "--runs and the grids need a between-run term: --icc, --between-run-variance "
                "or --icc-from-ledger"
            )
        _by_planning_icc(res, proto.design.training_runs_per_setting if proto else 1, independent)
        return res
    k = runs if runs is not None else (proto.design.training_runs_per_setting if proto else 1)
    _clustering(res, k, icc, between_run_variance, icc_from_ledger, grid_runs, grid_trials,
                simulate)  # fmt: skip
    return res


def _trials(
    proto: Any, p0: float | None, p1: float | None, alpha: float | None, n: int | None
) -> dict[str, Any]:
    """The trial-level analysis: the protocol's (``n`` overriding its trials per arm), else
    the defaults (the original's rates) or the figures given."""
    from mpreg.analysis import power as P

    if proto is not None:
        res = P.protocol_analysis(proto, p0=p0, p1=p1, alpha=alpha)
        if n is not None:
            res = P.analysis(res["p0"], res["p1"], res["alpha"], n, res["target_power"],
                             res["primary_sidedness"], source=res["source"])  # fmt: skip
        return res
    return P.analysis(
        p0=P.DEFAULT_P0 if p0 is None else p0,
        p1=P.DEFAULT_P1 if p1 is None else p1,
        alpha=DEFAULT_ALPHA if alpha is None else alpha,
        n=DEFAULT_N if n is None else n,
        source="defaults (the original's 82.5% -> 87.5%)"
        if p0 is None and p1 is None
        else "given on the command line",
    )


def _by_planning_icc(res: dict[str, Any], k: int, independent: bool) -> None:
    """No between-run term: a protocol whose trials come from k > 1 runs is shown by
    planning ICC (``clustering_by_icc``), unless ``independent``; else trials only."""
    from mpreg.analysis import power as P

    if k > 1 and not independent and k <= res["trials_per_arm"]:
        res["clustering_by_icc"] = [
            P.clustered(res["p0"], res["p1"], res["alpha"], k, res["trials_per_arm"] / k,
                        x, res["target_power"], res["primary_sidedness"],
                        "a planning value (no ICC given)")
            for x in PLANNING_ICCS
        ]  # fmt: skip


def _clustering(
    res: dict[str, Any], k: int, icc: float | None, between_run_variance: float | None,
    icc_from_ledger: str | None, grid_runs: str | None, grid_trials: str | None, simulate: int,
) -> None:  # fmt: skip
    """The design effect of k runs per setting at the given between-run term, its grid, and
    the run-level t-test's power (``clustering``, with ``run_level``)."""
    from mpreg.analysis import power as P
    from mpreg.analysis.power_runs import run_level_power

    if k < 1:
        raise MpregError(f"--runs must be at least 1, got {k}")
    if k > res["trials_per_arm"]:
        raise MpregError(
            f"{k} training runs per setting for {res['trials_per_arm']} trials per arm: each "
            "run needs at least one trial (raise --n or lower --runs)"
        )
    interval, source = None, "given on the command line (--icc)"
    if between_run_variance is not None:
        pbar = (res["p0"] + res["p1"]) / 2
        icc = P.icc_from_variance(between_run_variance, pbar)
        source = (f"between-run variance {between_run_variance:g} given on the command line, "
                  f"at p = {pbar:.4g}")  # fmt: skip
    elif icc_from_ledger is not None:
        icc, interval, source = ledger_icc(icc_from_ledger)
    grids = {
        "grid_runs": parse_ints(grid_runs, "--grid-runs") or P.DEFAULT_GRID_RUNS,
        "grid_trials": parse_ints(grid_trials, "--grid-trials") or P.DEFAULT_GRID_TRIALS,
    }
    res["clustering"] = P.clustered(
        res["p0"], res["p1"], res["alpha"], k, res["trials_per_arm"] / k, icc,
        res["target_power"], res["primary_sidedness"], source, interval, **grids,
    )  # fmt: skip
    if simulate < 0:
        raise MpregError(f"--simulate must be 0 or more, got {simulate}")
    res["clustering"]["run_level"] = run_level_power(
        res["p0"], res["p1"], res["alpha"], k, res["trials_per_arm"] / k,
        res["clustering"]["icc_used"], res["target_power"], res["primary_sidedness"], simulate,
    )  # fmt: skip


def parse_ints(text: str | None, name: str) -> tuple[int, ...] | None:
    """'2,3,4' -> (2, 3, 4); None for None (``name``: the option, for the error)."""
    if text is None:
        return None
    try:
        out = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise MpregError(f"{name} takes whole numbers separated by commas, got {text!r}") from None
    if not out or min(out) < 1:
        raise MpregError(f"{name} takes positive whole numbers, got {text!r}")
    return out


def ledger_icc(url: str) -> tuple[float, tuple[float, float], str]:
    """The between-run ICC of the ledger's analysed trials (as the report computes it), its
    interval and where it came from (the URL shown masked)."""
    from mpreg.analysis import counts as C
    from mpreg.analysis.icc import training_run_icc
    from mpreg.analysis.runs import training_runs
    from mpreg.ledger.errors import display_url

    ds = C.from_ledger(url)
    url = display_url(url)  # only shown from here on
    try:
        ckpts = {int(c["id"]): c for c in ds.ledger.checkpoints()}
        tr = training_runs(ds.cells, ckpts, [r["setting"] for r in ds.settings])
    finally:
        ds.ledger.close()
    est = training_run_icc(tr["runs"])
    if est is None:
        raise MpregError(f"ledger {url}: no setting has two or more training runs to estimate "
                         "an ICC from")  # fmt: skip
    pooled = est["pooled"]
    if pooled is None or pooled["icc"] is None:
        why = est.get("reason") or "every trial had the same outcome"
        raise MpregError(f"ledger {url}: the between-run ICC is undefined ({why})")
    source = (
        f"estimated from ledger {url}: {pooled['runs']} training runs, {pooled['trials']} "
        f"trials in {len(pooled['settings'])} setting(s), ICC {pooled['icc']:.4f} "
        f"[{pooled['low']:.4f}, {pooled['high']:.4f}] ({100 * pooled['confidence']:g}%)"
    )
    return pooled["icc"], (pooled["low"], pooled["high"]), source
