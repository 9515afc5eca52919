"""Power and sample size for the primary hypothesis (statsmodels, Cohen's h).

The effect size is Cohen's h = 2 asin(sqrt(p1)) - 2 asin(sqrt(p0))
(``statsmodels.stats.proportion.proportion_effectsize(p1, p0)``), and power comes from the
normal approximation for two independent samples of equal size
(``statsmodels.stats.power.NormalIndPower``). Every figure names its sidedness:
*one-sided* tests p1 > p0 (``alternative="larger"``; "smaller" when p1 < p0), *two-sided*
tests p1 != p0.

With the original's 82.5% -> 87.5% (h = 0.140) at alpha 0.05: 80 trials per arm give power
0.144 two-sided and 0.225 one-sided; 80% power needs 796 per arm two-sided, 627 one-sided.

Training runs (``clustered``): an arm's trials come from r runs of m trials whose success is
correlated within a run (intraclass correlation rho, `analysis.icc`); the pooled rate's
variance is the binomial one times the design effect ``1 + (sum m^2 / sum m - 1) rho``, so
power is computed at the effective n / DEFF, which can never exceed r / rho.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from mpreg.ledger.errors import MpregError

METHOD = (
    "statsmodels NormalIndPower (normal approximation, equal arms) with Cohen's h "
    "(proportion_effectsize)"
)
DEFAULT_P0 = 0.825  # the paper's neither: 66/80
DEFAULT_P1 = 0.875  # the paper's jerk only: 70/80
DEFAULT_DIFFERENCES = (0.025, 0.05, 0.075, 0.10, 0.125, 0.15)


def _check_p(p: float, name: str) -> float:
    if not isinstance(p, int | float) or not (0.0 < float(p) < 1.0):
        raise MpregError(f"{name} must be a proportion in (0, 1), got {p!r}")
    return float(p)


def effect_size(p1: float, p0: float) -> float:
    """Cohen's h of p1 versus p0."""
    from statsmodels.stats.proportion import proportion_effectsize

    return float(proportion_effectsize(_check_p(p1, "p1"), _check_p(p0, "p0")))


def _alt(h: float, sidedness: str) -> str:
    if sidedness == "two-sided":
        return "two-sided"
    if sidedness != "one-sided":
        raise MpregError(f"sidedness must be one-sided or two-sided, got {sidedness!r}")
    return "larger" if h >= 0 else "smaller"


def power_at(p0: float, p1: float, n_per_arm: float, alpha: float, sidedness: str) -> float:
    """Power of the test of p1 vs p0 with n_per_arm trials in each arm."""
    from statsmodels.stats.power import NormalIndPower

    if n_per_arm <= 0:
        raise MpregError(f"trials per arm must be positive, got {n_per_arm}")
    h = effect_size(p1, p0)
    return float(
        NormalIndPower().power(h, nobs1=n_per_arm, alpha=alpha, ratio=1.0,
                               alternative=_alt(h, sidedness))
    )  # fmt: skip


def n_per_arm(p0: float, p1: float, alpha: float, power: float, sidedness: str) -> float:
    """Trials per arm (unrounded) for the given power."""
    from statsmodels.stats.power import NormalIndPower

    if not 0 < power < 1:
        raise MpregError(f"power must be in (0, 1), got {power!r}")
    h = effect_size(p1, p0)
    if h == 0:
        return math.inf
    return float(
        NormalIndPower().solve_power(h, nobs1=None, alpha=alpha, power=power, ratio=1.0,
                                     alternative=_alt(h, sidedness))
    )  # fmt: skip


