"""The Gauss-Newton aligner (``optimizer: align``) on the real renderer, real pre-trained
features and the synthetic street scene."""
import threading

import numpy as np
import pytest

from mcloc_ros.geometry import offset_poses, pose_errors
from mcloc_ros.presets import ConfError, get_preset
from mcloc_ros.queries import load_image, load_queries
from mcloc_ros.probes import cov_probe_rise, minimum_rise
from mcloc_ros.refiner import Localizer, RefineCancelled
from mcloc_ros.uncertainty import image_motion_information, pixel_jacobians


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    """The synthetic street with 3 queries from exactly 5 cm / 1 deg (odometry-like starts) and
    a localizer on its mesh: (localizer, queries)."""
    from mcloc_ros.scenes import make_scene

    out = tmp_path_factory.mktemp("street_align")
    queries = load_queries(make_scene("street", out, n_queries=3, seed=11, init_trans_m=0.05, init_rot_deg=1.0))
    loc = Localizer(out / "mesh.glb")
    yield loc, queries
    loc.close()


@pytest.fixture(scope="module")
def results(street):
    """Each query from exactly 5 cm / 1 deg (odometry-like), the align preset: (query, result)."""
    loc, queries = street
    return [(q, loc.refine(load_image(q.image, q.camera), q.camera, q.world_from_cam, "align")) for q in queries]


def test_align_lands_near_the_truth_from_odometry_like_starts(results):
    conf = get_preset("align")
    budget = sum(s.steps for s in conf.stages)
    for q, res in results:
        t0, r0 = pose_errors(q.world_from_cam, q.gt_world_from_cam)
        t1, r1 = pose_errors(res.world_from_cam, q.gt_world_from_cam)
        assert abs(t0 - 0.05) < 1e-6 and abs(r0 - 1.0) < 1e-6
        assert t1 < 0.5 * t0 and r1 < 0.5 * r0, (t1, r1)
        assert res.converged, res.reason
        assert res.score < res.initial_score
        np.testing.assert_allclose(res.covariance, res.covariance.T)
        assert np.all(np.linalg.eigvalsh(res.covariance) > 0)
        d = res.diagnostics
        assert d["optimizer"] == "align" and [s["level"] for s in d["stages"]] == ["coarse", "mid", "fine"]
        # at most one render per start and step, plus the start's score at the last stage and the
        # result with its 12 minimum probes: a few dozen, not the hundreds of candidates of the beams
        assert res.steps == sum(s["steps"] for s in d["stages"]) <= budget
        assert res.steps < res.n_candidates <= conf.beams * res.steps + 1 + 13
        assert d["minimum_rise"] > 0  # the result is a minimum: every probe a feature cell away scores higher
        assert all(0 < a <= s["steps"] for s in d["stages"] for a in s["accepted"])
        # the starts met: every beam ended inside the winner's ellipsoid, and the step still left
        # at the winner moves the image by less than a pixel
        assert res.quality == 1.0 and len(res.particles) == conf.beams
        assert d["stages"][-1]["left_px"][d["winner"]] < conf.converge_spread_px


def test_align_is_deterministic(results, street):
    q, a = results[0]
    b = street[0].refine(load_image(q.image, q.camera), q.camera, q.world_from_cam, "align")
    np.testing.assert_array_equal(a.world_from_cam, b.world_from_cam)
    assert a.score == b.score and a.steps == b.steps


def test_align_from_the_truth_stays_there(street):
    localizer, queries = street
    q = queries[1]
    res = localizer.refine(load_image(q.image, q.camera), q.camera, q.gt_world_from_cam, "align")
    t, r = pose_errors(res.world_from_cam, q.gt_world_from_cam)
    assert t < 0.02 and r < 0.3, (t, r)
    assert res.converged, res.reason


def test_align_cancel_stops_within_a_step(street):
    localizer, queries = street
    q = queries[0]
    ev = threading.Event()
    ev.set()
    refiner = localizer.refiner
    refiner.cancel = ev
    try:
        with pytest.raises(RefineCancelled):
            localizer.refine(load_image(q.image, q.camera), q.camera, q.world_from_cam, "align")
        assert refiner.scorer.n_scored == 0
    finally:
        refiner.cancel = None


