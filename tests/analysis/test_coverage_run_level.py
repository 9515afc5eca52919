"""Coverage by simulation (issue 26, "Done when"): over >= 2 000 simulated beta-binomial studies
of study v3's shape (5 settings x 3 training runs x 4 conditions x 16 trials = 64 trials per
run, 192 per arm), do the 95 % intervals of the run-level methods cover the truth 0.93-0.97 of
the time (the issue's band)?

* each one-sided part of the run-level TOST (``replication.tost_runs``: Welch on run rates), at
  an equivalence bound equal to the true difference: its 95 % one-sided bound covers the truth
  unless that part rejects. In the band (measured 0.954-0.968).
* the run-level between-studies interval (``replication.between_runs``: the Welch SE on run
  rates and the original's Newcombe half-widths, t on the Welch-Satterthwaite df), against an
  original of 80 trials per arm: in the band (measured 0.944 and 0.958; the MOVER quadrature
  it replaced over-covered, 0.971 and 0.975).
* the ML ICC's interval (``analysis/icc_ml.py``): the Cox-Reid adjusted profile-likelihood
  interval, in the band (measured 0.952 at ICC 0.033, 0.941 at 0.1). The plain profile
  interval it replaced covers only about 0.76 (five setting means estimated from 15 runs make
  the profile too sharp, as ML variance components are); pinned below as the reason. The
  ANOVA estimate's F interval (analysis/icc.py) covers 0.950-0.951 on studies of the same
  shape.

Fixed seeds. The binomial SE of a coverage of 0.95 over 2 000 studies is 0.005.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import betaln, digamma, gammaln
from scipy.stats import chi2

from mpreg.analysis.icc import binary_icc
from mpreg.analysis.icc_ml import icc_ml
from mpreg.analysis.replication import between_runs, tost_runs

S = 2000
RUNS, CONDITIONS, PER_CELL = 3, 4, 16
PER_RUN = CONDITIONS * PER_CELL  # 64
V3_RATES = (0.24, 0.49, 0.33, 0.52, 0.58)  # study v3's five settings, pooled (report.json)
BAND = (0.93, 0.97)


def _runs(rng: np.random.Generator, mus, rho: float, size: int) -> np.ndarray:
    """Successes per run, shape (size, settings, RUNS): p_run ~ Beta(mean mu, ICC rho),
    then 4 conditions x 16 trials per run (binomial given p_run)."""
    mus = np.asarray(mus, float)[None, :, None]
    s = (1 - rho) / rho
    p = rng.beta(mus * s, (1 - mus) * s, size=(size, mus.shape[1], RUNS))
    return rng.binomial(PER_RUN, p).astype(float)


# ---------------------------------------------------------------- the ML ICC, vectorised
def _ll_mu(k: np.ndarray, n: float, mu: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Beta-binomial log-likelihood per (study, setting), summed over runs (icc_ml._ll)."""
    const = gammaln(n + 1) - gammaln(k + 1) - gammaln(n - k + 1)
    s = ((1 - rho) / rho)[:, None, None]
    a, b = mu[..., None] * s, (1 - mu[..., None]) * s
    return np.sum(const + betaln(k + a, n - k + b) - betaln(a, b), axis=-1)


def _profile(k: np.ndarray, n: float, rho: np.ndarray, adjusted: bool = False) -> np.ndarray:
    """l_p(rho) per study: each setting's mean maximised, as icc_ml's profile (Fisher scoring
    on the score in mu from the pooled rate: the expected information of R beta-binomial runs
    is R n / (mu (1 - mu) (1 + (n - 1) rho)))."""
    mu = np.clip(k.sum(-1) / (n * k.shape[-1]), 1e-6, 1 - 1e-6)
    s = ((1 - rho) / rho)[:, None, None]
    deff = (1 + (n - 1) * rho)[:, None]
    for _ in range(8):
        a, b = mu[..., None] * s, (1 - mu[..., None]) * s
        g = np.sum(s * (digamma(k + a) - digamma(a) - digamma(n - k + b) + digamma(b)), -1)
        info = k.shape[-1] * n / (mu * (1 - mu) * deff)
        mu = np.clip(mu + g / info, 1e-9, 1 - 1e-9)
    out = _ll_mu(k, n, mu, rho).sum(-1)
    if adjusted:  # Cox-Reid: less half the log information of each setting's mean
        info = k.shape[-1] * n / (mu * (1 - mu) * deff)
        out = out - 0.5 * np.log(info).sum(-1)
    return out


