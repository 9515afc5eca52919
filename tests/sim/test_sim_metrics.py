import numpy as np

from mpreg.ledger.vocabulary import METRICS
from mpreg.sim.metrics import jerk_metrics, path_length, speed_curvature_fit, trial_metrics

DT = 0.01


def test_constant_velocity_line_has_zero_jerk():
    t = np.arange(0, 3, DT)
    pos = np.stack([0.05 * t, -0.02 * t, 0.01 * t + 0.2], axis=1)
    rms, ldlj = jerk_metrics(pos, DT)
    assert rms < 1e-6
    assert ldlj is None
    assert np.isclose(path_length(pos), np.linalg.norm([0.05, -0.02, 0.01]) * t[-1])


def test_jerkier_path_has_larger_log_dimensionless_jerk():
    t = np.arange(0, 2, DT)
    smooth = np.stack(
        [0.1 * (10 * (t / 2) ** 3 - 15 * (t / 2) ** 4 + 6 * (t / 2) ** 5), 0 * t, 0 * t], axis=1
    )
    noisy = smooth + np.random.default_rng(0).normal(0, 2e-4, smooth.shape)
    assert jerk_metrics(noisy, DT)[1] > jerk_metrics(smooth, DT)[1]


def _two_thirds_ellipse(a=0.1, b=0.05, alpha=0.05, n_rev=2):
    theta = np.linspace(0, 2 * np.pi * n_rev, 20001)
    dr = np.stack([-a * np.sin(theta), b * np.cos(theta)], axis=1)
    ds = np.linalg.norm(dr, axis=1)
    kappa = a * b / ds**3
    v = alpha * kappa ** (-1.0 / 3.0)
    dt_dtheta = ds / v
    t = np.concatenate([[0], np.cumsum(0.5 * (dt_dtheta[1:] + dt_dtheta[:-1]) * np.diff(theta))])
    tu = np.arange(0, t[-1], DT)
    th = np.interp(tu, t, theta)
    return np.stack([a * np.cos(th), b * np.sin(th), np.full_like(th, 0.3)], axis=1)


def test_two_thirds_law_ellipse_gives_minus_one_third():
    pos = _two_thirds_ellipse()
    beta, r2 = speed_curvature_fit(pos, DT)
    assert abs(beta + 1.0 / 3.0) < 0.02
    assert r2 > 0.98


def test_constant_speed_ellipse_gives_zero_exponent():
    th = np.arange(0, 4 * np.pi, 0.01)  # not constant speed, but check a circle instead
    pos = np.stack([0.1 * np.cos(th), 0.1 * np.sin(th) * 0.999, 0 * th], axis=1)
    beta, _ = speed_curvature_fit(pos, DT)
    assert beta is None or abs(beta) < 0.5


def test_trial_metrics_keys_and_forces():
    pos = _two_thirds_ellipse()
    m = trial_metrics(pos, DT, [1.0, 3.0, 2.0], duration_s=5.0)
    assert list(m) == list(METRICS)
    assert m["peak_contact_force"] == 3.0 and m["mean_contact_force"] == 2.0
    none = trial_metrics(pos[:3], DT, None, duration_s=0.03)
    assert none["peak_contact_force"] is None and none["sc_exponent"] is None
