"""Synthetic-but-realistic scenes: the street and the room fused back into a TSDF mesh from
their own rendered depth, as a user with an RGB-D camera would map them.

A camera walks a smooth trajectory through the textured scene (:func:`fusion_trajectory`);
at each pose the textured mesh is rendered (colour and depth) at the sensor's resolution, the
depth goes through a sensor model (:func:`sensor_depth`: noise growing with depth squared,
disparity quantisation, a depth cut-off, holes at depth edges, at grazing angles and in
random blobs) and the colour through a mild camera response. The frames are written in the
SUN3D layout and fused by the same code as the real scenes (``mcloc mesh-from-rgbd``,
:func:`mcloc_ros.rgbd.fuse_tsdf`, Open3D UniformTSDFVolume); every ``exclude_every``-th pose
is held out of the fusion and its textured render, with the camera-like :func:`domain_shift`,
is a query with exact ground truth. The frames are fused at their poses with a smooth
mapping error (centimetre, fraction of a degree), as SLAM / SfM poses of real RGB-D scans.
The fused mesh therefore has what a real one has: holes, blur and centimetres of geometric
error, while the truth of the queries is known exactly.

Sensor figures: the Kinect v1's random depth error grows quadratically to about 4 cm at 5 m
and its depth resolution (disparity steps of 1/8 px, baseline 7.5 cm, f about 580 px) to
about 7 cm at 5 m (Khoshelham and Elberink, Sensors 2012). The room uses that sensor with a
4 m cut-off; the street, whose facades lie 4-12 m from the road, a longer-baseline outdoor
RGB-D camera with an 8 m cut-off (noise 0.8e-3 z^2: 5 cm at 8 m).
"""
from __future__ import annotations

import inspect
import json
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..geometry import Camera, invert_pose, look_at
from .appearance import domain_shift
from .cameras import default_camera
from .layout import check_kind

__all__ = ["FUSED_KINDS", "SensorConf", "SENSORS", "FUSION_DEFAULTS", "sensor_camera", "sensor_depth",
           "fusion_trajectory", "mapping_pose_error", "fused_mesh_checks", "make_fused_scene", "split_fused_kind"]

FUSED_KINDS = ("street-fused", "room-fused")


@dataclass(frozen=True)
class SensorConf:
    """An RGB-D sensor: image size and field of view, range, noise and dropouts.

    Axial noise std ``noise_per_m2 * z^2`` (m); depth quantised in disparity (``fx *
    baseline_m / z`` in steps of ``disparity_step_px``); no reading nearer than
    ``min_depth_m`` or beyond ``max_depth_m``, within ``edge_px`` pixels of a depth jump of
    more than ``edge_jump_m + edge_jump_rel * z`` (or of the background), with a probability
    rising from 0 at ``grazing_start_deg`` to 1 at ``grazing_full_deg`` between the view ray
    and the surface normal, at random pixels (``dropout_rate``) and in random blobs (about
    ``blob_fraction`` of the image, ``blob_px`` across). Systematic error: depth scaled by
    ``1 + depth_bias_rel + depth_bias_radial_rel * r^2`` (r = 1 at the image corners), as
    the uncalibrated depth distortion of such sensors.
    """

    width: int = 640
    height: int = 480
    fx_px: float = 580.0
    min_depth_m: float = 0.4
    max_depth_m: float = 4.0
    noise_per_m2: float = 1.5e-3
    baseline_m: float = 0.075
    disparity_step_px: float = 0.125
    edge_jump_m: float = 0.05
    edge_jump_rel: float = 0.03
    edge_px: int = 2
    grazing_start_deg: float = 70.0
    grazing_full_deg: float = 85.0
    dropout_rate: float = 0.01
    blob_fraction: float = 0.03
    blob_px: float = 6.0
    depth_bias_rel: float = 0.005
    depth_bias_radial_rel: float = 0.01


SENSORS = {
    "room": SensorConf(),
    "street": SensorConf(max_depth_m=8.0, noise_per_m2=0.8e-3, baseline_m=0.15, min_depth_m=0.6),
}
# Trajectory length, voxel and colour response per base kind (make_fused_scene defaults).
FUSION_DEFAULTS = {
    "room": {"n_frames": 300, "voxel_m": 0.02},
    "street": {"n_frames": 480, "voxel_m": 0.05},
}
STREET_SECTION_M = 24.0  # the stretch of street the trajectory walks (x in +-12 m)


