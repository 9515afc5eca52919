"""Mixed-effects logistic model with a random intercept per training run, by maximum
likelihood with adaptive Gauss-Hermite quadrature.

``logit P(success) = x'beta + u_run``, ``u_run ~ N(0, sigma^2)``: the fixed effects are the
setting (one coefficient per setting, no intercept) and the condition (treatment-coded), the
run is the unit that received the setting. The marginal likelihood of run g is
``int prod_cells Binom(k | n, expit(x'beta + u)) N(u; 0, sigma^2) du``; it is computed by
adaptive Gauss-Hermite quadrature (Pinheiro & Bates 1995, J Comput Graph Stat 4:12-35;
Liu & Pierce 1994): centred at each run's mode u_g with the curvature there, ``nodes``
points (1 node is exactly the Laplace approximation, as lme4's ``glmer`` default). The
likelihood is maximised over (beta, log sigma) with scipy's BFGS; standard errors come from a
central-difference Hessian of the negative log-likelihood.

Why this and not statsmodels ``BinomialBayesMixedGLM``: that is a variational-Bayes fit (its
"estimates" are the means of an approximating posterior under fixed priors, the variance's
prior included), not maximum likelihood, and its posterior SDs are known to be too small;
statsmodels has no ML fit for a binomial GLMM. The cells are aggregated (run x condition
counts), so the fit costs the same for 960 or 1 000 000 trials.

Inference on a contrast c'beta (treatment minus control setting, log odds ratio): Wald with a
t reference on G - S degrees of freedom (runs minus settings, the between-run residual df),
since the contrast is estimated between runs and with few runs a z reference is
anti-conservative. Tested against lme4's published Laplace fit of the cbpp data
(tests/analysis/test_glmm.py).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

METHOD = (
    "binomial GLMM, logit link, random intercept per training run, fixed effects setting + "
    "condition; maximum likelihood by adaptive Gauss-Hermite quadrature ({nodes} nodes; 1 = "
    "Laplace) with scipy BFGS, SEs from the numerical Hessian; contrasts: Wald with a t "
    "reference on runs - settings df"
)


def _gh(nodes: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.hermite.hermgauss(nodes)
    return x, w * np.exp(x**2)


def _modes(
    eta: np.ndarray, k: np.ndarray, n: np.ndarray, G: np.ndarray, sigma: float, u: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Each run's posterior mode of u (Newton from ``u``, vectorised over runs; ``G`` is the
    cells x runs indicator) and the curvature there."""
    u = u.copy()
    for _ in range(50):
        mu = 1.0 / (1.0 + np.exp(-(eta + G @ u)))
        grad = G.T @ (k - n * mu) - u / sigma**2
        hess = G.T @ (n * mu * (1 - mu)) + 1.0 / sigma**2
        step = grad / hess
        u += step
        if np.max(np.abs(step)) < 1e-10:
            break
    mu = 1.0 / (1.0 + np.exp(-(eta + G @ u)))
    return u, G.T @ (n * mu * (1 - mu)) + 1.0 / sigma**2


def loglik(
    params: np.ndarray,
    X: np.ndarray,
    k: np.ndarray,
    n: np.ndarray,
    groups: np.ndarray,
    g: int,
    nodes: int,
    _cache: dict | None = None,
) -> float:
    """Marginal log-likelihood (binomial coefficients included) at (beta, log sigma).

    ``_cache`` (a dict kept by the caller) holds the indicator matrix, the constant and the
    last modes, which start the next Newton search: the value does not depend on it."""
    from scipy.special import gammaln

    c = _cache if _cache is not None else {}
    if "G" not in c:
        c["G"] = np.eye(g)[groups]
        c["const"] = float(np.sum(gammaln(n + 1) - gammaln(k + 1) - gammaln(n - k + 1)))
        c["u"] = np.zeros(g)
        c["gh"] = _gh(nodes)
    G = c["G"]
    beta, sigma = params[:-1], math.exp(params[-1])
    eta = X @ beta
    u, h = _modes(eta, k, n, G, sigma, c["u"])
    if np.all(np.isfinite(u)):
        c["u"] = u
    x, w = c["gh"]
    scale = np.sqrt(2.0 / h)  # (g,)
    uq = u[:, None] + scale[:, None] * x[None, :]  # (g, q)
    lin = eta[:, None] + G @ uq  # (cells, q)
    per = G.T @ (k[:, None] * lin - n[:, None] * np.logaddexp(0.0, lin))
    per += -(uq**2) / (2 * sigma**2) - 0.5 * math.log(2 * math.pi * sigma**2)
    top = per.max(axis=1, keepdims=True)
    integral = np.log(np.sum(w[None, :] * np.exp(per - top), axis=1)) + top[:, 0]
    return float(np.sum(integral + np.log(scale)) + c["const"])


def _hessian(f: Any, x: np.ndarray, step: float = 1e-4) -> np.ndarray:
    """Central-difference Hessian of f at x."""
    p = len(x)
    H = np.zeros((p, p))
    for i in range(p):
        for j in range(i, p):
            e_i, e_j = np.eye(p)[i] * step, np.eye(p)[j] * step
            v = (f(x + e_i + e_j) - f(x + e_i - e_j) - f(x - e_i + e_j) + f(x - e_i - e_j)) / (
                4 * step * step
            )
            H[i, j] = H[j, i] = v
    return H


