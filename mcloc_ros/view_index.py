"""A view index of the map: rendered virtual cameras over the mesh's free space, a global
descriptor each, for retrieving where a photo was taken from the mesh alone (issue 39, part 1).

Views: positions on a grid over the mesh's bounds (``margin_m`` wider across the up axis: a camera
may stand off the edge of a partial map), ``step_m`` apart across the up axis and
``height_step_m`` along it, in a height band above the floor (``band_m``; the floor is the
1st area-weighted percentile of the surface's heights) or over the mesh's whole height
(``band_m=None``); at each position ``n_yaw`` yaws times ``pitches_deg`` (no roll).
A position is kept when, from a cube map of depth renders (6 faces of 32 x 32 px), every surface is
at least ``clearance_m`` away along any ray and at most ``max_back_share`` of the rays first hit the
back of a surface (the position is then not inside closed geometry nor behind a fused wall). A view
is kept when the front faces of the mesh cover at least ``min_coverage`` of its image (rendered
with back faces culled; the meshes here face their free space: the fused TSDF meshes and the
synthetic scenes render the same covered share from their true poses culled or not).

Descriptors (one backbone pass, several kept): ``gem-L`` is GeM (p = ``gem_p``) over the pixels
of level L's L2-normalised features split into their positive and negative parts (2C values,
as GeM needs non-negative input); ``mean-L`` the plain mean (C values); ``gem-L1+L2`` both
levels' vectors, each L2-normalised, concatenated. Every descriptor is L2-normalised; ranking
is by cosine (dot product). :meth:`ViewIndex.retrieve` ranks by ``gem-coarse`` by default
(benchmarks/bench_retrieval.py; docs/DECISIONS.md, "The view index").

The index is cached as ``.npz`` (poses, descriptors, coverage, settings) in :func:`default_index_dir`
(``index/`` beside the renderer's level-of-detail cache), named by the SHA-256 of the mesh
file's bytes, the settings and ``INDEX_VERSION``; :func:`load_or_build` reads it or builds it.
"""
from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .geometry import Camera, invert_pose, look_at, unit_up

__all__ = ["INDEX_VERSION", "DESCRIPTORS", "ViewIndexError", "IndexSettings", "ViewIndex", "Hypothesis",
           "default_index_dir", "mesh_content_key", "index_key", "floor_height", "grid_positions",
           "view_poses", "pool_descriptors", "build_index", "load_or_build", "resample_image", "mesh_up_axis"]

INDEX_VERSION = "vindex-v1"  # bump when what an index holds changes, so old cache files are not read
DESCRIPTORS = ("gem-mid", "gem-coarse", "mean-mid", "gem-mid+coarse")  # computed by default
_CUBE_PX = 32


class ViewIndexError(ValueError):
    """Bad index settings (naming the value), or no view survives the free-space / coverage rules."""


