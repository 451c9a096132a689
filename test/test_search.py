"""The beams' evolution strategy and the landscape fit, on analytic score functions."""
import json

import numpy as np
import pytest

from mcloc_ros.geometry import (apply_pivot_residuals, apply_residuals, invert_pose, look_at, pose_errors,
                                pose_residuals)
from mcloc_ros.search import ESBeam
from mcloc_ros.uncertainty import image_motion_information, image_noise_covariance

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


def test_pivot_step_keeps_the_pivot_in_the_image_centre():
    pivot = TRUTH[:3, 3] + 3.0 * TRUTH[:3, 2]
    r = np.array([[0.4, -0.3, 0.1, 0, 0, 0], [0.0, 0.5, 0.0, 0, 0, 0]])
    for T in apply_pivot_residuals(TRUTH, r, 3.0):
        xc = invert_pose(T) @ np.r_[pivot, 1.0]
        np.testing.assert_allclose(xc[:2] / xc[2], 0.0, atol=1e-9)
    # the centre moves by the residual; the rotation part is applied after the turn
    moved = apply_pivot_residuals(TRUTH, r, 3.0)
    np.testing.assert_allclose(moved[:, :3, 3], TRUTH[:3, 3] + r[:, :3])
    turned = apply_pivot_residuals(TRUTH, np.array([0, 0, 0, 0, 0, 0.2]), 3.0)
    np.testing.assert_allclose(turned, apply_residuals(TRUTH, np.array([0, 0, 0, 0, 0, 0.2])), atol=1e-12)


