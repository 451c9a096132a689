"""``mcloc make-queries``: queries, ground truth and a bag from held-out RGB-D frames.

The command-line adapter of :func:`mcloc_ros.realsets.make_query_set` (what it writes, and
the two kinds of initial poses, are described there).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ..queries import prior_covariance
from ..realsets import make_query_set, neighbour_priors
from ..rgbd import SUN3D_RATE_HZ, RGBDError

__all__ = ["add_arguments", "run", "main", "prior_covariance", "neighbour_priors", "SUN3D_RATE_HZ"]


def main(frames: str | Path | None, mesh_info: str | Path, out: str | Path, trans_m: float = 0.3,
         rot_deg: float = 10.0, seed: int = 0, width: int = 320, height: int = 240,
         up_axis: str = "auto", bag: bool = False, rate_hz: float | None = None,
         intrinsics: str | Path | None = None, with_prior_covariance: bool = True,
         prior_from_neighbour_s: float | None = None, bag_odom_drift: float | None = None,
         bag_prior_every: int = 1, overwrite: bool = False, progress: bool = True) -> dict:
    """:func:`mcloc_ros.realsets.make_query_set` (same arguments); returns its info dict."""
    return make_query_set(frames, mesh_info, out, trans_m=trans_m, rot_deg=rot_deg, seed=seed, width=width,
                          height=height, up_axis=up_axis, bag=bag, rate_hz=rate_hz, intrinsics=intrinsics,
                          with_prior_covariance=with_prior_covariance,
                          prior_from_neighbour_s=prior_from_neighbour_s, bag_odom_drift=bag_odom_drift,
                          bag_prior_every=bag_prior_every, overwrite=overwrite, progress=progress)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", default=None,
                        help="the SUN3D or TUM RGB-D folder the mesh was fused from (default: the mesh info's)")
    parser.add_argument("--mesh-info", required=True, help="MESH.ply.json written by mcloc mesh-from-rgbd")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--trans-m", type=float, default=None, help="initial translation error (exact), metres (0.3)")
    parser.add_argument("--rot-deg", type=float, default=None, help="initial rotation error (exact), degrees (10)")
    parser.add_argument("--prior-from-neighbour-s", type=float, default=None, metavar="S",
                        help="retrieval-like starts instead: the pose of the fused frame nearest to S seconds "
                             "before or after each query")
    parser.add_argument("--no-prior-covariance", action="store_true",
                        help="write no prior_covariance (bag priors: unknown covariance), as from a retrieval prior")
    parser.add_argument("--seed", type=int, default=0, help="seed of the perturbation directions")
    parser.add_argument("--width", type=int, default=320, help="query image width (pixels)")
    parser.add_argument("--height", type=int, default=240, help="query image height (pixels)")
    parser.add_argument("--up-axis", default="auto",
                        help="world vertical: x, y, z, -x, -y, -z, or auto (from the camera poses)")
    parser.add_argument("--rate-hz", type=float, default=None,
                        help=f"SUN3D only: frame rate turning frame numbers into stamps (default {SUN3D_RATE_HZ:g} Hz)")
    parser.add_argument("--intrinsics", default=None, help="3x3 K file (default: the one in the mesh info)")
    parser.add_argument("--bag", action="store_true", help="also write a rosbag2 (mcap) of the held-out frames")
    parser.add_argument("--bag-odom-drift", type=float, default=None, metavar="D",
                        help="also write /odom into the bag: the camera's drifting odometry over every posed frame, "
                             "make-bag's error model times D (0: exact; default: no odometry)")
    parser.add_argument("--bag-prior-every", type=int, default=1, metavar="N",
                        help="a prior on every N-th held-out frame of the bag only (default 1: every frame)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if args.prior_from_neighbour_s is not None and (args.trans_m is not None or args.rot_deg is not None):
        print("mcloc make-queries: error: --prior-from-neighbour-s replaces --trans-m / --rot-deg; give one or the other")
        return 2
    try:
        info = main(args.frames, args.mesh_info, args.out,
                    trans_m=0.3 if args.trans_m is None else args.trans_m,
                    rot_deg=10.0 if args.rot_deg is None else args.rot_deg,
                    seed=args.seed, width=args.width, height=args.height, up_axis=args.up_axis,
                    bag=args.bag, rate_hz=args.rate_hz, intrinsics=args.intrinsics,
                    with_prior_covariance=not args.no_prior_covariance,
                    prior_from_neighbour_s=args.prior_from_neighbour_s,
                    bag_odom_drift=args.bag_odom_drift, bag_prior_every=args.bag_prior_every,
                    overwrite=args.overwrite, progress=not args.no_progress)
    except (RGBDError, ValueError, FileExistsError, ImportError) as err:
        print(f"mcloc make-queries: error: {err}")
        return 1
    st, sr = info["start_trans_m"], info["start_rot_deg"]
    start = (f"neighbour priors {info['neighbour']['offset_s']:g} s away" if info["neighbour"]
             else f"exact offsets {info['trans_m']} m / {info['rot_deg']} deg")
    print(f"wrote {info['n_queries']} queries ({info['layout']} layout) to {Path(args.out) / 'queries.json'} "
          f"(up axis {info['up_axis']}; {start}: start error median {100 * st['median']:.1f} cm / "
          f"{sr['median']:.1f} deg, max {100 * st['max']:.1f} cm / {sr['max']:.1f} deg; "
          + ("with" if info["prior_covariance"] else "without") + " prior covariance)"
          + (", bag" if info["bag"] else ""))
    return 0
