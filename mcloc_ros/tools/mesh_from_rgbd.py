"""``mcloc mesh-from-rgbd``: TSDF-fuse posed RGB-D frames (SUN3D or TUM RGB-D layout) into a coloured PLY.

The command-line adapter of :func:`mcloc_ros.realsets.fuse_rgbd_mesh` (MESH.ply and the
sidecar MESH.ply.json read by ``mcloc make-queries``).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ..realsets import fuse_rgbd_mesh
from ..rgbd import RGBDError

__all__ = ["add_arguments", "run", "main"]


def main(frames: str | Path, intrinsics: str | Path | None, out: str | Path, voxel_m: float = 0.02,
         exclude_every: int = 0, max_depth_m: float = 6.0, simplify_to: int = 0,
         overwrite: bool = False, progress: bool = True, use: str | None = None) -> dict:
    """:func:`mcloc_ros.realsets.fuse_rgbd_mesh` (same arguments); returns the sidecar dict."""
    return fuse_rgbd_mesh(frames, intrinsics, out, voxel_m=voxel_m, exclude_every=exclude_every,
                          max_depth_m=max_depth_m, simplify_to=simplify_to, overwrite=overwrite, progress=progress,
                          use=use)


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
    parser.add_argument("--use", default=None, metavar="RANGES",
                        help="fuse only these frames, positions in the sequence's frame order as Python-slice-like "
                             "START:STOP[:STEP] items or single positions, comma-separated (e.g. 0:25 or "
                             "0:50,100:150); all others are held out (not with --exclude-every)")
    parser.add_argument("--max-depth-m", type=float, default=6.0, help="ignore depth beyond this")
    parser.add_argument("--simplify-to", type=int, default=0,
                        help="decimate to about this many triangles (0 = keep all); render cost grows with them")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    try:
        info = main(args.frames, args.intrinsics, args.out, voxel_m=args.voxel_m,
                    exclude_every=args.exclude_every, max_depth_m=args.max_depth_m,
                    simplify_to=args.simplify_to, overwrite=args.overwrite, progress=not args.no_progress,
                    use=args.use)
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
          + (f"; held-out frames' depth to the mesh surface: median {100 * held:.1f} cm" if held is not None else ""))
    return 0
