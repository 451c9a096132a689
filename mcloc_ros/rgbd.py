"""Posed RGB-D frames in the SUN3D / 3DMatch layout and their TSDF fusion into a mesh.

Layout: a folder of ``frame-XXXXXX.color.png`` (RGB), ``frame-XXXXXX.depth.png`` (uint16,
millimetres, 0 = no reading) and ``frame-XXXXXX.pose.txt`` (4x4 world_from_cam, metres,
OpenCV camera axes), plus a 3x3 intrinsics text file shared by colour and depth.
Fusion uses Open3D (optional extra, imported lazily) with a ``UniformTSDFVolume``; its
``ScalableTSDFVolume`` returned empty meshes on the development machine.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

__all__ = [
    "RGBDError",
    "Open3DMissingError",
    "RGBDFrame",
    "list_frames",
    "read_intrinsics",
    "read_pose",
    "read_depth_m",
    "read_color",
    "split_every",
    "estimate_up_axis",
    "backproject",
    "fusion_bounds",
    "fuse_tsdf",
    "simplify_mesh",
    "frame_to_mesh_distance",
    "mesh_alignment",
]

_FRAME_RE = re.compile(r"^(frame-\d+)\.color\.png$")
# Largest voxel grid side accepted (a uniform volume holds side^3 voxels of ~20 bytes).
MAX_GRID_SIDE = 640


class RGBDError(ValueError):
    """A frame folder, frame file or intrinsics file is missing or malformed (names the path)."""


class Open3DMissingError(ImportError):
    """Open3D, needed for TSDF fusion, is not importable."""


@dataclass(frozen=True)
class RGBDFrame:
    """One posed RGB-D frame on disk; ``name`` is e.g. ``frame-003160``."""

    name: str
    color_path: Path
    depth_path: Path
    pose_path: Path

    @property
    def index(self) -> int:
        """Frame number in the original sequence (the digits of the name)."""
        return int(self.name.split("-")[-1])

    def world_from_cam(self) -> np.ndarray:
        """(4, 4) world_from_cam, OpenCV axes, metres."""
        return read_pose(self.pose_path)

    def depth_m(self) -> np.ndarray:
        """(H, W) float32 depth in metres along the optical axis, 0 = invalid."""
        return read_depth_m(self.depth_path)

    def color(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        return read_color(self.color_path)


def list_frames(frames_dir: str | Path) -> list[RGBDFrame]:
    """All frames of a SUN3D-layout folder, sorted by name; every frame needs all three files."""
    d = Path(frames_dir)
    if not d.is_dir():
        raise RGBDError(f"frames folder '{d}' does not exist or is not a folder")
    frames = []
    for p in sorted(d.iterdir()):
        m = _FRAME_RE.match(p.name)
        if not m:
            continue
        name = m.group(1)
        f = RGBDFrame(name, p, d / f"{name}.depth.png", d / f"{name}.pose.txt")
        for q in (f.depth_path, f.pose_path):
            if not q.is_file():
                raise RGBDError(f"frame {name}: missing file '{q}'")
        frames.append(f)
    if not frames:
        raise RGBDError(f"no 'frame-XXXXXX.color.png' files in '{d}'")
    return frames


def _read_matrix(path: Path, shape: tuple[int, int], what: str) -> np.ndarray:
    path = Path(path)
    try:
        M = np.loadtxt(path, dtype=float)
    except OSError as err:
        raise RGBDError(f"cannot read {what} file '{path}': {err}") from err
    except ValueError as err:
        raise RGBDError(f"{what} file '{path}' is not a matrix of numbers: {err}") from err
    if M.shape != shape or not np.all(np.isfinite(M)):
        raise RGBDError(f"{what} file '{path}': expected a finite {shape[0]}x{shape[1]} matrix, got shape {M.shape}")
    return M


def read_intrinsics(path: str | Path) -> np.ndarray:
    """(3, 3) calibration matrix K (pixels) from a whitespace-separated text file."""
    K = _read_matrix(Path(path), (3, 3), "intrinsics")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise RGBDError(f"intrinsics file '{path}': not a pinhole K matrix: {K.tolist()}")
    return K


def read_pose(path: str | Path) -> np.ndarray:
    """(4, 4) world_from_cam from a text file; checks the rotation is orthonormal (to 1e-3)
    and returns it snapped to the nearest rotation matrix."""
    T = _read_matrix(Path(path), (4, 4), "pose")
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6) or not np.allclose(R.T @ R, np.eye(3), atol=1e-3):
        raise RGBDError(f"pose file '{path}': not a rigid 4x4 transform: {T.tolist()}")
    # Files keep ~6 decimals: snap R to the nearest rotation so that pose math stays exact.
    U, _, Vt = np.linalg.svd(R)
    T[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return T


def read_depth_m(path: str | Path) -> np.ndarray:
    """(H, W) float32 metres from a uint16 millimetre PNG (0 stays 0 = invalid)."""
    from PIL import Image

    path = Path(path)
    try:
        with Image.open(path) as im:
            a = np.asarray(im)
    except (OSError, ValueError) as err:
        raise RGBDError(f"cannot read depth image '{path}': {err}") from err
    if a.ndim != 2 or a.dtype not in (np.uint16, np.int32, np.uint32):
        raise RGBDError(f"depth image '{path}': expected a single-channel 16-bit PNG, got {a.dtype} {a.shape}")
    return a.astype(np.float32) / 1000.0


def read_color(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    from PIL import Image

    path = Path(path)
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except (OSError, ValueError) as err:
        raise RGBDError(f"cannot read colour image '{path}': {err}") from err


def split_every(frames: Sequence[RGBDFrame], every: int) -> tuple[list[RGBDFrame], list[RGBDFrame]]:
    """(fused, held_out): every ``every``-th frame (the 5th, 10th, ... for 5) is held out;
    ``every <= 0`` holds out nothing."""
    if every <= 0:
        return list(frames), []
    if every == 1:
        raise RGBDError("exclude_every=1 would hold out every frame and leave nothing to fuse")
    held = [f for i, f in enumerate(frames) if (i + 1) % every == 0]
    fused = [f for i, f in enumerate(frames) if (i + 1) % every != 0]
    return fused, held


def estimate_up_axis(world_from_cam: np.ndarray) -> tuple[str, float]:
    """World vertical from camera poses: the signed world axis closest to the mean of the
    cameras' up directions (-y of the OpenCV camera). Returns (axis like 'y' or '-z',
    angle in degrees between that axis and the mean camera up)."""
    T = np.asarray(world_from_cam, dtype=float).reshape(-1, 4, 4)
    up = -T[:, :3, 1].mean(axis=0)
    up /= max(np.linalg.norm(up), 1e-12)
    k = int(np.argmax(np.abs(up)))
    axis = ("-" if up[k] < 0 else "") + "xyz"[k]
    angle = float(np.degrees(np.arccos(np.clip(abs(up[k]), -1.0, 1.0))))
    return axis, angle


def backproject(depth_m: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray | None = None,
                stride: int = 1, max_depth_m: float = np.inf) -> np.ndarray:
    """(M, 3) points of the valid pixels of a (H, W) depth map (every ``stride``-th pixel),
    in camera coordinates or, with ``world_from_cam`` (4, 4), in world coordinates."""
    d = np.asarray(depth_m, dtype=float)[::stride, ::stride]
    v, u = np.mgrid[0:depth_m.shape[0]:stride, 0:depth_m.shape[1]:stride]
    ok = (d > 0) & (d <= max_depth_m)
    z = d[ok]
    x = (u[ok] - K[0, 2]) / K[0, 0] * z
    y = (v[ok] - K[1, 2]) / K[1, 1] * z
    P = np.stack([x, y, z], axis=-1)
    if world_from_cam is not None:
        T = np.asarray(world_from_cam, dtype=float)
        P = P @ T[:3, :3].T + T[:3, 3]
    return P


def fusion_bounds(frames: Iterable[RGBDFrame], K: np.ndarray, max_depth_m: float,
                  margin_m: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box (min (3,), max (3,), metres, world) holding the frames' depth points
    (0.2 / 99.8 percentiles, so that stray readings do not inflate it) plus ``margin_m``."""
    pts = [backproject(f.depth_m(), K, f.world_from_cam(), stride=8, max_depth_m=max_depth_m) for f in frames]
    P = np.concatenate([p for p in pts if len(p)] or [np.zeros((0, 3))])
    if len(P) == 0:
        raise RGBDError(f"no valid depth within {max_depth_m} m in any frame")
    lo = np.percentile(P, 0.2, axis=0) - margin_m
    hi = np.percentile(P, 99.8, axis=0) + margin_m
    return lo, hi