@dataclass(frozen=True)
class IndexSettings:
    """How the views are placed, rendered and described (all lengths in metres, world frame).

    step_m: grid step across ``up_axis``; height_step_m: along it (None: ``step_m``);
    band_m: (low, high) heights above the floor where cameras stand, or None for the mesh's
    whole height (from its lowest to its highest point, ``clearance_m`` inside); margin_m: the grid
    reaches this far beyond the mesh's bounds across the up axis (a camera may stand off a partial map);
    clearance_m: least distance of a view's centre to any surface; max_back_share: most share of
    a position's cube-map rays that may first hit a back face; min_coverage: least share of a
    view's image covered by the mesh's front faces; n_yaw, pitches_deg: orientations per position
    (pitch < 0 looks down); camera: the views' intrinsics (None: ``width`` x ``height`` with
    ``hfov_deg``); detail: the renders' detail budget, triangles a pixel; descriptors: which to
    compute (see the module doc); gem_p: GeM exponent; backbone: feature extractor's backbone.
    """

    up_axis: str = "z"
    step_m: float = 0.4
    height_step_m: float | None = 0.6
    band_m: tuple[float, float] | None = (0.8, 2.0)
    margin_m: float = 1.0
    clearance_m: float = 0.2
    max_back_share: float = 0.02
    min_coverage: float = 0.5
    n_yaw: int = 12
    pitches_deg: tuple[float, ...] = (-10.0, -30.0)
    width: int = 160
    height: int = 120
    hfov_deg: float = 65.0
    camera: Camera | None = None
    detail: float = 1.0
    descriptors: tuple[str, ...] = DESCRIPTORS
    gem_p: float = 3.0
    backbone: str = "efficientnet-lite0"

    def __post_init__(self) -> None:
        unit_up(self.up_axis)  # validates the name
        if not (isinstance(self.step_m, (int, float)) and math.isfinite(self.step_m) and self.step_m > 0):
            raise ViewIndexError(f"invalid step_m {self.step_m!r}: must be a finite value > 0")
        if self.height_step_m is not None and not (math.isfinite(self.height_step_m) and self.height_step_m > 0):
            raise ViewIndexError(f"invalid height_step_m {self.height_step_m!r}: must be a finite value > 0 (or None)")
        if self.band_m is not None:
            lo, hi = (float(v) for v in self.band_m)
            if not (math.isfinite(lo) and math.isfinite(hi)) or hi < lo:
                raise ViewIndexError(f"invalid band_m {self.band_m!r}: an empty height band (need low <= high)")
        if not (self.margin_m >= 0 and math.isfinite(self.margin_m)):
            raise ViewIndexError(f"invalid margin_m {self.margin_m!r}: must be >= 0")
        if not (self.clearance_m >= 0 and math.isfinite(self.clearance_m)):
            raise ViewIndexError(f"invalid clearance_m {self.clearance_m!r}: must be >= 0")
        if not 0 <= self.max_back_share <= 1:
            raise ViewIndexError(f"invalid max_back_share {self.max_back_share!r}: must be in [0, 1]")
        if not 0 <= self.min_coverage <= 1:
            raise ViewIndexError(f"invalid min_coverage {self.min_coverage!r}: must be in [0, 1]")
        if not (isinstance(self.n_yaw, int) and self.n_yaw >= 1):
            raise ViewIndexError(f"invalid n_yaw {self.n_yaw!r}: must be an int >= 1")
        if not self.pitches_deg or any(not -90 < p < 90 for p in self.pitches_deg):
            raise ViewIndexError(f"invalid pitches_deg {self.pitches_deg!r}: need at least one, each in (-90, 90)")
        if self.camera is None and not 1 < self.hfov_deg < 179:
            raise ViewIndexError(f"invalid hfov_deg {self.hfov_deg!r}: must be in (1, 179)")
        if not self.descriptors:
            raise ViewIndexError("no descriptor requested")
        for name in self.descriptors:
            _parse_descriptor(name)
        if not self.gem_p >= 1:
            raise ViewIndexError(f"invalid gem_p {self.gem_p!r}: must be >= 1")

    @property
    def view_camera(self) -> Camera:
        """The intrinsics every view is rendered with."""
        if self.camera is not None:
            return self.camera
        f = 0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2)
        return Camera(f, f, (self.width - 1) / 2, (self.height - 1) / 2, int(self.width), int(self.height))

    def to_json(self) -> dict[str, Any]:
        """Plain JSON-able dict (the camera as fx, fy, cx, cy, width, height)."""
        d = asdict(self)
        d["camera"] = asdict(self.view_camera)
        for k in ("width", "height", "hfov_deg"):
            d.pop(k)
        d["band_m"] = None if self.band_m is None else [float(v) for v in self.band_m]
        d["pitches_deg"] = [float(v) for v in self.pitches_deg]
        d["descriptors"] = list(self.descriptors)
        return d


