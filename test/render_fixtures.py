"""Real meshes for the renderer tests: the synthetic street as make-scene writes it (textured
GLB, vertex-coloured PLY, raw PLY, and the textured mesh re-exported as OBJ + MTL), and a
TSDF mesh fused from real SUN3D frames (vertex colours, ~100k triangles at 1.5 cm)."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.ndimage import binary_dilation, maximum_filter, minimum_filter

from mcloc_ros.geometry import invert_pose, perturb_poses


def sun3d_dir() -> Path:
    env = os.environ.get("MCLOC_SUN3D_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "shared" / "data" / "sun3d_studyroom"


def make_street(out: Path) -> dict:
    """Street meshes in ``out`` and cam_from_world views (12, 4, 4) at the queries' true and
    initial poses; returns {"glb", "ply_colour", "ply_raw", "obj", "views", "camera"}."""
    from mcloc_ros.queries import load_queries
    from mcloc_ros.scenes import make_scene

    qpath = make_scene("street", out, n_queries=6, seed=4, width=160, height=120)
    qs = load_queries(qpath)
    obj_dir = out / "obj"
    obj_dir.mkdir()
    trimesh.load_scene(str(out / "mesh.glb")).export(obj_dir / "street.obj")
    views = invert_pose(np.stack([q.gt_world_from_cam for q in qs] + [q.world_from_cam for q in qs]))
    return {"glb": out / "mesh.glb", "ply_colour": out / "mesh_colour.ply", "ply_raw": out / "mesh_raw.ply",
            "obj": obj_dir / "street.obj", "views": views, "camera": qs[0].camera}


def fuse_sun3d(out: Path, n_frames: int = 10, voxel_m: float = 0.015) -> dict:
    """TSDF mesh of the first ``n_frames`` frames of SUN3D fragment 2 (every 5th held out) and
    views around the held-out frames (4 perturbed poses each, like particle-filter candidates)."""
    pytest.importorskip("open3d", reason="TSDF fusion needs `pip install open3d-cpu` (+ apt libusb-1.0-0)")
    from mcloc_ros.geometry import Camera
    from mcloc_ros.rgbd import list_frames, read_intrinsics
    from mcloc_ros.tools.mesh_from_rgbd import main as mesh_main

    data = sun3d_dir()
    if not (data / "fragment-2-rgbd-frames").is_dir():
        pytest.skip(f"SUN3D study-room data not found at {data} (set MCLOC_SUN3D_DIR)")
    frames_dir = out / "frames"
    frames_dir.mkdir()
    for f in list_frames(data / "fragment-2-rgbd-frames")[:n_frames]:
        for p in (f.color_path, f.depth_path, f.pose_path):
            shutil.copy(p, frames_dir / p.name)
    mesh = out / "mesh.ply"
    info = mesh_main(frames_dir, data / "camera-intrinsics.txt", mesh, voxel_m=voxel_m, exclude_every=5,
                     max_depth_m=4.0, progress=False)
    frames = {f.name: f for f in list_frames(frames_dir)}
    held = np.stack([frames[n].world_from_cam() for n in info["held_out_frames"]])
    rng = np.random.default_rng(0)
    views = invert_pose(perturb_poses(np.repeat(held, 4, axis=0), rng, 0.1, 0.03, 5.0, "y"))
    K = read_intrinsics(data / "camera-intrinsics.txt")
    return {"ply_colour": mesh, "views": views, "camera": Camera.from_K(K, 640, 480), "info": info}


def edges(depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N, H, W) pixels within one pixel of a silhouette or of a depth step of more than 5 %."""
    k = np.ones((1, 3, 3), bool)
    far = maximum_filter(depth, footprint=k)
    near = minimum_filter(np.where(mask, depth, np.inf), footprint=k)
    e = (far > 1.05 * near) | (binary_dilation(mask, k) & ~mask) | (mask & ~minimum_filter(mask, footprint=k))
    return binary_dilation(e, k)


def agreement(ref, out, ref_edges: np.ndarray) -> tuple[float, float]:
    """(share of non-edge pixels within 8 grey levels in every channel, share of non-edge pixels
    whose masks agree) between two RenderOutputs."""
    diff = np.abs(out.rgb.astype(int) - ref.rgb.astype(int)).max(axis=-1)
    keep = ~ref_edges
    return float((diff <= 8)[keep].mean()), float((out.mask == ref.mask)[keep].mean())