def analysis(
    p0: float = DEFAULT_P0,
    p1: float = DEFAULT_P1,
    alpha: float = 0.05,
    n: int = 80,
    target_power: float = 0.8,
    primary_sidedness: str = "one-sided",
    differences: tuple[float, ...] = DEFAULT_DIFFERENCES,
    source: str = "defaults (the original's 82.5% -> 87.5%)",
) -> dict[str, Any]:
    """The power report: headline figures (each with its sidedness) and a range of effects."""
    _check_p(p0, "p0")
    _check_p(p1, "p1")
    if p0 == p1:
        raise MpregError("p1 must differ from p0")
    if not 0 < alpha < 0.5:
        raise MpregError(f"alpha must be in (0, 0.5), got {alpha!r}")
    h = effect_size(p1, p0)
    rows = []
    for side in ("two-sided", "one-sided"):
        rows.append(
            {"figure": f"power with {n} trials per arm", "sidedness": side,
             "value": power_at(p0, p1, n, alpha, side)}
        )  # fmt: skip
    for side in ("two-sided", "one-sided"):
        need = n_per_arm(p0, p1, alpha, target_power, side)
        rows.append(
            {"figure": f"trials per arm for {target_power:.0%} power", "sidedness": side,
             "value": need, "rounded_up": math.ceil(need)}
        )  # fmt: skip
    sign = 1.0 if p1 > p0 else -1.0
    grid = []
    for d in differences:
        q1 = p0 + sign * d
        if not 0 < q1 < 1:
            continue
        grid.append(
            {
                "p0": p0, "p1": q1, "difference": sign * d, "h": effect_size(q1, p0),
                "power_one_sided": power_at(p0, q1, n, alpha, "one-sided"),
                "power_two_sided": power_at(p0, q1, n, alpha, "two-sided"),
                "n_one_sided": math.ceil(n_per_arm(p0, q1, alpha, target_power, "one-sided")),
                "n_two_sided": math.ceil(n_per_arm(p0, q1, alpha, target_power, "two-sided")),
            }
        )  # fmt: skip
    return {
        "p0": p0, "p1": p1, "difference": p1 - p0, "alpha": alpha, "effect_size_h": h,
        "trials_per_arm": n, "target_power": target_power,
        "primary_sidedness": primary_sidedness, "source": source, "method": METHOD,
        "figures": rows, "effects": grid,
    }  # fmt: skip


def protocol_analysis(
    protocol: Any,
    p0: float | None = None,
    p1: float | None = None,
    alpha: float | None = None,
) -> dict[str, Any]:
    """Power of a protocol as declared: n = trials per setting, its primary's alpha and
    sidedness, p0/p1 from [sample_size] (else the original's counts for the two arms)."""
    h = protocol.primary
    src = f"protocol {protocol.title} v{protocol.version}"
    if protocol.sample_size is not None:
        q0, q1, target = (
            protocol.sample_size.p0,
            protocol.sample_size.p1,
            protocol.sample_size.target_power,
        )
    else:
        from mpreg.analysis.verdict import original_counts

        orig = original_counts(protocol)
        if h.control not in orig or h.treatment not in orig:
            q0, q1 = DEFAULT_P0, DEFAULT_P1
        else:
            (kc, nc), (kt, nt) = orig[h.control], orig[h.treatment]
            q0, q1 = kc / nc, kt / nt
        target = 0.8
    return analysis(
        p0=q0 if p0 is None else p0,
        p1=q1 if p1 is None else p1,
        alpha=h.alpha if alpha is None else alpha,
        n=protocol.trials_per_setting(),
        target_power=target,
        primary_sidedness="one-sided" if h.one_sided else "two-sided",
        source=src,
    )


# ------------------------------------------------------------ training runs (clusters)
CLUSTER_METHOD = (
    "design effect DEFF = 1 + (sum m_i^2 / sum m_i - 1) ICC for a pooled rate over training "
    "runs of m_i trials (1 + (m - 1) ICC for equal runs; Kish 1965; Donner & Klar 2000), "
    "power of NormalIndPower at the effective trials per arm n / DEFF"
)
DEFAULT_GRID_RUNS = (2, 3, 4, 6, 8, 12)
DEFAULT_GRID_TRIALS = (10, 20, 40, 80, 160)


def _check_icc(icc: float) -> float:
    if not isinstance(icc, int | float) or not (0.0 <= float(icc) <= 1.0) or math.isnan(icc):
        raise MpregError(f"the intraclass correlation must be in [0, 1], got {icc!r}")
    return float(icc)


def icc_from_variance(variance: float, p: float) -> float:
    """ICC of a between-run variance of the success probability at mean success p: the
    variance over the Bernoulli variance p(1 - p) (beta-binomial: rho = 1 / (a + b + 1))."""
    _check_p(p, "p")
    if not isinstance(variance, int | float) or not variance >= 0:
        raise MpregError(f"the between-run variance must be >= 0, got {variance!r}")
    if variance > p * (1 - p):
        raise MpregError(
            f"a between-run variance of {variance:g} exceeds p(1 - p) = {p * (1 - p):.4g} "
            f"at p = {p:.4g}: no success probabilities in [0, 1] vary that much"
        )
    return float(variance) / (p * (1 - p))


def design_effect(icc: float, sizes: float | Sequence[float]) -> float:
    """Variance inflation of a pooled rate over training runs: sizes is the trials per run
    (one number: equal runs) or each run's trials; DEFF = 1 + (sum m^2 / sum m - 1) ICC."""
    icc = _check_icc(icc)
    if isinstance(sizes, int | float):
        if sizes < 1:
            raise MpregError(f"trials per run must be >= 1, got {sizes!r}")
        return 1.0 + (float(sizes) - 1.0) * icc
    ms = [float(m) for m in sizes]
    if not ms or min(ms) < 1:
        raise MpregError("every training run needs at least one trial")
    return 1.0 + (sum(m * m for m in ms) / sum(ms) - 1.0) * icc