def _parse_descriptor(name: str) -> tuple[str, tuple[str, ...]]:
    from .features import LEVELS

    pool, _, levels = str(name).partition("-")
    lv = tuple(levels.split("+")) if levels else ()
    if pool not in ("gem", "mean") or not lv or any(v not in LEVELS for v in lv):
        raise ViewIndexError(f"invalid descriptor {name!r}: expected gem-LEVEL or mean-LEVEL, levels joined by '+', "
                          f"levels one of {', '.join(LEVELS)}")
    return pool, lv


# --------------------------------------------------------------------------- cache

def default_index_dir() -> Path:
    """``index/`` beside the level-of-detail cache: $MCLOC_CACHE_DIR/index, else
    $XDG_CACHE_HOME/mcloc_ros/index, else ~/.cache/mcloc_ros/index."""
    from .render.lod import default_cache_dir

    return default_cache_dir().parent / "index"


def mesh_content_key(mesh: str | Path) -> str:
    """SHA-256 hex of the mesh file's bytes."""
    h = hashlib.sha256()
    with open(mesh, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def index_key(mesh_key: str, settings: IndexSettings) -> str:
    """SHA-256 hex of INDEX_VERSION, the mesh's content key and the settings."""
    blob = json.dumps({"version": INDEX_VERSION, "mesh": mesh_key, "settings": settings.to_json()}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def mesh_up_axis(mesh: str | Path, default: str = "z") -> str:
    """The up axis a mesh's side files state: MESH.json ("up_axis", mcloc mesh-from-rgbd) or
    scene.json beside it ("up", mcloc make-scene); else ``default``."""
    p = Path(mesh)
    for side, key in ((p.with_name(p.name + ".json"), "up_axis"), (p.with_name("scene.json"), "up")):
        try:
            up = json.loads(side.read_text()).get(key)
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(up, str):
            return up
    return default


# --------------------------------------------------------------------------- placement

def floor_height(vertices: np.ndarray, faces: np.ndarray, up: np.ndarray) -> float:
    """Height along ``up`` (m) of the floor: the 1st percentile of the surface's heights, area-weighted."""
    tri = vertices[faces]
    h = tri.mean(axis=1) @ up
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    order = np.argsort(h)
    cum = np.cumsum(area[order])
    return float(h[order][min(len(h) - 1, int(np.searchsorted(cum, 0.01 * cum[-1])))])


def _axes(up: np.ndarray) -> tuple[int, int, int]:
    k = int(np.argmax(np.abs(up)))
    if abs(abs(up[k]) - 1.0) > 1e-9:
        raise ViewIndexError(f"up axis {up.tolist()} is not a world axis")
    a, b = (i for i in range(3) if i != k)
    return k, a, b


def grid_positions(bounds: np.ndarray, up_axis: str, step_m: float, heights: np.ndarray) -> np.ndarray:
    """(M, 3) grid over ``bounds`` (2, 3): cells of ``step_m`` across the up axis (centres),
    at ``heights`` along ``up_axis`` (signed, as ``position . up``)."""
    up = unit_up(up_axis)
    k, a, b = _axes(up)
    lo, hi = np.asarray(bounds, float)
    ga = np.arange(lo[a] + step_m / 2, hi[a], step_m)
    gb = np.arange(lo[b] + step_m / 2, hi[b], step_m)
    if not len(ga):
        ga = np.array([(lo[a] + hi[a]) / 2])
    if not len(gb):
        gb = np.array([(lo[b] + hi[b]) / 2])
    A, B, H = np.meshgrid(ga, gb, np.asarray(heights, float), indexing="ij")
    P = np.zeros(A.shape + (3,))
    P[..., a], P[..., b], P[..., k] = A, B, H * up[k]
    return P.reshape(-1, 3)


def view_poses(positions: np.ndarray, up_axis: str, n_yaw: int, pitches_deg: tuple[float, ...]) -> np.ndarray:
    """(M, 3) centres -> (M * n_yaw * len(pitches), 4, 4) world_from_cam (OpenCV axes, no roll),
    position-major (views of one position are contiguous)."""
    up = unit_up(up_axis)
    _, a, b = _axes(up)
    e1, e2 = np.eye(3)[a], np.eye(3)[b]
    dirs = []
    for yaw in np.arange(n_yaw) * (2 * np.pi / n_yaw):
        for p in np.radians(pitches_deg):
            dirs.append(math.cos(p) * (math.cos(yaw) * e1 + math.sin(yaw) * e2) + math.sin(p) * up)
    dirs = np.asarray(dirs)
    eye = np.repeat(np.asarray(positions, float), len(dirs), axis=0)
    return look_at(eye, eye + np.tile(dirs, (len(positions), 1)), up)


def _cube_poses(positions: np.ndarray, up_axis: str) -> np.ndarray:
    """(M, 3) -> (M * 6, 4, 4): the six 90-degree faces of a cube map at each position."""
    up = unit_up(up_axis)
    _, a, b = _axes(up)
    e1, e2 = np.eye(3)[a], np.eye(3)[b]
    faces = []
    for fwd, cup in ((e1, up), (-e1, up), (e2, up), (-e2, up), (up, e1), (-up, e1)):
        x = np.cross(fwd, cup)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(fwd, x), fwd], axis=1)
        faces.append(R)
    n = len(positions)
    T = np.tile(np.eye(4), (n * 6, 1, 1))
    T[:, :3, :3] = np.tile(np.stack(faces), (n, 1, 1))
    T[:, :3, 3] = np.repeat(np.asarray(positions, float), 6, axis=0)
    return T


