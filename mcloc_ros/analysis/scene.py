"""Benchmark scenes: meshes (textured / colour-only / raw geometry), queries with ground truth,
initial poses at a known error, the up axis and the scene's scale."""
from __future__ import annotations

import inspect
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..geometry import offset_poses, up_vector
from ..queries import Query, load_queries

__all__ = ["BenchSceneError", "BenchScene", "SCENE_SCALE", "prepare_scene", "default_sun3d_dir"]

# Multiplier of the convergence grid's translations (paper: metres outdoors); x0.1 indoors.
SCENE_SCALE = {"street": 1.0, "room": 0.1, "sun3d": 0.1}
# Start error of the accuracy table (metres, degrees): indoors the (0.3 m, 10 deg).
START_ERROR = {"street": (1.0, 10.0), "room": (0.3, 10.0), "sun3d": (0.3, 10.0)}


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


def _sun3d(work: Path, data: Path, width: int, height: int, seed: int, simplify_to: int) -> tuple:
    from ..tools.make_queries import main as make_queries
    from ..tools.mesh_from_rgbd import main as mesh_from_rgbd

    frames = data / "fragment-2-rgbd-frames"
    if not frames.is_dir():
        raise BenchSceneError(f"SUN3D data not found at '{data}' (set MCLOC_SUN3D_DIR or --sun3d-dir)")
    d = work / "sun3d"
    mesh = d / "mesh.ply"
    info_path = Path(str(mesh) + ".json")
    ok = False
    if info_path.is_file():
        info = json.loads(info_path.read_text())
        want = min(simplify_to, info.get("n_triangles_before_simplify", simplify_to))
        ok = (info.get("voxel_m") == 0.02 and info.get("exclude_every") == 5
              and 0.95 * want <= info.get("n_triangles", 0) <= 1.05 * want)
    if not ok:
        mesh_from_rgbd(frames, data / "camera-intrinsics.txt", mesh, voxel_m=0.02,
                       exclude_every=5, simplify_to=simplify_to, overwrite=True)
    raw = d / "mesh_raw.ply"
    if not raw.is_file() or raw.stat().st_mtime < mesh.stat().st_mtime:
        _raw_copy(mesh, raw)
    qdir = d / "queries"
    make_queries(frames, info_path, qdir, trans_m=START_ERROR["sun3d"][0], rot_deg=START_ERROR["sun3d"][1],
                 seed=seed, width=width, height=height, overwrite=True, progress=False)
    info = json.loads((qdir / "info.json").read_text())
    notes = ["SUN3D study room, fragment 2 (fragment 1 is not fused in: the two fragments' poses "
             "disagree by a few centimetres / about 1-2 deg, see docs/RESULTS.md); mesh fused from "
             f"{json.loads(info_path.read_text())['n_fused']} frames at 2 cm voxels, "
             f"simplified to {json.loads(info_path.read_text())['n_triangles']} triangles; queries = the "
             f"{info['n_queries']} held-out frames (every 5th). No textured mesh: the TSDF mesh is colour-only."]
    return {"colour": mesh, "raw": raw}, load_queries(qdir / "queries.json"), info["up_axis"], notes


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
                  start: tuple[float, float] | None = None) -> BenchScene:
    """Build or load ``scene`` ("street", "room", "sun3d" or a folder with queries.json) under
    ``work_dir``; keeps its first ``n_queries`` queries and draws their initial poses at the
    scene's start error (SUN3D and folders: the queries' own initial poses)."""
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    if scene in ("street", "room"):
        meshes, queries, up_axis, notes = _synthetic(scene, work, n_queries, width, height, seed)
        name = scene
    elif scene == "sun3d":
        meshes, queries, up_axis, notes = _sun3d(work, Path(sun3d_dir) if sun3d_dir else default_sun3d_dir(),
                                                 width, height, seed, simplify_to)
        name = scene
    elif Path(scene).is_dir():
        meshes, queries, up_axis, notes = _folder(Path(scene), Path(mesh) if mesh else None, up)
        name = Path(scene).name
    else:
        raise BenchSceneError(f"unknown scene {scene!r}: expected street, room, sun3d or a folder")
    up_axis = up or up_axis
    up_vector(up_axis)
    queries = queries[:max(1, n_queries)]
    gt = np.stack([q.gt_world_from_cam for q in queries])
    t0, r0 = start or START_ERROR.get(name, (None, None))
    if scene in ("street", "room"):
        initial = offset_poses(gt, np.random.default_rng(seed + 1000), t0, r0, up=up_axis)
    else:
        from ..geometry import pose_errors

        initial = np.stack([q.world_from_cam for q in queries])
        te, re = pose_errors(initial, gt)
        t0, r0 = float(np.median(te)), float(np.median(re))
    return BenchScene(name, meshes, queries, initial, up_axis, scale if scale is not None else SCENE_SCALE.get(name, 1.0),
                      float(t0), float(r0), notes)
