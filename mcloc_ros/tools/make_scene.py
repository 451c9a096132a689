"""``mcloc make-scene``: write a synthetic street or room scene and a queries file.

Writes DIR/mesh.glb (textured), mesh_colour.ply (vertex colours), mesh_raw.ply (geometry),
images/query_NNN.png (rendered at the true pose, then a camera-like domain shift),
queries.json (initial poses exactly --init-trans-m / --init-rot-deg from the truth, which is
kept as "gt_world_from_cam") and scene.json (kind, seed, up axis, triangle counts, camera).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..scenes import QUERY_APPEARANCES, SCENE_KINDS, make_scene

__all__ = ["add_arguments", "run", "main"]


def main(kind: str = "street", out: str | Path = Path("runs/scene"), n_queries: int = 20, seed: int = 0,
         width: int = 320, height: int = 240, fx: float | None = None, init_trans_m: float = 1.5,
         init_rot_deg: float = 10.0, query_appearance: str = "textured", overwrite: bool = False,
         progress: bool = True) -> Path:
    """Write the scene into ``out``; returns the path of queries.json (see scenes.make_scene)."""
    return make_scene(kind, out, n_queries=n_queries, seed=seed, width=width, height=height, fx=fx,
                      init_trans_m=init_trans_m, init_rot_deg=init_rot_deg,
                      query_appearance=query_appearance, overwrite=overwrite, progress=progress)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--kind", default="street", choices=SCENE_KINDS, help="which synthetic scene")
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
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    try:
        qpath = main(args.kind, args.out, n_queries=args.n_queries, seed=args.seed, width=args.width,
                     height=args.height, fx=args.fx, init_trans_m=args.init_trans_m,
                     init_rot_deg=args.init_rot_deg, query_appearance=args.query_appearance,
                     overwrite=args.overwrite, progress=not args.no_progress)
    except (FileExistsError, ValueError) as err:
        print(f"mcloc make-scene: error: {err}")
        return 1
    meta = json.loads((qpath.parent / "scene.json").read_text())
    tri = meta["triangles"]
    print(f"wrote {qpath.parent}: {args.kind} scene (seed {args.seed}), {args.n_queries} queries in {qpath.name}, "
          f"meshes mesh.glb ({tri['textured']} triangles), mesh_colour.ply ({tri['colour']}), "
          f"mesh_raw.ply ({tri['raw']})")
    return 0