def _cube_camera() -> Camera:
    f = _CUBE_PX / 2
    return Camera(f, f, (_CUBE_PX - 1) / 2, (_CUBE_PX - 1) / 2, _CUBE_PX, _CUBE_PX)


def _free_positions(front, both, positions: np.ndarray, s: IndexSettings) -> tuple[np.ndarray, np.ndarray]:
    """Which positions pass the clearance and back-face rules: ((M,) bool, (M,) back-face share)."""
    cam = _cube_camera()
    T = invert_pose(_cube_poses(positions, s.up_axis))
    df = front.render(T, cam, depth=True, max_triangles_per_px=s.detail).depth.reshape(len(positions), -1)
    db = both.render(T, cam, depth=True, max_triangles_per_px=s.detail).depth.reshape(len(positions), -1)
    v, u = np.mgrid[0:_CUBE_PX, 0:_CUBE_PX]
    ray = np.sqrt(1 + ((u - cam.cx) / cam.fx) ** 2 + ((v - cam.cy) / cam.fy) ** 2).ravel()
    ray = np.tile(ray, 6)
    hit = db > 0
    dist = np.where(hit, db * ray, np.inf).min(axis=1)
    back = hit & ((df == 0) | (db < df * 0.98 - 1e-3))
    share = back.mean(axis=1)
    return (dist >= s.clearance_m) & (share <= s.max_back_share), share


# --------------------------------------------------------------------------- descriptors

def pool_descriptors(feats: dict, names: tuple[str, ...], gem_p: float = 3.0) -> dict[str, np.ndarray]:
    """Level -> (N, C, h, w) L2-normalised features (torch) -> name -> (N, D) float32 unit descriptors."""
    import torch

    per: dict[tuple[str, str], torch.Tensor] = {}

    def one(pool: str, level: str) -> torch.Tensor:
        if (pool, level) not in per:
            f = feats[level].float()
            if pool == "gem":
                x = torch.cat([f.clamp_min(0), (-f).clamp_min(0)], dim=1).clamp_min(1e-6)
                d = x.pow(gem_p).mean(dim=(2, 3)).pow(1.0 / gem_p)
            else:
                d = f.mean(dim=(2, 3))
            per[(pool, level)] = torch.nn.functional.normalize(d, dim=1)
        return per[(pool, level)]

    out = {}
    for name in names:
        pool, levels = _parse_descriptor(name)
        d = torch.cat([one(pool, lv) for lv in levels], dim=1)
        out[name] = torch.nn.functional.normalize(d, dim=1).cpu().numpy().astype(np.float32)
    return out


