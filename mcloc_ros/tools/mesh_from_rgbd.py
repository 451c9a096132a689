"""``mcloc mesh-from-rgbd``: TSDF-fuse posed RGB-D frames (SUN3D or TUM RGB-D layout) into a coloured PLY.

Writes MESH.ply and the sidecar MESH.ply.json (layout, fused and held-out frame names, voxel
size, frame and triangle counts, world up axis, the held-out frames' distance to the mesh,
TUM association counts) read by ``mcloc make-queries``. The defaults are the same for both
layouts: what a user gets without tuning.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from ..rgbd import (RGBDError, estimate_up_axis, frame_to_mesh_distance, fuse_tsdf, load_sequence,
                    read_intrinsics, simplify_mesh, split_every)

__all__ = ["add_arguments", "run", "main"]


def main(frames: str | Path, intrinsics: str | Path | None, out: str | Path, voxel_m: float = 0.02,
         exclude_every: int = 0, max_depth_m: float = 6.0, simplify_to: int = 0,
         overwrite: bool = False, progress: bool = True) -> dict:
    """Fuse the frames of ``frames`` (SUN3D or TUM folder, detected; minus every
    ``exclude_every``-th, the held-out queries) into ``out`` (PLY, world frame of the poses,
    metres, vertex colours); ``intrinsics`` None: the folder's camera-intrinsics.txt (or the
    one beside it). Returns the sidecar dict."""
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
        "held_out_dist_median_m": float(np.median(held_dist)) if held_dist else None,
        "frames": seq.stats,
        "seconds": seconds,
    }
    info_path.write_text(json.dumps(info, indent=1))
    return info


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", required=True,
                        help="SUN3D folder (frame-XXXXXX.{color,depth}.png + .pose.txt) or TUM RGB-D folder "
                             "(rgb.txt, depth.txt, groundtruth.txt); the layout is detected")
    parser.add_argument("--intrinsics", default=None,
                        help="3x3 K text file (colour = depth); default: camera-intrinsics.txt in or beside --frames")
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
    fr = info["frames"]
    dropped = ""
    if info["layout"] == "tum":
        dropped = (f" ({fr['n_rgb']} colour images: {fr['no_depth']} without depth within {fr['max_dt_s']:g} s, "
                   f"{fr['outside_ground_truth']} outside the ground truth, {fr['ground_truth_gap']} in a gap of it)")
    held = info["held_out_dist_median_m"]
    print(f"{info['layout']} layout: {info['n_frames']} posed frames{dropped}")
    print(f"wrote {args.out}: {info['n_triangles']} triangles from {info['n_fused']} frames "
          f"({len(info['held_out_frames'])} held out), voxel {info['voxel_m']} m, depth cut {info['max_depth_m']} m, "
          f"up axis {info['up_axis']}, {info['seconds']:.1f} s"
          + (f"; held-out frames' depth to mesh: median {100 * held:.1f} cm" if held is not None else ""))
    return 0