def test_starts_that_end_apart_are_not_converged(street):
    """Extra starts put far outside the features' basin (150 px of image motion on a 160 px
    wide first stage) do not all come back to the start's minimum: with three starts that all
    must meet (min_agree 3) the result is not converged and says why; with min_agree 1 the winner, from
    the 5 cm start, is as good as before. (A start far outside the stated start uncertainty can still settle
    in a wrong minimum that draws all starts, as with the beams: docs/DECISIONS.md.)"""
    localizer, queries = street
    q = queries[0]
    image = load_image(q.image, q.camera)
    conf = get_preset("align").replace_flat({"beams": 3, "stages.0.start_spread_px": 150.0, "min_agree": 3})
    res = localizer.refine(image, q.camera, q.world_from_cam, conf)
    assert not res.converged and "beams ended at the result (min_agree 3)" in res.reason, res.reason
    assert res.quality < 1.0
    alone = localizer.refine(image, q.camera, q.world_from_cam, conf.replace_flat({"min_agree": 1}))
    assert alone.converged, alone.reason
    t, r = pose_errors(alone.world_from_cam, q.gt_world_from_cam)
    assert t < 0.025 and r < 0.5, (t, r)


def _lone_pose_inputs(ref, T, cam):
    """The judge's inputs for the single pose ``T`` at ``cam``: the image-motion information of its
    real render, a zero score and neutral gates (nothing else against it)."""
    from mcloc_ros.geometry import invert_pose
    from mcloc_ros.refiner import JudgeInputs

    out = ref.renderer.render(invert_pose(T[None]), cam, depth=True)
    info, coverage = image_motion_information(T, out.depth[0], out.mask[0], cam.K)
    return JudgeInputs(poses=T[None], scores=np.zeros(1), winner_spread_px=0.0, winner_last_median=np.nan,
                       scale=np.full(6, 0.1), focal_px=cam.fx, depth_m=5.0, info=info, coverage=coverage,
                       prior_d2=0.0)


def _result_and_start(ref, results, st):
    """Per query of ``results``: its camera and features at stage ``st``, and (name, pose, the judge's
    inputs for that pose alone) for its align result and for its start."""
    for q, res in results:
        cam = q.camera.with_short_side(st.short_side_px)
        query = ref.scorer.features_of(load_image(q.image, q.camera), cam, st.levels)
        yield cam, query, [(name, T, _lone_pose_inputs(ref, T, cam))
                           for name, T in (("result", res.world_from_cam), ("start", q.world_from_cam))]


def test_minimum_probes_tell_a_minimum_from_a_slope(results, street):
    """The 12 probes one fine feature cell of image motion about a pose (each pose axis, both ways) all score
    higher than align's result, while about the 5 cm / 1 deg start, on the slope of the score,
    one of them scores lower; the judge then says "not a minimum" (with nothing else against it)."""
    from mcloc_ros.refiner import judge

    loc, _ = street
    ref = loc.refiner
    conf = get_preset("align")
    st = conf.stages[-1]
    for cam, query, cases in _result_and_start(ref, results, st):
        rise = {}
        for name, T, inp in cases:
            rise[name] = minimum_rise(ref.scorer, conf, inp, cam, query, st.map_triangles_per_px)
            inp.minimum_rise = rise[name]
            verdict = judge(conf.replace_flat({"min_agree": 1}), inp)
            assert verdict["converged"] == (name == "result"), (name, verdict["reason"])
        assert rise["result"] > 0 > rise["start"], rise
        assert f"not a minimum: a pose {conf.minimum_probe_px:g} px of image motion away scores" in verdict["reason"]
    assert minimum_rise(ref.scorer, conf.replace_flat({"minimum_probe_px": 0.0}), inp, cam, query, 0.0) is None