def split_fused_kind(kind: str) -> str:
    """'street-fused' -> 'street'; ValueError naming the kind otherwise."""
    if kind not in FUSED_KINDS:
        raise ValueError(f"invalid fused scene kind {kind!r}: expected one of {', '.join(FUSED_KINDS)}")
    return kind[: -len("-fused")]


def sensor_camera(conf: SensorConf) -> Camera:
    """The sensor's pinhole camera (square pixels, principal point at the image centre)."""
    return Camera(float(conf.fx_px), float(conf.fx_px), (conf.width - 1) / 2, (conf.height - 1) / 2,
                  int(conf.width), int(conf.height))


def _normals_cos(depth: np.ndarray, camera: Camera) -> np.ndarray:
    """|cos| of the angle between each pixel's view ray and the surface normal estimated from
    the depth map's neighbours (H, W); 1 where undefined."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    z = depth.astype(np.float64)
    P = np.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], -1)
    du = np.gradient(P, axis=1)
    dv = np.gradient(P, axis=0)
    n = np.cross(du, dv)
    nn = np.linalg.norm(n, axis=-1)
    pn = np.linalg.norm(P, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.abs(np.sum(n * P, axis=-1)) / (nn * pn)
    return np.where((nn > 0) & (pn > 0) & np.isfinite(c), c, 1.0)


def sensor_depth(depth_m: np.ndarray, camera: Camera, rng: np.random.Generator, conf: SensorConf) -> np.ndarray:
    """A true depth map (H, W) float, metres along the optical axis, 0 = nothing, as the
    sensor of ``conf`` would measure it (float32, 0 = no reading); see :class:`SensorConf`."""
    from scipy.ndimage import gaussian_filter, maximum_filter, minimum_filter

    z = np.asarray(depth_m, dtype=np.float64)
    if z.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {z.shape}")
    surf = z > 0
    # Depth jumps, the background counting as far away.
    zf = np.where(surf, z, 1e3)
    jump = maximum_filter(zf, size=3) - minimum_filter(zf, size=3)
    edge = jump > conf.edge_jump_m + conf.edge_jump_rel * zf
    if conf.edge_px > 0:
        edge = maximum_filter(edge, size=2 * int(conf.edge_px) + 1)
    # Grazing angles.
    ang = np.degrees(np.arccos(np.clip(_normals_cos(z, camera), 0.0, 1.0)))
    span = max(conf.grazing_full_deg - conf.grazing_start_deg, 1e-6)
    p_graze = np.clip((ang - conf.grazing_start_deg) / span, 0.0, 1.0)
    graze = rng.random(z.shape) < p_graze
    # Random pixels and blobs (e.g. dark or shiny patches).
    drop = rng.random(z.shape) < conf.dropout_rate
    if conf.blob_fraction > 0:
        field = gaussian_filter(rng.standard_normal(z.shape), conf.blob_px)
        drop |= field > np.quantile(field, 1.0 - conf.blob_fraction)
    ok = surf & (z >= conf.min_depth_m) & (z <= conf.max_depth_m) & ~edge & ~graze & ~drop
    # Systematic distortion, noise growing with z^2, then disparity quantisation.
    h, w = z.shape
    v, u = np.mgrid[0:h, 0:w]
    r2 = ((u - camera.cx) ** 2 + (v - camera.cy) ** 2) / (camera.cx ** 2 + camera.cy ** 2)
    biased = z * (1.0 + conf.depth_bias_rel + conf.depth_bias_radial_rel * r2)
    noisy = biased + rng.standard_normal(z.shape) * conf.noise_per_m2 * z**2
    fb = camera.fx * conf.baseline_m
    with np.errstate(divide="ignore", invalid="ignore"):
        disp = np.round(fb / noisy / conf.disparity_step_px) * conf.disparity_step_px
        zq = fb / disp
    ok &= np.isfinite(zq) & (zq > 0) & (zq <= conf.max_depth_m)
    return np.where(ok, zq, 0.0).astype(np.float32)


def _smooth(rng: np.random.Generator, s: np.ndarray, n_waves: int = 3) -> np.ndarray:
    """A smooth random signal in [-1, 1] over s in [0, 1] (sum of seeded sines)."""
    out = np.zeros_like(s)
    for k in range(n_waves):
        f = rng.uniform(1.0, 4.0) * (k + 1)
        out += np.sin(2 * np.pi * f * s + rng.uniform(0, 2 * np.pi)) / (k + 1)
    return out / sum(1.0 / (k + 1) for k in range(n_waves))


def fusion_trajectory(kind: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 4, 4) world_from_cam, OpenCV axes: a smooth mapping walk through the scene.

    Room: two loops of an ellipse (1.2 x 0.7 m semi-axes, clear of the furniture) at 1.4-1.6 m,
    the first looking out towards the nearer walls, the second diagonally across the room,
    yaw sweeping +-40 deg, pitch -25..0 deg. Street: along the road at y = +1.5 m towards +x
    and back at y = -1.5 m, over the middle 24 m, looking between ahead and the near facade
    (yaw 5-85 deg off the walking direction), pitch 0..10 deg, 1.4-1.6 m high.
    """
    check_kind(kind)
    n = int(n)
    if n < 2:
        raise ValueError(f"a trajectory needs at least 2 poses, got {n}")
    s = np.linspace(0.0, 1.0, n, endpoint=False)
    sweep = np.deg2rad(40.0) * _smooth(rng, s)
    height = 1.5 + 0.1 * _smooth(rng, s)
    if kind == "room":
        theta = 2 * 2 * np.pi * s
        eyes = np.stack([1.2 * np.cos(theta), 0.7 * np.sin(theta), height], -1)
        second = s >= 0.5
        yaw = theta + np.where(second, 0.6 * np.pi, 0.0) + sweep
        pitch = np.deg2rad(-12.5 + 12.5 * _smooth(rng, s))
    else:
        half = STREET_SECTION_M / 2
        first = s < 0.5
        u = np.where(first, s * 2, (s - 0.5) * 2)  # 0..1 along each pass
        x = np.where(first, -half + 2 * half * u, half - 2 * half * u)
        y = np.where(first, 1.5, -1.5)
        eyes = np.stack([x, y, height], -1)
        heading = np.where(first, 0.0, np.pi)
        towards_facade = np.where(first, 1.0, -1.0)  # +y on the first pass, -y on the second
        yaw = heading + towards_facade * (np.deg2rad(45.0) + sweep)
        pitch = np.deg2rad(5.0 + 5.0 * _smooth(rng, s))
    d = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], -1)
    return look_at(eyes, eyes + 3.0 * d, "z")


