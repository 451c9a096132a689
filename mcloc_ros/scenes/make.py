"""Build a scene and write it with its queries (``mcloc make-scene``)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from ..geometry import Camera, invert_pose, offset_poses
from .appearance import domain_shift
from .cameras import default_camera, is_free, sample_camera_poses
from .layout import QUERY_APPEARANCES, check_kind
from .room import build_room
from .street import build_street
from .variants import colour_only, raw_geometry


def build_scene(kind: str = "street", seed: int = 0) -> trimesh.Scene:
    """Seeded textured scene (one mesh, one texture atlas), z-up, metres.

    ``scene.metadata["mcloc"]`` holds the kind, layout sizes and the axis-aligned boxes of
    solid objects (``solids``: [[min xyz], [max xyz]], used to keep cameras out of them).
    """
    check_kind(kind)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0 if kind == "street" else 1]))
    return build_street(rng) if kind == "street" else build_room(rng)


def free_offsets(scene, true_wfc, rng, trans_m, rot_deg, tries: int = 200) -> np.ndarray:
    """offset_poses one query at a time, redrawing the direction until the start is in free space."""
    out = np.zeros_like(true_wfc)
    for i, T in enumerate(true_wfc):
        for _ in range(tries):
            cand = offset_poses(T[None], rng, trans_m, rot_deg, "z")[0]
            if is_free(scene, cand[:3, 3], 0.1):
                break
        out[i] = cand
    return out


def make_scene(
    kind: str,
    out_dir: str | Path,
    n_queries: int = 20,
    seed: int = 0,
    width: int = 320,
    height: int = 240,
    fx: float | None = None,
    init_trans_m: float = 1.5,
    init_rot_deg: float = 10.0,
    query_appearance: str = "textured",
    overwrite: bool = False,
    domain_shift_strength: float = 1.0,
    progress: bool = False,
) -> Path:
    """Write a synthetic scene and its queries; returns the path of queries.json.

    out_dir gets mesh.glb (textured), mesh_colour.ply (vertex colours), mesh_raw.ply
    (geometry only), images/query_NNN.png (rendered at the true pose from the mesh of
    ``query_appearance``, then domain_shift), queries.json (initial world_from_cam exactly
    ``init_trans_m`` / ``init_rot_deg`` from the truth, plus "name" and "gt_world_from_cam")
    and scene.json (kind, seed, up axis, triangle counts, camera). fx: default 65 deg
    horizontal field of view. Raises FileExistsError when outputs exist and not overwrite.
    """
    from ..queries import Query, pose_to_json, save_queries
    from ..render import Renderer

    check_kind(kind)
    if query_appearance not in QUERY_APPEARANCES:
        raise ValueError(f"invalid query_appearance {query_appearance!r}: expected one of {', '.join(QUERY_APPEARANCES)}")
    if int(n_queries) < 1:
        raise ValueError(f"invalid n_queries {n_queries}: need at least 1")
    if init_trans_m < 0 or init_rot_deg < 0:
        raise ValueError(f"invalid initial error {init_trans_m} m / {init_rot_deg} deg: must be >= 0")
    out = Path(out_dir)
    files = ["mesh.glb", "mesh_colour.ply", "mesh_raw.ply", "queries.json", "scene.json", "images"]
    existing = [f for f in files if (out / f).exists()]
    if existing and not overwrite:
        raise FileExistsError(f"'{out}' already holds {', '.join(existing)}; pass overwrite=True (--overwrite) to replace them")
    (out / "images").mkdir(parents=True, exist_ok=True)
    if overwrite:
        for old in (out / "images").glob("query_*.png"):
            old.unlink()

    camera = default_camera(width, height)
    if fx is not None:
        camera = Camera(float(fx), float(fx), camera.cx, camera.cy, camera.width, camera.height)
    ss = np.random.SeedSequence([int(seed), 0 if kind == "street" else 1, 7])
    rng_pose, rng_init, rng_shift = (np.random.default_rng(s) for s in ss.spawn(3))

    scene = build_scene(kind, seed)
    colour = colour_only(scene)
    raw = raw_geometry(scene)
    scene.export(out / "mesh.glb")
    colour.to_mesh().export(out / "mesh_colour.ply")
    raw.to_mesh().export(out / "mesh_raw.ply")

    gt = sample_camera_poses(kind, int(n_queries), rng_pose)
    init = free_offsets(scene, gt, rng_init, init_trans_m, init_rot_deg)
    mesh_file = {"textured": "mesh.glb", "colour": "mesh_colour.ply", "raw": "mesh_raw.ply"}[query_appearance]
    queries = []
    iterator = range(len(gt))
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc=f"rendering {kind} queries", unit="image")
    with Renderer(out / mesh_file) as renderer:
        for i in iterator:
            rgb = renderer.render(invert_pose(gt[i]), camera).rgb[0]
            img = domain_shift(rgb, rng_shift, domain_shift_strength)
            path = out / "images" / f"query_{i:03d}.png"
            Image.fromarray(img).save(path)
            queries.append(Query(path, camera, init[i], {"name": f"{kind}_{i:03d}", "gt_world_from_cam": pose_to_json(gt[i])}))
    qpath = out / "queries.json"
    save_queries(qpath, queries)
    meta = {
        "kind": kind, "seed": int(seed), "up": "z", "units": "m",
        "triangles": {"textured": int(sum(len(g.faces) for g in scene.geometry.values())),
                      "colour": int(sum(len(g.faces) for g in colour.geometry.values())),
                      "raw": int(sum(len(g.faces) for g in raw.geometry.values()))},
        "bounds": np.asarray(scene.bounds).tolist(),
        "camera": {"K": [camera.fx, camera.fy, camera.cx, camera.cy], "width": camera.width, "height": camera.height},
        "n_queries": int(n_queries), "init_trans_m": float(init_trans_m), "init_rot_deg": float(init_rot_deg),
        "query_appearance": query_appearance, "domain_shift_strength": float(domain_shift_strength),
        "files": {"textured": "mesh.glb", "colour": "mesh_colour.ply", "raw": "mesh_raw.ply", "queries": "queries.json"},
    }
    (out / "scene.json").write_text(json.dumps(meta, indent=1))
    return qpath
