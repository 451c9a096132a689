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


# ---- novel-viewpoint splits (issue 38): frame ranges, nearest mapping view, mesh coverage ----

@pytest.fixture(scope="module")
def split(tmp_path_factory):
    """A real mesh fused from the first 8 frames of SUN3D fragment 2 (``--use 0:8``); the
    other 42 frames are held out."""
    pytest.importorskip("open3d", reason="TSDF fusion needs open3d")
    from mcloc_ros.tools.mesh_from_rgbd import main as mesh_main

    frames_dir = _data() / "fragment-2-rgbd-frames"
    out = tmp_path_factory.mktemp("split")
    info = mesh_main(frames_dir, None, out / "mesh.ply", voxel_m=0.03, max_depth_m=4.0, use="0:8", progress=False)
    return frames_dir, out / "mesh.ply.json", info


def test_frame_ranges_parse_and_bad_values_are_named(split, capsys):
    from mcloc_ros.cli import main as cli_main
    from mcloc_ros.rgbd import parse_frame_ranges

    assert parse_frame_ranges("25:50:2", 50) == list(range(25, 50, 2))
    assert parse_frame_ranges("0:3, 10 ,-2:", 50) == [0, 1, 2, 10, 48, 49]
    assert parse_frame_ranges(":4,2:6", 50) == [0, 1, 2, 3, 4, 5]
    for bad in ("0:x", "5:5", "1:9:0", "1:9:-1", "50", "1:2:3:4", ",", ""):
        with pytest.raises(RGBDError) as e:
            parse_frame_ranges(bad, 50)
        assert repr(bad.split(",")[0].strip()) in str(e.value) or repr(bad) in str(e.value)
    frames_dir, info_path, _ = split
    for cmd in (["mesh-from-rgbd", "--frames", str(frames_dir), "--out", str(info_path.parent / "x.ply"),
                 "--use", "0:8:0"],
                ["make-queries", "--mesh-info", str(info_path), "--out", str(info_path.parent / "bad"),
                 "--use", "20:2a"]):
        capsys.readouterr()
        assert cli_main([*cmd, "--no-progress"]) == 1
        msg = capsys.readouterr().out
        assert ("'0:8:0'" in msg if cmd[0] == "mesh-from-rgbd" else "'20:2a'" in msg), msg
    assert not (info_path.parent / "x.ply").exists() and not (info_path.parent / "bad" / "queries.json").exists()


def test_split_sidecar_and_mapping_frames_rejected_as_queries(split, tmp_path):
    frames_dir, info_path, info = split
    names = [f.name for f in list_frames(frames_dir)]
    assert info["use"] == "0:8" and info["fused_frames"] == names[:8] and info["held_out_frames"] == names[8:]
    assert info["fused_positions"] == list(range(8)) and info["n_fused"] == 8
    with pytest.raises(RGBDError, match=names[7]):
        make_queries(None, info_path, tmp_path / "q", use="7:9", progress=False)
    from mcloc_ros.tools.mesh_from_rgbd import main as mesh_main
    with pytest.raises(RGBDError, match="0:8"):
        mesh_main(frames_dir, None, tmp_path / "m.ply", exclude_every=5, use="0:8", progress=False)


def test_split_queries_report_nearest_view_and_coverage(split, tmp_path):
    """Queries from frames 10, 20, 30, 40: the nearest mapping view is the brute-force nearest
    camera centre among the 8 mapping frames, and the coverage (exact distance to the mesh's
    triangles) is at least the one measured to the mesh's vertices with a KD-tree."""
    import trimesh
    from scipy.spatial import cKDTree

    from mcloc_ros.rgbd import backproject

    frames_dir, info_path, _ = split
    frames = list_frames(frames_dir)
    out = tmp_path / "q"
    res = make_queries(None, info_path, out, use="10:41:10", width=64, height=48, with_prior_covariance=False,
                       progress=False)
    qs = load_queries(out / "queries.json")
    assert [q.extra["name"] for q in qs] == [frames[i].name for i in (10, 20, 30, 40)]
    t, r = pose_errors(np.stack([q.world_from_cam for q in qs]), np.stack([q.gt_world_from_cam for q in qs]))
    assert np.allclose(t, 0.3) and np.allclose(r, 10.0, atol=1e-4)  # the offsets are as without --use
    mapping = np.stack([f.world_from_cam() for f in frames[:8]])
    K = read_intrinsics(_data() / "camera-intrinsics.txt")
    mesh = trimesh.load(info_path.parent / "mesh.ply", force="mesh", process=False)
    tree = cKDTree(np.asarray(mesh.vertices))
    for q, i in zip(qs, (10, 20, 30, 40)):
        T = frames[i].world_from_cam()
        d = np.linalg.norm(mapping[:, :3, 3] - T[:3, 3], axis=1)
        nv = q.extra["nearest_view"]
        assert nv["frame"] == frames[int(np.argmin(d))].name and nv["dist_m"] == pytest.approx(d.min())
        _, ang = pose_errors(mapping[int(np.argmin(d))], T)
        assert nv["angle_deg"] == pytest.approx(float(ang))
        _, angs = pose_errors(mapping, np.repeat(T[None], 8, axis=0))
        assert q.extra["nearest_angle_view"]["angle_deg"] == pytest.approx(angs.min())
        P = backproject(frames[i].depth_m(), K, T, stride=4)
        by_vertex = float(np.mean(tree.query(P)[0] <= 0.05))
        cov = q.extra["mesh_coverage"]
        assert by_vertex - 1e-9 <= cov <= 1.0 and cov > 0.5
        assert q.extra["mesh_coverage_within_cut"] >= cov - 0.2  # 4 m cut: fewer far (uncovered) pixels
    v = res["views"]
    assert v["dist_m"]["median"] == pytest.approx(np.median([q.extra["nearest_view"]["dist_m"] for q in qs]))
    assert v["mesh_coverage"]["min"] == pytest.approx(min(q.extra["mesh_coverage"] for q in qs))
    # Farther along the trajectory from the 8 mapping frames, farther from the nearest view.
    assert np.all(np.diff([q.extra["nearest_view"]["dist_m"] for q in qs]) > 0)