def mapping_pose_error(world_from_cam: np.ndarray, rng: np.random.Generator, trans_std_m: float,
                       rot_std_deg: float, corr_frames: float = 20.0) -> np.ndarray:
    """(N, 4, 4) poses with a smooth error, as a SLAM / SfM trajectory has: per axis a random
    signal correlated over about ``corr_frames`` poses with std ``trans_std_m`` (centre, world
    axes) and ``rot_std_deg`` (rotation about the world axes)."""
    from scipy.ndimage import gaussian_filter1d

    from ..geometry import rotvec_to_matrix

    T = np.asarray(world_from_cam, dtype=float).copy()
    n = len(T)
    g = gaussian_filter1d(rng.standard_normal((n, 6)), corr_frames, axis=0, mode="nearest")
    g /= np.maximum(g.std(axis=0, keepdims=True), 1e-12)
    T[:, :3, 3] += trans_std_m * g[:, :3]
    T[:, :3, :3] = rotvec_to_matrix(np.deg2rad(rot_std_deg) * g[:, 3:]) @ T[:, :3, :3]
    return T


def _render(renderer, poses: np.ndarray, camera: Camera, depth: bool):
    """Renderer.render, asking for depth where the renderer makes it opt-in."""
    if "depth" in inspect.signature(renderer.render).parameters:
        return renderer.render(invert_pose(poses), camera, depth=depth)
    return renderer.render(invert_pose(poses), camera)


