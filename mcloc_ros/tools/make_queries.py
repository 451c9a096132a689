"""``mcloc make-queries``: queries, ground truth and a bag from held-out RGB-D frames.

The command-line adapter of :func:`mcloc_ros.realsets.make_query_set` (what it writes, and
the two kinds of initial poses, are described there).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ..queries import prior_covariance
from ..realsets import START_KINDS, TRUTH_KINDS, make_query_set, neighbour_priors
from ..rgbd import SUN3D_RATE_HZ, RGBDError

__all__ = ["add_arguments", "run", "main", "prior_covariance", "neighbour_priors", "SUN3D_RATE_HZ"]


def main(frames: str | Path | None, mesh_info: str | Path, out: str | Path, trans_m: float = 0.3,
         rot_deg: float = 10.0, seed: int = 0, width: int = 320, height: int = 240,
         up_axis: str = "auto", bag: bool = False, rate_hz: float | None = None,
         intrinsics: str | Path | None = None, with_prior_covariance: bool = True,
         prior_from_neighbour_s: float | None = None, bag_odom_drift: float | None = None,
         bag_prior_every: int = 1, overwrite: bool = False, progress: bool = True, use: str | None = None,
         start: str = "offset", truth: str = "dataset") -> dict:
    """:func:`mcloc_ros.realsets.make_query_set` (same arguments); returns its info dict."""
    return make_query_set(frames, mesh_info, out, trans_m=trans_m, rot_deg=rot_deg, seed=seed, width=width,
                          height=height, up_axis=up_axis, bag=bag, rate_hz=rate_hz, intrinsics=intrinsics,
                          with_prior_covariance=with_prior_covariance,
                          prior_from_neighbour_s=prior_from_neighbour_s, bag_odom_drift=bag_odom_drift,
                          bag_prior_every=bag_prior_every, overwrite=overwrite, progress=progress, use=use,
                          start=start, truth=truth)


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
    parser.add_argument("--use", default=None, metavar="RANGES",
                        help="queries from these frames only: positions in the sequence's frame order as "
                             "Python-slice-like START:STOP[:STEP] items or single positions, comma-separated "
                             "(e.g. 25:50:2); each must be held out of the mesh (default: every held-out frame). "
                             "Writes each query's nearest mapping view and mesh coverage into queries.json")
    parser.add_argument("--start", choices=START_KINDS, default="offset",
                        help="offset: the exact --trans-m / --rot-deg offsets (default); nearest-mapping: the true "
                             "pose of the mapping frame nearest to each query (by camera-centre distance), as an "
                             "image-retrieval node gives")
    parser.add_argument("--truth", choices=TRUTH_KINDS, default="dataset",
                        help="dataset: the sequence's own poses (default); map: each query's pose registered to "
                             "the mesh by its own depth (ICP) where that is trusted, as the map's frame has it "
                             "(a sequence's poses drift against a map fused from another stretch of it)")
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
    if args.start != "offset" and (args.trans_m is not None or args.rot_deg is not None
                                   or args.prior_from_neighbour_s is not None):
        print(f"mcloc make-queries: error: --start {args.start} replaces --trans-m / --rot-deg / "
              "--prior-from-neighbour-s; give one or the other")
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
                    overwrite=args.overwrite, progress=not args.no_progress, use=args.use, start=args.start,
                    truth=args.truth)
    except (RGBDError, ValueError, FileExistsError, ImportError) as err:
        print(f"mcloc make-queries: error: {err}")
        return 1
    st, sr = info["start_trans_m"], info["start_rot_deg"]
    if info["neighbour"]:
        start = f"neighbour priors {info['neighbour']['offset_s']:g} s away"
    elif info["start"] == "nearest-mapping":
        start = "the nearest mapping frames' poses"
    else:
        start = f"exact offsets {info['trans_m']} m / {info['rot_deg']} deg"
    print(f"wrote {info['n_queries']} queries ({info['layout']} layout) to {Path(args.out) / 'queries.json'} "
          f"(up axis {info['up_axis']}; {start}: start error median {100 * st['median']:.1f} cm / "
          f"{sr['median']:.1f} deg, max {100 * st['max']:.1f} cm / {sr['max']:.1f} deg; "
          + ("with" if info["prior_covariance"] else "without") + " prior covariance)"
          + (", bag" if info["bag"] else ""))
    t = info.get("truth")
    if t:
        moved = (f"; corrections median {100 * t['shift_m']['median']:.1f} cm / {t['shift_deg']['median']:.2f} deg "
                 f"(max {100 * t['shift_m']['max']:.1f} cm / {t['shift_deg']['max']:.2f} deg)") if t["registered"] else ""
        print(f"truth registered to the map for {t['registered']} of {t['registered'] + t['kept']} queries{moved}; "
              f"{t['kept']} kept the sequence's pose (fitness under {t['trusted_when']['min_fitness']:g} or a "
              f"correction over {100 * t['trusted_when']['max_shift_m']:g} cm / {t['trusted_when']['max_shift_deg']:g} deg)")
    v = info.get("views")
    if v:
        d, a, ma, c = v["dist_m"], v["angle_deg"], v["min_angle_deg"], v["mesh_coverage"]
        cc = v["mesh_coverage_within_cut"]
        print(f"nearest mapping view (by distance): median {100 * d['median']:.1f} cm / {a['median']:.1f} deg "
              f"(distance {100 * d['min']:.1f}-{100 * d['max']:.1f} cm, angle {a['min']:.1f}-{a['max']:.1f} deg); "
              f"nearest by angle: median {ma['median']:.1f} deg ({ma['min']:.1f}-{ma['max']:.1f}); "
              f"depth pixels with mesh within {100 * v['cover_m']:.0f} cm: median {100 * c['median']:.0f} % "
              f"({100 * c['min']:.0f}-{100 * c['max']:.0f} %; of those within the fusion's "
              f"{v['fusion_depth_cut_m']:g} m depth cut: median {100 * cc['median']:.0f} %, "
              f"{100 * cc['min']:.0f}-{100 * cc['max']:.0f} %)")
    return 0
