"""Fused synthetic scenes: the sensor model's noise, quantisation, cut-off and holes on depth
maps of known geometry; the mapping trajectories; a small room fused back from its own
rendered depth (holes exist, centimetre geometry, renders at held-out poses overlay the
queries) and the make-scene CLI."""
from __future__ import annotations

import json
import os
from dataclasses import replace

import numpy as np
import pytest

from mcloc_ros.geometry import Camera, invert_pose, offset_poses, pose_errors
from mcloc_ros.scenes import SENSORS, SensorConf, build_scene, fusion_trajectory, is_free, sensor_depth

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

CAM = Camera(290.0, 290.0, 159.5, 119.5, 320, 240)
# Only noise, quantisation and cut-offs.
QUIET = SensorConf(dropout_rate=0.0, blob_fraction=0.0, depth_bias_rel=0.0, depth_bias_radial_rel=0.0)


def _plane(z: float) -> np.ndarray:
    return np.full((CAM.height, CAM.width), z)


def _tilted(angle_deg: float, z0: float = 2.0) -> np.ndarray:
    """Depth of a plane through (0, 0, z0) whose normal is tilted by angle_deg about the
    camera's y axis (0 = facing the camera)."""
    a = np.deg2rad(angle_deg)
    n = np.array([np.sin(a), 0.0, -np.cos(a)])
    u = np.arange(CAM.width)[None, :].repeat(CAM.height, 0)
    v = np.arange(CAM.height)[:, None].repeat(CAM.width, 1)
    ray = np.stack([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, np.ones(u.shape)], -1)
    return (n @ np.array([0, 0, z0])) / (ray @ n)


def test_noise_grows_with_depth_squared():
    rng = np.random.default_rng(0)
    fine = replace(QUIET, disparity_step_px=1e-6)  # noise alone, no quantisation
    for conf in (fine, QUIET):
        std = {}
        for z in (1.0, 3.0):
            d = sensor_depth(_plane(z), CAM, rng, conf)
            ok = d > 0
            assert ok.mean() > 0.95
            std[z] = float(np.std(d[ok] - z))
        if conf is fine:
            assert std[1.0] == pytest.approx(1.5e-3, rel=0.05) and std[3.0] == pytest.approx(1.5e-3 * 9, rel=0.05)
        # Quadratic growth: about x9 from 1 to 3 m (linear would be x3), with quantisation too.
        assert 6.0 < std[3.0] / std[1.0] < 12.0, std


def test_depth_is_quantised_in_disparity():
    d = sensor_depth(_plane(2.5), CAM, np.random.default_rng(1), QUIET)
    disp = CAM.fx * QUIET.baseline_m / d[d > 0] / QUIET.disparity_step_px
    assert np.allclose(disp, np.round(disp), atol=1e-3)
    assert 3 <= len(np.unique(np.round(d[d > 0], 6))) < 30


def test_range_cut_offs():
    rng = np.random.default_rng(2)
    assert not np.any(sensor_depth(_plane(QUIET.max_depth_m + 0.3), CAM, rng, QUIET))
    assert not np.any(sensor_depth(_plane(0.2), CAM, rng, QUIET))
    street = SENSORS["street"]
    assert np.mean(sensor_depth(_plane(6.0), CAM, rng, replace(street, dropout_rate=0, blob_fraction=0)) > 0) > 0.9


def test_holes_at_depth_edges_and_background():
    z = _plane(1.5)
    z[:, 160:] = 3.0
    z[:40] = 0.0  # background (nothing hit) at the top
    d = sensor_depth(z, CAM, np.random.default_rng(3), QUIET)
    cols = np.mean(d[60:] == 0, axis=0)
    assert np.all(cols[157:163] == 1.0) and np.all(cols[:150] < 0.05) and np.all(cols[170:] < 0.05)
    assert np.all(d[40:42] == 0) and np.mean(d[50:] > 0) > 0.9


def test_holes_at_grazing_angles():
    rng = np.random.default_rng(4)
    frac = {a: float(np.mean(sensor_depth(_tilted(a), CAM, rng, QUIET)[:, 100:220] == 0)) for a in (0, 60, 83, 88)}
    assert frac[0] < 0.02 and frac[60] < 0.05 and frac[83] > 0.5 and frac[88] > 0.95, frac


def test_systematic_depth_distortion():
    conf = replace(QUIET, disparity_step_px=1e-6, noise_per_m2=0.0, depth_bias_rel=0.005, depth_bias_radial_rel=0.01)
    d = sensor_depth(_plane(2.0), CAM, np.random.default_rng(6), conf)
    assert d[120, 160] == pytest.approx(2.0 * 1.005, abs=2e-4)
    r2 = ((2 - CAM.cx) ** 2 + (2 - CAM.cy) ** 2) / (CAM.cx ** 2 + CAM.cy ** 2)
    assert d[2, 2] == pytest.approx(2.0 * (1.005 + 0.01 * r2), abs=2e-4)


def test_mapping_pose_error_is_smooth_and_sized():
    from mcloc_ros.scenes.fused import mapping_pose_error

    T = fusion_trajectory("room", 400, np.random.default_rng(0))
    M = mapping_pose_error(T, np.random.default_rng(1), 0.01, 0.3)
    t, r = pose_errors(M, T)
    assert 0.008 < np.sqrt(np.mean(t**2)) / np.sqrt(3) < 0.012 and 0.2 < np.sqrt(np.mean(r**2)) / np.sqrt(3) < 0.4
    dt, _ = pose_errors(M[1:] @ np.linalg.inv(T[1:]), M[:-1] @ np.linalg.inv(T[:-1]))
    assert np.median(dt) < 0.002  # the error drifts slowly, it does not jump from frame to frame