def test_pattern_moves_repeat_the_last_improving_step():
    H = np.eye(6) * 10.0
    far = apply_residuals(TRUTH, np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
    beam = ESBeam(far, SCALE, np.eye(6), 0.3, 12, np.random.default_rng(2))
    beam.move_to(far, float(_bowl(far[None], H)[0]))
    c = beam.ask()
    beam.tell(c, _bowl(c, H))
    last = pose_residuals(beam.best_pose[None], far[None])[0]
    c = beam.ask()
    steps = pose_residuals(c[-3:], beam.best_pose[None])
    for k, m in enumerate((1.0, 2.0, 4.0)):
        np.testing.assert_allclose(steps[k], m * last, atol=1e-6)


def test_spread_px_follows_rotation_and_depth():
    beam = ESBeam(TRUTH, np.array([0.1, 0.1, 0.1, 0.01, 0.01, 0.01]), np.eye(6), 1.0, 8, np.random.default_rng(0))
    # 0.01 rad at f = 300 px: 3 px; 0.1 m at 5 m: 0.02 rad, 6 px.
    assert beam.spread_px(300.0, 5.0) == pytest.approx(3.0 + 6.0)
    beam.widen(2.0)
    assert beam.spread_px(300.0, 5.0) == pytest.approx(18.0)


def _project(world_from_cam, K, X):
    Xc = (X - world_from_cam[:3, 3]) @ world_from_cam[:3, :3]
    return np.stack([K[0, 0] * Xc[:, 0] / Xc[:, 2] + K[0, 2], K[1, 1] * Xc[:, 1] / Xc[:, 2] + K[1, 2]], 1)


def test_image_motion_information_predicts_the_pixel_motion_of_a_pose_offset():
    # A tilted plane 2-4 m in front of the camera; depth rendered analytically.
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    h, w = 120, 160
    v, u = np.mgrid[0:h, 0:w].astype(float)
    z = 2.0 + 2.0 * u / w
    mask = np.ones((h, w), bool)
    mask[:, :40] = False  # a hole: a quarter of the image shows nothing
    z[~mask] = 0
    M, coverage = image_motion_information(TRUTH, z, mask, K, stride=2)
    assert coverage == pytest.approx(0.75)
    vs, us = np.nonzero(mask[::2, ::2])
    us, vs = us * 2.0, vs * 2.0
    zz = z[::2, ::2][mask[::2, ::2]]
    Xc = np.stack([(us - K[0, 2]) / K[0, 0] * zz, (vs - K[1, 2]) / K[1, 1] * zz, zz], 1)
    X = Xc @ TRUTH[:3, :3].T + TRUTH[:3, 3]
    rng = np.random.default_rng(5)
    for _ in range(5):
        r = rng.normal(size=6) * np.array([0.01, 0.01, 0.01, 0.002, 0.002, 0.002])
        moved = _project(apply_residuals(TRUTH, r), K, X) - _project(TRUTH, K, X)
        rms_all = np.sqrt(np.sum(moved ** 2) / (mask[::2, ::2].size))  # holes move nothing
        assert np.sqrt(r @ M @ r) == pytest.approx(rms_all, rel=0.02)
    # sigma px of image noise -> covariance whose principal directions each move the image by sigma
    cov = image_noise_covariance(M, 1.5, np.eye(6))
    ev, V = np.linalg.eigh(cov)
    for k in range(6):
        r = V[:, k] * np.sqrt(ev[k])
        assert np.sqrt(r @ M @ r) == pytest.approx(1.5, rel=1e-6)


def test_image_noise_covariance_caps_what_the_view_does_not_constrain():
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    M, coverage = image_motion_information(TRUTH, np.zeros((120, 160)), np.zeros((120, 160), bool), K)
    assert coverage == 0.0 and np.all(M == 0)
    cap = np.diag(SCALE ** 2)
    np.testing.assert_allclose(image_noise_covariance(M, 1.0, cap), cap, atol=1e-12)


def test_prior_gate_keeps_the_poses_the_start_uncertainty_allows():
    from mcloc_ros.verdict import inside_gate

    T0 = np.eye(4)
    cov = np.diag([0.5 ** 2, 0.5 ** 2, 0.1 ** 2] + [np.deg2rad(15.0) ** 2] * 3)
    inv = np.linalg.inv(cov)
    r = np.array([[0.3, 0.0, 0.0, 0.0, 0.0, 0.0],             # 0.6 sigma: inside
                  [0.0, 0.0, 0.5, 0.0, 0.0, 0.0],             # 5 sigma vertically: d2 25 > 22.46
                  [0.0, 0.0, 0.0, 0.0, np.deg2rad(60.0), 0.0],  # 4 sigma in rotation: d2 16: inside
                  [0.0, 0.0, 0.0, 0.0, np.deg2rad(75.0), 0.0]])  # 5 sigma: outside
    poses = apply_residuals(T0, r)
    np.testing.assert_array_equal(inside_gate(poses, T0, inv, 22.46), [True, False, True, False])
    assert inside_gate(poses, T0, inv, 0.0).all()  # 0: no gate


def test_image_shaped_noise_moves_the_image_equally_in_every_direction():
    # A deep view: forward (z) and sideways + turn barely move the image, the turns much.
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    z = np.full((120, 160), 8.0)
    M, _ = image_motion_information(TRUTH, z, np.ones((120, 160), bool), K, stride=4)
    beam = ESBeam(TRUTH, SCALE, np.eye(6), 1.0, 12, np.random.default_rng(0))
    beam.shape_to_image(M)
    # in search units (residual / SCALE) the image moves by y^T Ms y; a step of one noise std
    # along each principal direction of Ms moves it by the same amount
    Ms = M * np.outer(SCALE, SCALE)
    ev, V = np.linalg.eigh(Ms)
    Cinv = np.linalg.inv(beam.C)
    motion = np.array([np.sqrt(ev[k] / (V[:, k] @ Cinv @ V[:, k])) for k in range(6)])
    # (within the 100:1 bound on the variances that the view leaves almost unconstrained)
    kept = ev >= 1e-2 * ev.max()
    np.testing.assert_allclose(motion[kept], motion.max(), rtol=1e-6)
    assert kept.sum() == 3 and np.all(motion[~kept] < motion.max())  # at 8 m only the turns are stiff
    assert np.mean(np.diag(beam.C)) == pytest.approx(1.0)
    # the cap bounds each principal std in search units; sigma and the directions stay
    beam.sigma = 2.0
    beam.cap_noise(1.5)
    ev2 = np.linalg.eigvalsh(beam.sigma ** 2 * beam.C)
    assert beam.sigma == 2.0 and ev2.max() <= 1.5 ** 2 * (1 + 1e-9)


def test_judge_calls_two_minima_within_the_score_ripple_ambiguous():
    from mcloc_ros.geometry import Camera
    from mcloc_ros.presets import get_preset
    from mcloc_ros.refiner import JudgeInputs, judge

    conf = get_preset("standalone")
    cam = Camera(270.0, 270.0, 159.5, 119.5, 320, 240)
    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]])
    M, coverage = image_motion_information(TRUTH, np.full((240, 320), 3.0), np.ones((240, 320), bool), K)
    far = apply_residuals(TRUTH, np.array([0.4, 0.0, 0.0, 0.0, 0.0, np.deg2rad(20.0)]))
    beams = [ESBeam(T, SCALE, np.eye(6), 0.01, 12, np.random.default_rng(0)) for T in (TRUTH, far)]
    last = np.full((2, 12), 1.0 + 1e-4)  # the winner's candidates barely worse: a tiny noise tolerance
    rel = conf.ambiguity_rel_score
    for gap, ambiguous in ((0.75 * rel, True), (2.5 * rel, False)):  # the other minimum just within / well beyond
        beams[0].best_score, beams[1].best_score = 1.0, 1.0 + gap
        inp = JudgeInputs(poses=np.stack([b.best_pose for b in beams]), scores=np.array([b.best_score for b in beams]),
                          winner_spread_px=beams[0].spread_px(cam.fx, 3.0), winner_last_median=float(np.median(last[0])),
                          scale=SCALE, focal_px=cam.fx, depth_m=3.0, info=M, coverage=coverage, prior_d2=0.0)
        j = judge(conf, inp)
        assert j["diagnostics"]["score_tolerance"] == pytest.approx(conf.ambiguity_rel_score)
        assert ("found a minimum as good" in j["reason"]) is ambiguous, j["reason"]
        assert j["converged"] is (not ambiguous)


