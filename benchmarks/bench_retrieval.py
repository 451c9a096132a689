"""Retrieval from the view index (issue 39, part 1): for each scene's query photos, is a view
within 0.5 m / 30 deg of the truth among the index's top 1 / 5 / 10?

    python benchmarks/bench_retrieval.py [--scenes tum,sun3d,street,room] [--step-m ...]

Scenes (built by others or by hand, see README): ``tum`` and ``sun3d``: the novel-viewpoint splits
(mesh fused from the first half of the trajectory, queries from the second), ``street`` / ``room``:
``mcloc make-scene --kind street|room`` (the vertex-coloured mesh, queries rendered from the
textured one with the domain shift). Each scene is indexed with the height band and without it
(the mesh's whole height); every descriptor of the index is scored. ``reach`` is the share of
queries that have any view of the index within the tolerance (the grid's own bound on recall).
Times are on whatever CPU runs it; the index is built once per setting and cached.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from mcloc_ros.features import FeatureExtractor
from mcloc_ros.geometry import pose_errors
from mcloc_ros.queries import load_image, load_queries
from mcloc_ros.view_index import IndexSettings, load_or_build, mesh_up_axis

SCENES = {
    "tum": ("/tmp/novel/tum_split/mesh.ply", "/tmp/novel/tum_split/q03/queries.json", "z"),
    "sun3d": ("/tmp/novel/sun3d_split/mesh.ply", "/tmp/novel/sun3d_split/q03/queries.json", "y"),
    "street": ("/tmp/vindex/street/mesh_colour.ply", "/tmp/vindex/street/queries.json", None),
    "room": ("/tmp/vindex/room/mesh_colour.ply", "/tmp/vindex/room/queries.json", None),
    # the textured room the queries were rendered from (less the domain shift): the appearance gap
    "room-tex": ("/tmp/vindex/room/mesh.glb", "/tmp/vindex/room/queries.json", None),
}
STEP_M = {"tum": 0.4, "sun3d": 0.4, "street": 1.0, "room": 0.4, "room-tex": 0.4}


def within(index_poses: np.ndarray, gt: np.ndarray, trans_m: float, rot_deg: float) -> np.ndarray:
    """(N, 4, 4) views, (4, 4) truth -> (N,) bool: centre within trans_m and rotation within rot_deg."""
    t, r = pose_errors(index_poses, np.broadcast_to(gt, index_poses.shape))
    return (t <= trans_m) & (r <= rot_deg)


def run_scene(name: str, mesh: str, queries: str, up: str | None, args, extractor) -> list[dict]:
    qs = load_queries(queries)
    cam = qs[0].camera
    up = up or qs[0].extra.get("up_axis") or mesh_up_axis(mesh)
    base = IndexSettings(up_axis=up, step_m=args.step_m or STEP_M[name], camera=cam.scaled(160, 120),
                         height_step_m=args.height_step_m, min_coverage=args.min_coverage, margin_m=args.margin_m)
    images = [load_image(q.image) for q in qs]
    gts = [q.gt_world_from_cam for q in qs]
    rows = []
    for band_name, band in (("band", base.band_m), ("whole", None)):
        if band_name not in args.heights.split(",") or (band_name == "whole" and name == "street"):
            continue  # the street's whole height (20 m of facades) is not where a camera stands
        s = replace(base, band_m=band)
        index = load_or_build(mesh, s, cache_dir=args.cache_dir, extractor=extractor, progress=not args.no_progress)
        ok = [within(index.poses, g, args.trans_m, args.rot_deg) for g in gts]
        reach = float(np.mean([o.any() for o in ok]))
        for dname in index.descriptors:
            index.describe(images[:1], cam, extractor, dname)  # warm-up
            t0 = time.perf_counter()
            tops = []
            for im, q in zip(images, qs):
                d = index.describe([im], q.camera, extractor, dname)
                tops.append(index.rank(d, dname, 10)[0][0])
            per_query_s = (time.perf_counter() - t0) / len(qs)
            hit = {k: float(np.mean([o[top[:k]].any() for o, top in zip(ok, tops)])) for k in (1, 5, 10)}
            rows.append({"scene": name, "heights": band_name, "step_m": s.step_m, "views": len(index),
                         "build_s": index.info.get("seconds", float("nan")), "loaded": index.info.get("loaded"),
                         "MB": index.info.get("bytes", 0) / 1e6, "descriptor": dname, "reach": reach,
                         "n": len(qs), "query_ms": 1000 * per_query_s, **{f"top{k}": v for k, v in hit.items()}})
        print(f"{name} {band_name}: {len(index)} views, built in {index.info.get('seconds', 0):.1f} s"
              f"{' (cached)' if index.info.get('loaded') else ''}, {index.info.get('bytes', 0) / 1e6:.1f} MB, "
              f"grid {index.info.get('grid_positions')} positions, {index.info.get('free_positions')} free", flush=True)
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", default="tum,sun3d,street,room")
    p.add_argument("--step-m", type=float, default=None, help="grid step (default per scene: rooms 0.4, street 1.0)")
    p.add_argument("--height-step-m", type=float, default=0.6, help="grid step along up (m)")
    p.add_argument("--min-coverage", type=float, default=0.5, help="least covered share of a view's image")
    p.add_argument("--margin-m", type=float, default=1.0, help="grid beyond the mesh's bounds, across up (m)")
    p.add_argument("--trans-m", type=float, default=0.5)
    p.add_argument("--rot-deg", type=float, default=30.0)
    p.add_argument("--cache-dir", default=None, help="index cache (default: beside the LOD cache)")
    p.add_argument("--heights", default="band,whole",
                   help="band: the default height band; whole: the mesh's whole height")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (1: best on a shared 2-core machine)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    extractor = FeatureExtractor()
    rows = []
    for name in args.scenes.split(","):
        mesh, queries, up = SCENES[name]
        if not (Path(mesh).is_file() and Path(queries).is_file()):
            print(f"{name}: skipped ({mesh} or {queries} missing)")
            continue
        rows += run_scene(name, mesh, queries, up, args, extractor)
    print(f"\nrecall of a view within {args.trans_m} m / {args.rot_deg} deg of the truth")
    print(f"{'scene':7} {'heights':7} {'views':>6} {'build s':>7} {'MB':>5} {'descriptor':15} {'n':>3} "
          f"{'reach':>5} {'top1':>5} {'top5':>5} {'top10':>5} {'ms/q':>6}")
    for r in rows:
        print(f"{r['scene']:7} {r['heights']:7} {r['views']:6d} {r['build_s']:7.1f} {r['MB']:5.1f} "
              f"{r['descriptor']:15} {r['n']:3d} {r['reach']:5.2f} {r['top1']:5.2f} {r['top5']:5.2f} "
              f"{r['top10']:5.2f} {r['query_ms']:6.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