def test_covariance_probes_tell_a_minimum_from_a_slope(results, street):
    """The 12 sigma points of the judged covariance (1 std along each principal axis, both ways) all
    score higher than align's result, while about the 5 cm / 1 deg start, on the slope of the score,
    one of them scores lower; the judge then says the result is not the lowest pose of its covariance
    (with nothing else against it). The probes lie where the judge's covariance says: at
    Mahalanobis distance 1 from the pose."""
    from mcloc_ros.geometry import pose_residuals
    from mcloc_ros.refiner import judge

    loc, _ = street
    ref = loc.refiner
    conf = get_preset("align").replace_flat({"cov_probe_sigma": 1.0, "minimum_probe_px": 0.0, "min_agree": 1})
    st = conf.stages[-1]
    scored = []
    real_score = ref.scorer.score
    ref.scorer.score = lambda poses, *a, **k: (scored.append(np.array(poses)), real_score(poses, *a, **k))[1]
    try:
        for cam, query, cases in _result_and_start(ref, results, st):
            rise = {}
            for name, T, inp in cases:
                scored.clear()
                rise[name] = cov_probe_rise(ref.scorer, conf, inp, cam, query, st.map_triangles_per_px)
                cov = judge(conf, inp)["cov"]
                (poses,) = scored
                assert len(poses) == 13 and np.allclose(poses[0], T)
                r = pose_residuals(poses[1:], T)
                np.testing.assert_allclose(np.einsum("ni,ij,nj->n", r, np.linalg.inv(cov), r), 1.0, rtol=1e-3)
                inp.cov_probe_rise = rise[name]
                verdict = judge(conf, inp)
                assert verdict["converged"] == (name == "result"), (name, verdict["reason"])
            assert rise["result"] > 0 > rise["start"], rise
            assert "not the lowest pose of its covariance: a pose 1 std away" in verdict["reason"]
    finally:
        ref.scorer.score = real_score
    assert cov_probe_rise(ref.scorer, conf.replace_flat({"cov_probe_sigma": 0.0}), inp, cam, query, 0.0) is None


def test_align_on_real_photos_against_a_fused_mesh(sun3d):
    """SUN3D: a TSDF mesh fused from 8 of the first 10 frames, the 2 held-out photos from
    exactly 5 cm / 1 deg off their ground truth: each ends nearer the truth in position and in
    rotation, converged, with the truth inside its 99 % ellipsoid."""
    from mcloc_ros.metrics import mahalanobis_sq
    from mcloc_ros.rgbd import list_frames

    fused = sun3d
    frames = {f.name: f for f in list_frames(fused["frames"])}
    loc = Localizer(fused["ply_colour"])
    try:
        for i, name in enumerate(fused["info"]["held_out_frames"]):
            f = frames[name]
            gt = f.world_from_cam()
            start = offset_poses(gt[None], np.random.default_rng(i), 0.05, 1.0, up="y")[0]
            image = load_image(f.color_path, fused["camera"])
            res = loc.refine(image, fused["camera"], start, "align", up="y")
            t, r = pose_errors(res.world_from_cam, gt)
            print(name, f"{100 * t:.1f} cm {r:.2f} deg", res.converged, res.reason)
            assert t < 0.04 and r < 1.0, (name, t, r)
            assert res.converged, res.reason
            assert float(mahalanobis_sq(res.world_from_cam[None], gt[None], res.covariance[None])[0]) < 16.81
    finally:
        loc.close()


def test_optimizer_and_min_agree_are_checked():
    with pytest.raises(ConfError, match="optimizer: 'newton'"):
        get_preset("align").replace_flat({"optimizer": "newton"})
    with pytest.raises(ConfError, match="min_agree"):
        get_preset("align").replace_flat({"min_agree": 0})
    with pytest.raises(ConfError, match="min_agree: 2 beams cannot meet with only 1"):
        get_preset("align").replace_flat({"beams": 1})
    with pytest.raises(ConfError, match="minimum_probe_px: must lie in"):
        get_preset("align").replace_flat({"minimum_probe_px": -1.0})
    with pytest.raises(ConfError, match="minimum_probe_px: 2.0 needs a Gauss-Newton result"):
        get_preset("tracking").replace_flat({"align_stages": 0, "minimum_probe_px": 2.0})
    with pytest.raises(ConfError, match="cov_probe_sigma: must lie in"):
        get_preset("align").replace_flat({"cov_probe_sigma": 5.0})
    with pytest.raises(ConfError, match="cov_probe_sigma: 1.0 needs a Gauss-Newton result"):
        get_preset("tracking").replace_flat({"align_stages": 0, "cov_probe_sigma": 1.0})
    assert get_preset("standalone").optimizer == "beams" and get_preset("standalone").min_agree == 1


