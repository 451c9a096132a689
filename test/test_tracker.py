"""Tracker: pose math of the odometry prior, covariance handling, input validation, and the
state machine over the real refiner on a rendered synthetic scene."""
import math
import threading

import numpy as np
import pytest

from mcloc_ros.geometry import (camera_motion, interpolate_pose, invert_pose, make_pose, pose_errors, pose_residuals,
                                rotvec_to_matrix, slerp)
from mcloc_ros.tracker import (InputError, Tracker, TrackerConf, TrackerState, build_refiner_confs, frame_seed,
                               validate_covariance, validate_pose)
from mcloc_ros.uncertainty import base_to_cam, cam_to_base, floor_covariance, position_heading_std

# Camera mounted on a robot base (x forward, y left, z up), looking forward: optical z = base x,
# optical x = -base y, optical y = -base z.
R_BASE_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _rz(deg):
    return rotvec_to_matrix(np.array([0.0, 0.0, math.radians(deg)]))


def test_frame_seed_is_deterministic_and_varies():
    assert frame_seed(0, 1_000) == frame_seed(0, 1_000)
    seeds = {frame_seed(0, s) for s in range(0, 10_000_000_000, 200_000_000)}
    assert len(seeds) == 50
    assert frame_seed(1, 1_000) != frame_seed(0, 1_000)


def test_slerp_and_interpolation():
    s = math.sqrt(0.5)
    q = slerp(np.array([0, 0, 0, 1.0]), np.array([0, 0, s, s]), 0.5)  # identity -> 90 deg about z
    assert np.allclose(q, [0, 0, math.sin(math.pi / 8), math.cos(math.pi / 8)])
    T0 = make_pose(np.eye(3), [0.0, 0.0, 0.0])
    T1 = make_pose(_rz(90), [2.0, 4.0, 0.0])
    Tm = interpolate_pose(T0, T1, 0.25)
    assert np.allclose(Tm[:3, 3], [0.5, 1.0, 0.0])
    assert np.allclose(Tm[:3, :3], _rz(22.5))


def test_camera_motion_through_the_extrinsic():
    B = make_pose(R_BASE_CAM, [0.3, 0.0, 1.2])
    O0 = make_pose(np.eye(3), [0.0, 0.0, 0.0])
    O1 = make_pose(np.eye(3), [1.0, 0.0, 0.0])  # robot drives 1 m forward
    M = camera_motion(O0, O1, B)
    assert np.allclose(M, make_pose(np.eye(3), [0.0, 0.0, 1.0]))  # camera moves 1 m along its optical axis
    O2 = make_pose(_rz(90), [0.0, 0.0, 0.0])  # robot turns left in place
    M2 = camera_motion(O0, O2, B)
    # The camera, 0.3 m ahead of the base centre, swings to the left (-x optical) and back (-z).
    assert np.allclose(M2[:3, 3], [-0.3, 0.0, -0.3], atol=1e-12)
    # Its rotation: 90 deg about the optical -y axis (base up = optical -y).
    assert np.allclose(M2[:3, :3], rotvec_to_matrix(np.array([0.0, -math.pi / 2, 0.0])), atol=1e-12)


def test_covariance_through_the_extrinsic_matches_sampling():
    rng = np.random.default_rng(3)
    B = make_pose(R_BASE_CAM, [0.5, 0.2, 1.0])
    W = make_pose(_rz(30), [3.0, -1.0, 1.5])  # world_from_cam
    A = rng.standard_normal((6, 6)) * np.array([0.05] * 3 + [0.01] * 3)
    cov = A @ A.T + np.diag([1e-4] * 3 + [1e-5] * 3)
    L = np.linalg.cholesky(cov)
    d = rng.standard_normal((20000, 6)) @ L.T
    samples = make_pose(rotvec_to_matrix(d[:, 3:]) @ W[:3, :3], W[:3, 3] + d[:, :3])
    Wb, cov_b = cam_to_base(W, cov, B)
    assert np.allclose(Wb, W @ invert_pose(B))
    emp = np.cov(pose_residuals(samples @ invert_pose(B), Wb).T)
    assert np.allclose(cov_b, emp, atol=0.06 * np.abs(cov_b).max())
    Wc, cov_c = base_to_cam(Wb, cov_b, B)
    assert np.allclose(Wc, W) and np.allclose(cov_c, cov, atol=1e-12)


