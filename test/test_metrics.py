"""Metrics of mcloc bench: calibration of Gaussian errors drawn from known covariances, the
reported sigma, flag statistics, 'farther than the start' and the per-set summary."""
from __future__ import annotations

import numpy as np
import pytest

from mcloc_ros.geometry import look_at, pose_errors, rotvec_to_matrix
from mcloc_ros.metrics import (CHI2_3DOF_95, CHI2_6DOF_95, calibration, farther_than_start, flag_stats,
                               reported_sigma, summarize_set)
from mcloc_ros.queries import pose_to_json


def _truths(n: int, rng) -> np.ndarray:
    eyes = rng.uniform(-3, 3, (n, 3))
    return look_at(eyes, eyes + rng.normal(size=(n, 3)) + [2, 0, 0], "z")


def _apply(gt: np.ndarray, res: np.ndarray) -> np.ndarray:
    """Estimates whose residual about the truth (pose_residuals(gt, est)) is ``res`` (N, 6)."""
    est = gt.copy()
    est[:, :3, 3] = gt[:, :3, 3] - res[:, :3]
    est[:, :3, :3] = np.swapaxes(rotvec_to_matrix(res[:, 3:]), 1, 2) @ gt[:, :3, :3]
    return est


def _random_cov(rng) -> np.ndarray:
    A = rng.normal(size=(6, 6))
    S = A @ A.T + 0.5 * np.eye(6)
    d = np.array([0.05, 0.05, 0.02, 0.01, 0.01, 0.02])  # metres, radians
    return S * np.outer(d, d)


def test_calibration_of_gaussian_errors():
    rng = np.random.default_rng(0)
    n = 4000
    gt = _truths(n, rng)
    cov = _random_cov(rng)
    res = rng.multivariate_normal(np.zeros(6), cov, n)
    est = _apply(gt, res)
    covs = np.repeat(cov[None], n, 0)
    c = calibration(est, gt, covs)
    assert c["n"] == n
    assert c["inside_95_6dof"] == pytest.approx(0.95, abs=0.015)
    assert c["inside_95_3dof"] == pytest.approx(0.95, abs=0.015)
    assert c["median_mahalanobis_sq_6dof"] == pytest.approx(5.348, rel=0.06)  # chi2(6) median
    over = calibration(est, gt, covs / 4)  # reported std half the true one: over-confident
    assert over["inside_95_6dof"] < 0.5 and over["inside_95_3dof"] < 0.6
    under = calibration(est, gt, covs * 4)
    assert under["inside_95_6dof"] > 0.99
    assert CHI2_6DOF_95 == pytest.approx(12.5916, abs=1e-4) and CHI2_3DOF_95 == pytest.approx(7.8147, abs=1e-4)
    empty = calibration(np.zeros((0, 4, 4)), np.zeros((0, 4, 4)), np.zeros((0, 6, 6)))
    assert empty["n"] == 0 and np.isnan(empty["inside_95_6dof"])


def test_reported_sigma_along_the_error_and_largest():
    rng = np.random.default_rng(1)
    gt = _truths(3, rng)
    cov = np.diag([0.03**2, 0.01**2, 0.01**2, np.deg2rad(2.0) ** 2, np.deg2rad(0.5) ** 2, np.deg2rad(0.5) ** 2])
    res = np.array([[0.05, 0, 0, 0, np.deg2rad(1.0), 0],     # along the wide x, rotation about narrow y
                    [0, 0.02, 0, np.deg2rad(3.0), 0, 0],     # along narrow y, rotation about wide x
                    [0, 0, 0, 0, 0, 0]])                      # no error: mean variance
    est = _apply(gt, res)
    s = reported_sigma(est, gt, np.repeat(cov[None], 3, 0))
    t, r = pose_errors(est, gt)
    assert np.allclose(s["trans_err_m"], t) and np.allclose(s["rot_err_deg"], r, atol=1e-6)
    assert s["trans_sigma_along_m"][:2] == pytest.approx([0.03, 0.01])
    assert s["rot_sigma_along_deg"][:2] == pytest.approx([0.5, 2.0])
    assert s["trans_sigma_max_m"] == pytest.approx([0.03] * 3) and s["rot_sigma_max_deg"] == pytest.approx([2.0] * 3)
    assert s["trans_sigma_along_m"][2] == pytest.approx(np.sqrt((0.03**2 + 2 * 0.01**2) / 3))


def test_flags_and_farther():
    t = np.array([0.01, 0.2, 0.03, 0.5, 0.02])
    r = np.array([0.5, 1.0, 7.0, 20.0, 0.3])
    conv = np.array([True, True, False, False, False])
    f = flag_stats(t, r, conv)
    assert f == {"n": 5, "n_not_converged": 3, "n_failures": 3, "failures_flagged": 2, "failures_published": 1,
                 "good_flagged": 1, "failure_def": [0.1, 5.0]}
    t0 = np.array([0.1, 0.1, 0.1, 0.1, 0.1])
    r0 = np.array([5.0, 0.5, 5.0, 5.0, 5.0])
    far = farther_than_start(t0, r0, t, r, conv)
    assert far == {"n_converged": 2, "farther_trans": 1, "farther_rot": 1, "farther_either": 1}


def test_summarize_set_from_result_json():
    rng = np.random.default_rng(2)
    n = 6
    gt = _truths(n, rng)
    cov = np.diag([0.02**2] * 3 + [np.deg2rad(1.0) ** 2] * 3)
    res = np.zeros((n, 6))
    res[:, 0] = [0.01, 0.02, 0.04, 0.08, 0.35, 0.005]
    est = _apply(gt, res)
    init = _apply(gt, np.tile([0.3, 0, 0, 0, 0, np.deg2rad(10.0)], (n, 1)))
    conv = [True, True, True, False, True, True]
    results = [{"refined": pose_to_json(e), "covariance": cov.ravel().tolist(), "converged": c, "seconds": 2.0 + i,
                "quality": 0.5, "score": 0.1} for i, (e, c) in enumerate(zip(est, conv))]  # extra keys tolerated
    s = summarize_set(init, results, gt)
    assert s["n"] == n and s["before"]["median_trans_m"] == pytest.approx(0.3)
    assert s["median_trans_m"] == pytest.approx(np.median(res[:, 0]))
    assert s["recall"]["0.05m_5deg"] == pytest.approx(4 / 6) and s["recall"]["0.1m_5deg"] == pytest.approx(5 / 6)
    assert list(s["recall"])[2:] == ["0.25m_2deg", "0.5m_5deg", "5m_10deg"]
    # Published: 5 results; inside the 3-dof 95 % ellipsoid (radius 2.80 sigma = 5.6 cm): 0.01, 0.02, 0.04, 0.005.
    assert s["calibration_published"]["n"] == 5
    assert s["calibration_published"]["inside_95_3dof"] == pytest.approx(4 / 5)
    assert s["flags"]["n_failures"] == 1 and s["flags"]["failures_flagged"] == 0
    assert s["farther"] == {"n_converged": 5, "farther_trans": 1, "farther_rot": 0, "farther_either": 1}
    assert s["seconds_per_query"]["median"] == pytest.approx(4.5)
    assert s["per_result"]["trans_sigma_along_m"] == pytest.approx([0.02] * n)
    with pytest.raises(ValueError, match="as many results"):
        summarize_set(init[:2], results, gt)