def fused_mesh_checks(truth_mesh: str | Path, fused_mesh: str | Path, poses: np.ndarray, camera: Camera,
                      max_depth_m: float) -> dict:
    """The fused mesh against the truth at (N, 4, 4) world_from_cam views: the share of the
    truth's surface pixels the fused mesh leaves empty (all, and within ``max_depth_m``), and
    |fused - true| depth (m, median and 90th percentile) where both show surface."""
    from ..render import Renderer

    with Renderer(truth_mesh) as rt:
        dt = np.concatenate([_render(rt, poses[i:i + 8], camera, True).depth for i in range(0, len(poses), 8)])
    with Renderer(fused_mesh) as rf:
        df = np.concatenate([_render(rf, poses[i:i + 8], camera, True).depth for i in range(0, len(poses), 8)])
    surf = dt > 0
    near = surf & (dt <= max_depth_m)
    both = surf & (df > 0)
    err = np.abs(df[both] - dt[both])
    per_view = [float(np.mean(df[i][surf[i]] == 0)) if surf[i].any() else 0.0 for i in range(len(poses))]
    return {"holes_share": float(np.mean(df[surf] == 0)) if surf.any() else float("nan"),
            "holes_share_within_range": float(np.mean(df[near] == 0)) if near.any() else float("nan"),
            "holes_share_per_view": per_view,
            "depth_error_median_m": float(np.median(err)) if err.size else float("nan"),
            "depth_error_p90_m": float(np.percentile(err, 90)) if err.size else float("nan"),
            "n_views": int(len(poses)), "max_depth_m": float(max_depth_m)}


def _check_fused_options(n_frames: int, exclude_every: int, n_queries: int, init_trans_m: float,
                         init_rot_deg: float) -> None:
    """ValueError for an option of :func:`make_fused_scene` out of its range."""
    if int(exclude_every) < 2:
        raise ValueError(f"invalid exclude_every {exclude_every}: need >= 2 (every N-th pose is a query)")
    n_held = n_frames // int(exclude_every)
    if int(n_queries) < 1 or int(n_queries) > n_held:
        raise ValueError(f"invalid n_queries {n_queries}: need 1 .. {n_held} ({n_frames} poses, every "
                         f"{exclude_every}-th held out)")
    if init_trans_m < 0 or init_rot_deg < 0:
        raise ValueError(f"invalid initial error {init_trans_m} m / {init_rot_deg} deg: must be >= 0")


def _clear_fused_out(out: Path, overwrite: bool) -> None:
    """FileExistsError where ``out`` holds a fused scene's files and not ``overwrite``; else
    remove its images/ and frames/ and make an empty images/."""
    files = ["mesh.ply", "mesh.ply.json", "mesh_raw.ply", "mesh_truth.glb", "queries.json", "scene.json", "images",
             "frames"]
    existing = [f for f in files if (out / f).exists()]
    if existing and not overwrite:
        raise FileExistsError(f"'{out}' already holds {', '.join(existing)}; pass overwrite=True (--overwrite) "
                              "to replace them")
    for f in ("images", "frames"):
        if (out / f).exists():
            shutil.rmtree(out / f)
    (out / "images").mkdir(parents=True, exist_ok=True)