def test_floor_and_validation():
    f_t, f_r = 0.02, math.radians(0.5)
    c = floor_covariance(np.zeros((6, 6)), f_t, f_r)
    assert np.allclose(np.diag(c), [f_t ** 2] * 3 + [f_r ** 2] * 3)
    big = np.diag([1.0] * 3 + [0.1] * 3)
    assert np.allclose(floor_covariance(big, f_t, f_r), big)
    # A rank-deficient covariance becomes SPD and dominates the floor (Loewner order).
    v = np.ones(6)
    c = floor_covariance(np.outer(v, v) * 1e-3, f_t, f_r)
    assert np.linalg.eigvalsh(c - np.diag([f_t ** 2] * 3 + [f_r ** 2] * 3)).min() > -1e-12
    validate_covariance(c)
    with pytest.raises(InputError, match="positive definite"):
        validate_covariance(np.diag([1.0, 1, 1, 1, 1, 0]))
    with pytest.raises(InputError, match="symmetric"):
        validate_covariance(np.eye(6) + np.triu(np.ones((6, 6)), 1))
    with pytest.raises(InputError, match="not finite"):
        validate_covariance(np.full((6, 6), np.nan))
    with pytest.raises(InputError, match="rigid"):
        validate_pose(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(InputError, match="not finite"):
        validate_pose(np.full((4, 4), np.inf))


def test_position_heading_std():
    cov = np.diag([0.01, 0.04, 0.0001, 1e-4, 1e-4, math.radians(2.0) ** 2])
    pos, head = position_heading_std(cov, "z")
    assert math.isclose(pos, math.sqrt(0.0501)) and math.isclose(head, 2.0)


def test_inputs_are_validated_and_counted():
    tr = Tracker(None, TrackerConf())
    with pytest.raises(InputError, match="prior_pose"):
        tr.add_prior(0, np.full((4, 4), np.nan))
    with pytest.raises(InputError, match="covariance"):
        tr.add_prior(0, np.eye(4), np.full((6, 6), np.nan))
    with pytest.raises(InputError, match="odometry"):
        tr.add_odom(0, np.diag([1.0, 1.0, 3.0, 1.0]))
    assert tr.stats.rejected_inputs["prior_pose"] == 2 and tr.stats.rejected_inputs["odom"] == 1
    # A valid prior with a singular PSD covariance is kept with a floored covariance.
    tr.add_prior(5, np.eye(4), np.diag([1.0, 1.0, 0.0, 0.0, 0.0, 0.01]))


def test_odometry_lookup_interpolates_and_holds():
    tr = Tracker(None, TrackerConf(odom_tolerance_s=0.1))
    tr.add_odom(2_000_000_000, make_pose(_rz(90), [2.0, 0.0, 0.0]))
    tr.add_odom(1_000_000_000, make_pose(np.eye(3), [0.0, 0.0, 0.0]))  # out of order on purpose
    T = tr.odom_at(1_500_000_000)
    assert np.allclose(T, make_pose(_rz(45), [1.0, 0.0, 0.0]))
    assert np.allclose(tr.odom_at(2_050_000_000), make_pose(_rz(90), [2.0, 0.0, 0.0]))
    assert tr.odom_at(2_200_000_000) is None
    assert tr.odom_at(800_000_000) is None


def test_build_refiner_confs_roles():
    confs = build_refiner_confs("tracking", "standalone", {"tracking.stages.0.steps": 3, "standalone.beams": 1})
    assert confs["tracking"].stages[0].steps == 3 and confs["standalone"].beams == 1
    # The beams that a frame without odometry runs while the tracking role is align: always the
    # tracking preset, with their own keys.
    confs = build_refiner_confs("align", "standalone", {"tracking_beams.beams": 1})
    assert confs["tracking"].optimizer == "align" and confs["tracking_beams"].beams == 1
    from mcloc_ros.presets import ConfError, get_preset

    assert confs["tracking_beams"].stages == get_preset("tracking").stages

    with pytest.raises(ConfError, match="nope"):
        build_refiner_confs(overrides={"nope.beams": 1})
    with pytest.raises(ConfError, match="bogus"):
        build_refiner_confs(overrides={"tracking.bogus": 1})


# ----------------------------------------------------------------------------- with the real refiner
# Fewer candidates and beams and the last stages at 120 px; the step budgets stay the presets'
# own (a stage ends early once its search has settled, and only a settled search converges).
FAST = {
    "standalone.beams": 2, "standalone.stages.2.short_side_px": 120,
    "standalone.stages.0.candidates_per_beam": 8, "standalone.stages.1.candidates_per_beam": 8,
    "standalone.stages.2.candidates_per_beam": 8,
    "tracking.beams": 1, "tracking.stages.1.short_side_px": 120, "tracking.stages.2.short_side_px": 120,
    "tracking.stages.0.candidates_per_beam": 8, "tracking.stages.1.candidates_per_beam": 8,
}


def _beams_confs(**more):
    """FAST on the tracking preset's beams for the tracking role (its default, align, has its own
    test: test_align_tracks_only_frames_with_odometry)."""
    return build_refiner_confs("tracking", "standalone", {**FAST, **more})


BEAMS = {"tracking_preset": "tracking"}


@pytest.fixture(scope="module")
def street(street_walk):
    """A rendered street: scene, camera, a short camera path (4 frames 0.2 m apart along the
    optical axis projected on the ground, from seed 0) and its images."""
    walk = street_walk(0, 4)
    return walk.scene, walk.camera, walk.poses, walk.rgb


def test_tracker_states_over_the_real_refiner(street):
    from mcloc_ros.refiner import Localizer

    scene, cam, poses, rgb = street
    loc = Localizer(scene)
    confs = _beams_confs()
    tr = Tracker(loc, TrackerConf(**BEAMS), confs)
    ns = [1_000_000_000 + 200_000_000 * i for i in range(len(poses))]
    try:
        o = tr.process_frame(ns[0], rgb[0], cam)
        assert (o.status, o.reason, tr.state) == ("skipped", "no prior", TrackerState.WAITING)
        # odometry of the camera itself (identity extrinsic), with a drift of 2 cm per frame
        for i, s in enumerate(ns):
            drift = make_pose(np.eye(3), [0.02 * i, 0.0, 0.0])
            tr.add_odom(s, drift @ poses[i])
        prior = make_pose(_rz(3) @ poses[1][:3, :3], poses[1][:3, 3] + [0.3, -0.2, 0.0])
        tr.add_prior(ns[1] + 20_000_000, prior, np.diag([0.1] * 3 + [math.radians(5) ** 2] * 3))
        o1 = tr.process_frame(ns[1], rgb[1], cam)
        assert o1.preset == "standalone" and o1.prior_source == "prior_pose"
        assert o1.published, o1.reason
        assert tr.state == TrackerState.TRACKING
        t1, r1 = pose_errors(o1.world_from_cam, poses[1])
        assert t1 < 0.25 and r1 < 2.5
        o2 = tr.process_frame(ns[2], rgb[2], cam)
        assert (o2.preset, o2.prior_source) == ("tracking", "odometry") and o2.published, o2.reason
        t2, r2 = pose_errors(o2.world_from_cam, poses[2])
        assert t2 < 0.25 and r2 < 2.5
        validate_covariance(o2.covariance)
        # Same seed and inputs -> the same result (determinism by stamp).
        # (the same localizer: two renderers in one thread share pyrender's EGL display)
        again = Tracker(loc, TrackerConf(**BEAMS), confs)
        for i, s in enumerate(ns):
            again.add_odom(s, make_pose(np.eye(3), [0.02 * i, 0.0, 0.0]) @ poses[i])
        again.add_prior(ns[1] + 20_000_000, prior, np.diag([0.1] * 3 + [math.radians(5) ** 2] * 3))
        assert np.allclose(again.process_frame(ns[1], rgb[1], cam).world_from_cam, o1.world_from_cam)
        # Stamps going backwards are skipped with the reason.
        o = tr.process_frame(ns[1], rgb[1], cam)
        assert o.status == "skipped" and "backwards" in o.reason
        assert tr.stats.skipped["stamp went backwards"] == 1
        # A prior that agrees with the track is not used while tracking. A tracking result that
        # cannot converge (max_score below any score; retry_with_prior off) is not published and
        # the track carries on by odometry; the second failure in a row with max_failed_frames 1,
        # or one more than lost_after_s after the last published pose, loses it; then the next
        # frame relocalizes by itself with the standalone preset.
        tr.add_prior(ns[3], poses[3], np.diag([0.25] * 3 + [math.radians(5) ** 2] * 3))
        tr.refiner_confs = _beams_confs(**{"tracking.max_score": 1e-6})
        tr.set_conf(TrackerConf(retry_with_prior=False, max_failed_frames=1, **BEAMS))
        o3 = tr.process_frame(ns[3], rgb[3], cam)
        assert o3.preset == "tracking" and tr.stats.priors_agreeing == 1
        assert o3.status == "failed" and o3.reason.startswith("not converged"), o3.reason
        assert o3.carried and "carried by odometry (1 of max_failed_frames 1)" in o3.reason
        assert tr.state == TrackerState.TRACKING and (tr.stats.carried, tr.stats.failed_in_row) == (1, 1)
        assert o3.world_from_cam is not None  # reported, not published
        assert tr.last_good[0] == ns[2]  # the track is still the last published pose
        o3b = tr.process_frame(ns[3] + 60_000_000, rgb[3], cam)
        assert o3b.preset == "tracking" and o3b.prior_source == "odometry"
        assert o3b.status == "failed" and not o3b.carried and tr.state == TrackerState.LOST, o3b.reason
        assert (tr.stats.carried, tr.stats.failed_in_row) == (1, 2)
        o4 = tr.process_frame(ns[3] + 150_000_000, rgb[3], cam)  # beyond prior_tolerance_s of that prior
        assert o4.preset == "standalone" and o4.prior_source.startswith("auto relocalize")
        assert o4.published, o4.reason
        # With retry_with_prior (the default) the same failure on a frame with its own prior runs
        # the standalone preset around that prior at once: the frame is published, and the failed
        # tracking attempt is not counted as a failed frame.
        tr.set_conf(TrackerConf(**BEAMS))
        failed = tr.stats.failed
        tr.add_prior(ns[3] + 200_000_000, poses[3], np.diag([0.25] * 3 + [math.radians(5) ** 2] * 3))
        o = tr.process_frame(ns[3] + 200_000_000, rgb[3], cam)
        assert o.preset == "standalone" and o.prior_source.startswith("prior_pose (tracking failed: not converged")
        assert o.published, o.reason
        assert tr.stats.tracking_retries == 1 and tr.stats.failed == failed and tr.state == TrackerState.TRACKING
        assert tr.stats.failed_in_row == 0
        # lost_after_s: a failure more than that after the last published pose loses the track.
        tr.set_conf(TrackerConf(retry_with_prior=False, lost_after_s=0.05, **BEAMS))
        o = tr.process_frame(ns[3] + 260_000_000, rgb[3], cam)
        assert o.preset == "tracking" and o.status == "failed" and not o.carried, o.reason
        assert tr.state == TrackerState.LOST
        tr.set_conf(TrackerConf(**BEAMS))
        o = tr.process_frame(ns[3] + 280_000_000, rgb[3], cam)  # lost: the prior at +200 ms, standalone
        assert o.preset == "standalone" and o.published and tr.state == TrackerState.TRACKING, o.reason
        # A prior 3 m off the track, with a covariance that excludes the track, is acted upon.
        far = poses[3].copy()
        far[:3, 3] += [3.0, 0.0, 0.0]
        tr.add_prior(ns[3] + 300_000_000, far, np.diag([0.04] * 3 + [math.radians(2) ** 2] * 3))
        o5 = tr.process_frame(ns[3] + 300_000_000, rgb[3], cam)
        assert o5.preset == "standalone" and o5.prior_source.startswith("prior_pose (disagrees")
        assert tr.stats.priors_disagreeing == 1
        print("seconds per refinement:", [round(o.seconds, 2) for o in (o1, o2, o3, o4, o5)])
        # The refiner's cancel event set (its owner is stopping): the frame is skipped as
        # cancelled; the track and the failure counts stay as they were.
        failed, state, processed = tr.stats.failed, tr.state, tr.stats.processed
        stop = threading.Event()
        stop.set()
        loc.refiner.cancel = stop
        o6 = tr.process_frame(ns[3] + 400_000_000, rgb[3], cam)
        loc.refiner.cancel = None
        assert (o6.status, o6.reason) == ("skipped", "cancelled: refinement cancelled"), o6
        assert (tr.stats.failed, tr.state, tr.stats.processed) == (failed, state, processed)
    finally:
        loc.close()


def test_constant_velocity_without_odometry(street):
    """Without odometry the track moves on at the velocity of its last two good poses (a
    camera stepping 6 cm sideways and turning 1 deg per frame, real refinements); off, or
    after a gap beyond velocity_max_gap_s, it stays where it was. The motion model carries an
    exact constant-velocity walk forward exactly, for a whole or a partial frame interval."""
    from mcloc_ros.refiner import Localizer
    from mcloc_ros.render import Renderer

    scene, cam, walk, _ = street
    # The same motion in the camera's frame each frame: 6 cm along its x axis (sideways), and a
    # turn of 1 deg about its y axis (down: a pan).
    V = make_pose(rotvec_to_matrix(np.array([0.0, math.radians(1.0), 0.0])), [0.06, 0.0, 0.0])
    poses = [walk[0]]
    for _ in range(4):
        poses.append(poses[-1] @ V)
    poses = np.stack(poses)
    with Renderer(scene) as r:
        rgb = r.render(invert_pose(poses), cam).rgb
    ns = [1_000_000_000 + 200_000_000 * i for i in range(len(poses))]
    loc = Localizer(scene)
    try:
        tr = Tracker(loc, TrackerConf(**BEAMS), _beams_confs())
        tr.add_prior(ns[0], poses[0], np.diag([0.01] * 3 + [math.radians(2) ** 2] * 3))
        sources = []
        for i in range(3):
            o = tr.process_frame(ns[i], rgb[i], cam)
            assert o.published, o.reason
            sources.append(o.prior_source)
        assert sources == ["prior_pose", "last_pose", "constant velocity"], sources
        assert tr._propagated_last(ns[2] + 1_500_000_000)[1] == "last_pose"  # beyond velocity_max_gap_s
        tr.set_conf(TrackerConf(constant_velocity=False, **BEAMS))
        assert tr._propagated_last(ns[3])[1] == "last_pose"
        tr.set_conf(TrackerConf(**BEAMS))
        assert tr._propagated_last(ns[3])[1] == "constant velocity"
        # A relocalization may jump: the velocity starts again after it.
        tr.request_relocalization(poses[3], np.diag([0.01] * 3 + [math.radians(2) ** 2] * 3))
        o = tr.process_frame(ns[3], rgb[3], cam)
        assert o.published and o.preset == "standalone", o.reason
        assert tr._propagated_last(ns[4])[1] == "last_pose"
        # The model on the true walk: the next pose, and the pose half an interval on.
        tr._prev_good, tr._last_good = (ns[2], poses[2]), (ns[3], poses[3], np.eye(6))
        pred, how = tr._propagated_last(ns[4])
        assert how == "constant velocity" and np.allclose(pred, poses[4], atol=1e-9)
        half = interpolate_pose(poses[3], poses[4], 0.5)
        t_half, r_half = pose_errors(tr._propagated_last(ns[3] + 100_000_000)[0], half)
        assert t_half < 1e-3 and r_half < 1e-3, (t_half, r_half)
        # A tracking frame's start uncertainty: the tracking preset's default width, plus the last
        # pose's covariance, plus velocity_noise_ratio (odom_noise_ratio by odometry) of the
        # predicted motion's length and turn as std; nothing more where the pose stays put.
        from mcloc_ros.geometry import up_vector
        from mcloc_ros.refiner import search_space

        last_cov = np.diag([1e-4] * 3 + [1e-6] * 3)
        tr._last_good = (ns[3], poses[3], last_cov)
        scale, _ = search_space(tr._conf_for("tracking"), None, up_vector(tr.conf.up_axis))
        still = tr.tracking_start_cov(None, "last_pose")
        assert np.allclose(still, np.diag(scale ** 2) + last_cov)
        u = up_vector(tr.conf.up_axis)
        M = make_pose(V[:3, :3], [0.06, 0.03, 0.0])  # the step, and 3 cm along the camera's y (down)
        d = poses[3][:3, :3] @ M[:3, 3]  # the move in the world frame
        P_up = np.outer(u, u)
        assert abs(d @ u) > 0.02  # a move with a vertical part: both parts are exercised
        for how, ratio in (("constant velocity", 0.5), ("odometry", 0.2)):
            grown = tr.tracking_start_cov(M, how) - still
            expect = np.zeros((6, 6))
            expect[:3, :3] = ratio ** 2 * ((d @ d) * (np.eye(3) - P_up) + (d @ u) ** 2 * P_up)
            expect[3:, 3:] = (ratio * math.radians(1.0)) ** 2 * np.eye(3)
            assert np.allclose(grown, expect)
        # A (nearly) level move widens the search across the ground, hardly along the up axis.
        level = tr.tracking_start_cov(V, "odometry") - still
        assert np.trace(level[:3, :3]) > 1e-4 and abs(u @ level[:3, :3] @ u) < 1e-3 * np.trace(level[:3, :3])
        tr.set_conf(TrackerConf(velocity_noise_ratio=0.0, **BEAMS))
        assert np.allclose(tr.tracking_start_cov(M, "constant velocity"), still)
        assert np.allclose(tr.tracking_start_cov(M, "last_pose"), still)
    finally:
        loc.close()


def test_align_tracks_only_frames_with_odometry(street):
    """With ``tracking_preset: align`` a tracking frame predicted by odometry runs Gauss-Newton;
    one predicted without odometry (last pose, constant velocity: decimetres off on a real bag)
    searches with the tracking preset's beams instead and says so, with the tracking_beams
    role's keys (one beam here, against the preset's two)."""
    from mcloc_ros.refiner import Localizer

    scene, cam, poses, rgb = street
    ns = [1_000_000_000 + 200_000_000 * i for i in range(len(poses))]
    loc = Localizer(scene)
    try:
        # The default tracking preset is align.
        assert TrackerConf().tracking_preset == "align"
        beams = {"tracking_beams.beams": 1, "tracking_beams.stages.1.short_side_px": 120,
                 "tracking_beams.stages.2.short_side_px": 120}
        confs = build_refiner_confs(overrides={**{k: v for k, v in FAST.items() if k.startswith("standalone.")},
                                               **beams})
        tr = Tracker(loc, TrackerConf(), confs)
        tr.add_prior(ns[0], poses[0], np.diag([0.01] * 3 + [math.radians(2) ** 2] * 3))
        first = tr.process_frame(ns[0], rgb[0], cam)
        assert first.published and first.preset == "standalone", first.reason
        o = tr.process_frame(ns[1], rgb[1], cam)  # no odometry: the last pose
        assert o.preset == "tracking" and o.prior_source.startswith("last_pose; the tracking preset's beams")
        assert o.result is not None and "optimizer" not in o.result.diagnostics
        assert len(o.result.particles) == 1  # tracking_beams.beams
        for i in (1, 2):
            tr.add_odom(ns[i], poses[i])
        tr.add_odom(ns[3], poses[3])
        o = tr.process_frame(ns[3], rgb[3], cam)
        assert o.preset == "tracking" and o.prior_source == "odometry", o.prior_source
        assert o.result.diagnostics["optimizer"] == "align"
        assert o.published, o.reason
        t, r = pose_errors(o.world_from_cam, poses[3])
        assert t < 0.05 and r < 0.5, (t, r)
    finally:
        loc.close()


def test_a_long_relocalization_is_brought_forward_by_odometry(street_walk):
    """A relocalization that took a minute: the next frame the worker takes is 3 m further on.
    The track is the relocalized pose moved by the odometry between the two image stamps (2 %
    drift), so the frame tracks with Gauss-Newton from there and lands; nothing in between is
    replayed."""
    from mcloc_ros.refiner import Localizer

    w = street_walk(0, 16)
    ns = [1_000_000_000 + 4_000_000_000 * i for i in range(len(w.poses))]  # 4 s a frame: 60 s in all
    loc = Localizer(w.scene)
    try:
        confs = build_refiner_confs(overrides={k: v for k, v in FAST.items() if k.startswith("standalone.")})
        tr = Tracker(loc, TrackerConf(), confs)
        for i, s in enumerate(ns):
            tr.add_odom(s, make_pose(np.eye(3), [0.02 * 0.2 * i, 0.0, 0.0]) @ w.poses[i])
        tr.add_prior(ns[0], w.poses[0], np.diag([0.01] * 3 + [math.radians(2) ** 2] * 3))
        first = tr.process_frame(ns[0], w.rgb[0], w.camera)
        assert first.published and first.preset == "standalone", first.reason
        o = tr.process_frame(ns[-1], w.rgb[-1], w.camera)
        assert (o.preset, o.prior_source) == ("tracking", "odometry") and o.published, o.reason
        moved = np.linalg.norm(w.poses[-1][:3, 3] - w.poses[0][:3, 3])
        t, r = pose_errors(o.world_from_cam, w.poses[-1])
        print(f"moved {moved:.2f} m in {(ns[-1] - ns[0]) * 1e-9:.0f} s; landed {100 * t:.1f} cm / {r:.2f} deg")
        assert moved > 2.9 and t < 0.05 and r < 1.0, (moved, t, r)
    finally:
        loc.close()


# ----------------------------------------------------------------------------- node logic: frames, 2-D poses, resets
def test_map_from_odom_is_amcls():
    # The robot is at (2, 1) heading 90 deg in map; odometry believes it is at (1, 0) heading 0.
    map_from_base = make_pose(_rz(90), [2.0, 1.0, 0.0])
    odom_from_base = make_pose(np.eye(3), [1.0, 0.0, 0.0])
    from mcloc_ros.geometry import map_from_odom

    M = map_from_odom(map_from_base, odom_from_base)
    # odom's origin lies 1 m behind the robot along its heading: at (2, 0) in map, rotated 90 deg.
    assert np.allclose(M, make_pose(_rz(90), [2.0, 0.0, 0.0]))
    assert np.allclose(M @ odom_from_base, map_from_base)


def test_planar_detection_and_completion():
    from mcloc_ros.geometry import complete_planar_pose
    from mcloc_ros.uncertainty import is_planar, planar_covariance

    rviz = np.zeros((6, 6))
    rviz[0, 0] = rviz[1, 1] = 0.25
    rviz[5, 5] = 0.06853891945200942  # rviz2's "2D Pose Estimate" covariance
    assert is_planar(rviz, 1e-4)
    full = np.diag([0.25, 0.25, 0.01, 0.01, 0.01, 0.07])
    assert not is_planar(full, 1e-4) and not is_planar(None, 1e-4)
    # A 2-D pose (z = 0, level) at (3, 4) heading 30 deg; the track is at 1.2 m, pitched 5 deg
    # (about its y axis) and heading 10 deg.
    pose2d = make_pose(_rz(30), [3.0, 4.0, 0.0])
    pitch = rotvec_to_matrix(np.array([0.0, math.radians(5.0), 0.0]))
    track = make_pose(_rz(10) @ pitch, [2.5, 4.5, 1.2])
    T = complete_planar_pose(pose2d, track)
    assert np.allclose(T[:3, 3], [3.0, 4.0, 1.2])
    assert np.allclose(T[:3, :3], _rz(30) @ pitch, atol=1e-12)
    # Without a track: a level base at the given height with the given heading, even when
    # the message carries a tilt.
    tilted = make_pose(_rz(30) @ pitch, [3.0, 4.0, 0.5])
    assert np.allclose(complete_planar_pose(tilted, None), make_pose(_rz(30), [3.0, 4.0, 0.5]))
    cov = planar_covariance(rviz, math.radians(20.0) ** 2)
    assert np.allclose(np.diag(cov), [0.25, 0.25, 0.05 ** 2] + [math.radians(1.0) ** 2] * 2 + [math.radians(20.0) ** 2])
    validate_covariance(cov)


def test_time_jump_back_resets_the_tracker():
    from mcloc_ros.geometry import Camera

    cam = Camera(10.0, 10.0, 3.5, 2.5, 8, 6)
    img = np.zeros((6, 8, 3), dtype=np.uint8)
    tr = Tracker(None, TrackerConf(time_jump_tolerance_s=1.0))
    for k in range(5):
        tr.add_odom(50_000_000_000 + k * 10_000_000, np.eye(4))
    tr.process_frame(50_040_000_000, img, cam)
    # A frame a little older: out of order, skipped.
    o = tr.process_frame(49_500_000_000, img, cam)
    assert o.status == "skipped" and "backwards" in o.reason and tr.stats.time_jumps == 0
    # The bag loops: 40 s back. Buffers are cleared, the frame goes on (here: no localizer).
    rid = tr.request_relocalization()
    tr.initial_pose_on_reset = (make_pose(np.eye(3), [1.0, 2.0, 0.0]), None, True)
    tr.add_odom(10_000_000_000, np.eye(4))
    assert tr.stats.time_jumps == 1 and "time jumped back by 40.040 s on odom" in tr.stats.last_reason
    assert tr.odom_at(50_040_000_000) is None and tr.odom_at(10_000_000_000) is not None
    assert tr.state == TrackerState.RELOCALIZING and len(tr.pending_requests) == 2 and tr.pending_requests[0] == rid
    o = tr.process_frame(10_000_000_000, img, cam)
    assert o.reason == "no localizer" and tr.stats.time_jumps == 1
    # With reset_on_time_jump off, the old behaviour: skipped.
    tr2 = Tracker(None, TrackerConf(reset_on_time_jump=False))
    tr2.process_frame(50_000_000_000, img, cam)
    assert "backwards" in tr2.process_frame(10_000_000_000, img, cam).reason and tr2.stats.time_jumps == 0
