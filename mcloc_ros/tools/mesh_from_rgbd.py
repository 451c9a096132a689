"""``mcloc mesh-from-rgbd``: TSDF-fuse posed RGB-D frames (SUN3D layout) into a coloured PLY.

Writes MESH.ply and the sidecar MESH.ply.json (fused and held-out frame names, voxel size,
frame count, triangle count, world up axis) read by ``mcloc make-queries``.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from ..rgbd import (RGBDError, estimate_up_axis, frame_to_mesh_distance, fuse_tsdf, list_frames,
                    read_intrinsics, simplify_mesh, split_every)

__all__ = ["add_arguments", "run", "main"]


def main(frames: str | Path, intrinsics: str | Path, out: str | Path, voxel_m: float = 0.02,
         exclude_every: int = 0, max_depth_m: float = 6.0, simplify_to: int = 0,
         overwrite: bool = False, progress: bool = True) -> dict:
    """Fuse the frames of ``frames`` (minus every ``exclude_every``-th) into ``out`` (PLY,
    world frame of the poses, metres, vertex colours); returns the sidecar dict."""
    out = Path(out)
    info_path = Path(str(out) + ".json")
    if out.suffix.lower() != ".ply":
        raise RGBDError(f"output mesh '{out}' must end in .ply")
    for p in (out, info_path):
        if p.exists() and not overwrite:
            raise FileExistsError(f"'{p}' exists; pass --overwrite to replace it")
    K = read_intrinsics(intrinsics)
    all_frames = list_frames(frames)
    fused, held = split_every(all_frames, exclude_every)
    t0 = time.perf_counter()
    mesh = fuse_tsdf(fused, K, voxel_m=voxel_m, max_depth_m=max_depth_m, progress=progress)
    n_full = len(mesh.faces)
    if simplify_to and simplify_to < n_full:
        mesh = simplify_mesh(mesh, simplify_to)
    seconds = time.perf_counter() - t0
    up, up_angle = estimate_up_axis(np.stack([f.world_from_cam() for f in all_frames]))
    # Agreement of the held-out frames' depth with the mesh (renderer-free sanity check).
    held_dist = [float(np.median(frame_to_mesh_distance(mesh, f, K, stride=8, max_depth_m=max_depth_m)))
                 for f in held]
    out.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(out)
    info = {
        "mesh": out.name,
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
        "seconds": seconds,
    }
    info_path.write_text(json.dumps(info, indent=1))
    return info


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", required=True, help="folder of frame-XXXXXX.{color,depth}.png + .pose.txt")
    parser.add_argument("--intrinsics", required=True, help="3x3 K text file (colour = depth)")
    parser.add_argument("--out", required=True, help="output mesh .ply (sidecar .ply.json next to it)")
    parser.add_argument("--voxel-m", type=float, default=0.02, help="TSDF voxel size in metres")
    parser.add_argument("--exclude-every", type=int, default=0,
                        help="hold out every N-th frame (the N-th, 2N-th, ...) as queries; 0 = none")
    parser.add_argument("--max-depth-m", type=float, default=6.0, help="ignore depth beyond this")
    parser.add_argument("--simplify-to", type=int, default=0,
                        help="decimate to about this many triangles (0 = keep all); render cost grows with them")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    try:
        info = main(args.frames, args.intrinsics, args.out, voxel_m=args.voxel_m,
                    exclude_every=args.exclude_every, max_depth_m=args.max_depth_m,
                    simplify_to=args.simplify_to, overwrite=args.overwrite, progress=not args.no_progress)
    except (RGBDError, FileExistsError, ImportError) as err:
        print(f"mcloc mesh-from-rgbd: error: {err}")
        return 1
    print(f"wrote {args.out}: {info['n_triangles']} triangles from {info['n_fused']} frames "
          f"({len(info['held_out_frames'])} held out), voxel {info['voxel_m']} m, up axis {info['up_axis']}, "
          f"{info['seconds']:.1f} s")
    return 0