def test_an_as_good_minimum_close_to_the_winner_joins_the_covariance_when_asked():
    """join_minima_within_m / _deg: another beam's as-good minimum that close to the winner
    joins the covariance's spread (which then reaches it) instead of making the result
    ambiguous; a farther one, or one outside either bound, stays an ambiguity; a near beam
    worse than the tolerance changes nothing; 0 (the default, and the standalone preset's) never
    joins."""
    from mcloc_ros.geometry import Camera
    from mcloc_ros.presets import ConfError, get_preset
    from mcloc_ros.verdict import CHI2_6DOF_99, JudgeInputs, judge

    base = get_preset("standalone")
    assert base.join_minima_within_m == 0.0 and base.join_minima_within_deg == 0.0
    on = base.replace_flat({"join_minima_within_m": 0.1, "join_minima_within_deg": 5.0})
    cam = Camera(270.0, 270.0, 159.5, 119.5, 320, 240)
    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]])
    M, coverage = image_motion_information(TRUTH, np.full((240, 320), 3.0), np.ones((240, 320), bool), K)
    rel = base.ambiguity_rel_score

    def verdict(conf, offset, gap):
        other = apply_residuals(TRUTH, np.asarray(offset, dtype=float))
        inp = JudgeInputs(poses=np.stack([TRUTH, other]), scores=np.array([1.0, 1.0 + gap]), winner_spread_px=0.1,
                          winner_last_median=1.0 + 1e-4, scale=SCALE, focal_px=cam.fx, depth_m=3.0, info=M,
                          coverage=coverage, prior_d2=0.0)
        return judge(conf, inp), pose_residuals(other, TRUTH)

    near = [0.04, -0.02, 0.0, 0.0, 0.0, np.deg2rad(2.0)]  # 4.5 cm / 2 deg: outside the winner's 99 % ellipsoid
    off, r = verdict(base, near, 0.5 * rel)
    assert not off["converged"] and "found a minimum as good 0.045 m" in off["reason"], off["reason"]
    assert r @ np.linalg.solve(off["cov"], r) > CHI2_6DOF_99
    joined, _ = verdict(on, near, 0.5 * rel)
    assert joined["converged"], joined["reason"]
    assert joined["quality"] == 1.0 and joined["diagnostics"]["beams"][0]["joined_near"]
    assert r @ np.linalg.solve(joined["cov"], r) < CHI2_6DOF_99  # the covariance reaches the other minimum
    assert np.linalg.eigvalsh(joined["cov"] - off["cov"]).min() > -1e-12
    # Outside either bound: still ambiguous.
    for far in ([0.0, 0.12, 0.0, 0.0, 0.0, 0.0], [0.0, 0.02, 0.0, 0.0, 0.0, np.deg2rad(6.0)]):
        j, _ = verdict(on, far, 0.5 * rel)
        assert not j["converged"] and "found a minimum as good" in j["reason"], far
        assert not j["diagnostics"]["beams"][0]["joined_near"]
    # Near but clearly worse: not an ambiguity, and not joined either (the covariance is the same).
    worse_on, _ = verdict(on, near, 2.5 * rel)
    worse_off, _ = verdict(base, near, 2.5 * rel)
    assert worse_on["converged"] and not worse_on["diagnostics"]["beams"][0]["joined_near"]
    np.testing.assert_array_equal(worse_on["cov"], worse_off["cov"])
    # The diagnostics go into results files as they are: plain JSON types (a numpy bool there
    # once made every results file of such a frame unwritable).
    for v in (joined, worse_on, off):
        json.dumps(v["diagnostics"])
    with pytest.raises(ConfError, match="join_minima_within_deg"):
        base.replace_flat({"join_minima_within_deg": -1.0})
