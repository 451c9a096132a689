"""Real query sets from posed RGB-D frames (SUN3D or TUM RGB-D layout): the mesh fused from
them and the queries of the frames held out of the fusion.

:func:`fuse_rgbd_mesh` (``mcloc mesh-from-rgbd``) writes MESH.ply and the sidecar MESH.ply.json
(layout, fused and held-out frame names, voxel size, frame and triangle counts, world up axis,
the held-out frames' distance to the mesh, TUM association counts). The defaults are the same
for both layouts: what a user gets without tuning.

:func:`make_query_set` (``mcloc make-queries``) reads that sidecar and writes, for the held-out
frames: OUT/queries.json (``mcloc refine`` format, plus ``gt_world_from_cam``, ``name``,
``stamp``, ``up_axis`` and, unless ``with_prior_covariance=False``, ``prior_covariance`` per
query), OUT/images/*.png resized to ``width x height``, OUT/gt.tum and OUT/initial.tum (TUM
trajectories, stamps in seconds: TUM's own, SUN3D frame number / rate), OUT/info.json
(settings, layout, realised start errors) and, with ``bag=True``, OUT/bag (rosbag2: images,
camera info, priors, ground truth; with ``bag_odom_drift`` also /odom, a drifting odometry of
the camera over every posed frame of the sequence, the error model of ``mcloc make-bag``
(:mod:`mcloc_ros.odometry`) scaled by the value; with ``bag_prior_every=N`` a prior on every
N-th held-out frame only, as a retrieval node that answers now and then).

Initial poses, one of:
* exact offsets: the true pose moved by exactly ``trans_m`` and rotated by exactly
  ``rot_deg`` (:func:`mcloc_ros.geometry.offset_poses`, seeded), the vertical part of the move
  Gaussian with the prior covariance's vertical std (``gaussian_vertical``: until 2026-12-17
  the scaled direction put some starts, the first of every set among them, beyond the
  covariance's 99.9 % bound, where a correct landing fails the prior gate);
* retrieval-like (``prior_from_neighbour_s=S``): the pose of the fused (mapping) frame
  nearest in time to S seconds before or after the query (direction drawn per query,
  seeded; the other one where the sequence ends), as an image-retrieval prior would give.
  The prior covariance is then matched to the set's median realised start error.
"""
from __future__ import annotations

import json
import re
import time
from pathlib import Path
from typing import Any

import numpy as np

from .geometry import Camera, offset_poses, pose_errors, up_vector
from .metrics import write_tum
from .queries import Query, pose_to_json, prior_covariance, save_queries
from .rgbd import (RGBDError, estimate_up_axis, frames_to_mesh_distance, fuse_tsdf, load_sequence,
                   parse_frame_ranges, read_intrinsics, simplify_mesh, split_every)

__all__ = ["TRUTH_KINDS", "fuse_rgbd_mesh", "make_query_set", "neighbour_priors", "nearest_views", "mesh_coverage",
           "resize_query_image", "COVER_M", "START_KINDS"]

COVER_M = 0.05  # a query's depth pixel is covered when a mesh surface lies within this (m)
START_KINDS = ("offset", "nearest-mapping")
TRUTH_KINDS = ("dataset", "map")   # the queries' true poses: the sequence's own, or registered to the mesh


