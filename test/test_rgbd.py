"""TSDF fusion of real SUN3D frames: the fused mesh, rendered at a frame's pose, reproduces
that frame's depth; reader errors name the bad path."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from mcloc_ros.geometry import Camera, invert_pose, look_at
from mcloc_ros.rgbd import (RGBDError, estimate_up_axis, list_frames, read_intrinsics, read_pose,
                            split_every)

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

VOXEL_M = 0.025


def sun3d_dir() -> Path | None:
    env = os.environ.get("MCLOC_SUN3D_DIR")
    if env:
        return Path(env)
    # <repo>/test/this_file -> <repo>/../shared/data/sun3d_studyroom
    return Path(__file__).resolve().parents[2] / "shared" / "data" / "sun3d_studyroom"


def _require_data() -> Path:
    d = sun3d_dir()
    if d is None or not (d / "fragment-2-rgbd-frames").is_dir():
        pytest.skip(f"SUN3D study-room data not found at {d} (set MCLOC_SUN3D_DIR)")
    return d


@pytest.fixture(scope="module")
def fused(tmp_path_factory):
    """10 frames of fragment 2, every 5th held out (8 fused, 2 held out), 2.5 cm voxels."""
    pytest.importorskip("open3d", reason="TSDF fusion needs `pip install open3d-cpu` (+ apt libusb-1.0-0)")
    from mcloc_ros.tools.mesh_from_rgbd import main as mesh_main

    data = _require_data()
    frames_dir = tmp_path_factory.mktemp("frames")
    for f in list_frames(data / "fragment-2-rgbd-frames")[:10]:
        for p in (f.color_path, f.depth_path, f.pose_path):
            shutil.copy(p, frames_dir / p.name)
    out = tmp_path_factory.mktemp("mesh") / "mesh.ply"
    info = mesh_main(frames_dir, data / "camera-intrinsics.txt", out, voxel_m=VOXEL_M,
                     exclude_every=5, progress=False)
    return frames_dir, data / "camera-intrinsics.txt", out, info


def _depth_error(mesh_path: Path, frame, K: np.ndarray) -> tuple[float, float]:
    """(median |rendered - measured| depth over pixels valid in both (m), fraction of the
    measured valid pixels that the render covers)."""
    from mcloc_ros.render import Renderer

    depth = frame.depth_m()
    h, w = depth.shape
    cam = Camera.from_K(K, w, h)
    with Renderer(mesh_path) as r:
        out = r.render(invert_pose(frame.world_from_cam())[None], cam)
    rd = out.depth[0]
    valid = (depth > 0) & (depth < 6.0)
    both = valid & (rd > 0)
    return float(np.median(np.abs(rd[both] - depth[both]))), float(both.sum() / valid.sum())


def test_sidecar_lists_fused_and_held_out_frames(fused):
    frames_dir, _, out, info = fused
    side = json.loads(Path(str(out) + ".json").read_text())
    assert side == json.loads(json.dumps(info))
    names = [f.name for f in list_frames(frames_dir)]
    assert side["held_out_frames"] == [names[4], names[9]]
    assert side["fused_frames"] == [n for n in names if n not in side["held_out_frames"]]
    assert side["n_fused"] == 8 and side["n_frames"] == 10 and side["voxel_m"] == VOXEL_M
    assert side["n_triangles"] > 1000
    assert side["up_axis"] == "y"  # SUN3D: camera y (down) is mostly world -y


def test_render_at_fused_frame_reproduces_its_depth(fused):
    frames_dir, k_path, out, info = fused
    K = read_intrinsics(k_path)
    frame = next(f for f in list_frames(frames_dir) if f.name == info["fused_frames"][2])
    err, cover = _depth_error(out, frame, K)
    assert err < 0.6 * VOXEL_M, f"median depth error {err:.4f} m vs voxel {VOXEL_M} m"
    assert cover > 0.8, f"render covers only {cover:.0%} of the measured pixels"


def test_render_at_held_out_frame_reproduces_its_depth(fused):
    frames_dir, k_path, out, info = fused
    K = read_intrinsics(k_path)
    frame = next(f for f in list_frames(frames_dir) if f.name == info["held_out_frames"][0])
    err, cover = _depth_error(out, frame, K)
    assert err < 1.0 * VOXEL_M, f"median depth error {err:.4f} m vs voxel {VOXEL_M} m"
    assert cover > 0.6


def test_wrong_pose_does_not_reproduce_depth(fused):
    """The depth check is discriminative: 20 cm sideways, the error is far above the voxel."""
    frames_dir, k_path, out, info = fused
    K = read_intrinsics(k_path)
    frame = next(f for f in list_frames(frames_dir) if f.name == info["fused_frames"][2])

    class Moved:
        def depth_m(self):
            return frame.depth_m()

        def world_from_cam(self):
            T = frame.world_from_cam().copy()
            T[:3, 3] += 0.2 * T[:3, 0]
            return T

    err, _ = _depth_error(out, Moved(), K)
    assert err > 2 * VOXEL_M


def test_tool_refuses_to_overwrite(fused):
    from mcloc_ros.tools.mesh_from_rgbd import main as mesh_main

    frames_dir, k_path, out, _ = fused
    with pytest.raises(FileExistsError, match="overwrite"):
        mesh_main(frames_dir, k_path, out, voxel_m=VOXEL_M, progress=False)


def test_missing_pose_file_names_the_path(tmp_path):
    data = _require_data()
    f = list_frames(data / "fragment-2-rgbd-frames")[0]
    shutil.copy(f.color_path, tmp_path / f.color_path.name)
    shutil.copy(f.depth_path, tmp_path / f.depth_path.name)
    with pytest.raises(RGBDError, match=str(tmp_path / f"{f.name}.pose.txt")):
        list_frames(tmp_path)


def test_malformed_files_raise(tmp_path):
    bad = tmp_path / "K.txt"
    bad.write_text("1 2 3\n4 5 6\n")
    with pytest.raises(RGBDError, match="K.txt"):
        read_intrinsics(bad)
    pose = tmp_path / "p.txt"
    pose.write_text("\n".join(" ".join(str(v) for v in row) for row in 2 * np.eye(4)))
    with pytest.raises(RGBDError, match="not a rigid"):
        read_pose(pose)
    with pytest.raises(RGBDError, match="does not exist"):
        list_frames(tmp_path / "nope")
    with pytest.raises(RGBDError, match="no 'frame-"):
        list_frames(tmp_path)


def test_split_and_up_axis():
    frames = list(range(12))
    fused, held = split_every(frames, 4)
    assert held == [3, 7, 11] and fused == [0, 1, 2, 4, 5, 6, 8, 9, 10]
    assert split_every(frames, 0) == (frames, [])
    with pytest.raises(RGBDError):
        split_every(frames, 1)
    eyes = np.array([[0.0, 0, 1.5], [1, 0, 1.4], [2, 1, 1.6]])
    for up in ("z", "-y", "x"):
        axis, angle = estimate_up_axis(look_at(eyes, eyes + _horizontal(up), up=up))
        assert axis == up and angle < 1e-6


def _horizontal(up: str) -> np.ndarray:
    return {"z": np.array([1.0, 0, 0]), "-y": np.array([0, 0, 1.0]), "x": np.array([0, 1.0, 0])}[up]


def test_cli_simplifies_and_keeps_colours(fused, tmp_path):
    import trimesh

    from mcloc_ros.cli import main as cli_main

    frames_dir, k_path, _, _ = fused
    out = tmp_path / "small.ply"
    rc = cli_main(["mesh-from-rgbd", "--frames", str(frames_dir), "--intrinsics", str(k_path), "--out", str(out),
                   "--voxel-m", "0.04", "--simplify-to", "3000", "--no-progress"])
    assert rc == 0
    info = json.loads(Path(str(out) + ".json").read_text())
    m = trimesh.load(out, process=False)
    assert len(m.faces) == info["n_triangles"] <= 3000 < info["n_triangles_before_simplify"]
    colours = np.asarray(m.visual.vertex_colors)[:, :3]
    assert colours.std() > 10  # real photo colours, not a flat default
    # The simplified mesh still lies on the frames' depth: median distance within 2 voxels.
    K = read_intrinsics(k_path)
    from mcloc_ros.rgbd import frame_to_mesh_distance

    d = frame_to_mesh_distance(m, list_frames(frames_dir)[0], K)
    assert np.median(d) < 0.08
    assert cli_main(["mesh-from-rgbd", "--frames", str(frames_dir), "--intrinsics", str(k_path),
                     "--out", str(out), "--no-progress"]) == 1  # exists, no --overwrite


def test_tiled_fusion_matches_one_volume(fused):
    """A volume cut into tiles on the same voxel lattice gives the same surface as one cube
    (Open3D's float arithmetic differs a little with the tile's origin)."""
    pytest.importorskip("open3d")
    from scipy.spatial import cKDTree

    from mcloc_ros.rgbd import fuse_tsdf

    frames_dir, k_path, _, _ = fused
    K = read_intrinsics(k_path)
    frames = list_frames(frames_dir)[:6]
    one = fuse_tsdf(frames, K, voxel_m=0.05, progress=False, tile_side=512)
    tiled = fuse_tsdf(frames, K, voxel_m=0.05, progress=False, tile_side=40)
    assert abs(len(tiled.faces) - len(one.faces)) < 0.01 * len(one.faces)
    for a, b in ((one, tiled), (tiled, one)):
        d, _ = cKDTree(np.asarray(a.vertices)).query(np.asarray(b.vertices))
        assert np.mean(d < 0.005) > 0.99 and np.percentile(d, 99.9) < 0.05