def _binomial_profile(k: np.ndarray, n: float) -> np.ndarray:
    """l_p(0): the binomial log-likelihood at each setting's pooled rate."""
    const = gammaln(n + 1) - gammaln(k + 1) - gammaln(n - k + 1)
    mu = np.clip(k.sum(-1, keepdims=True) / (n * k.shape[-1]), 1e-300, 1 - 1e-16)
    return np.sum(const + k * np.log(mu) + (n - k) * np.log1p(-mu), axis=(-1, -2))


def _l_max(k: np.ndarray, n: float, adjusted: bool = False) -> np.ndarray:
    """max over rho of l_p (icc_ml's search: a logit grid on [-12, 3], then refined; rho = 0
    when the binomial fits at least as well)."""
    grid = np.linspace(-12, 3, 16)
    vals = np.stack([_profile(k, n, np.full(len(k), 1 / (1 + math.exp(-z))), adjusted)
                     for z in grid])  # fmt: skip
    i = np.argmax(vals, axis=0)
    lo, hi = grid[np.maximum(i - 1, 0)], grid[np.minimum(i + 1, len(grid) - 1)]
    gr = (math.sqrt(5) - 1) / 2  # golden section, every study at once
    for _ in range(25):
        z1, z2 = hi - gr * (hi - lo), lo + gr * (hi - lo)
        f1 = _profile(k, n, 1 / (1 + np.exp(-z1)), adjusted)
        f2 = _profile(k, n, 1 / (1 + np.exp(-z2)), adjusted)
        lo, hi = np.where(f1 > f2, lo, z1), np.where(f1 > f2, z2, hi)
    mid = _profile(k, n, 1 / (1 + np.exp(-(lo + hi) / 2)), adjusted)
    best = np.maximum(vals.max(axis=0), mid)
    return best if adjusted else np.maximum(best, _binomial_profile(k, n))


def _icc_covers(k: np.ndarray, rho: float, confidence: float = 0.95,
                adjusted: bool = False) -> np.ndarray:  # fmt: skip
    """Whether the profile-likelihood interval {rho: 2 (l_max - l_p(rho)) <= chi2_1} holds the
    true rho, per study; ``adjusted``: the same with the Cox-Reid adjusted profile l_A (the
    interval icc_ml reports, found there by root-finding on that inequality)."""
    cut = chi2.ppf(confidence, 1) / 2
    l_true = _profile(k, PER_RUN, np.full(len(k), rho), adjusted)
    return _l_max(k, PER_RUN, adjusted) - l_true <= cut


def _rows(k_study: np.ndarray) -> list[dict]:
    return [{"setting": f"s{g}", "successes": int(k), "trials": PER_RUN}
            for g, ks in enumerate(k_study) for k in ks]  # fmt: skip


@pytest.mark.parametrize("rho", [0.033, 0.1])
def test_vectorised_profile_is_icc_ml(rho):
    """The vectorised criterion gives icc_ml's maximum log-likelihood (plain and adjusted) and
    its interval's verdict on the truth, study by study (so the coverage below is icc_ml's)."""
    rng = np.random.default_rng(26)
    k = _runs(rng, V3_RATES, rho, 6)
    covers = _icc_covers(k, rho, adjusted=True)
    l_max = _l_max(k, PER_RUN)
    la_max = _l_max(k, PER_RUN, adjusted=True)
    for b in range(len(k)):
        res = icc_ml(_rows(k[b]))
        assert res["estimated"]
        assert l_max[b] == pytest.approx(res["loglik"], abs=1e-6)
        assert la_max[b] == pytest.approx(res["loglik_adjusted"], abs=1e-6)
        assert bool(covers[b]) == (res["low"] <= rho <= res["high"])


@pytest.mark.parametrize("rho", [0.033, 0.1])
def test_plain_profile_interval_undercovers_at_study_v3s_shape(rho):
    """Why icc_ml adjusts: at study v3's shape (5 settings x 3 runs x 64 trials), at its ANOVA
    ICC (0.033) and at 0.1, the PLAIN profile-likelihood interval covers only about 0.76
    (measured 0.757 and 0.752), far below the issue's 0.93-0.97."""
    rng = np.random.default_rng(int(rho * 1e4))
    k = _runs(rng, V3_RATES, rho, S)
    coverage = float(_icc_covers(k, rho).mean())
    assert 0.70 <= coverage <= 0.82, coverage
    assert coverage < BAND[0]


