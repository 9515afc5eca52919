"""Logistic regression with cluster-robust (CR2, bias-reduced) standard errors by training run.

For one comparison (treatment vs control settings): the binomial GLM ``logit P(success) =
b0 + b_treated treated (+ condition effects)`` on the two arms' trials, fitted by IRLS on the
run x condition cells (the same likelihood as the trial-level fit), with the CR2 sandwich of
Bell & McCaffrey (2002, Survey Methodology 28:169-181) as extended to GLMs (McCaffrey & Bell
2006; Pustejovsky & Tipton 2018, J Bus Econ Stat 36:672-683): each run's score is adjusted
by ``A_g = (I - H_gg)^(-1/2)``, ``H_gg`` the run's block of the weighted hat matrix, which
removes most of the small-sample bias of the plain sandwich. The reference distribution is
t with G - 2 degrees of freedom (G runs in the comparison; the cluster-level analysis's df for
two arms of whole clusters, Donner & Klar 2000): with 3 + 3 runs, t on 4 df. The coverage of
this interval is checked by simulating 2 000 beta-binomial studies of study v3's shape
(tests/analysis/test_cluster_robust.py).

The adjustment is computed at the cell level: trials of one cell share their covariates and
fitted probability, so ``H_gg`` has rank <= the run's cells and ``A_g`` acts on the run's
trials through a cells x cells matrix; the cost does not grow with trials per cell. A test
checks this against the trial-level matrices. Everything is batched over a leading axis of
studies (same design, different counts) so the simulation runs in seconds.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

METHOD = (
    "binomial GLM (logit) on the two arms' trials, treated + condition, fitted on run x "
    "condition cells; CR2 bias-reduced cluster-robust SEs by training run (Bell & McCaffrey "
    "2002; Pustejovsky & Tipton 2018), t reference on runs - 2 df"
)


def irls(
    X: np.ndarray, k: np.ndarray, n: np.ndarray, link: str = "logit", iters: int = 50
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched fit: X (cells, p), k and n (S, cells) -> beta (S, p), mu (S, cells), ok (S,).

    ``logit``: binomial ML by IRLS; ``identity``: least squares on the trials (the linear
    probability model), closed form."""
    S, p = k.shape[0], X.shape[1]
    if link == "identity":
        A = np.einsum("sj,jp,jq->spq", n, X, X)
        b = np.einsum("sj,jp->sp", k, X)
        beta = np.linalg.solve(A, b[..., None])[..., 0]
        return beta, beta @ X.T, np.ones(S, bool)
    beta = np.zeros((S, p))
    for _ in range(iters):
        eta = beta @ X.T
        mu = 1.0 / (1.0 + np.exp(-eta))
        w = n * mu * (1 - mu)
        A = np.einsum("sj,jp,jq->spq", w, X, X)
        b = np.einsum("sj,jp->sp", w * eta + (k - n * mu), X)
        try:
            new = np.linalg.solve(A, b[..., None])[..., 0]
        except np.linalg.LinAlgError:
            return beta, mu, np.zeros(S, bool)
        done = np.max(np.abs(new - beta)) < 1e-10
        beta = new
        if done:
            break
    mu = 1.0 / (1.0 + np.exp(-(beta @ X.T)))
    ok = np.all(np.isfinite(beta), axis=1) & (np.max(np.abs(beta), axis=1) < 25)
    return beta, mu, ok