def test_pixel_jacobians_predict_the_motion_of_a_pose_offset():
    """J from pixel_jacobians against the projection of the same surface points after a small
    pose offset (centre and rotation), and image_motion_information built on it."""
    from mcloc_ros.geometry import apply_residuals, invert_pose

    K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0.3, -0.2, 0.1]
    rng = np.random.default_rng(0)
    u, v, z = rng.uniform(0, 160, 50), rng.uniform(0, 120, 50), rng.uniform(1.0, 4.0, 50)
    X_cam = np.stack([(u - 80) / 200 * z, (v - 60) / 200 * z, z], 1)
    X = X_cam @ T[:3, :3].T + T[:3, 3]
    r = np.array([0.004, -0.003, 0.002, 0.001, -0.002, 0.0015])
    T2 = apply_residuals(T, r)
    Xc2 = (np.c_[X, np.ones(50)] @ invert_pose(T2).T)[:, :3]
    uv2 = (Xc2 @ K.T)[:, :2] / Xc2[:, 2:]
    J = pixel_jacobians(T, u, v, z, K)
    np.testing.assert_allclose(np.stack([u, v], 1) + J @ r, uv2, atol=0.02)
    M, cov = image_motion_information(T, np.full((120, 160), 2.0), np.ones((120, 160), bool), K)
    assert cov == 1.0 and np.all(np.linalg.eigvalsh(M) > 0)


def test_align_stages_solve_the_last_stages_from_the_beams(street):
    """``align_stages``: the standalone preset's beams search its coarse, mid and fine stages
    from 0.3 m / 5 deg off (cut to 6, 4 and 3 steps); Gauss-Newton solves its fine stage from the
    best poses of the beams the fine stage kept (``last_stage_beams``), then restarts each of
    those three results from it and two starts about it down the levels again (coarse, mid,
    fine: ``restart_starts``). The result lands near the truth, converged, at one render per
    start and step there, and each beam ends no higher than it was before the restart."""
    localizer, queries = street
    q = queries[2]
    start = offset_poses(q.gt_world_from_cam[None], np.random.default_rng(5), 0.3, 5.0)[0]
    conf = get_preset("standalone").replace_flat({"stages.0.steps": 6, "stages.1.steps": 4, "stages.2.steps": 3})
    assert conf.align_stages == 4 and [conf.stage_beams(i) for i in range(7)] == [24, 6, 3, 3, 3, 3, 3]
    res = localizer.refine(load_image(q.image, q.camera), q.camera, start, conf, seed=1)
    t, r = pose_errors(res.world_from_cam, q.gt_world_from_cam)
    assert t < 0.03 and r < 0.5, (t, r)
    assert res.converged, res.reason
    stages = res.diagnostics["stages"]
    assert [(s["level"], s.get("optimizer", "beams")) for s in stages] == [
        ("coarse", "beams"), ("mid", "beams"), ("fine", "beams"), ("fine", "align"),
        ("coarse", "align"), ("mid", "align"), ("fine", "align")]
    assert len(stages[2]["beams_kept"]) == len(stages[3]["best_scores"]) == len(res.particles) == 3
    assert stages[4]["restart"] == {"starts": 9, "of_beams": 3} and "restart" not in stages[3]
    assert len(stages[4]["best_scores"]) == len(stages[6]["best_scores"]) == 9  # no start was dropped
    # Each beam keeps the lowest of its three restarted starts (consecutive) and of its result
    # before the restart (stage 3: the same level, resolution and detail as the last stage).
    scores = np.asarray(res.diagnostics["judge_inputs"]["scores"])
    before, after = np.array(stages[3]["best_scores"]), np.array(stages[6]["best_scores"]).reshape(3, 3)
    np.testing.assert_allclose(scores, np.minimum(before, after.min(1)), atol=1e-5)
    kept = stages[6]["beams_kept_before_restart"]
    assert all(b in kept for b in range(3) if before[b] < after[b].min() - 1e-5)  # (scores rounded to 1e-5 there)
    assert not any(b in kept for b in range(3) if before[b] > after[b].min() + 1e-5)
    assert res.score <= before.min() + 1e-5
    assert res.steps == sum(s["steps"] for s in stages)
    trace = localizer.refiner.last_trace  # the fine beams' samples and the beams' path, for analysis
    assert len(trace["window"]) == stages[2]["steps"] and len(trace["path"]) == sum(s["steps"] for s in stages[:3])
    # the beams' candidates (and their best poses scored again at each stage's start), then at
    # most one render per start and step, the prior's score and the ridge probes
    nb = [conf.stage_beams(i) for i in range(3)]
    beams = 1 + nb[1] + nb[2] + 1 + 12 * sum(n * s["steps"] for n, s in zip(nb, stages[:3]))
    probes = 13 if conf.cov_probe_sigma else 0  # the result and its covariance's 12 sigma points
    solved = 3 * stages[3]["steps"] + 9 * sum(s["steps"] for s in stages[4:]) + 1 + 2 * conf.ridge_probes + probes
    assert beams - res.diagnostics["gated"] + 3 + 9 * 3 + probes <= res.n_candidates <= beams + solved
    assert res.diagnostics["cov_probe_rise"] == res.diagnostics["judge_inputs"]["cov_probe_rise"]
    assert np.isfinite(res.initial_score) and res.score < res.initial_score