def _fuse_sensor_frames(kind: str, out: Path, traj: np.ndarray, mapped: np.ndarray, sensor: SensorConf,
                        rng_sensor: np.random.Generator, rng_colour: np.random.Generator, colour_shift: float,
                        voxel_m: float, exclude_every: int, simplify_to: int, keep_frames: bool,
                        progress: bool) -> tuple[dict, float]:
    """Render the sensor frames at the true poses ``traj`` (N, 4, 4), write them (SUN3D layout,
    poses ``mapped``) into OUT/frames or a temporary folder, fuse them into OUT/mesh.ply;
    returns the mesh sidecar and the seconds the frames took."""
    from PIL import Image
    from tqdm import tqdm

    from ..realsets import fuse_rgbd_mesh
    from ..render import Renderer
    from ..rgbd import RGBDError

    n_frames = len(traj)
    cam = sensor_camera(sensor)
    t0 = time.perf_counter()
    tmp = None
    frames_dir = out / "frames"
    if not keep_frames:
        tmp = tempfile.TemporaryDirectory(prefix="mcloc_fused_")
        frames_dir = Path(tmp.name)
    frames_dir.mkdir(parents=True, exist_ok=True)
    try:
        np.savetxt(frames_dir / "camera-intrinsics.txt", cam.K)
        it = tqdm(range(0, n_frames, 8), desc=f"sensor frames ({kind})", unit="batch", disable=not progress)
        with Renderer(out / "mesh_truth.glb") as r:
            for i0 in it:
                batch = _render(r, traj[i0:i0 + 8], cam, True)
                for k in range(len(batch.rgb)):
                    i = i0 + k
                    depth = sensor_depth(batch.depth[k], cam, rng_sensor, sensor)
                    colour = domain_shift(batch.rgb[k], rng_colour, colour_shift)
                    name = f"frame-{i:06d}"
                    Image.fromarray(colour).save(frames_dir / f"{name}.color.png", compress_level=1)
                    Image.fromarray(np.round(depth * 1000.0).astype(np.uint16)).save(
                        frames_dir / f"{name}.depth.png", compress_level=1)
                    np.savetxt(frames_dir / f"{name}.pose.txt", mapped[i])
        sensor_s = time.perf_counter() - t0
        try:
            info = fuse_rgbd_mesh(frames_dir, frames_dir / "camera-intrinsics.txt", out / "mesh.ply",
                                  voxel_m=voxel_m, exclude_every=int(exclude_every), max_depth_m=sensor.max_depth_m,
                                  simplify_to=simplify_to, overwrite=True, progress=progress)
        except RGBDError as err:
            raise ValueError(f"fusing the {kind} scene failed: {err}") from err
    finally:
        if tmp is not None:
            tmp.cleanup()
    return info, sensor_s


def _write_fused_queries(out: Path, kind: str, traj: np.ndarray, pick: np.ndarray, gt: np.ndarray,
                         init: np.ndarray, qcam: Camera, rng_shift: np.random.Generator,
                         domain_shift_strength: float) -> Path:
    """Render the query images (textured, at ``traj[pick]``, then domain_shift) and write
    OUT/queries.json; returns its path."""
    from PIL import Image

    from ..queries import Query, pose_to_json, save_queries
    from ..render import Renderer

    queries = []
    with Renderer(out / "mesh_truth.glb") as r:
        for j, i in enumerate(pick):
            rgb = _render(r, traj[i][None], qcam, False).rgb[0]
            img = domain_shift(rgb, rng_shift, domain_shift_strength)
            path = out / "images" / f"query_{j:03d}.png"
            Image.fromarray(img).save(path)
            queries.append(Query(path, qcam, init[j], {"name": f"{kind}_{j:03d}", "frame": f"frame-{int(i):06d}",
                                                       "gt_world_from_cam": pose_to_json(gt[j])}))
    qpath = out / "queries.json"
    save_queries(qpath, queries)
    return qpath