def _levels_of(names: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(dict.fromkeys(lv for n in names for lv in _parse_descriptor(n)[1]))


def resample_image(image: np.ndarray, camera: Camera, target: Camera) -> np.ndarray:
    """(H, W, 3) uint8 taken with ``camera`` -> as seen by ``target`` (same centre and axes,
    pinhole to pinhole: a homography K_src K_tgt^-1; area-filtered first when shrinking)."""
    import cv2

    if (camera.width, camera.height) == (target.width, target.height) and np.allclose(camera.K, target.K):
        return image
    img, cam = image, camera
    shrink = min(target.fx / camera.fx, target.fy / camera.fy)
    if shrink < 0.75:  # pre-shrink so that the warp does not alias
        w, h = max(1, round(camera.width * shrink)), max(1, round(camera.height * shrink))
        img = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
        cam = camera.scaled(w, h)
    H = cam.K @ np.linalg.inv(target.K)  # target pixel -> source pixel
    return cv2.warpPerspective(img, H, (target.width, target.height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT)


# --------------------------------------------------------------------------- the index

@dataclass
class Hypothesis:
    """One retrieved view: world_from_cam (4, 4, OpenCV axes), cosine score, row in the index."""

    world_from_cam: np.ndarray
    score: float
    view: int


@dataclass
class ViewIndex:
    """Views of a mesh and their descriptors.

    poses: (N, 4, 4) world_from_cam; coverage: (N,) covered share of each view's image;
    descriptors: name -> (N, D) float32, unit rows; settings; info: build facts (key, mesh,
    floor height, grid size, positions kept, seconds, bytes, path, loaded from the cache or not).
    """

    poses: np.ndarray
    coverage: np.ndarray
    descriptors: dict[str, np.ndarray]
    settings: IndexSettings
    info: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(len(self.poses))

    def describe(self, images: np.ndarray, cameras: list[Camera] | Camera, extractor, name: str) -> np.ndarray:
        """(Q, H, W, 3) uint8 photos (or a list), each resampled to the index camera -> (Q, D) descriptors."""
        if name not in self.descriptors:
            raise ViewIndexError(f"descriptor {name!r} is not in this index (it has {', '.join(self.descriptors)})")
        cams = [cameras] * len(images) if isinstance(cameras, Camera) else list(cameras)
        vc = self.settings.view_camera
        batch = np.stack([resample_image(np.asarray(im), c, vc) for im, c in zip(images, cams)])
        feats = extractor.extract_levels(batch, _levels_of((name,)))
        return pool_descriptors(feats, (name,), self.settings.gem_p)[name]

    def rank(self, query_desc: np.ndarray, name: str, k: int = 10) -> tuple[np.ndarray, np.ndarray]:
        """(Q, D) or (D,) query descriptors -> ((Q, k) view rows best first, (Q, k) cosine scores)."""
        q = np.atleast_2d(np.asarray(query_desc, np.float32))
        sim = q @ self.descriptors[name].T
        k = min(int(k), sim.shape[1])
        top = np.argpartition(-sim, k - 1, axis=1)[:, :k]
        order = np.argsort(-np.take_along_axis(sim, top, 1), axis=1)
        top = np.take_along_axis(top, order, 1)
        return top, np.take_along_axis(sim, top, 1)

    def retrieve(self, image: np.ndarray, camera: Camera, extractor, k: int = 5, descriptor: str = "gem-coarse",
                 min_separation_m: float = 1.0, min_separation_deg: float = 45.0, pool: int = 200) -> list[Hypothesis]:
        """The ``k`` best views for a photo (H, W, 3) uint8 taken with ``camera``, made spatially
        distinct: best first, a view is kept unless a kept one lies within ``min_separation_m``
        of its centre and ``min_separation_deg`` of its rotation (looked for among the ``pool``
        best). Fewer than ``k`` when the pool runs out."""
        from .geometry import pose_errors

        if not (isinstance(k, int) and k >= 1):
            raise ViewIndexError(f"invalid k {k!r}: must be an int >= 1")
        if not (min_separation_m >= 0 and min_separation_deg >= 0):
            raise ViewIndexError(f"invalid separation {min_separation_m!r} m / {min_separation_deg!r} deg: "
                                 "must be >= 0")
        top, scores = self.rank(self.describe([image], camera, extractor, descriptor), descriptor, max(pool, k))
        kept: list[Hypothesis] = []
        for row, score in zip(top[0], scores[0]):
            T = self.poses[row]
            if kept:
                t, r = pose_errors(np.stack([h.world_from_cam for h in kept]), np.broadcast_to(T, (len(kept), 4, 4)))
                if np.any((t < min_separation_m) & (r < min_separation_deg)):
                    continue
            kept.append(Hypothesis(np.array(T, dtype=float), float(score), int(row)))
            if len(kept) == k:
                break
        return kept


def _render_views(front, extractor, poses: np.ndarray, s: IndexSettings) -> tuple[np.ndarray, np.ndarray, dict]:
    """Render (n, 4, 4) views culled; -> (kept rows, coverage of all, descriptors of the kept)."""
    cam = s.view_camera
    out = front.render(invert_pose(poses), cam, max_triangles_per_px=s.detail)
    cov = out.mask.reshape(len(poses), -1).mean(axis=1)
    keep = np.flatnonzero(cov >= s.min_coverage)
    if not len(keep):
        return keep, cov, {}
    feats = extractor.extract_levels(out.rgb[keep], _levels_of(s.descriptors))
    return keep, cov, pool_descriptors(feats, s.descriptors, s.gem_p)


def build_index(mesh: str | Path, settings: IndexSettings, extractor=None, progress: bool = True,
                positions_per_batch: int = 16) -> ViewIndex:
    """Place, render and describe the views of ``mesh`` (a file) under ``settings`` (no cache)."""
    import trimesh
    from tqdm import tqdm

    from .features import FeatureExtractor
    from .render import Renderer

    t0 = time.perf_counter()
    s = settings
    up = unit_up(s.up_axis)
    tm = trimesh.load(str(mesh), force="mesh")
    V, F = np.asarray(tm.vertices, float), np.asarray(tm.faces)
    bounds = np.stack([V.min(0), V.max(0)])
    hs = V @ up
    floor = floor_height(V, F, up)
    hstep = s.height_step_m or s.step_m
    if s.band_m is None:
        lo, hi = float(hs.min()) + s.clearance_m, float(hs.max()) - s.clearance_m
    else:
        lo, hi = floor + float(s.band_m[0]), floor + float(s.band_m[1])
    if hi < lo:
        raise ViewIndexError(f"empty height band: {lo:.3f}..{hi:.3f} m along {s.up_axis} (band_m={s.band_m}, "
                          f"mesh heights {hs.min():.3f}..{hs.max():.3f} m)")
    n_h = int(math.floor((hi - lo) / hstep + 1e-9)) + 1
    heights = lo + (hi - lo - (n_h - 1) * hstep) / 2 + np.arange(n_h) * hstep  # centred in the band
    across = np.ones(3) - np.abs(up)
    grid = grid_positions(bounds + np.array([-1.0, 1.0])[:, None] * s.margin_m * across, s.up_axis, s.step_m, heights)
    if extractor is None:
        extractor = FeatureExtractor(s.backbone)
    front = Renderer(str(mesh), cull_faces=True)
    both = Renderer(str(mesh), cull_faces=False)
    t_setup = time.perf_counter() - t0
    n_orient = s.n_yaw * len(s.pitches_deg)
    poses, covs, descs = [], [], {n: [] for n in s.descriptors}
    n_free = 0
    try:
        with tqdm(total=len(grid), desc="view index", unit="pos", disable=not progress) as bar:
            for start in range(0, len(grid), positions_per_batch):
                P = grid[start:start + positions_per_batch]
                free, _ = _free_positions(front, both, P, s)
                n_free += int(free.sum())
                if free.any():
                    T = view_poses(P[free], s.up_axis, s.n_yaw, s.pitches_deg)
                    keep, cov, d = _render_views(front, extractor, T, s)
                    poses.append(T[keep])
                    covs.append(cov[keep])
                    for n in d:
                        descs[n].append(d[n])
                bar.update(len(P))
                bar.set_postfix(views=sum(len(p) for p in poses))
    finally:
        front.close()
        both.close()
    if not poses or not sum(len(p) for p in poses):
        raise ViewIndexError(f"no view of '{mesh}' passes the rules: {len(grid)} grid positions, {n_free} free "
                          f"(clearance_m={s.clearance_m}, max_back_share={s.max_back_share}), none with coverage "
                          f">= min_coverage={s.min_coverage}")
    index = ViewIndex(np.concatenate(poses), np.concatenate(covs).astype(np.float32),
                      {n: np.concatenate(v) for n, v in descs.items() if v}, s)
    index.info.update({"mesh": str(mesh), "floor_m": floor, "heights_m": heights.tolist(), "grid_positions": len(grid),
                       "free_positions": n_free, "orientations": n_orient, "views": len(index),
                       "setup_s": t_setup, "seconds": time.perf_counter() - t0, "loaded": False})
    return index


def _save(path: Path, index: ViewIndex) -> None:
    from .render.lod import save_npz

    arrays = {"poses": index.poses, "coverage": index.coverage,
              "settings": np.array(json.dumps(index.settings.to_json())),
              "info": np.array(json.dumps({k: v for k, v in index.info.items() if k not in ("path", "loaded")}))}
    arrays.update({f"desc_{n}": d for n, d in index.descriptors.items()})
    save_npz(path, arrays, what="view-index")


def _load(path: Path, settings: IndexSettings) -> ViewIndex | None:
    try:
        with np.load(path) as z:
            if json.loads(str(z["settings"])) != json.loads(json.dumps(settings.to_json())):
                return None
            descs = {n: z[f"desc_{n}"] for n in settings.descriptors}
            index = ViewIndex(z["poses"], z["coverage"], descs, settings, json.loads(str(z["info"])))
    except Exception:  # a partial or foreign file: rebuild it
        return None
    return index


def load_or_build(mesh: str | Path, settings: IndexSettings | None = None, cache_dir: str | Path | None = None,
                  extractor=None, progress: bool = True, rebuild: bool = False, **overrides: Any) -> ViewIndex:
    """The index of ``mesh`` under ``settings`` (with ``overrides`` replaced; up_axis defaults to
    the mesh's side files, :func:`mesh_up_axis`): read from the cache, else built and written.
    ``cache_dir``: None for :func:`default_index_dir`; ``rebuild``: ignore a cached file."""
    mesh = Path(mesh)
    if not mesh.is_file():
        raise ViewIndexError(f"cannot index mesh '{mesh}': no such file")
    if settings is None:
        settings = IndexSettings(up_axis=overrides.pop("up_axis", None) or mesh_up_axis(mesh))
    if overrides:
        settings = replace(settings, **overrides)
    directory = Path(cache_dir) if cache_dir is not None else default_index_dir()
    key = index_key(mesh_content_key(mesh), settings)
    path = directory / f"{key[:32]}.npz"
    t0 = time.perf_counter()
    index = None if rebuild or not path.is_file() else _load(path, settings)
    if index is not None:
        index.info.update({"loaded": True, "load_s": time.perf_counter() - t0})
    else:
        index = build_index(mesh, settings, extractor=extractor, progress=progress)
        _save(path, index)
    index.info.update({"path": str(path), "key": key, "bytes": path.stat().st_size if path.is_file() else 0})
    return index