def fuse_rgbd_mesh(frames: str | Path, intrinsics: str | Path | None, out: str | Path, voxel_m: float = 0.02,
                   exclude_every: int = 0, max_depth_m: float = 6.0, simplify_to: int = 0,
                   overwrite: bool = False, progress: bool = True, use: str | None = None) -> dict:
    """Fuse the frames of ``frames`` (SUN3D or TUM folder, detected; minus every
    ``exclude_every``-th, the held-out queries) into ``out`` (PLY, world frame of the poses,
    metres, vertex colours); ``intrinsics`` None: the folder's camera-intrinsics.txt (or the
    one beside it). ``use``: fuse only the frames at these positions of the sequence
    (:func:`mcloc_ros.rgbd.parse_frame_ranges`, e.g. ``"0:25"``), all others held out; the
    sidecar then also records ``use`` and the fused positions. The mapping frames' poses
    are referenced by name (``fused_frames``, read from ``frames_dir``). Returns the sidecar dict."""
    out = Path(out)
    info_path = Path(str(out) + ".json")
    if out.suffix.lower() != ".ply":
        raise RGBDError(f"output mesh '{out}' must end in .ply")
    for p in (out, info_path):
        if p.exists() and not overwrite:
            raise FileExistsError(f"'{p}' exists; pass --overwrite to replace it")
    seq = load_sequence(frames)
    if intrinsics is None:
        if seq.intrinsics is None:
            raise RGBDError(f"no camera-intrinsics.txt in or beside '{frames}'; pass the K file (--intrinsics)")
        intrinsics = seq.intrinsics
    K = read_intrinsics(intrinsics)
    all_frames = seq.frames
    if use is not None:
        if exclude_every:
            raise RGBDError(f"give a frame range (use={use!r}) or exclude_every={exclude_every}, not both")
        pos = parse_frame_ranges(use, len(all_frames))
        chosen = set(pos)
        fused = [all_frames[i] for i in pos]
        held = [f for i, f in enumerate(all_frames) if i not in chosen]
    else:
        fused, held = split_every(all_frames, exclude_every)
    t0 = time.perf_counter()
    mesh = fuse_tsdf(fused, K, voxel_m=voxel_m, max_depth_m=max_depth_m, progress=progress)
    n_full = len(mesh.faces)
    if simplify_to and simplify_to < n_full:
        mesh = simplify_mesh(mesh, simplify_to)
    seconds = time.perf_counter() - t0
    up, up_angle = estimate_up_axis(np.stack([f.world_from_cam() for f in all_frames]))
    # Agreement of the held-out frames' depth with the mesh's surface (renderer-free check).
    held_dist = [float(np.median(d)) if d.size else float("nan")
                 for d in frames_to_mesh_distance(mesh, held, K, stride=8, max_depth_m=max_depth_m)]
    out.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(out)
    info = {
        "mesh": out.name,
        "layout": seq.layout,
        "frames_dir": str(Path(frames).resolve()),
        "intrinsics": str(Path(intrinsics).resolve()),
        "voxel_m": voxel_m,
        "max_depth_m": max_depth_m,
        "exclude_every": exclude_every,
        "n_frames": len(all_frames),
        "n_fused": len(fused),
        "fused_frames": [f.name for f in fused],
        "held_out_frames": [f.name for f in held],
        "n_triangles": int(len(mesh.faces)),
        "n_triangles_before_simplify": int(n_full),
        "n_vertices": int(len(mesh.vertices)),
        "bounds_m": np.asarray(mesh.bounds).tolist(),
        "up_axis": up,
        "up_axis_angle_deg": up_angle,
        "held_out_median_dist_to_mesh_m": held_dist,
        "held_out_dist_median_m": float(np.nanmedian(held_dist)) if held_dist else None,
        "frames": seq.stats,
        "seconds": seconds,
    }
    if use is not None:
        info["use"] = use
        info["fused_positions"] = pos
    info_path.write_text(json.dumps(info, indent=1))
    return info


