"""Power and sample size for the primary hypothesis (statsmodels, Cohen's h).

The effect size is Cohen's h = 2 asin(sqrt(p1)) - 2 asin(sqrt(p0))
(``statsmodels.stats.proportion.proportion_effectsize(p1, p0)``), and power comes from the
normal approximation for two independent samples of equal size
(``statsmodels.stats.power.NormalIndPower``). Every figure names its sidedness:
*one-sided* tests p1 > p0 (``alternative="larger"``; "smaller" when p1 < p0), *two-sided*
tests p1 != p0.

With the original's 82.5% -> 87.5% (h = 0.140) at alpha 0.05: 80 trials per arm give power
0.144 two-sided and 0.225 one-sided; 80% power needs 796 per arm two-sided, 627 one-sided.
"""

from __future__ import annotations

import math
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
