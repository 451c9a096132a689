"""``mcloc make-scene``: write a synthetic street or room scene and a queries file.

Kinds ``street`` and ``room`` are the textured scenes themselves; ``street-fused`` and
``room-fused`` are the same scenes TSDF-fused back into a mesh from their own rendered depth
through an RGB-D sensor model (``mcloc_ros.scenes.fused``): DIR/mesh.ply is then the fused
mesh to refine against, mesh_truth.glb the textured truth, and the queries are renders at
trajectory poses held out of the fusion.

Writes DIR/mesh.glb (textured), mesh_colour.ply (vertex colours), mesh_raw.ply (geometry),
images/query_NNN.png (rendered at the true pose, then a camera-like domain shift),
queries.json (initial poses exactly --init-trans-m / --init-rot-deg from the truth, which is
kept as "gt_world_from_cam") and scene.json (kind, seed, up axis, triangle counts, camera).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..scenes import FUSED_KINDS, QUERY_APPEARANCES, SCENE_KINDS, make_fused_scene, make_scene

__all__ = ["add_arguments", "run", "main"]


def main(kind: str = "street", out: str | Path = Path("runs/scene"), n_queries: int = 20, seed: int = 0,
         width: int = 320, height: int = 240, fx: float | None = None, init_trans_m: float = 1.5,
         init_rot_deg: float = 10.0, query_appearance: str = "textured", overwrite: bool = False,
         progress: bool = True, n_frames: int | None = None, exclude_every: int | None = None,
         voxel_m: float | None = None, max_depth_m: float | None = None, simplify_to: int | None = None,
         keep_frames: bool = False) -> Path:
    """Write the scene into ``out``; returns the path of queries.json (see scenes.make_scene
    and, for the fused kinds, scenes.make_fused_scene, whose options are the last six)."""
    fused_opts = {"n_frames": n_frames, "exclude_every": exclude_every, "voxel_m": voxel_m,
                  "max_depth_m": max_depth_m, "simplify_to": simplify_to}
    if kind in FUSED_KINDS:
        from dataclasses import replace

        from ..scenes import SENSORS
        from ..scenes.fused import split_fused_kind

        if fx is not None or query_appearance != "textured":
            raise ValueError("fused scenes take neither --fx nor --query-appearance (queries: textured renders)")
        sensor = SENSORS[split_fused_kind(kind)]
        if max_depth_m is not None:
            sensor = replace(sensor, max_depth_m=float(max_depth_m))
        return make_fused_scene(kind, out, n_queries=n_queries, seed=seed, width=width, height=height,
                                init_trans_m=init_trans_m, init_rot_deg=init_rot_deg, n_frames=n_frames,
                                exclude_every=5 if exclude_every is None else exclude_every, voxel_m=voxel_m,
                                sensor=sensor, simplify_to=simplify_to or 0, keep_frames=keep_frames,
                                overwrite=overwrite, progress=progress)
    given = [k for k, v in fused_opts.items() if v is not None] + (["keep_frames"] if keep_frames else [])
    if given:
        raise ValueError(f"{', '.join(given)}: only for the fused kinds ({', '.join(FUSED_KINDS)})")
    return make_scene(kind, out, n_queries=n_queries, seed=seed, width=width, height=height, fx=fx,
                      init_trans_m=init_trans_m, init_rot_deg=init_rot_deg,
                      query_appearance=query_appearance, overwrite=overwrite, progress=progress)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--kind", default="street", choices=SCENE_KINDS + FUSED_KINDS,
                        help="which synthetic scene; *-fused: TSDF-fused back from sensor-like rendered depth")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--n-queries", type=int, default=20, help="number of query images")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scene, poses and domain shift")
    parser.add_argument("--width", type=int, default=320, help="query image width (px)")
    parser.add_argument("--height", type=int, default=240, help="query image height (px)")
    parser.add_argument("--fx", type=float, default=None, help="focal length (px); default: 65 deg horizontal FOV")
    parser.add_argument("--init-trans-m", type=float, default=1.5, help="initial pose error: camera centre (m)")
    parser.add_argument("--init-rot-deg", type=float, default=10.0, help="initial pose error: rotation (deg)")
    parser.add_argument("--query-appearance", default="textured", choices=QUERY_APPEARANCES,
                        help="which mesh the query images are rendered from")
    g = parser.add_argument_group("fused kinds (street-fused, room-fused)")
    g.add_argument("--frames", type=int, default=None, help="trajectory poses (default: room 300, street 480)")
    g.add_argument("--exclude-every", type=int, default=None,
                   help="every N-th pose is held out of the fusion; the queries are drawn from those (default 5)")
    g.add_argument("--voxel-m", type=float, default=None, help="TSDF voxel (default: room 0.02, street 0.05)")
    g.add_argument("--max-depth-m", type=float, default=None, help="sensor depth cut-off (default: room 4, street 8)")
    g.add_argument("--simplify-to", type=int, default=None, help="decimate the fused mesh to about this many triangles")
    g.add_argument("--keep-frames", action="store_true", help="keep the sensor frames in DIR/frames (SUN3D layout)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    try:
        qpath = main(args.kind, args.out, n_queries=args.n_queries, seed=args.seed, width=args.width,
                     height=args.height, fx=args.fx, init_trans_m=args.init_trans_m,
                     init_rot_deg=args.init_rot_deg, query_appearance=args.query_appearance,
                     overwrite=args.overwrite, progress=not args.no_progress, n_frames=args.frames,
                     exclude_every=args.exclude_every, voxel_m=args.voxel_m, max_depth_m=args.max_depth_m,
                     simplify_to=args.simplify_to, keep_frames=args.keep_frames)
    except (FileExistsError, ValueError, ImportError) as err:
        print(f"mcloc make-scene: error: {err}")
        return 1
    meta = json.loads((qpath.parent / "scene.json").read_text())
    tri = meta["triangles"]
    if args.kind in FUSED_KINDS:
        f, c = meta["fusion"], meta["checks"]
        print(f"wrote {qpath.parent}: {args.kind} scene (seed {args.seed}), mesh.ply fused from {f['n_fused']} of "
              f"{f['n_frames']} sensor frames ({tri['colour']} triangles, voxel {f['voxel_m']} m, depth cut "
              f"{f['sensor']['max_depth_m']} m; sensor frames {f['sensor_seconds']:.0f} s, fusion "
              f"{f['fusion_seconds']:.0f} s), {args.n_queries} queries at held-out poses in {qpath.name}; at the "
              f"queries the fused mesh leaves {100 * c['holes_share']:.1f} % of the true surface empty "
              f"({100 * c['holes_share_within_range']:.1f} % within the cut-off), depth error median "
              f"{100 * c['depth_error_median_m']:.1f} cm (p90 {100 * c['depth_error_p90_m']:.1f} cm)")
        return 0
    print(f"wrote {qpath.parent}: {args.kind} scene (seed {args.seed}), {args.n_queries} queries in {qpath.name}, "
          f"meshes mesh.glb ({tri['textured']} triangles), mesh_colour.ply ({tri['colour']}), "
          f"mesh_raw.ply ({tri['raw']})")
    return 0