@pytest.mark.parametrize("rho", [0.033, 0.1])
def test_anova_icc_interval_covers_at_study_v3s_shape(rho):
    """The report's other ICC, the ANOVA estimate's F interval (analysis/icc.py), on studies of
    the same shape: in the band (measured 0.950 and 0.951), so it is the one to read for rho's
    uncertainty until the ML interval is fixed."""
    rng = np.random.default_rng(int(rho * 1e4) + 3)
    k = _runs(rng, V3_RATES, rho, S)
    hits = []
    for study in k:
        r = binary_icc({f"s{g}": [(int(x), PER_RUN) for x in ks] for g, ks in enumerate(study)})
        hits.append(r["low"] <= rho <= r["high"])
    coverage = float(np.mean(hits))
    assert BAND[0] <= coverage <= BAND[1], coverage


@pytest.mark.parametrize("rho", [0.033, 0.1])
def test_ml_icc_interval_covers_at_study_v3s_shape(rho):
    """icc_ml's interval, the Cox-Reid adjusted profile l_p(rho) - 1/2 sum_s log
    I_s(mu_s(rho), rho) (the expected information of each setting's mean), covers 0.952 (ICC
    0.033) and 0.941 (0.1) on the same studies as the plain profile above: in the issue's band
    (0.978 at 0.01: conservative near the boundary)."""
    rng = np.random.default_rng(int(rho * 1e4))
    k = _runs(rng, V3_RATES, rho, S)
    coverage = float(_icc_covers(k, rho, adjusted=True).mean())
    assert BAND[0] <= coverage <= BAND[1], coverage


# ---------------------------------------------------------------- run level, two arms
def _arm_rates(rng: np.random.Generator, mu_t: float, mu_c: float, rho: float) -> np.ndarray:
    """Run success rates, shape (S, 2, RUNS): [treatment, control]."""
    return _runs(rng, (mu_t, mu_c), rho, S) / PER_RUN


@pytest.mark.parametrize("rho", [0.033, 0.1])
def test_run_level_tost_parts_cover_at_the_bound(rho):
    """H1's shape (52 % vs 42 %, 3 + 3 runs): with the equivalence bound at the true
    difference, the upper one-sided test rejects (its 95 % bound misses the truth) 3-7 % of
    the time; the same for the lower part on studies whose true difference is the lower
    bound."""
    rng = np.random.default_rng(int(rho * 1e4) + 1)
    margin = 0.52 - 0.42
    rates = _arm_rates(rng, 0.52, 0.42, rho)  # true difference +0.10: the upper bound
    upper = [tost_runs(r[0], r[1], margin)["p_upper"] for r in rates]
    rates = _arm_rates(rng, 0.42, 0.52, rho)  # new studies, true difference -0.10: the lower
    lower = [tost_runs(r[0], r[1], margin)["p_lower"] for r in rates]
    for p in (upper, lower):
        coverage = float(np.mean(np.asarray(p) >= 0.05))
        assert BAND[0] <= coverage <= BAND[1], coverage


@pytest.mark.parametrize("rho", [0.033, 0.1])
def test_run_level_between_studies_interval_coverage(rho):
    """Replication of study v3's shape (52 % vs 42 %, 3 + 3 runs) against an original of 80
    trials per arm (87.5 % vs 82.5 %, the paper's H1 arms): the 95 % interval of
    d_replication - d_original (Welch SE and Newcombe half-widths, t on the Satterthwaite df)
    covers the true difference of differences 0.93-0.97 of the time: measured 0.944 (ICC
    0.033) and 0.958 (0.1); the former MOVER quadrature gave 0.971 and 0.975."""
    rng = np.random.default_rng(int(rho * 1e4) + 2)
    rates = _arm_rates(rng, 0.52, 0.42, rho)
    po_t, po_c = 0.875, 0.825
    ko = rng.binomial(80, [po_t, po_c], size=(S, 2))
    truth = (0.52 - 0.42) - (po_t - po_c)
    hits = []
    for r, (kt, kc) in zip(rates, ko, strict=True):
        res = between_runs(list(r[0]), list(r[1]), (int(kt), 80, int(kc), 80), 0.95)
        if res is not None:
            hits.append(res["low"] <= truth <= res["high"])
    assert len(hits) > 0.99 * S
    coverage = float(np.mean(hits))
    assert BAND[0] <= coverage <= BAND[1], coverage