def cr2_vcov(
    X: np.ndarray,
    k: np.ndarray,
    n: np.ndarray,
    mu: np.ndarray,
    groups: np.ndarray,
    link: str = "logit",
) -> np.ndarray:
    """CR2 covariance (S, p, p) of a batched fit, clusters ``groups`` (cells,)."""
    w = mu * (1 - mu) if link == "logit" else np.ones_like(mu)  # per-trial working weight
    w = np.maximum(w, 1e-12)
    bread = np.linalg.inv(np.einsum("sj,jp,jq->spq", n * w, X, X))
    r = (k - n * mu) / np.sqrt(w)  # sum over a cell's trials of W^(-1/2) residuals
    meat = np.zeros_like(bread)
    for g in np.unique(groups):
        idx = np.flatnonzero(groups == g)
        D = np.sqrt(w[:, idx])[..., None] * X[idx][None]  # (S, Jg, p)
        nh = np.sqrt(n[:, idx])  # (S, Jg)
        Sg = nh[..., :, None] * np.einsum("sjp,spq,skq->sjk", D, bread, D) * nh[..., None, :]
        evals, evecs = np.linalg.eigh(np.eye(len(idx))[None] - Sg)
        inv_half = np.einsum("sij,sj,skj->sik", evecs, 1 / np.sqrt(np.maximum(evals, 1e-12)), evecs)
        u = np.einsum("sjp,sj,sjk,sk->sp", D, nh, inv_half, r[:, idx] / nh)
        meat += u[:, :, None] * u[:, None, :]
    return bread @ meat @ bread


def cells_design(
    cells: Sequence[Mapping[str, Any]], treatment: str, control: str, conditions: bool = True
) -> tuple[np.ndarray, ...]:
    """X (intercept, treated, condition dummies), k, n and run index of the two arms' cells."""
    rows = [c for c in cells if c["setting"] in (treatment, control) and int(c["trials"])]
    conds = sorted({str(c["condition"]) for c in rows}) if conditions else []
    runs = sorted({int(c["checkpoint_id"]) for c in rows})
    X = np.array(
        [
            [1.0, float(c["setting"] == treatment)]
            + [float(c["condition"] == x) for x in conds[1:]]
            for c in rows
        ]
    )
    k = np.array([[float(c["successes"]) for c in rows]])
    n = np.array([[float(c["trials"]) for c in rows]])
    g = np.array([runs.index(int(c["checkpoint_id"])) for c in rows])
    return X, k, n, g


def compare(
    cells: Sequence[Mapping[str, Any]], pair: Mapping[str, Any], confidence: float = 0.95
) -> dict[str, Any]:
    """CR2 log odds ratio (treatment vs control) for one preregistered pair."""
    from mpreg.analysis.intervals import t_log_odds

    tname, cname = str(pair["treatment"]), str(pair["control"])
    alt = str(pair.get("alternative") or "two-sided")
    out: dict[str, Any] = {
        "name": pair["name"],
        "treatment": tname,
        "control": cname,
        "alternative": alt,
        "estimated": False,
        "reason": None,
    }
    X, k, n, g = cells_design(cells, tname, cname)
    runs_t = len({int(c["checkpoint_id"]) for c in cells if c["setting"] == tname and c["trials"]})
    runs_c = len({int(c["checkpoint_id"]) for c in cells if c["setting"] == cname and c["trials"]})
    if runs_t < 2 or runs_c < 2:
        out["reason"] = "needs >= 2 training runs per arm"
        return out
    kt = sum(int(c["successes"]) for c in cells if c["setting"] == tname)
    kc = sum(int(c["successes"]) for c in cells if c["setting"] == cname)
    nt = sum(int(c["trials"]) for c in cells if c["setting"] == tname)
    nc = sum(int(c["trials"]) for c in cells if c["setting"] == cname)
    if kt in (0, nt) or kc in (0, nc):
        out["reason"] = "an arm has all successes or all failures: the log odds ratio is infinite"
        return out
    beta, mu, ok = irls(X, k, n)
    if not ok[0]:
        # a condition with one outcome separates; fall back to the fit without conditions
        X, k, n, g = cells_design(cells, tname, cname, conditions=False)
        beta, mu, ok = irls(X, k, n)
        out["conditions_dropped"] = True
        if not ok[0]:
            out["reason"] = "the logistic fit did not converge to finite values"
            return out
    V = cr2_vcov(X, k, n, mu, g)[0]
    est, se = float(beta[0, 1]), float(math.sqrt(V[1, 1]))
    df = runs_t + runs_c - 2
    out.update(t_log_odds(est, se, df, confidence, alt))
    out["runs"] = runs_t + runs_c
    return out