def neighbour_priors(query_stamps_s: np.ndarray, map_stamps_s: np.ndarray, offset_s: float,
                     rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """For each query stamp (Q,), the index into ``map_stamps_s`` (M,) of the mapping frame
    nearest to ``stamp -offset_s`` or ``stamp + offset_s`` (direction drawn per query; the
    other direction where the first target lies beyond the map's span), and the realised
    time offsets map - query (Q,) in seconds."""
    q = np.asarray(query_stamps_s, dtype=float)
    m = np.asarray(map_stamps_s, dtype=float)
    if m.size == 0:
        raise RGBDError("no fused (mapping) frames to take neighbour priors from")
    if not offset_s > 0:
        raise ValueError(f"prior_from_neighbour_s must be positive, got {offset_s}")
    sign = np.where(rng.random(q.size) < 0.5, -1.0, 1.0)
    target = q + sign * offset_s
    beyond = (target < m.min()) | (target > m.max())
    target = np.where(beyond, q - sign * offset_s, target)
    idx = np.argmin(np.abs(m[None, :] - target[:, None]), axis=1)
    return idx, m[idx] - q


def nearest_views(query_T: np.ndarray, map_T: np.ndarray) -> dict[str, np.ndarray]:
    """Per query pose (Q, 4, 4) against the mapping poses (M, 4, 4), world_from_cam: the
    mapping view nearest by camera-centre distance (``index``, ``dist_m``, ``angle_deg``: its
    distance and rotation angle to the query) and the one nearest by rotation angle
    (``angle_index``, ``min_angle_deg``, ``angle_view_dist_m``); ties go to the smaller
    angle (resp. distance). Arrays of (Q,)."""
    q = np.asarray(query_T, dtype=float)
    m = np.asarray(map_T, dtype=float)
    if m.shape[0] == 0:
        raise RGBDError("no mapping frames to measure the nearest view against")
    dist, ang = pose_errors(m[None, :, :, :], q[:, None, :, :])  # (Q, M)
    by_d = np.array([np.lexsort((a, d))[0] for d, a in zip(dist, ang)], dtype=int)
    by_a = np.array([np.lexsort((d, a))[0] for d, a in zip(dist, ang)], dtype=int)
    r = np.arange(q.shape[0])
    return {"index": by_d, "dist_m": dist[r, by_d], "angle_deg": ang[r, by_d],
            "angle_index": by_a, "min_angle_deg": ang[r, by_a], "angle_view_dist_m": dist[r, by_a]}


def mesh_coverage(mesh, frames: list, K: np.ndarray, stride: int = 4, cover_m: float = COVER_M,
                  max_depth_m: float = np.inf) -> np.ndarray:
    """(Q,) share of each frame's valid depth pixels (every ``stride``-th, depth up to
    ``max_depth_m``, moved to the world with the frame's true pose) that have a mesh surface
    within ``cover_m`` (exact point-to-triangle distance, Open3D RaycastingScene; NaN for a
    frame without such depth)."""
    d = frames_to_mesh_distance(mesh, frames, K, stride=stride, max_depth_m=max_depth_m, to="surface")
    return np.array([float(np.mean(x <= cover_m)) if x.size else float("nan") for x in d])


def _summary(v: np.ndarray) -> dict[str, float]:
    v = np.asarray(v, dtype=float)
    return {"median": float(np.nanmedian(v)), "min": float(np.nanmin(v)), "max": float(np.nanmax(v))}


def _views(held: list, gt: np.ndarray, info_in: dict, by_name: dict, mesh_path: Path, K: np.ndarray,
           mesh_info: Path) -> dict:
    """The views record of info.json (per query and summaries: nearest mapping view, mesh
    coverage; ``_start_T`` (Q, 4, 4): the nearest mapping views' poses). RGBDError where the
    sidecar lists no fused frames of the sequence or the mesh is missing."""
    fused_names = [n for n in info_in.get("fused_frames", []) if n in by_name]
    if not fused_names or not mesh_path.is_file():
        what = "no fused (mapping) frames of the sequence" if not fused_names else f"no mesh at '{mesh_path}'"
        raise RGBDError(f"mesh info '{mesh_info}' gives {what}: cannot measure the nearest mapping view "
                        "and the mesh coverage")
    import trimesh

    fused = sorted((by_name[n] for n in fused_names), key=lambda f: f.stamp_s)
    near = nearest_views(gt, np.stack([f.world_from_cam() for f in fused]))
    mesh = trimesh.load(mesh_path, force="mesh", process=False)
    cov = mesh_coverage(mesh, held, K)
    cut = float(info_in.get("max_depth_m") or np.inf)
    cov_cut = mesh_coverage(mesh, held, K, max_depth_m=cut)
    per = []
    for k in range(len(held)):
        per.append({"nearest_view": {"frame": fused[near["index"][k]].name, "dist_m": float(near["dist_m"][k]),
                                     "angle_deg": float(near["angle_deg"][k])},
                    "nearest_angle_view": {"frame": fused[near["angle_index"][k]].name,
                                           "dist_m": float(near["angle_view_dist_m"][k]),
                                           "angle_deg": float(near["min_angle_deg"][k])},
                    "mesh_coverage": float(cov[k]), "mesh_coverage_within_cut": float(cov_cut[k])})
    return {"metric": "nearest by camera-centre distance (angle breaks ties); also the nearest by angle",
            "cover_m": COVER_M, "fusion_depth_cut_m": cut, "per_query": per,
            "start_frames": [fused[i].name for i in near["index"]],
            "dist_m": _summary(near["dist_m"]), "angle_deg": _summary(near["angle_deg"]),
            "min_angle_deg": _summary(near["min_angle_deg"]), "mesh_coverage": _summary(cov),
            "mesh_coverage_within_cut": _summary(cov_cut),
            "_start_T": np.stack([fused[i].world_from_cam() for i in near["index"]])}


def resize_query_image(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """A frame's (H, W, 3) uint8 colour as make-queries writes its query image (PIL box filter)."""
    from PIL import Image

    if (rgb.shape[1], rgb.shape[0]) == (width, height):
        return rgb
    return np.asarray(Image.fromarray(rgb).resize((width, height), Image.Resampling.BOX))


def _check_options(trans_m: float, rot_deg: float, width: int, height: int, rate_hz: float | None,
                   prior_from_neighbour_s: float | None, bag_odom_drift: float | None,
                   bag_prior_every: int) -> None:
    """ValueError for an option of :func:`make_query_set` out of its range."""
    if trans_m < 0 or rot_deg < 0:
        raise ValueError(f"offsets must be >= 0, got trans_m={trans_m}, rot_deg={rot_deg}")
    if width <= 0 or height <= 0:
        raise ValueError(f"invalid output size {width}x{height}")
    if rate_hz is not None and not rate_hz > 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    if prior_from_neighbour_s is not None and not prior_from_neighbour_s > 0:
        raise ValueError(f"prior_from_neighbour_s must be positive seconds, got {prior_from_neighbour_s}")
    if bag_odom_drift is not None and not (bag_odom_drift >= 0 and np.isfinite(bag_odom_drift)):
        raise ValueError(f"bag_odom_drift must be a finite value >= 0, got {bag_odom_drift}")
    if int(bag_prior_every) != bag_prior_every or bag_prior_every < 1:
        raise ValueError(f"bag_prior_every must be an integer >= 1, got {bag_prior_every}")


def _read_mesh_info(mesh_info: Path) -> tuple[dict, list[str]]:
    """The sidecar of ``mcloc mesh-from-rgbd`` and its held-out frame names (RGBDError: none)."""
    try:
        info_in = json.loads(mesh_info.read_text())
        held_names = list(info_in["held_out_frames"])
    except OSError as err:
        raise RGBDError(f"cannot read mesh info '{mesh_info}': {err}") from err
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise RGBDError(f"mesh info '{mesh_info}' has no 'held_out_frames' list: {err}") from err
    if not held_names:
        raise RGBDError(f"mesh info '{mesh_info}' lists no held-out frames (fuse with --exclude-every N)")
    return info_in, held_names


def _held_frames(seq, held_names: list[str], mesh_info: Path, frames: str | Path) -> tuple[dict, list]:
    """The sequence's frames by name and the held-out ones, in stamp order."""
    by_name = {f.name: f for f in seq.frames}
    missing = [n for n in held_names if n not in by_name]
    if missing:
        raise RGBDError(f"held-out frame {missing[0]!r} of '{mesh_info}' is not in '{frames}'")
    held = sorted((by_name[n] for n in held_names), key=lambda f: f.stamp_s)
    return by_name, held


def _intrinsics_path(intrinsics: str | Path | None, info_in: dict, seq, mesh_info: Path,
                     frames: str | Path) -> Path:
    """The K file: ``intrinsics``, else the sidecar's, else the sequence's own."""
    if intrinsics:
        return Path(intrinsics)
    if info_in.get("intrinsics"):
        return Path(info_in["intrinsics"])
    if seq.intrinsics is not None:
        return seq.intrinsics
    raise RGBDError(f"no intrinsics: mesh info '{mesh_info}' names none and '{frames}' has no "
                    "camera-intrinsics.txt in or beside it (pass --intrinsics)")


def _starts(gt: np.ndarray, stamps: np.ndarray, rng: np.random.Generator, trans_m: float, rot_deg: float,
            up: str, prior_from_neighbour_s: float | None, info_in: dict, by_name: dict, mesh_info: Path,
            frames: str | Path) -> tuple[np.ndarray, np.ndarray, dict | None]:
    """Initial poses (Q, 4, 4), their prior covariance (6, 6) and, for neighbour priors, the
    neighbour record of info.json (None for exact offsets)."""
    if prior_from_neighbour_s is None:
        init = offset_poses(gt, rng, trans_m, rot_deg, up=up, gaussian_vertical=True)
        cov = prior_covariance(trans_m, rot_deg, up)
        return init, cov, None
    fused_names = [n for n in info_in.get("fused_frames", []) if n in by_name]
    if not fused_names:
        raise RGBDError(f"mesh info '{mesh_info}' lists no fused frames of '{frames}' to take neighbour "
                        "priors from")
    fused = sorted((by_name[n] for n in fused_names), key=lambda f: f.stamp_s)
    idx, dt = neighbour_priors(stamps, np.array([f.stamp_s for f in fused]), prior_from_neighbour_s, rng)
    init = np.stack([fused[i].world_from_cam() for i in idx])
    te, re = pose_errors(init, gt)
    cov = prior_covariance(float(np.median(te)), float(np.median(re)), up)
    neighbour = {"offset_s": float(prior_from_neighbour_s), "frames": [fused[i].name for i in idx],
                 "dt_s": dt.tolist()}
    return init, cov, neighbour


def _write_queries(out: Path, held: list, init: np.ndarray, gt: np.ndarray, K: np.ndarray, width: int,
                   height: int, up: str, neighbour: dict | None, cov: np.ndarray, with_prior_covariance: bool,
                   progress: bool, per_query: list[dict] | None = None
                   ) -> tuple[list[Query], list[tuple[np.ndarray, Camera]]]:
    """Resize and save the held-out images into OUT/images; returns the queries and, per
    query, the (resized image, camera) for the bag. ``per_query``: extra fields per query
    (appended after the usual ones)."""
    from PIL import Image
    from tqdm import tqdm

    img_dir = out / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    queries, bag_frames = [], []
    for k, (f, T0, Tgt) in enumerate(tqdm(list(zip(held, init, gt)), desc="queries", unit="frame",
                                          disable=not progress)):
        rgb = f.color()
        cam = Camera.from_K(K, rgb.shape[1], rgb.shape[0]).scaled(width, height)
        small = resize_query_image(rgb, width, height)
        img_path = img_dir / f"{f.name}.png"
        Image.fromarray(small).save(img_path)
        extra = {"name": f.name, "stamp": float(f.stamp_s), "gt_world_from_cam": pose_to_json(Tgt), "up_axis": up}
        if neighbour is not None:
            extra["prior_frame"] = neighbour["frames"][k]
        if with_prior_covariance:
            extra["prior_covariance"] = [float(v) for v in cov.ravel()]
        if per_query is not None:
            extra.update(per_query[k])
        queries.append(Query(img_path, cam, T0, extra))
        bag_frames.append((small, cam))
    return queries, bag_frames


def _map_truth(mesh_path: Path, held: list, K: np.ndarray, gt: np.ndarray, max_depth_m: float,
               mesh_info: Path) -> tuple[np.ndarray, dict]:
    """Each held frame's pose registered to the mesh by its depth where trusted, else its own
    pose; and the record of info.json's ``truth``."""
    import trimesh

    from .rgbd import REGISTER_DISTANCES_M, REGISTER_MAX_SHIFT, REGISTER_MIN_FITNESS, registration_target, \
        frame_to_mesh_registration

    if not mesh_path.is_file():
        raise RGBDError(f"mesh info '{mesh_info}': no mesh at '{mesh_path}' to register the queries' depth to")
    mesh = trimesh.load(mesh_path, force="mesh", process=False)
    target = registration_target(mesh)
    out, per = gt.copy(), []
    for k, f in enumerate(held):
        r = frame_to_mesh_registration(mesh, f, K, gt[k], max_depth_m=max_depth_m, target=target)
        if r["trusted"]:
            out[k] = r["world_from_cam"]
        per.append({"registered": r["trusted"], "shift_m": r["trans_m"], "shift_deg": r["rot_deg"],
                    "fitness": r["fitness"], "dataset_world_from_cam": gt[k].reshape(-1).tolist()})
    used = [p for p in per if p["registered"]]
    return out, {"kind": "map", "method": f"point-to-plane ICP of each frame's depth (every 2nd pixel, up to "
                                          f"{max_depth_m:g} m) to the mesh's vertices, at "
                                          f"{', '.join(f'{d:g}' for d in REGISTER_DISTANCES_M)} m",
                 "trusted_when": {"min_fitness": REGISTER_MIN_FITNESS, "max_shift_m": REGISTER_MAX_SHIFT[0],
                                  "max_shift_deg": REGISTER_MAX_SHIFT[1]},
                 "registered": len(used), "kept": len(per) - len(used),
                 "shift_m": _summary([p["shift_m"] for p in used]) if used else None,
                 "shift_deg": _summary([p["shift_deg"] for p in used]) if used else None,
                 "per_query": per}


def make_query_set(frames: str | Path | None, mesh_info: str | Path, out: str | Path, trans_m: float = 0.3,
                   rot_deg: float = 10.0, seed: int = 0, width: int = 320, height: int = 240,
                   up_axis: str = "auto", bag: bool = False, rate_hz: float | None = None,
                   intrinsics: str | Path | None = None, with_prior_covariance: bool = True,
                   prior_from_neighbour_s: float | None = None, bag_odom_drift: float | None = None,
                   bag_prior_every: int = 1, overwrite: bool = False, progress: bool = True,
                   use: str | None = None, start: str = "offset", truth: str = "dataset") -> dict:
    """Write the queries of the held-out frames of ``mesh_info`` into ``out``; returns info.

    ``truth="map"``: each query's true pose is its frame's pose registered to the mesh by its
    own depth (:func:`mcloc_ros.rgbd.frame_to_mesh_registration`), where that registration is
    trusted, else the sequence's pose; a robot's pose is wanted in the map's frame, and a
    sequence's poses drift against a map fused from another stretch of it. The starts are drawn
    around it; per query, queries.json and info.json's ``truth`` give the correction, the
    fitness and the sequence's own pose.

    ``use``: only the frames at these positions of the sequence (Python-slice-like ranges,
    :func:`mcloc_ros.rgbd.parse_frame_ranges`; each must be held out of the mesh).
    ``start="nearest-mapping"``: each query starts at the true pose of its nearest mapping
    frame (by camera-centre distance), as an image-retrieval node would give, instead of the
    exact offsets. Per query, info.json's ``views`` (and, with ``use`` or that start, each
    query of queries.json) gives the nearest mapping view (distance m, angle deg; also the
    nearest by angle) and the share of its depth pixels with a mesh surface within
    :data:`COVER_M` (:func:`mesh_coverage`); without these options queries.json is as before.

    ``frames`` None: the sidecar's ``frames_dir``. ``rate_hz``: SUN3D stamps (default
    30 Hz; TUM frames have their own). ``with_prior_covariance=False`` writes no
    ``prior_covariance`` (and all-zero = unknown covariances in the bag's priors), as a user
    with a retrieval prior runs it. ``prior_from_neighbour_s``: retrieval-like starts (see
    the module docstring) instead of the exact ``trans_m`` / ``rot_deg`` offsets.
    ``bag_odom_drift``: /odom in the bag (None: none; 0: exact; 1: make-bag's error model);
    ``bag_prior_every``: priors on every N-th held-out frame of the bag (the queries keep all)."""
    out = Path(out)
    mesh_info = Path(mesh_info)
    _check_options(trans_m, rot_deg, width, height, rate_hz, prior_from_neighbour_s, bag_odom_drift,
                   bag_prior_every)
    if start not in START_KINDS:
        raise ValueError(f"invalid start {start!r}: expected one of {', '.join(START_KINDS)}")
    if truth not in TRUTH_KINDS:
        raise ValueError(f"invalid truth {truth!r}: expected one of {', '.join(TRUTH_KINDS)}")
    if start != "offset" and prior_from_neighbour_s is not None:
        raise ValueError(f"start={start!r} and prior_from_neighbour_s={prior_from_neighbour_s} both choose the "
                         "initial poses; give one")
    new_views = use is not None or start != "offset"
    info_in, held_names = _read_mesh_info(mesh_info)
    if frames is None:
        if not info_in.get("frames_dir"):
            raise RGBDError(f"mesh info '{mesh_info}' names no frames_dir; pass the frames folder (--frames)")
        frames = info_in["frames_dir"]
    qpath = out / "queries.json"
    if qpath.exists() and not overwrite:
        raise FileExistsError(f"'{qpath}' exists; pass --overwrite to replace it")

    seq = load_sequence(frames, rate_hz=rate_hz)
    if info_in.get("layout") and info_in["layout"] != seq.layout:
        raise RGBDError(f"'{frames}' is a {seq.layout} folder but mesh info '{mesh_info}' was fused from a "
                        f"{info_in['layout']} folder")
    all_frames = seq.frames
    by_name, held = _held_frames(seq, held_names, mesh_info, frames)
    if use is not None:
        fused_set = set(info_in.get("fused_frames", []))
        held = [all_frames[i] for i in parse_frame_ranges(use, len(all_frames))]
        for f in held:
            if f.name in fused_set:
                raise RGBDError(f"frame {f.name!r} (chosen by {use!r}) is a mapping frame of '{mesh_info}'; "
                                "queries must be held out of the mesh")
        held = sorted(held, key=lambda f: f.stamp_s)
    k_path = _intrinsics_path(intrinsics, info_in, seq, mesh_info, frames)
    K = read_intrinsics(k_path)

    if up_axis == "auto":
        up = info_in.get("up_axis") or estimate_up_axis(np.stack([f.world_from_cam() for f in all_frames]))[0]
    else:
        up_vector(up_axis)  # validates
        up = up_axis
    gt = np.stack([f.world_from_cam() for f in held])
    stamps = np.array([f.stamp_s for f in held])
    rng = np.random.default_rng(seed)
    mesh_path = mesh_info.parent / info_in.get("mesh", mesh_info.name[:-len(".json")])
    truth_rec = None
    if truth == "map":
        gt, truth_rec = _map_truth(mesh_path, held, K, gt, float(info_in.get("max_depth_m") or 6.0), mesh_info)
    views = _views(held, gt, info_in, by_name, mesh_path, K, mesh_info) if new_views else None
    if start == "nearest-mapping":
        init = views["_start_T"]
        te, re = pose_errors(init, gt)
        cov = prior_covariance(float(np.median(te)), float(np.median(re)), up)
        neighbour = None
    else:
        init, cov, neighbour = _starts(gt, stamps, rng, trans_m, rot_deg, up, prior_from_neighbour_s, info_in,
                                       by_name, mesh_info, frames)
    t_err, r_err = pose_errors(init, gt)
    per_query = None
    if new_views:
        per_query = [dict(v) for v in views["per_query"]]
        if start == "nearest-mapping":
            for v, name in zip(per_query, views["start_frames"]):
                v["prior_frame"] = name
    if truth_rec is not None:
        per_query = per_query or [{} for _ in held]
        for v, t in zip(per_query, truth_rec["per_query"]):
            v["truth"] = t

    queries, bag_frames = _write_queries(out, held, init, gt, K, width, height, up, neighbour, cov,
                                         with_prior_covariance, progress, per_query)
    save_queries(qpath, queries)
    write_tum(out / "gt.tum", stamps, gt)
    write_tum(out / "initial.tum", stamps, init)

    info = {
        "queries": qpath.name, "gt_tum": "gt.tum", "initial_tum": "initial.tum",
        "mesh": str(mesh_path.resolve()), "layout": seq.layout, "frames_dir": str(Path(frames).resolve()),
        "intrinsics": str(k_path.resolve()), "n_queries": len(held), "names": [f.name for f in held],
        "start": "neighbour" if neighbour else start,
        "trans_m": trans_m if start == "offset" and not neighbour else None,
        "rot_deg": rot_deg if start == "offset" and not neighbour else None,
        "neighbour": neighbour,
        "start_trans_m": {"median": float(np.median(t_err)), "max": float(np.max(t_err)), "all": t_err.tolist()},
        "start_rot_deg": {"median": float(np.median(r_err)), "max": float(np.max(r_err)), "all": r_err.tolist()},
        "prior_covariance": with_prior_covariance, "seed": seed, "width": width, "height": height,
        "up_axis": up, "rate_hz": seq.stats.get("rate_hz"), "frames": seq.stats, "bag": None,
    }
    if use is not None:
        info["use"] = use
    if truth_rec is not None:
        info["truth"] = truth_rec
    if views is not None:
        info["views"] = {k: v for k, v in views.items() if not k.startswith("_")}
    if bag:
        _write_bag(out, info, seq, held, all_frames, bag_frames, gt, init, cov if with_prior_covariance else None,
                   up, seed, bag_odom_drift, bag_prior_every, overwrite)
    (out / "info.json").write_text(json.dumps(info, indent=1))
    return info


def _write_bag(out: Path, info: dict[str, Any], seq, held: list, all_frames: list,
               bag_frames: list[tuple[np.ndarray, Camera]], gt: np.ndarray, init: np.ndarray,
               prior_cov: np.ndarray | None, up: str, seed: int, bag_odom_drift: float | None,
               bag_prior_every: int, overwrite: bool) -> None:
    """OUT/bag (mcap) of the held-out frames (see the module docstring); fills ``info``'s
    ``bag``, ``bag_prior_every`` and, with odometry, ``bag_odom``."""
    from .bagio import BagFrame, PoseStamp, Sequence, write_sequence

    ns = [_stamp_ns(f, seq.layout) for f in held]
    every = int(bag_prior_every)
    odom, twist_cov = [], None
    if bag_odom_drift is not None:
        from .bagio import ODOM_FRAME
        from .odometry import OdomModel, odom_twist_covariance, simulate_odometry

        # The camera's odometry over every posed frame (fused and held out, in stamp
        # order): the odometry's own rate is the sequence's frame rate.
        posed = sorted(all_frames, key=lambda f: f.stamp_s)
        T_true = np.stack([f.world_from_cam() for f in posed])
        t_s = np.array([f.stamp_s for f in posed])
        model = OdomModel()
        odom_T, odom_C, drawn = simulate_odometry(T_true, t_s, up, np.random.default_rng([seed, 1]), model,
                                                  float(bag_odom_drift))
        odom = [PoseStamp(_stamp_ns(f, seq.layout), T, C, ODOM_FRAME) for f, T, C in zip(posed, odom_T, odom_C)]
        rate = (len(t_s) - 1) / max(float(t_s[-1] - t_s[0]), 1e-9)
        speed = float(np.sum(np.linalg.norm(np.diff(T_true[:, :3, 3], axis=0), axis=1))) / max(
            float(t_s[-1] - t_s[0]), 1e-9)
        d = float(bag_odom_drift)
        twist_cov = odom_twist_covariance(model, drawn, speed, rate, d)
        info["bag_odom"] = {"drift": d, "n": len(odom), "rate_hz": rate, **drawn,
                            "final_error_m": float(np.linalg.norm(odom_T[-1, :3, 3] - T_true[-1, :3, 3]))}
    seq_out = Sequence(
        frames=[BagFrame(n, rgb, cam, Tg) for n, (rgb, cam), Tg in zip(ns, bag_frames, gt)],
        odom=odom,
        priors=[PoseStamp(n, T, prior_cov) for k, (n, T) in enumerate(zip(ns, init)) if k % every == 0],
        ground_truth=[PoseStamp(n, T) for n, T in zip(ns, gt)],
    )
    write_sequence(out / "bag", seq_out, storage="mcap", overwrite=overwrite, odom_twist_covariance=twist_cov)
    info["bag"] = "bag"
    info["bag_prior_every"] = every


def _stamp_ns(frame, layout: str) -> int:
    """Integer nanoseconds of a frame's stamp; TUM stamps from their decimal text (no float
    rounding at 1e9 s), SUN3D from number / rate."""
    name = frame.name
    if layout == "tum" and re.fullmatch(r"\d+(\.\d+)?", name):
        whole, _, frac = name.partition(".")
        return int(whole) * 1_000_000_000 + int((frac + "000000000")[:9])
    return int(round(frame.stamp_s * 1e9))