def test_nearest_mapping_start_and_plain_queries_unchanged(split, tmp_path, capsys):
    from mcloc_ros.cli import main as cli_main

    frames_dir, info_path, _ = split
    frames = {f.name: f for f in list_frames(frames_dir)}
    out = tmp_path / "near"
    rc = cli_main(["make-queries", "--mesh-info", str(info_path), "--out", str(out), "--use", "12,30",
                   "--start", "nearest-mapping", "--no-prior-covariance", "--width", "64", "--height", "48",
                   "--no-progress"])
    assert rc == 0 and "nearest mapping view (by distance): median" in capsys.readouterr().out
    qs = load_queries(out / "queries.json")
    info = json.loads((out / "info.json").read_text())
    assert info["start"] == "nearest-mapping" and info["trans_m"] is None and len(qs) == 2
    for q, t0 in zip(qs, info["start_trans_m"]["all"]):
        assert q.extra["prior_frame"] == q.extra["nearest_view"]["frame"] and "prior_covariance" not in q.extra
        assert np.allclose(q.world_from_cam, frames[q.extra["prior_frame"]].world_from_cam())
        assert t0 == pytest.approx(q.extra["nearest_view"]["dist_m"])
    assert cli_main(["make-queries", "--mesh-info", str(info_path), "--out", str(tmp_path / "x"),
                     "--start", "nearest-mapping", "--trans-m", "0.3"]) == 2
    assert "--start nearest-mapping replaces" in capsys.readouterr().out
    # Without the new options: no per-query figures, no views record (the files as before).
    plain = tmp_path / "plain"
    make_queries(None, info_path, plain, width=64, height=48, progress=False)
    doc = json.loads((plain / "queries.json").read_text())
    assert len(doc["queries"]) == 42 and all("nearest_view" not in q and "mesh_coverage" not in q
                                             for q in doc["queries"])
    assert "views" not in json.loads((plain / "info.json").read_text())


def test_truth_registered_to_the_map(split, tmp_path):
    """--truth map: each query's true pose is its frame's depth registered to the mesh (ICP);
    the registration lands on the same pose from a start 3 cm / 1.5 deg off, and queries.json,
    gt.tum and info.json carry the registered pose, the correction and the sequence's own pose."""
    import trimesh

    from mcloc_ros.geometry import make_pose
    from mcloc_ros.rgbd import frame_to_mesh_registration
    from scipy.spatial.transform import Rotation

    frames_dir, info_path, _ = split
    frames = list_frames(frames_dir)
    K = read_intrinsics(_data() / "camera-intrinsics.txt")
    mesh = trimesh.load(info_path.parent / "mesh.ply", force="mesh", process=False)
    f = frames[9]
    a = frame_to_mesh_registration(mesh, f, K)
    T0 = f.world_from_cam()
    off = make_pose(Rotation.from_rotvec(np.radians(1.5) * np.array([0.0, 1.0, 0.0])).as_matrix() @ T0[:3, :3],
                    T0[:3, 3] + [0.03, 0.0, 0.0])
    b = frame_to_mesh_registration(mesh, f, K, off)
    assert a["trusted"] and b["trusted"] and a["fitness"] > 0.7, (a["fitness"], b["fitness"])
    t, r = pose_errors(a["world_from_cam"], b["world_from_cam"])
    assert t < 0.01 and r < 0.3, (t, r)
    assert b["trans_m"] > 0.02  # it did move the perturbed start back
    out = tmp_path / "q"
    res = make_queries(None, info_path, out, use="9:12", width=64, height=48, truth="map", progress=False)
    qs = load_queries(out / "queries.json")
    rec = res["truth"]
    assert rec["kind"] == "map" and rec["registered"] + rec["kept"] == 3 and rec["registered"] >= 1
    _, gt_tum = read_tum(out / "gt.tum")
    for q, i, T_tum in zip(qs, (9, 10, 11), gt_tum):
        tq = q.extra["truth"]
        own = frames[i].world_from_cam()
        assert np.allclose(np.asarray(tq["dataset_world_from_cam"]).reshape(4, 4), own)
        assert np.allclose(T_tum, q.gt_world_from_cam, atol=1e-5)
        ts, rs = pose_errors(q.gt_world_from_cam, own)
        if tq["registered"]:
            assert ts == pytest.approx(tq["shift_m"], abs=1e-6) and ts < 0.15
        else:
            assert ts < 1e-9
        t, r = pose_errors(q.world_from_cam, q.gt_world_from_cam)  # starts drawn around the registered truth
        assert t == pytest.approx(0.3) and r == pytest.approx(10.0, abs=1e-4)
    with pytest.raises(ValueError, match="'nope'"):
        make_queries(None, info_path, tmp_path / "bad", truth="nope", progress=False)