def trials_per_run_needed(n_eff: float, runs: int, icc: float) -> float | None:
    """Trials per run giving n_eff effective trials with ``runs`` runs, or None when no number
    does: r m / (1 + (m - 1) rho) tends to r / rho, so it needs r > n_eff rho."""
    if icc == 0:
        return n_eff / runs
    if runs <= n_eff * icc:
        return None
    return max(1.0, n_eff * (1 - icc) / (runs - n_eff * icc))


def _int_list(values: Sequence[int], name: str) -> tuple[int, ...]:
    out = tuple(int(v) for v in values)
    if not out or min(out) < 1:
        raise MpregError(f"{name} must be positive whole numbers, got {list(values)!r}")
    return out


def clustered(
    p0: float,
    p1: float,
    alpha: float,
    runs: int,
    trials_per_run: float,
    icc: float,
    target_power: float = 0.8,
    primary_sidedness: str = "one-sided",
    icc_source: str = "given",
    icc_interval: tuple[float, float] | None = None,
    grid_runs: Sequence[int] = DEFAULT_GRID_RUNS,
    grid_trials: Sequence[int] = DEFAULT_GRID_TRIALS,
) -> dict[str, Any]:
    """Power and sample sizes when each arm's trials come from ``runs`` training runs of
    ``trials_per_run`` trials with between-run ICC ``icc`` (a negative estimate counts as 0)."""
    if not isinstance(runs, int) or runs < 1:
        raise MpregError(f"training runs per setting must be a positive whole number, got {runs!r}")
    used = max(0.0, float(icc)) if isinstance(icc, int | float) else icc
    used = _check_icc(used)
    deff = design_effect(used, trials_per_run)
    n = runs * trials_per_run
    n_eff = n / deff
    sides = ("one-sided", "two-sided")
    figures = []
    for side in sides:
        figures.append(
            {"figure": f"power with {runs} runs x {trials_per_run:g} trials per arm",
             "sidedness": side, "value": power_at(p0, p1, n_eff, alpha, side),
             "without_clustering": power_at(p0, p1, n, alpha, side)}
        )  # fmt: skip
    if icc_interval is not None and icc_interval[1] is not None:
        hi = min(1.0, max(0.0, float(icc_interval[1])))
        n_hi = n / design_effect(hi, trials_per_run)
        for side in sides:
            figures.append(
                {"figure": f"power at the ICC's upper bound {hi:.3f}", "sidedness": side,
                 "value": power_at(p0, p1, n_hi, alpha, side), "without_clustering": None}
            )  # fmt: skip
    needs = []
    for side in sides:
        need = n_per_arm(p0, p1, alpha, target_power, side)
        m_need = trials_per_run_needed(need, runs, used)
        runs_need = math.ceil(need * deff / trials_per_run - 1e-9)
        needs.append(
            {"sidedness": side, "effective_trials_per_arm": need,
             "runs_needed_at_trials_per_run": runs_need,
             "trials_per_arm_at_trials_per_run": runs_need * trials_per_run,
             "trials_per_run_needed_at_runs": None if m_need is None else math.ceil(m_need - 1e-9),
             "max_effective_trials_at_runs": math.inf if used == 0 else runs / used}
        )  # fmt: skip
    g_runs = _int_list(grid_runs, "grid runs")
    g_trials = _int_list(grid_trials, "grid trials per run")
    grid = []
    for r in g_runs:
        for m in g_trials:
            d = design_effect(used, m)
            grid.append(
                {"runs_per_setting": r, "trials_per_run": m, "trials_per_arm": r * m,
                 "design_effect": d, "effective_trials_per_arm": r * m / d,
                 "power": power_at(p0, p1, r * m / d, alpha, primary_sidedness)}
            )  # fmt: skip
    return {
        "icc": icc, "icc_used": used, "icc_source": icc_source,
        "icc_interval": None if icc_interval is None else list(icc_interval),
        "runs_per_setting": runs, "trials_per_run": trials_per_run, "trials_per_arm": n,
        "design_effect": deff, "effective_trials_per_arm": n_eff,
        "target_power": target_power, "grid_sidedness": primary_sidedness,
        "figures": figures, "required": needs, "grid": grid, "method": CLUSTER_METHOD,
    }  # fmt: skip
