"""Scores at the truth: a map's own mapping frames against held-out queries (issue 38).

    python benchmarks/bench_truth_scores.py MESH.ply QUERIES.json [--every K] [--json OUT]

Each photo is scored (paper eq. 2) at its true pose at every stage of the standalone preset
(level @ short side): the mapping frames named in the mesh's sidecar (``fused_frames``, every
K-th), resized as ``mcloc make-queries`` resizes its queries, and the queries of QUERIES.json at
their ``gt_world_from_cam``. Prints the 10th, 50th and 90th percentiles per stage. Where the
queries score higher than the mapping frames even at the truth, the score level alone cannot
tell a poor landing from a novel view.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    from mcloc_ros.geometry import Camera
    from mcloc_ros.presets import get_preset
    from mcloc_ros.queries import load_image, load_queries
    from mcloc_ros.realsets import resize_query_image
    from mcloc_ros.refiner import Localizer
    from mcloc_ros.rgbd import list_frames, read_intrinsics

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mesh", type=Path)
    ap.add_argument("queries", type=Path)
    ap.add_argument("--every", type=int, default=1, help="every K-th mapping frame")
    ap.add_argument("--json", type=Path, default=None, help="write the per-photo scores here")
    args = ap.parse_args()
    info = json.loads(Path(f"{args.mesh}.json").read_text())
    stages = get_preset("standalone").stages
    loc = Localizer(args.mesh)
    res: dict[str, list[dict]] = {"mapping": [], "queries": []}

    def scores(img: np.ndarray, cam: Camera, T: np.ndarray) -> dict[str, float]:
        return {f"{s.level}@{s.short_side_px}": float(loc.scorer.score_level(img, cam.with_short_side(s.short_side_px),
                                                                             s.level, T[None])[0]) for s in stages}

    try:
        qs = load_queries(args.queries)
        for q in qs:
            res["queries"].append({"name": q.extra.get("name", str(q.image)),
                                   **scores(load_image(q.image, q.camera), q.camera, q.gt_world_from_cam)})
        frames = {f.name: f for f in list_frames(info["frames_dir"])}
        K = read_intrinsics(info["intrinsics"])
        for name in info["fused_frames"][::args.every]:
            f = frames[name]
            rgb = f.color()
            cam = Camera.from_K(K, rgb.shape[1], rgb.shape[0]).scaled(qs[0].camera.width, qs[0].camera.height)
            small = resize_query_image(rgb, cam.width, cam.height)
            res["mapping"].append({"name": name, **scores(small, cam, f.world_from_cam())})
    finally:
        loc.close()
    if args.json is not None:
        args.json.write_text(json.dumps(res, indent=1))
    for kind, rows in res.items():
        keys = [k for k in rows[0] if k != "name"]
        pct = {k: np.round(np.percentile([r[k] for r in rows], [10, 50, 90]), 3).tolist() for k in keys}
        print(f"{kind:8s} n={len(rows):3d} p10/p50/p90 per stage: {pct}")


if __name__ == "__main__":
    main()
