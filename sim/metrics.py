"""Per-trial executed-motion metrics (pure numpy; keys are ``ledger.vocabulary.METRICS``).

All are computed from the end-effector positions sampled at the controller rate.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from mpreg.ledger.vocabulary import METRICS


def _smooth(p: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average (valid part only); keeps straight lines straight."""
    if window <= 1 or len(p) < window:
        return p
    k = np.ones(window) / window
    return np.stack([np.convolve(p[:, i], k, mode="valid") for i in range(p.shape[1])], axis=1)


def jerk_metrics(
    pos: np.ndarray, dt: float, smooth_window: int = 5
) -> tuple[float | None, float | None]:
    """(RMS jerk in m/s^3, log dimensionless jerk).

    Jerk is the third finite difference over dt^3 of the (lightly smoothed) positions. The log
    dimensionless jerk is ``ln(T^3 / v_peak^2 * integral |jerk|^2 dt)`` so that, as the
    vocabulary says, more negative is smoother (None for a jerk-free or motionless path).
    """
    p = _smooth(np.asarray(pos, dtype=float), smooth_window)
    if len(p) < 5:
        return None, None
    j = np.diff(p, n=3, axis=0) / dt**3
    j2 = np.sum(j * j, axis=1)
    rms = float(math.sqrt(j2.mean()))
    v = np.linalg.norm(np.diff(p, axis=0), axis=1) / dt
    v_peak = float(v.max())
    duration = (len(p) - 1) * dt
    integral = float(j2.sum() * dt)
    if v_peak < 1e-9 or integral <= 1e-18 * max(1.0, v_peak**2):
        return rms, None
    return rms, float(math.log(duration**3 / v_peak**2 * integral))


def speed_curvature_fit(
    pos: np.ndarray,
    dt: float,
    smooth_window: int = 5,
    min_speed_frac: float = 0.05,
    min_samples: int = 10,
) -> tuple[float | None, float | None]:
    """Fit ``log v = log k + beta log kappa``; returns (beta, R^2) (two-thirds law: -1/3).

    Samples slower than ``min_speed_frac`` of the peak speed (or 1 mm/s) and those with
    vanishing curvature are excluded; None when too few samples remain.
    """
    p = _smooth(np.asarray(pos, dtype=float), smooth_window)
    if len(p) < min_samples + 2:
        return None, None
    v = np.gradient(p, dt, axis=0)
    a = np.gradient(v, dt, axis=0)
    speed = np.linalg.norm(v, axis=1)
    cross = np.linalg.norm(np.cross(v, a), axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        kappa = cross / speed**3
    keep = (speed > max(min_speed_frac * speed.max(), 1e-3)) & np.isfinite(kappa) & (kappa > 1e-6)
    keep[:2] = keep[-2:] = False  # one-sided differences at the ends
    if keep.sum() < min_samples:
        return None, None
    x, y = np.log(kappa[keep]), np.log(speed[keep])
    if np.ptp(x) < 1e-9:
        return None, None
    beta, intercept = np.polyfit(x, y, 1)
    resid = y - (beta * x + intercept)
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - float(np.sum(resid**2)) / ss_tot if ss_tot > 0 else None
    return float(beta), r2


def path_length(pos: np.ndarray) -> float:
    p = np.asarray(pos, dtype=float)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def trial_metrics(
    pos: np.ndarray, dt: float, insertion_forces: Sequence[float] | None, duration_s: float
) -> dict[str, float | None]:
    """All METRICS keys for one trial.

    ``pos`` (T, 3) executed end-effector positions at the controller rate (step ``dt``);
    ``insertion_forces`` the wrist force magnitudes (N) sampled during the insertion window
    (None or empty when the trial never got there).
    """
    pos = np.asarray(pos, dtype=float).reshape(-1, 3)
    jr, ldlj = jerk_metrics(pos, dt)
    beta, r2 = speed_curvature_fit(pos, dt)
    f = np.asarray(insertion_forces if insertion_forces is not None else [], dtype=float)
    out = {
        "executed_jerk_rms": jr,
        "log_dimensionless_jerk": ldlj,
        "sc_exponent": beta,
        "sc_r2": r2,
        "peak_contact_force": float(f.max()) if f.size else None,
        "mean_contact_force": float(f.mean()) if f.size else None,
        "duration_s": float(duration_s),
        "path_length": path_length(pos),
    }
    assert tuple(out) == tuple(METRICS)
    return out
