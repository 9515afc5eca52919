"""The trial-level metric statistics from aggregates, for large ledgers: the same numbers as
scipy's Mann-Whitney U and statsmodels' OLS with cluster-robust covariance, without their
per-trial cost (scipy ranks through a general ``rankdata``; statsmodels takes the SVD of an
N x K design and keeps N-length arrays per fit).

* ``mann_whitney(x, y)``: U of x from the two sorted samples (#(y < x) + #(y = x)/2 by binary
  search, the pooled ties from their merge), the tie-corrected normal approximation with
  continuity correction, two-sided (what ``scipy.stats.mannwhitneyu(x, y,
  alternative="two-sided")`` does for samples too large for its exact method, or with ties).
* ``ols_cluster(y, treated, conditions, groups, confidence)``: ``y ~ 1 + treated +
  C(condition)`` by least squares from the sufficient statistics of its cells (checkpoint x
  treated x condition: count, sum, within-cell sum of squares), with statsmodels'
  ``cov_type="cluster"`` covariance (small-sample factor G/(G-1) (N-1)/(N-K), t on G - 1 df)
  and the model-based one (t on N - K df).

Every covariate is categorical, so the cells carry the fit exactly: X'X, X'y, the residual
sum of squares and each cluster's score are sums over cells. Tested against scipy and
statsmodels on the trials themselves to 1e-9 (tests/analysis/test_large_sample.py). The report
uses them above ``LARGE`` trials per comparison (`analysis/mechanism.py`, `analysis/motion.py`)
and the libraries below, so small ledgers keep the libraries' own bytes.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

LARGE = 50_000  # trials per test above which the report uses these aggregates


def mann_whitney(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(U of x, two-sided p): scipy's asymptotic Mann-Whitney U with tie and continuity
    corrections, from the sorted samples."""
    from scipy.special import ndtr

    xs = np.sort(np.asarray(x, dtype=float))
    ys = np.sort(np.asarray(y, dtype=float))
    n1, n2 = xs.size, ys.size
    # U of x = sum over x of #(y < x) + #(y == x) / 2 (sorted queries: cache-friendly search)
    below = np.searchsorted(ys, xs, side="left")
    ties = np.searchsorted(ys, xs, side="right") - below
    u1 = float(np.sum(below, dtype=np.int64)) + float(np.sum(ties, dtype=np.int64)) / 2.0
    pooled = np.sort(np.concatenate([xs, ys]), kind="stable")  # two sorted runs: a merge
    n = n1 + n2
    edges = np.flatnonzero(np.diff(pooled)) + 1
    t = np.diff(np.concatenate([[0], edges, [n]])).astype(np.float64)
    tie = float(np.sum(t**3 - t))
    u = max(u1, n1 * n2 - u1)
    mu = n1 * n2 / 2.0
    s = math.sqrt(n1 * n2 / 12.0 * ((n + 1) - tie / (n * (n - 1))))
    z = (u - mu - 0.5) / s if s > 0 else 0.0
    p = min(1.0, 2.0 * float(ndtr(-z))) if s > 0 else 1.0
    return u1, p


def _codes(values: np.ndarray) -> tuple[np.ndarray, int]:
    """Dense codes 0..L-1 of integer values (sorted order) and L."""
    values = np.asarray(values)
    if values.size and values.min() >= 0 and values.max() < 1 << 20:
        present = np.bincount(values.astype(np.int64)) > 0
        lookup = np.cumsum(present) - 1
        return lookup[values.astype(np.int64)], int(present.sum())
    levels, inv = np.unique(values, return_inverse=True)
    return inv, len(levels)


def ols_cluster(
    y: Any, treated: Any, conditions: Any, groups: Any, confidence: float = 0.95
) -> dict[str, float]:
    """The treated coefficient of y ~ 1 + treated + C(condition): estimate, cluster-robust SE,
    interval and p (statsmodels cov_type="cluster", t on G - 1 df), and the iid SE and
    interval (t on N - K df). Raises ValueError when the design is rank-deficient."""
    from scipy.special import stdtr, stdtrit

    y = np.asarray(y, dtype=float)
    t = np.asarray(treated).astype(np.int64)
    c, n_levels = _codes(conditions)
    g, n_groups = _codes(groups)
    n = y.size
    key = (g * 2 + t) * n_levels + c
    n_cells = n_groups * 2 * n_levels
    cnt = np.bincount(key, minlength=n_cells).astype(float)
    tot = np.bincount(key, weights=y, minlength=n_cells)
    used = cnt > 0
    mean = np.zeros(n_cells)
    mean[used] = tot[used] / cnt[used]
    within = float(np.bincount(key, weights=(y - mean[key]) ** 2, minlength=n_cells).sum())
    cells = np.flatnonzero(used)
    cell_c = cells % n_levels
    cell_t = (cells // n_levels) % 2
    cell_g = cells // (2 * n_levels)
    dummies = [(cell_c == lev).astype(float) for lev in range(1, n_levels)]
    x = np.column_stack([np.ones(cells.size), cell_t.astype(float), *dummies])
    k = x.shape[1]
    w = cnt[cells]
    xtx = x.T @ (x * w[:, None])
    if np.linalg.matrix_rank(xtx) < k:
        raise ValueError("the design is rank-deficient")
    inv = np.linalg.inv(xtx)
    beta = inv @ (x.T @ tot[cells])
    resid = mean[cells] - x @ beta  # cell mean minus fitted value
    rss = within + float(np.sum(w * resid**2))
    scores = np.zeros((n_groups, k))
    np.add.at(scores, cell_g, x * (w * resid)[:, None])
    factor = n_groups / (n_groups - 1.0) * (n - 1.0) / (n - k)
    cov = factor * (inv @ (scores.T @ scores) @ inv)
    se = math.sqrt(cov[1, 1])
    se_iid = math.sqrt(rss / (n - k) * inv[1, 1])
    alpha = 1 - confidence
    q = float(stdtrit(n_groups - 1, 1 - alpha / 2))
    q_iid = float(stdtrit(n - k, 1 - alpha / 2))
    est = float(beta[1])
    p = 2 * float(stdtr(n_groups - 1, -abs(est) / se)) if se > 0 else math.nan
    return {
        "estimate": est,
        "se": se,
        "low": est - q * se,
        "high": est + q * se,
        "p_value": p,
        "se_iid": se_iid,
        "iid_low": est - q_iid * se_iid,
        "iid_high": est + q_iid * se_iid,
        "n_checkpoints": n_groups,
    }
