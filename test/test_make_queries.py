"""mcloc make-queries on real SUN3D frames: queries at exactly the requested start error,
matching TUM ground truth, and a readable bag."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from mcloc_ros.geometry import Camera, pose_errors, up_vector
from mcloc_ros.metrics import read_tum
from mcloc_ros.queries import load_image, load_queries
from mcloc_ros.rgbd import RGBDError, list_frames, read_intrinsics
from mcloc_ros.tools.make_queries import SUN3D_RATE_HZ, main as make_queries


def _data() -> Path:
    env = os.environ.get("MCLOC_SUN3D_DIR")
    d = Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data" / "sun3d_studyroom"
    if not (d / "fragment-2-rgbd-frames").is_dir():
        pytest.skip(f"SUN3D study-room data not found at {d} (set MCLOC_SUN3D_DIR)")
    return d


@pytest.fixture()
def setup(tmp_path):
    d = _data()
    frames_dir = d / "fragment-2-rgbd-frames"
    names = [f.name for f in list_frames(frames_dir)]
    held = names[4:20:5]  # 4 held-out frames, as mesh-from-rgbd --exclude-every 5 would list
    info = tmp_path / "mesh.ply.json"
    info.write_text(json.dumps({"mesh": "mesh.ply", "held_out_frames": held,
                                "intrinsics": str(d / "camera-intrinsics.txt")}))
    return frames_dir, info, held, tmp_path / "q"


def test_queries_are_exactly_at_the_requested_error(setup):
    frames_dir, info, held, out = setup
    res = make_queries(frames_dir, info, out, trans_m=0.3, rot_deg=10.0, seed=3, width=160, height=120,
                       progress=False)
    qs = load_queries(out / "queries.json")
    assert [q.extra["name"] for q in qs] == held == res["names"]
    frames = {f.name: f for f in list_frames(frames_dir)}
    gt = np.stack([frames[n].world_from_cam() for n in held])
    assert np.allclose(np.stack([q.gt_world_from_cam for q in qs]), gt, atol=1e-6)
    t, r = pose_errors(np.stack([q.world_from_cam for q in qs]), gt)
    assert np.allclose(t, 0.3, atol=1e-6) and np.allclose(r, 10.0, atol=1e-4)
    # Up axis found from the poses: SUN3D's world is y-up; offsets are mostly horizontal.
    assert res["up_axis"] == "y" and all(q.extra["up_axis"] == "y" for q in qs)
    dc = np.stack([q.world_from_cam[:3, 3] for q in qs]) - gt[:, :3, 3]
    assert np.all(np.abs(dc @ up_vector("y")) < 0.3 * 0.9)
    # Images resized, intrinsics scaled with them.
    K = read_intrinsics(_data() / "camera-intrinsics.txt")
    cam = Camera.from_K(K, 640, 480).scaled(160, 120)
    for q in qs:
        assert q.camera == cam
        assert load_image(q.image, q.camera).shape == (120, 160, 3)
    cov = np.asarray(qs[0].extra["prior_covariance"]).reshape(6, 6)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_tum_ground_truth_matches(setup):
    frames_dir, info, held, out = setup
    make_queries(frames_dir, info, out, progress=False)
    stamps, poses = read_tum(out / "gt.tum")
    frames = {f.name: f for f in list_frames(frames_dir)}
    assert np.allclose(stamps, [frames[n].index / SUN3D_RATE_HZ for n in held])
    assert np.allclose(poses, np.stack([frames[n].world_from_cam() for n in held]), atol=1e-6)
    _, init = read_tum(out / "initial.tum")
    qs = load_queries(out / "queries.json")
    assert np.allclose(init, np.stack([q.world_from_cam for q in qs]), atol=1e-6)


def test_seed_reproducible_and_overwrite_guard(setup):
    frames_dir, info, _, out = setup
    make_queries(frames_dir, info, out, seed=1, progress=False)
    a = np.stack([q.world_from_cam for q in load_queries(out / "queries.json")])
    with pytest.raises(FileExistsError, match="overwrite"):
        make_queries(frames_dir, info, out, seed=1, progress=False)
    make_queries(frames_dir, info, out, seed=1, overwrite=True, progress=False)
    b = np.stack([q.world_from_cam for q in load_queries(out / "queries.json")])
    make_queries(frames_dir, info, out, seed=2, overwrite=True, progress=False)
    c = np.stack([q.world_from_cam for q in load_queries(out / "queries.json")])
    assert np.array_equal(a, b) and not np.allclose(a, c)


def test_bag_holds_the_held_out_frames(setup):
    from mcloc_ros import bagio
    frames_dir, info, held, out = setup
    make_queries(frames_dir, info, out, width=160, height=120, bag=True, progress=False)
    seq = bagio.read_sequence(out / "bag")
    qs = load_queries(out / "queries.json")
    assert len(seq.frames) == len(held) == len(seq.priors) == len(seq.ground_truth)
    stamps = [f.stamp_ns for f in seq.frames]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    for f, p, g, q in zip(seq.frames, seq.priors, seq.ground_truth, qs):
        assert np.array_equal(f.rgb, load_image(q.image))
        assert f.camera.width == 160 and abs(f.camera.fx - q.camera.fx) < 1e-6
        assert np.allclose(p.world_from_cam, q.world_from_cam, atol=1e-6)
        assert np.allclose(g.world_from_cam, q.gt_world_from_cam, atol=1e-6)
        assert p.covariance is not None and np.allclose(p.covariance.ravel(), q.extra["prior_covariance"])


def test_bag_with_drifting_odometry_and_sparse_priors(setup):
    """``bag_odom_drift``: /odom over every posed frame of the sequence, exact with 0 (the
    ground truth's motion from the first frame), drifting with 1 (its error grows along the
    path and its covariance with it); ``bag_prior_every``: priors on every N-th frame."""
    from mcloc_ros import bagio
    from mcloc_ros.geometry import invert_pose

    frames_dir, info, held, out = setup
    posed = sorted(list_frames(frames_dir), key=lambda f: f.index)
    truth = np.stack([f.world_from_cam() for f in posed])
    odom = {}
    for drift in (0.0, 1.0):
        q = out.parent / f"q{drift:g}"
        res = make_queries(frames_dir, info, q, width=64, height=48, bag=True, bag_odom_drift=drift,
                           bag_prior_every=3, progress=False)
        seq = bagio.read_sequence(q / "bag")
        assert len(seq.frames) == len(held) and len(seq.ground_truth) == len(held)
        assert [p.stamp_ns for p in seq.priors] == [seq.frames[k].stamp_ns for k in range(0, len(held), 3)]
        assert len(seq.odom) == len(posed) == res["bag_odom"]["n"] and res["bag_prior_every"] == 3
        stamps = [o.stamp_ns for o in seq.odom]
        assert stamps == sorted(stamps) and stamps[0] <= seq.frames[0].stamp_ns
        assert {f.stamp_ns for f in seq.frames} <= set(stamps)  # odometry at every held-out frame
        T = np.stack([o.world_from_cam for o in seq.odom])
        # odom frame = map at the first stamp: odom_from_cam(t0) is the true first pose.
        assert np.allclose(T[0], truth[0], atol=1e-6)
        odom[drift] = (T, np.stack([o.covariance for o in seq.odom]))
    T0, _ = odom[0.0]
    assert np.allclose(T0, truth, atol=1e-6)
    T1, C1 = odom[1.0]
    t_err = np.linalg.norm(T1[:, :3, 3] - truth[:, :3, 3], axis=1)
    assert 0.0 < t_err[-1] < 0.1 and t_err[-1] > t_err[1]
    rel = np.stack([invert_pose(a) @ b for a, b in zip(truth[:-1], truth[1:])])
    rel1 = np.stack([invert_pose(a) @ b for a, b in zip(T1[:-1], T1[1:])])
    assert np.abs(rel1[:, :3, 3] - rel[:, :3, 3]).max() < 0.02  # per-frame motion: millimetres off
    assert C1[-1, 0, 0] > C1[1, 0, 0] > 0
    with pytest.raises(ValueError, match="bag_prior_every"):
        make_queries(frames_dir, info, out, bag=True, bag_prior_every=0, progress=False)
    with pytest.raises(ValueError, match="bag_odom_drift"):
        make_queries(frames_dir, info, out, bag=True, bag_odom_drift=-1.0, progress=False)


def test_bad_inputs(setup, tmp_path):
    frames_dir, info, _, out = setup
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"held_out_frames": ["frame-999999"]}))
    with pytest.raises(RGBDError, match="frame-999999"):
        make_queries(frames_dir, bad, out, progress=False)
    bad.write_text(json.dumps({"mesh": "x.ply"}))
    with pytest.raises(RGBDError, match="held_out_frames"):
        make_queries(frames_dir, bad, out, progress=False)
    with pytest.raises(ValueError, match="up axis"):
        make_queries(frames_dir, info, out, up_axis="w", progress=False)


def test_cli(setup):
    from mcloc_ros.cli import main as cli_main

    frames_dir, info, held, out = setup
    rc = cli_main(["make-queries", "--frames", str(frames_dir), "--mesh-info", str(info), "--out", str(out),
                   "--trans-m", "0.1", "--rot-deg", "3", "--width", "64", "--height", "48", "--no-progress"])
    assert rc == 0
    qs = load_queries(out / "queries.json")
    t, r = pose_errors(np.stack([q.world_from_cam for q in qs]), np.stack([q.gt_world_from_cam for q in qs]))
    assert len(qs) == len(held) and np.allclose(t, 0.1) and np.allclose(r, 3.0, atol=1e-4)
    saved = json.loads((out / "info.json").read_text())
    assert saved["trans_m"] == 0.1 and saved["width"] == 64 and saved["up_axis"] == "y"


def test_neighbour_priors_and_no_prior_covariance(tmp_path):
    """Retrieval-like starts on SUN3D: each query starts at the pose of a fused frame about
    S = 0.5 s (15 frames at 30 Hz) away; without prior covariance the key is absent and the
    bag's priors carry none."""
    from mcloc_ros import bagio

    d = _data()
    frames_dir = d / "fragment-2-rgbd-frames"
    names = [f.name for f in list_frames(frames_dir)]
    held, fused = names[4::5], [n for i, n in enumerate(names) if (i + 1) % 5]
    info = tmp_path / "mesh.ply.json"
    info.write_text(json.dumps({"mesh": "mesh.ply", "layout": "sun3d", "held_out_frames": held, "fused_frames": fused,
                                "frames_dir": str(frames_dir), "intrinsics": str(d / "camera-intrinsics.txt")}))
    out = tmp_path / "q"
    res = make_queries(None, info, out, prior_from_neighbour_s=0.5, with_prior_covariance=False, width=64,
                       height=48, bag=True, progress=False)
    frames = {f.name: f for f in list_frames(frames_dir)}
    qs = load_queries(out / "queries.json")
    for q, prior, dt in zip(qs, res["neighbour"]["frames"], res["neighbour"]["dt_s"]):
        assert prior in fused and "prior_covariance" not in q.extra
        assert np.allclose(q.world_from_cam, frames[prior].world_from_cam())
        assert dt == pytest.approx((frames[prior].index - frames[q.extra["name"]].index) / SUN3D_RATE_HZ)
        assert abs(abs(dt) - 0.5) <= 1.5 / SUN3D_RATE_HZ or abs(dt) < 0.5  # clipped at the sequence's ends
    assert sum(abs(abs(dt) - 0.5) <= 1.5 / SUN3D_RATE_HZ for dt in res["neighbour"]["dt_s"]) >= len(held) // 2
    t, _ = pose_errors(np.stack([q.world_from_cam for q in qs]), np.stack([q.gt_world_from_cam for q in qs]))
    assert res["start_trans_m"]["median"] == pytest.approx(float(np.median(t))) and np.all(t > 0.01)
    seq = bagio.read_sequence(out / "bag")
    assert len(seq.priors) == len(held) and all(p.covariance is None for p in seq.priors)
    assert res["prior_covariance"] is False and res["layout"] == "sun3d"