def _import_open3d():
    try:
        import open3d as o3d  # noqa: PLC0415 (optional extra, imported lazily)
    except ImportError as err:
        raise Open3DMissingError(
            "TSDF fusion needs Open3D: `pip install open3d-cpu` (or `open3d`) and, on Debian, "
            f"`apt-get install libusb-1.0-0` for its native library ({err})") from err
    return o3d


def fuse_tsdf(frames: Sequence[RGBDFrame], K: np.ndarray, voxel_m: float = 0.02,
              max_depth_m: float = 6.0, trunc_voxels: float = 4.0, progress: bool = True):
    """TSDF-fuse posed RGB-D frames into a vertex-coloured ``trimesh.Trimesh`` (world frame,
    metres). K: (3, 3) for colour and depth (registered); depth beyond ``max_depth_m`` is
    ignored; truncation distance ``trunc_voxels * voxel_m``."""
    import trimesh
    from tqdm import tqdm

    if voxel_m <= 0 or not np.isfinite(voxel_m):
        raise RGBDError(f"voxel size must be a positive number of metres, got {voxel_m}")
    if max_depth_m <= 0:
        raise RGBDError(f"max depth must be positive, got {max_depth_m}")
    if not frames:
        raise RGBDError("no frames to fuse")
    o3d = _import_open3d()
    lo, hi = fusion_bounds(frames, K, max_depth_m, margin_m=2 * trunc_voxels * voxel_m)
    side = int(np.ceil((hi - lo).max() / voxel_m))
    if side > MAX_GRID_SIDE:
        raise RGBDError(
            f"the scene spans {(hi - lo).max():.2f} m: {side}^3 voxels at {voxel_m} m exceed the "
            f"{MAX_GRID_SIDE}^3 limit; use a larger voxel or a smaller max depth")
    length = side * voxel_m
    origin = (lo + hi) / 2 - length / 2  # cube centred on the box
    volume = o3d.pipelines.integration.UniformTSDFVolume(
        length=length, resolution=side, sdf_trunc=trunc_voxels * voxel_m,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8, origin=origin.reshape(3, 1))
    first = frames[0].color()
    h, w = first.shape[:2]
    intr = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    for f in tqdm(frames, desc="TSDF fusion", unit="frame", disable=not progress):
        color, depth = f.color(), f.depth_m()
        if color.shape[:2] != (h, w) or depth.shape != (h, w):
            raise RGBDError(f"frame {f.name}: colour {color.shape[:2]} / depth {depth.shape} differ from {(h, w)}")
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(color)), o3d.geometry.Image(np.ascontiguousarray(depth)),
            depth_scale=1.0, depth_trunc=float(max_depth_m), convert_rgb_to_intensity=False)
        volume.integrate(rgbd, intr, np.linalg.inv(f.world_from_cam()))
    m = volume.extract_triangle_mesh()
    V = np.asarray(m.vertices)
    F = np.asarray(m.triangles)
    if len(F) == 0:
        raise RGBDError("TSDF fusion produced an empty mesh (check poses, depth units and max depth)")
    C = np.clip(np.asarray(m.vertex_colors) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return trimesh.Trimesh(V, F, vertex_colors=np.concatenate([C, np.full((len(C), 1), 255, np.uint8)], 1),
                           process=False)


def simplify_mesh(mesh, n_triangles: int):
    """Quadric decimation (fast-simplification) to about ``n_triangles``; vertex colours are
    carried over from the nearest original vertex. Returns a new ``trimesh.Trimesh``."""
    import fast_simplification
    import trimesh
    from scipy.spatial import cKDTree

    if n_triangles <= 0:
        raise RGBDError(f"target triangle count must be positive, got {n_triangles}")
    F = np.asarray(mesh.faces)
    if n_triangles >= len(F):
        return mesh
    V = np.asarray(mesh.vertices, dtype=np.float64)
    V2, F2 = fast_simplification.simplify(V, F.astype(np.int64), target_reduction=1.0 - n_triangles / len(F))
    colors = np.asarray(mesh.visual.vertex_colors)
    _, idx = cKDTree(V).query(V2)
    return trimesh.Trimesh(V2, F2, vertex_colors=colors[idx], process=False)


def frame_to_mesh_distance(mesh, frame: RGBDFrame, K: np.ndarray, stride: int = 4,
                           max_depth_m: float = 6.0) -> np.ndarray:
    """(M,) distances (m) from a frame's depth points, moved to world with its pose, to the
    nearest mesh vertex: a renderer-free check that a frame agrees with a mesh (e.g. one
    fused from another fragment)."""
    from scipy.spatial import cKDTree

    P = backproject(frame.depth_m(), K, frame.world_from_cam(), stride=stride, max_depth_m=max_depth_m)
    d, _ = cKDTree(np.asarray(mesh.vertices)).query(P)
    return d


def mesh_alignment(mesh_src, mesh_dst, max_dist_m: float = 0.1, sample_m: float = 0.03) -> dict:
    """Rigid ICP (point-to-plane, Open3D) of one mesh's vertices onto another's, to check
    whether two fragments share a world frame. Returns {"dst_from_src": (4, 4) list,
    "trans_m", "rot_deg" (size of the correction), "fitness" (fraction of source points
    matched within ``max_dist_m``), "rmse_m"}."""
    from .geometry import pose_errors

    o3d = _import_open3d()
    clouds = []
    for m in (mesh_src, mesh_dst):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(m.vertices, dtype=float)))
        pc = pc.voxel_down_sample(sample_m)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * sample_m, max_nn=30))
        clouds.append(pc)
    reg = o3d.pipelines.registration.registration_icp(
        clouds[0], clouds[1], max_dist_m, np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPlane())
    T = np.asarray(reg.transformation)
    t, r = pose_errors(T, np.eye(4))
    return {"dst_from_src": T.tolist(), "trans_m": float(t), "rot_deg": float(r),
            "fitness": float(reg.fitness), "rmse_m": float(reg.inlier_rmse)}