def test_lowest_per_beam_keeps_each_beams_lowest():
    """The restart's reduction: each beam's lowest among its starts and its result before."""
    from mcloc_ros.align import AlignResult, StartResult, lowest_per_beam

    poses = np.stack([np.eye(4) * (k + 1) for k in range(5)])
    out = AlignResult(poses=poses, scores=np.array([0.5, 0.4, 0.9, 0.7, 0.8]), left_px=np.arange(5.0),
                      depth=[np.full((2, 2), k) for k in range(5)], mask=[np.ones((2, 2), bool)] * 5,
                      initial_score=float("nan"), stages=[], history=[], steps=3, kept=list(range(5)))
    owner = [0, 0, 1, 1, 2]  # beam 2's other starts were dropped (no finite score)
    before = {1: StartResult(pose=np.eye(4) * 10, score=0.6, left_px=9.0, depth=np.zeros((2, 2)),
                             mask=np.zeros((2, 2), bool)),
              3: StartResult(pose=np.eye(4) * 11, score=0.2, left_px=8.0, depth=np.zeros((2, 2)),
                             mask=np.zeros((2, 2), bool))}  # beam 3: all its starts dropped
    red, kept_before = lowest_per_beam(out, owner, before)
    np.testing.assert_allclose(red.scores, [0.4, 0.6, 0.8, 0.2])
    np.testing.assert_allclose(red.left_px, [1.0, 9.0, 4.0, 8.0])
    np.testing.assert_allclose(red.poses[:, 0, 0], [2, 10, 5, 11])
    assert [float(d[0, 0]) for d in red.depth] == [1.0, 0.0, 4.0, 0.0]
    assert kept_before == [1, 3] and red.steps == 3


def test_align_stages_are_checked():
    with pytest.raises(ConfError, match=r"align_stages: must be an integer in \[0, 6\]"):
        get_preset("standalone").replace_flat({"align_stages": 7})
    with pytest.raises(ConfError, match=r"stages.2.restart_starts: 2, but stage 2 is not solved"):
        get_preset("standalone").replace_flat({"stages.2.restart_starts": 2})
    with pytest.raises(ConfError, match=r"restart_starts: set on stages \[4, 5\]; one stage restarts at most"):
        get_preset("standalone").replace_flat({"stages.5.restart_starts": 1})
    with pytest.raises(ConfError, match=r"stages.4.restart_starts: must be an integer in \[0, 16\], got -1"):
        get_preset("standalone").replace_flat({"stages.4.restart_starts": -1})
    with pytest.raises(ConfError, match=r"stages.0.restart_starts: 1, but stage 0 is not solved"):
        get_preset("refine").replace_flat({"stages.0.restart_starts": 1})
    with pytest.raises(ConfError, match="align_stages: 1 needs optimizer beams"):
        get_preset("align").replace_flat({"align_stages": 1})
