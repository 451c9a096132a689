"""Benchmark scenes: meshes (textured / colour-only / raw geometry), queries with ground truth,
initial poses at a known error, the up axis and the scene's scale."""
from __future__ import annotations

import inspect
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..geometry import offset_poses, up_vector
from ..queries import Query, load_queries

__all__ = ["BenchSceneError", "BenchScene", "SCENE_KINDS", "SCENE_SCALE", "prepare_scene", "default_sun3d_dir",
           "default_tum_dir"]

# Scene names mcloc bench builds itself (besides folders with a queries.json).
SCENE_KINDS = ("street", "room", "street-fused", "room-fused", "sun3d", "tum")
# Multiplier of the convergence grid's translations (paper: metres outdoors); x0.1 indoors.
SCENE_SCALE = {"street": 1.0, "room": 0.1, "sun3d": 0.1, "tum": 0.1, "street-fused": 1.0, "room-fused": 0.1}
# Start error of the accuracy table (metres, degrees): indoors the (0.3 m, 10 deg).
START_ERROR = {"street": (1.0, 10.0), "room": (0.3, 10.0), "sun3d": (0.3, 10.0), "tum": (0.3, 10.0),
               "street-fused": (1.0, 10.0), "room-fused": (0.3, 10.0)}


class BenchSceneError(ValueError):
    """A scene name or folder the benchmark cannot use."""


@dataclass
class BenchScene:
    """Everything an analysis needs about one scene. Poses: world_from_cam (N, 4, 4), OpenCV."""

    name: str
    meshes: dict[str, Path]          # "textured", "colour", "raw" (those available)
    queries: list[Query]             # with gt_world_from_cam
    initial: np.ndarray              # (N, 4, 4) initial guesses at (start_trans_m, start_rot_deg)
    up: str
    scale: float
    start_trans_m: float
    start_rot_deg: float
    notes: list[str] = field(default_factory=list)
    is_free: Callable[[np.ndarray], bool] | None = None   # camera centre (3,) in free space (synthetic scenes)

    @property
    def main_mesh(self) -> Path:
        """The mesh refined against: textured if there is one, else colour-only, else raw."""
        for k in ("textured", "colour", "raw"):
            if k in self.meshes:
                return self.meshes[k]
        raise BenchSceneError(f"scene {self.name!r} has no mesh")

    @property
    def gt(self) -> np.ndarray:
        return np.stack([q.gt_world_from_cam for q in self.queries])


