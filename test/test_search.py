"""The beams' evolution strategy and the landscape fit, on analytic score functions."""
import numpy as np
import pytest

from mcloc_ros.geometry import apply_residuals, look_at, pose_errors, pose_residuals
from mcloc_ros.search import ESBeam
from mcloc_ros.uncertainty import fit_quadratic, landscape_covariance

TRUTH = look_at(np.array([1.0, 2.0, 1.5]), np.array([4.0, 1.0, 1.2]))
SCALE = np.array([0.3, 0.3, 0.05, np.deg2rad(8.0), np.deg2rad(8.0), np.deg2rad(8.0)])


def _bowl(poses: np.ndarray, H: np.ndarray) -> np.ndarray:
    r = pose_residuals(poses, TRUTH[None])
    return 0.5 * np.einsum("ni,ij,nj->n", r, H, r)


def test_beam_climbs_down_an_anisotropic_bowl_and_its_noise_shrinks():
    # Sideways translation and yaw nearly cancel in the image: a long, tilted valley.
    H = np.diag([40.0, 40.0, 400.0, 60.0, 60.0, 600.0])
    H[0, 5] = H[5, 0] = 45.0
    start = apply_residuals(TRUTH, np.array([0.25, -0.2, 0.03, 0.05, -0.08, 0.1]))
    rng = np.random.default_rng(0)
    beam = ESBeam(start, SCALE, np.eye(6), 1.0, 12, rng, damping=0.5)
    beam.move_to(start, float(_bowl(start[None], H)[0]))
    sigma0 = beam.sigma
    for _ in range(60):
        c = beam.ask()
        beam.tell(c, _bowl(c, H))
    t, r = pose_errors(beam.best_pose, TRUTH)
    assert t < 0.01 and r < 0.2, (t, r)
    assert beam.sigma < 0.1 * sigma0
    # elitism: the beam's best score is the score of its best pose
    assert beam.best_score == pytest.approx(float(_bowl(beam.best_pose[None], H)[0]))


def test_too_wide_noise_shrinks_and_too_narrow_noise_grows():
    H = np.eye(6) * 50.0
    rng = np.random.default_rng(1)
    near = apply_residuals(TRUTH, np.full(6, 1e-4))
    wide = ESBeam(near, SCALE, np.eye(6), 2.0, 12, rng)
    wide.move_to(near, float(_bowl(near[None], H)[0]))
    for _ in range(10):
        c = wide.ask()
        wide.tell(c, _bowl(c, H))
    assert wide.sigma < 2.0 * 0.5
    far = apply_residuals(TRUTH, np.array([2.0, 2.0, 0.2, 0.5, 0.5, 0.5]))
    narrow = ESBeam(far, SCALE, np.eye(6), 0.02, 12, rng)
    narrow.move_to(far, float(_bowl(far[None], H)[0]))
    for _ in range(10):
        c = narrow.ask()
        narrow.tell(c, _bowl(c, H))
    assert narrow.sigma > 0.02 * 2.0


def test_tell_needs_the_last_ask():
    beam = ESBeam(TRUTH, SCALE, np.eye(6), 1.0, 8, np.random.default_rng(0))
    with pytest.raises(RuntimeError, match="last ask"):
        beam.tell(np.broadcast_to(TRUTH, (8, 4, 4)), np.zeros(8))
    with pytest.raises(ValueError, match="at least 2"):
        beam.set_population(1)


def test_spread_px_follows_rotation_and_depth():
    beam = ESBeam(TRUTH, np.array([0.1, 0.1, 0.1, 0.01, 0.01, 0.01]), np.eye(6), 1.0, 8, np.random.default_rng(0))
    # 0.01 rad at f = 300 px: 3 px; 0.1 m at 5 m: 0.02 rad, 6 px.
    assert beam.spread_px(300.0, 5.0) == pytest.approx(3.0 + 6.0)
    beam.widen(2.0)
    assert beam.spread_px(300.0, 5.0) == pytest.approx(18.0)


def test_quadratic_fit_recovers_curvature_and_minimum():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    H = A @ A.T + 6 * np.eye(6)
    H = H / np.outer(SCALE, SCALE) * 1e-3  # score units per m^2 / rad^2
    r_min = 0.1 * SCALE * rng.normal(size=6)
    r = SCALE * rng.normal(size=(300, 6))
    d = r - r_min
    s = 0.7 + 0.5 * np.einsum("ni,ij,nj->n", d, H, d) + rng.normal(0, 1e-5, 300)
    fit = fit_quadratic(r, s, SCALE)
    assert fit.pd
    np.testing.assert_allclose(fit.H, H, rtol=0.05, atol=1e-3 * np.abs(H).max())
    np.testing.assert_allclose(fit.r_min, r_min, atol=0.02 * SCALE.max())
    assert fit.sigma_res < 3e-5
    cov = landscape_covariance(fit, 2.0, np.diag(SCALE ** 2) * 100)
    np.testing.assert_allclose(cov, 2.0 * fit.sigma_res * np.linalg.inv(fit.H), rtol=1e-6)
    assert fit_quadratic(r[:20], s[:20], SCALE) is None


def test_landscape_covariance_caps_flat_directions():
    r = SCALE * np.random.default_rng(4).normal(size=(200, 6))
    s = 1.0 + 0.5 * 100.0 * (r[:, 0] / SCALE[0]) ** 2 - 0.5 * (r[:, 1] / SCALE[1]) ** 2  # curves down in y
    fit = fit_quadratic(r, s, SCALE)
    assert not fit.pd
    cap = np.diag(SCALE ** 2)
    cov = landscape_covariance(fit, 1.0, cap)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    assert cov[1, 1] == pytest.approx(cap[1, 1], rel=0.05)