def fit(
    X: np.ndarray, k: np.ndarray, n: np.ndarray, groups: np.ndarray, nodes: int = 15
) -> dict[str, Any]:
    """ML fit; returns beta, its covariance, sigma (with SE of log sigma), loglik, converged."""
    from scipy.optimize import minimize

    X, k, n = np.asarray(X, float), np.asarray(k, float), np.asarray(n, float)
    groups = np.asarray(groups, int)
    g = int(groups.max()) + 1
    # start: the GLM without the random effect (a few IRLS steps), sigma 0.5
    beta = np.zeros(X.shape[1])
    for _ in range(25):
        mu = np.clip(1 / (1 + np.exp(-(X @ beta))), 1e-9, 1 - 1e-9)
        W = n * mu * (1 - mu)
        z = X @ beta + (k - n * mu) / np.maximum(W, 1e-12)
        beta = np.linalg.lstsq(X * np.sqrt(W)[:, None], z * np.sqrt(W), rcond=None)[0]
    x0 = np.append(beta, math.log(0.5))

    cache: dict[str, Any] = {}

    def nll(p: np.ndarray) -> float:
        return -loglik(p, X, k, n, groups, g, nodes, cache)

    res = minimize(nll, x0, method="BFGS", options={"gtol": 1e-7, "maxiter": 2000})
    H = _hessian(nll, res.x)
    try:
        cov = np.linalg.inv(H)
        ok = bool(np.all(np.isfinite(cov)) and np.all(np.diag(cov) > 0))
    except np.linalg.LinAlgError:
        cov, ok = np.full_like(H, np.nan), False
    return {
        "beta": res.x[:-1],
        "cov": cov[:-1, :-1],
        "sigma": math.exp(res.x[-1]),
        "log_sigma_se": math.sqrt(cov[-1, -1]) if ok else None,
        "loglik": -float(res.fun),
        "converged": bool(res.success or np.max(np.abs(res.jac)) < 1e-4) and ok,
        "groups": g,
        "nodes": nodes,
    }


def design(
    cells: Sequence[Mapping[str, Any]], settings: Sequence[str], conditions: Sequence[str]
) -> tuple[np.ndarray, ...]:
    """X (settings one-hot, conditions treatment-coded), k, n, run index, run ids."""
    runs = sorted({int(c["checkpoint_id"]) for c in cells})
    index = {r: i for i, r in enumerate(runs)}
    X, k, n, grp = [], [], [], []
    for c in cells:
        if int(c["trials"]) == 0:
            continue
        row = [1.0 if c["setting"] == s else 0.0 for s in settings]
        row += [1.0 if c["condition"] == x else 0.0 for x in conditions[1:]]
        X.append(row)
        k.append(int(c["successes"]))
        n.append(int(c["trials"]))
        grp.append(index[int(c["checkpoint_id"])])
    return np.array(X), np.array(k, float), np.array(n, float), np.array(grp), np.array(runs)


def glmm(
    cells: Sequence[Mapping[str, Any]],
    settings: Sequence[str],
    conditions: Sequence[str],
    pairs: Sequence[Mapping[str, Any]],
    confidence: float = 0.95,
    nodes: int = 15,
) -> dict[str, Any]:
    """The report's GLMM block: one fit, one log odds ratio per preregistered pair.

    ``cells`` are run x condition counts (setting, condition, checkpoint_id, successes,
    trials; corrections applied); settings without trials are left out."""
    from mpreg.analysis.intervals import t_log_odds

    present = [s for s in settings if any(c["setting"] == s and c["trials"] for c in cells)]
    conds = [x for x in conditions if any(c["condition"] == x and c["trials"] for c in cells)]
    out: dict[str, Any] = {
        "fitted": False,
        "reason": None,
        "method": METHOD.format(nodes=nodes),
        "comparisons": [],
    }
    if not cells or not present:
        out["reason"] = "no trials"
        return out
    X, k, n, grp, runs = design(cells, present, conds)
    df = len(runs) - len(present)
    if df < 1:
        out["reason"] = "needs more training runs than settings (between-run df >= 1)"
        return out
    f = fit(X, k, n, grp, nodes)
    if not f["converged"]:
        out["reason"] = "the likelihood maximisation did not converge to a finite optimum"
        return out
    sigma = f["sigma"]
    out.update(
        {
            "fitted": True,
            "runs": len(runs),
            "trials": int(n.sum()),
            "df": df,
            "sigma": sigma,
            "loglik": f["loglik"],
            "icc_latent": sigma**2 / (sigma**2 + math.pi**2 / 3),
            "settings": present,
            "conditions": conds,
        }
    )
    for pair in pairs:
        tname, cname = str(pair["treatment"]), str(pair["control"])
        alt = str(pair.get("alternative") or "two-sided")
        row: dict[str, Any] = {
            "name": pair["name"],
            "treatment": tname,
            "control": cname,
            "alternative": alt,
            "estimated": False,
        }
        if tname not in present or cname not in present:
            row["reason"] = "an arm has no trials"
            out["comparisons"].append(row)
            continue
        c = np.zeros(len(f["beta"]))
        c[present.index(tname)], c[present.index(cname)] = 1.0, -1.0
        est = float(c @ f["beta"])
        se = float(math.sqrt(c @ f["cov"] @ c))
        row.update(t_log_odds(est, se, df, confidence, alt))
        out["comparisons"].append(row)
    return out