def test_random_dropouts_and_blobs():
    conf = SensorConf()
    d = sensor_depth(_plane(2.0), CAM, np.random.default_rng(5), conf)
    miss = float(np.mean(d == 0))
    assert conf.dropout_rate < miss < conf.dropout_rate + conf.blob_fraction + 0.02
    from scipy.ndimage import label

    _, n_blobs = label(d == 0)
    assert n_blobs > 10


@pytest.mark.parametrize("kind", ["room", "street"])
def test_trajectories_are_smooth_and_free(kind):
    scene = build_scene(kind, 0)
    T = fusion_trajectory(kind, 120, np.random.default_rng(0))
    assert T.shape == (120, 4, 4)
    assert np.allclose(T[:, :3, :3] @ np.swapaxes(T[:, :3, :3], 1, 2), np.eye(3), atol=1e-9)
    assert all(is_free(scene, c, 0.2) for c in T[:, :3, 3])
    t, r = pose_errors(T[1:], T[:-1])
    # A walk: no jumps between consecutive poses except where the street turns back.
    assert np.median(t) < 0.5 and np.median(r) < 10.0
    assert np.sum(r > 30) <= 1


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    pytest.importorskip("open3d", reason="TSDF fusion needs `pip install open3d-cpu` (+ apt libusb-1.0-0)")
    from mcloc_ros.scenes import make_fused_scene

    out = tmp_path_factory.mktemp("room_fused")
    sensor = replace(SENSORS["room"], width=320, height=240, fx_px=290.0)
    q = make_fused_scene("room-fused", out, n_queries=5, n_frames=60, voxel_m=0.05, sensor=sensor, width=160,
                         height=120, keep_frames=True, overwrite=True)
    return out, q


def test_room_fused_files_and_held_out_queries(room):
    from mcloc_ros.queries import load_queries

    out, q = room
    meta = json.loads((out / "scene.json").read_text())
    side = json.loads((out / "mesh.ply.json").read_text())
    assert meta["kind"] == "room-fused" and meta["files"]["colour"] == "mesh.ply"
    assert side["layout"] == "sun3d" and side["n_fused"] == 48 and len(side["held_out_frames"]) == 12
    qs = load_queries(q)
    assert len(qs) == 5
    from mcloc_ros.rgbd import list_frames

    frames = {f.name: f for f in list_frames(out / "frames")}
    for x in qs:
        assert x.extra["frame"] in side["held_out_frames"] and x.extra["frame"] not in side["fused_frames"]
        # The frames hold the mapping trajectory's poses: the truth with a centimetre error.
        te, re = pose_errors(frames[x.extra["frame"]].world_from_cam(), x.gt_world_from_cam)
        assert 0 < te < 0.08 and 0 < re < 2.0
    t, r = pose_errors(np.stack([x.world_from_cam for x in qs]), np.stack([x.gt_world_from_cam for x in qs]))
    assert np.allclose(t, 1.5, atol=1e-6) and np.allclose(r, 10.0, atol=1e-4)
    # The sensor frames are real RGB-D frames: holes, and depth within the cut-off.
    d = frames["frame-000010"].depth_m()
    assert 0.02 < np.mean(d == 0) < 0.6 and d.max() <= 4.0


def test_room_fused_mesh_has_holes_and_centimetre_geometry(room):
    out, _ = room
    c = json.loads((out / "scene.json").read_text())["checks"]
    assert c["holes_share"] > 0.01 and max(c["holes_share_per_view"]) > 0.03  # the truth shows surface it lacks
    assert c["holes_share"] < 0.5
    assert c["depth_error_median_m"] < 0.025 and c["depth_error_p90_m"] < 0.08  # centimetres, 5 cm voxels


def test_renders_at_held_out_poses_overlay_the_queries(room):
    """The fused mesh rendered at a query's true pose matches the query photo better than
    rendered 10 cm / 3 deg away (normalised cross-correlation of grey levels)."""
    from mcloc_ros.queries import load_image, load_queries
    from mcloc_ros.render import Renderer

    out, q = room
    qs = load_queries(q)
    rng = np.random.default_rng(0)
    wins = 0
    with Renderer(out / "mesh.ply") as r:
        for x in qs:
            img = load_image(x.image, x.camera).mean(-1)
            moved = offset_poses(x.gt_world_from_cam[None], rng, 0.1, 3.0)[0]
            ren = r.render(invert_pose(np.stack([x.gt_world_from_cam, moved])), x.camera)
            ncc = []
            for k in range(2):
                m = ren.depth[k] > 0
                a, b = img[m], ren.rgb[k].mean(-1)[m]
                ncc.append(float(np.mean((a - a.mean()) * (b - b.mean())) / (a.std() * b.std())))
            assert ncc[0] > 0.5
            wins += ncc[0] > ncc[1]
    assert wins >= len(qs) - 1


def test_cli(tmp_path, capsys):
    pytest.importorskip("open3d")
    from mcloc_ros.cli import main as cli_main

    rc = cli_main(["make-scene", "--kind", "room-fused", "--out", str(tmp_path / "s"), "--n-queries", "2",
                   "--frames", "20", "--voxel-m", "0.08", "--max-depth-m", "3.0", "--width", "80", "--height", "60",
                   "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "room-fused scene" in text and "% of the true surface empty" in text
    meta = json.loads((tmp_path / "s" / "scene.json").read_text())
    assert meta["fusion"]["sensor"]["max_depth_m"] == 3.0 and meta["fusion"]["voxel_m"] == 0.08
    assert not (tmp_path / "s" / "frames").exists()
    assert cli_main(["make-scene", "--kind", "room", "--out", str(tmp_path / "r"), "--voxel-m", "0.05",
                     "--no-progress"]) == 1
    assert "only for the fused kinds" in capsys.readouterr().out