def make_fused_scene(
    kind: str,
    out_dir: str | Path,
    n_queries: int = 20,
    seed: int = 0,
    width: int = 320,
    height: int = 240,
    init_trans_m: float = 1.5,
    init_rot_deg: float = 10.0,
    n_frames: int | None = None,
    exclude_every: int = 5,
    voxel_m: float | None = None,
    sensor: SensorConf | None = None,
    colour_shift: float = 0.4,
    pose_error_m: float = 0.01,
    pose_error_deg: float = 0.3,
    domain_shift_strength: float = 1.0,
    simplify_to: int = 0,
    keep_frames: bool = False,
    overwrite: bool = False,
    progress: bool = False,
) -> Path:
    """Write a fused scene (``kind``: 'street-fused' or 'room-fused') and its queries into
    ``out_dir``; returns the path of queries.json.

    Files: mesh.ply (the fused TSDF mesh, vertex colours: the mesh to refine against),
    mesh.ply.json (``mesh-from-rgbd``'s sidecar: fused and held-out frames, voxel, seconds),
    mesh_raw.ply (its geometry), mesh_truth.glb (the textured scene it was fused from),
    images/query_NNN.png (textured renders at held-out trajectory poses + domain_shift),
    queries.json (initial poses exactly ``init_trans_m`` / ``init_rot_deg`` from the truth,
    as ``make_scene``), scene.json (settings, sensor, triangle counts, holes
    and geometric error of the fused mesh at the query poses) and, with ``keep_frames``,
    frames/ (the sensor frames, SUN3D layout). Defaults per kind: :data:`FUSION_DEFAULTS`,
    :data:`SENSORS`. The frames are fused at their poses as a mapping system would know them:
    the true trajectory with a smooth error of ``pose_error_m`` / ``pose_error_deg`` std
    (:func:`mapping_pose_error`; the frames' pose.txt hold these); queries keep the exact truth.
    """
    from ..geometry import pose_errors
    from .make import build_scene, free_offsets

    base = split_fused_kind(kind)
    d = FUSION_DEFAULTS[base]
    n_frames = int(d["n_frames"] if n_frames is None else n_frames)
    voxel_m = float(d["voxel_m"] if voxel_m is None else voxel_m)
    sensor = sensor or SENSORS[base]
    _check_fused_options(n_frames, exclude_every, n_queries, init_trans_m, init_rot_deg)
    out = Path(out_dir)
    _clear_fused_out(out, overwrite)

    ss = np.random.SeedSequence([int(seed), 0 if base == "street" else 1, 11])
    rng_traj, rng_sensor, rng_colour, rng_init, rng_shift, rng_map = (np.random.default_rng(s) for s in ss.spawn(6))
    scene = build_scene(base, seed)
    scene.export(out / "mesh_truth.glb")
    traj = fusion_trajectory(base, n_frames, rng_traj)
    mapped = mapping_pose_error(traj, rng_map, pose_error_m, pose_error_deg)
    info, sensor_s = _fuse_sensor_frames(kind, out, traj, mapped, sensor, rng_sensor, rng_colour, colour_shift,
                                         voxel_m, exclude_every, simplify_to, keep_frames, progress)
    import trimesh

    fused = trimesh.load(out / "mesh.ply", process=False)
    trimesh.Trimesh(fused.vertices, fused.faces, process=False).export(out / "mesh_raw.ply")

    fused_idx = np.array([int(n.split("-")[1]) for n in info["fused_frames"]])
    pe_t, pe_r = pose_errors(mapped[fused_idx], traj[fused_idx])
    held = np.array([int(n.split("-")[1]) for n in info["held_out_frames"]])
    pick = held[np.round(np.linspace(0, len(held) - 1, int(n_queries))).astype(int)]
    gt = traj[pick]
    init = free_offsets(scene, gt, rng_init, init_trans_m, init_rot_deg)
    qcam = default_camera(width, height)
    qpath = _write_fused_queries(out, kind, traj, pick, gt, init, qcam, rng_shift, domain_shift_strength)
    checks = fused_mesh_checks(out / "mesh_truth.glb", out / "mesh.ply", gt, qcam, sensor.max_depth_m)
    meta = {
        "kind": kind, "base_kind": base, "seed": int(seed), "up": "z", "units": "m",
        "triangles": {"colour": int(len(fused.faces)), "raw": int(len(fused.faces)),
                      "truth": int(sum(len(g.faces) for g in scene.geometry.values()))},
        "bounds": np.asarray(fused.bounds).tolist(),
        "camera": {"K": [qcam.fx, qcam.fy, qcam.cx, qcam.cy], "width": qcam.width, "height": qcam.height},
        "n_queries": int(n_queries), "init_trans_m": float(init_trans_m), "init_rot_deg": float(init_rot_deg),
        "domain_shift_strength": float(domain_shift_strength),
        "fusion": {"n_frames": n_frames, "exclude_every": int(exclude_every), "n_fused": info["n_fused"],
                   "voxel_m": voxel_m, "sensor": asdict(sensor), "colour_shift": float(colour_shift),
                   "pose_error_std": [float(pose_error_m), float(pose_error_deg)],
                   "pose_error_median": [float(np.median(pe_t)), float(np.median(pe_r))],
                   "sensor_seconds": sensor_s, "fusion_seconds": info["seconds"],
                   "simplify_to": int(simplify_to), "held_out_dist_median_m": info["held_out_dist_median_m"]},
        "checks": checks,
        "files": {"colour": "mesh.ply", "raw": "mesh_raw.ply", "truth": "mesh_truth.glb", "queries": "queries.json",
                  "mesh_info": "mesh.ply.json"},
    }
    (out / "scene.json").write_text(json.dumps(meta, indent=1))
    return qpath

