"""``mcloc make-index``: build (or find cached) the view index of a mesh ahead of use.

The command-line adapter of :func:`mcloc_ros.view_index.load_or_build`: rendered views over the
mesh's free space with their global descriptors, cached beside the level-of-detail cache.
"""
from __future__ import annotations

import argparse

__all__ = ["add_arguments", "run"]


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from err


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mesh", required=True, help="mesh file to index")
    parser.add_argument("--up-axis", default=None,
                        help="world vertical: x, y, z, -x, -y, -z (default: MESH.json's or scene.json's, else z)")
    parser.add_argument("--step-m", type=float, default=0.4, help="grid step across the up axis (m)")
    parser.add_argument("--height-step-m", type=float, default=0.6, help="grid step along the up axis (m)")
    parser.add_argument("--band-m", type=_floats, default=(0.8, 2.0), metavar="LOW,HIGH",
                        help="camera heights above the floor (m)")
    parser.add_argument("--whole-height", action="store_true", help="no height band: the mesh's whole height")
    parser.add_argument("--margin-m", type=float, default=1.0, help="grid beyond the mesh's bounds, across up (m)")
    parser.add_argument("--clearance-m", type=float, default=0.2, help="least distance of a view to any surface (m)")
    parser.add_argument("--min-coverage", type=float, default=0.5, help="least share of a view's image the mesh covers")
    parser.add_argument("--n-yaw", type=int, default=12, help="yaws per position")
    parser.add_argument("--pitches-deg", type=_floats, default=(-10.0, -30.0), metavar="P,P",
                        help="pitches (deg, < 0: down)")
    parser.add_argument("--width", type=int, default=160, help="view width (px)")
    parser.add_argument("--height", type=int, default=120, help="view height (px)")
    parser.add_argument("--hfov-deg", type=float, default=65.0, help="views' horizontal field of view (deg)")
    parser.add_argument("--cache-dir", default=None, help="index cache folder (default: index/ beside the LOD cache)")
    parser.add_argument("--rebuild", action="store_true", help="build even when a cached index exists")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from ..view_index import IndexSettings, ViewIndexError, load_or_build, mesh_up_axis

    try:
        if len(args.band_m) != 2:
            raise ViewIndexError(f"invalid --band-m {args.band_m!r}: expected LOW,HIGH")
        settings = IndexSettings(up_axis=args.up_axis or mesh_up_axis(args.mesh), step_m=args.step_m,
                                 height_step_m=args.height_step_m, band_m=None if args.whole_height else args.band_m,
                                 margin_m=args.margin_m, clearance_m=args.clearance_m, min_coverage=args.min_coverage,
                                 n_yaw=args.n_yaw, pitches_deg=args.pitches_deg, width=args.width, height=args.height,
                                 hfov_deg=args.hfov_deg)
        index = load_or_build(args.mesh, settings, cache_dir=args.cache_dir, progress=not args.no_progress,
                              rebuild=args.rebuild)
    except (ViewIndexError, ValueError, OSError) as err:
        print(f"mcloc make-index: error: {err}")
        return 2
    i = index.info
    how = f"loaded in {i['load_s']:.2f} s (built in {i.get('seconds', 0):.1f} s)" if i.get("loaded") \
        else f"built in {i['seconds']:.1f} s"
    print(f"view index of {args.mesh}: {len(index)} views ({i.get('free_positions')} of {i.get('grid_positions')} "
          f"grid positions free, {i.get('orientations')} orientations each), {how}, {i['bytes'] / 1e6:.1f} MB "
          f"at {i['path']}")
    return 0