def default_sun3d_dir() -> Path:
    """MCLOC_SUN3D_DIR, else ``<repo>/../shared/data/sun3d_studyroom``."""
    env = os.environ.get("MCLOC_SUN3D_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "shared" / "data" / "sun3d_studyroom"


def default_tum_dir() -> Path:
    """MCLOC_TUM_DIR, else ``<repo>/../shared/data/tum_fr3_teddy``."""
    env = os.environ.get("MCLOC_TUM_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "shared" / "data" / "tum_fr3_teddy"


def _call_with_supported(fn, *args, **kwargs):
    params = inspect.signature(fn).parameters
    if not any(p.kind == p.VAR_KEYWORD for p in params.values()):
        kwargs = {k: v for k, v in kwargs.items() if k in params}
    return fn(*args, **kwargs)


def _raw_copy(mesh_path: Path, out: Path) -> Path:
    import trimesh

    m = trimesh.load(mesh_path, process=False)
    trimesh.Trimesh(m.vertices, m.faces, process=False).export(out)
    return out


def _with_gt(queries: list[Query], where: Path) -> list[Query]:
    if not queries:
        raise BenchSceneError(f"'{where}' holds no queries")
    missing = [i for i, q in enumerate(queries) if q.gt_world_from_cam is None]
    if missing:
        raise BenchSceneError(f"'{where}': query {missing[0]} has no gt_world_from_cam")
    return queries


def _synthetic(kind: str, work: Path, n_queries: int, width: int, height: int, seed: int) -> tuple:
    try:
        from ..scenes import make_scene
    except ImportError as err:
        raise BenchSceneError(f"synthetic scenes need mcloc_ros.scenes ({err})") from err
    d = work / f"{kind}_{width}x{height}_n{n_queries}_s{seed}"
    if not (d / "queries.json").is_file():
        res = Path(_call_with_supported(make_scene, kind, d, seed=seed, n_queries=n_queries,
                                        width=width, height=height, overwrite=True))
        d = res.parent if res.is_file() else res
    meshes = {}
    for key, name in (("textured", "mesh.glb"), ("colour", "mesh_colour.ply"), ("raw", "mesh_raw.ply")):
        if (d / name).is_file():
            meshes[key] = d / name
    up = "z"
    if (d / "scene.json").is_file():
        sj = json.loads((d / "scene.json").read_text())
        up = sj.get("up") or sj.get("up_axis") or up
    return meshes, _with_gt(load_queries(d / "queries.json"), d / "queries.json"), up, []


def _rgbd(name: str, frames: Path, work: Path, width: int, height: int, seed: int, simplify_to: int) -> tuple:
    """A real RGB-D scene as a user builds it: mesh-from-rgbd at its defaults (every 5th frame
    held out), simplified to ``simplify_to`` triangles for the CPU render budget (0 keeps all),
    queries = the held-out frames at the scene's start error."""
    from ..realsets import fuse_rgbd_mesh as mesh_from_rgbd
    from ..realsets import make_query_set as make_queries

    d = work / name
    mesh = d / "mesh.ply"
    info_path = Path(str(mesh) + ".json")
    ok = False
    if info_path.is_file():
        info = json.loads(info_path.read_text())
        full = info.get("n_triangles_before_simplify", 0)
        want = min(simplify_to, full) if simplify_to else full
        ok = (info.get("voxel_m") == 0.02 and info.get("exclude_every") == 5 and info.get("max_depth_m") == 6.0
              and info.get("frames_dir") == str(frames.resolve())
              and 0.95 * want <= info.get("n_triangles", 0) <= 1.05 * want)
    if not ok:
        mesh_from_rgbd(frames, None, mesh, exclude_every=5, simplify_to=simplify_to, overwrite=True, progress=False)
    raw = d / "mesh_raw.ply"
    if not raw.is_file() or raw.stat().st_mtime < mesh.stat().st_mtime:
        _raw_copy(mesh, raw)
    qdir = d / "queries"
    make_queries(frames, info_path, qdir, trans_m=START_ERROR[name][0], rot_deg=START_ERROR[name][1],
                 seed=seed, width=width, height=height, overwrite=True, progress=False)
    info = json.loads((qdir / "info.json").read_text())
    side = json.loads(info_path.read_text())
    fr = side.get("frames", {})
    kept = (f"simplified from {side['n_triangles_before_simplify']} to {side['n_triangles']} triangles"
            if side["n_triangles"] < side["n_triangles_before_simplify"] else f"{side['n_triangles']} triangles")
    what = {"sun3d": "SUN3D study room, fragment 2 (fragment 1 is not fused in: the two fragments' poses "
                     "disagree by a few centimetres / about 1-2 deg)",
            "tum": (f"TUM RGB-D fr3/teddy, {fr.get('n_frames')} of {fr.get('n_rgb')} colour images with a depth "
                    "within 20 ms and a ground-truth pose")}[name]
    notes = [f"{what}; mesh fused by mesh-from-rgbd at its defaults (2 cm voxels, depth cut 6 m) from "
             f"{side['n_fused']} frames ({side['n_triangles_before_simplify']} triangles in "
             f"{side['seconds']:.0f} s), {kept}; queries = the {info['n_queries']} held-out frames (every 5th, "
             f"never fused; their depth lies a median {100 * side['held_out_dist_median_m']:.1f} cm from the mesh's "
             "surface). No textured mesh: the TSDF mesh is colour-only."]
    return {"colour": mesh, "raw": raw}, load_queries(qdir / "queries.json"), info["up_axis"], notes


def _sun3d(work: Path, data: Path, width: int, height: int, seed: int, simplify_to: int) -> tuple:
    frames = data / "fragment-2-rgbd-frames"
    if not frames.is_dir():
        raise BenchSceneError(f"SUN3D data not found at '{data}' (set MCLOC_SUN3D_DIR or --sun3d-dir)")
    return _rgbd("sun3d", frames, work, width, height, seed, simplify_to)


def _tum(work: Path, data: Path, width: int, height: int, seed: int, simplify_to: int) -> tuple:
    if not (data / "rgb.txt").is_file():
        raise BenchSceneError(f"TUM RGB-D data not found at '{data}' (set MCLOC_TUM_DIR or --tum-dir)")
    return _rgbd("tum", data, work, width, height, seed, simplify_to)


def _fused(kind: str, work: Path, n_queries: int, width: int, height: int, seed: int, simplify_to: int,
           quick: bool) -> tuple:
    """street-fused / room-fused at make-scene's defaults (quick: a short trajectory, coarse
    voxels and a 320x240 sensor), the fused mesh simplified like the real ones."""
    from dataclasses import replace

    from ..scenes.fused import FUSION_DEFAULTS, SENSORS, make_fused_scene, split_fused_kind

    base = split_fused_kind(kind)
    opts: dict = {}
    if quick:
        opts = {"n_frames": max(40, 5 * n_queries), "voxel_m": 2.5 * FUSION_DEFAULTS[base]["voxel_m"],
                "sensor": replace(SENSORS[base], width=320, height=240, fx_px=SENSORS[base].fx_px / 2)}
    n_frames = opts.get("n_frames", FUSION_DEFAULTS[base]["n_frames"])
    n_q = max(1, min(n_queries, n_frames // 5))
    d = work / f"{kind}_{width}x{height}_n{n_q}_s{seed}{'_quick' if quick else ''}_t{simplify_to}"
    if not (d / "scene.json").is_file():
        make_fused_scene(kind, d, n_queries=n_q, seed=seed, width=width, height=height, simplify_to=simplify_to,
                         overwrite=True, **opts)
    meta = json.loads((d / "scene.json").read_text())
    f, c = meta["fusion"], meta["checks"]
    notes = [f"{base} fused back from {f['n_fused']} of {f['n_frames']} sensor-like rendered depth frames "
             f"({f['sensor']['width']}x{f['sensor']['height']}, cut-off {f['sensor']['max_depth_m']:g} m, noise "
             f"{f['sensor']['noise_per_m2']:g} z^2, mapping pose error std {f['pose_error_std'][0] * 100:g} cm / "
             f"{f['pose_error_std'][1]:g} deg) at {f['voxel_m']:g} m voxels, {meta['triangles']['colour']} triangles"
             + (f" (simplified to {simplify_to})" if simplify_to else "")
             + f"; at the {meta['n_queries']} queries (held-out poses, exact truth) the mesh leaves "
             f"{100 * c['holes_share']:.1f} % of the true surface empty, depth error median "
             f"{100 * c['depth_error_median_m']:.1f} cm (p90 {100 * c['depth_error_p90_m']:.1f} cm)."]
    files = meta["files"]
    meshes = {"colour": d / files["colour"], "raw": d / files["raw"]}
    return meshes, _with_gt(load_queries(d / "queries.json"), d / "queries.json"), "z", notes


def _folder(d: Path, mesh: Path | None, up: str | None) -> tuple:
    qpath = d / "queries.json"
    if not qpath.is_file():
        raise BenchSceneError(f"scene folder '{d}' has no queries.json")
    info = json.loads((d / "info.json").read_text()) if (d / "info.json").is_file() else {}
    meshes = {}
    if mesh is not None:
        meshes["textured" if mesh.suffix.lower() in (".glb", ".gltf", ".obj") else "colour"] = mesh
    elif info.get("mesh"):
        meshes["colour"] = Path(info["mesh"])
    else:
        for key, name in (("textured", "mesh.glb"), ("colour", "mesh_colour.ply"), ("raw", "mesh_raw.ply"),
                          ("colour", "mesh.ply")):
            if (d / name).is_file() and key not in meshes:
                meshes[key] = d / name
    if not meshes:
        raise BenchSceneError(f"scene folder '{d}': no mesh found (pass --mesh)")
    return meshes, _with_gt(load_queries(qpath), qpath), up or info.get("up_axis", "z"), []


def prepare_scene(scene: str, work_dir: str | Path, n_queries: int = 4, width: int = 320, height: int = 240,
                  seed: int = 0, sun3d_dir: str | Path | None = None, simplify_to: int = 30000,
                  mesh: str | Path | None = None, up: str | None = None, scale: float | None = None,
                  start: tuple[float, float] | None = None, tum_dir: str | Path | None = None,
                  quick: bool = False) -> BenchScene:
    """Build or load ``scene`` (one of :data:`SCENE_KINDS` or a folder with queries.json)
    under ``work_dir``; keeps its first ``n_queries`` queries and draws their initial poses at
    the scene's start error (real scenes and folders: the queries' own initial poses).
    ``simplify_to``: triangles of the TSDF meshes (real and fused; 0 keeps all)."""
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    free = None
    if scene in ("street", "room"):
        meshes, queries, up_axis, notes = _synthetic(scene, work, n_queries, width, height, seed)
        name = scene
    elif scene in ("street-fused", "room-fused"):
        meshes, queries, up_axis, notes = _fused(scene, work, n_queries, width, height, seed, simplify_to, quick)
        name = scene
    elif scene == "sun3d":
        meshes, queries, up_axis, notes = _sun3d(work, Path(sun3d_dir) if sun3d_dir else default_sun3d_dir(),
                                                 width, height, seed, simplify_to)
        name = scene
    elif scene == "tum":
        meshes, queries, up_axis, notes = _tum(work, Path(tum_dir) if tum_dir else default_tum_dir(),
                                               width, height, seed, simplify_to)
        name = scene
    elif Path(scene).is_dir():
        meshes, queries, up_axis, notes = _folder(Path(scene), Path(mesh) if mesh else None, up)
        name = Path(scene).name
    else:
        raise BenchSceneError(f"unknown scene {scene!r}: expected one of {', '.join(SCENE_KINDS)} or a folder")
    if name in ("street", "room", "street-fused", "room-fused"):
        from ..scenes import build_scene, is_free

        truth = build_scene(name.split("-")[0], seed)
        free = lambda c: is_free(truth, c, 0.1)  # noqa: E731
    up_axis = up or up_axis
    up_vector(up_axis)
    queries = queries[:max(1, n_queries)]
    gt = np.stack([q.gt_world_from_cam for q in queries])
    t0, r0 = start or START_ERROR.get(name, (None, None))
    if scene in ("street", "room", "street-fused", "room-fused"):
        initial = offset_poses(gt, np.random.default_rng(seed + 1000), t0, r0, up=up_axis)
    else:
        from ..geometry import pose_errors

        initial = np.stack([q.world_from_cam for q in queries])
        te, re = pose_errors(initial, gt)
        t0, r0 = float(np.median(te)), float(np.median(re))
    return BenchScene(name, meshes, queries, initial, up_axis, scale if scale is not None else SCENE_SCALE.get(name, 1.0),
                      float(t0), float(r0), notes, free)
