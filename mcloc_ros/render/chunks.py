"""Map chunks: the mesh partitioned into cells of a regular grid, with their bounds, and the
tests that decide which chunks a set of views draws.

Faces are assigned to the cell of their centroid (no face is cut, so a level of detail has
no cracks inside itself); each level of each draw group keeps its faces sorted by chunk, so
a chunk is one contiguous index range. A chunk's box is the axis-aligned bound of all its
faces' vertices over every level and group.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import Camera
from .meshdata import DrawGroup

__all__ = ["Chunks", "choose_cell_size", "partition", "frustum_planes", "boxes_in_frusta", "box_distances"]


@dataclass
class Chunks:
    """boxes (C, 2, 3) world min / max (m); offsets[g][L] (C + 1,) face offsets of chunk c in
    level L of group g; area_m2 (C,) surface of the decimatable faces at level 0;
    triangles (n_levels, C) decimatable triangles per level (level index clamped per group)."""

    cell_m: float
    boxes: np.ndarray
    offsets: list[list[np.ndarray]]
    area_m2: np.ndarray
    triangles: np.ndarray

    def __len__(self) -> int:
        return len(self.boxes)


def _centroids(g: DrawGroup) -> np.ndarray:
    return g.positions[g.faces].mean(axis=1, dtype=np.float64)


def _cell_ids(points: np.ndarray, origin: np.ndarray, cell_m: float, dims: np.ndarray) -> np.ndarray:
    ijk = np.clip(np.floor((points - origin) / cell_m).astype(np.int64), 0, dims - 1)
    return ijk[:, 0] + dims[0] * (ijk[:, 1] + dims[1] * ijk[:, 2])


def _grid(bounds: np.ndarray, cell_m: float) -> tuple[np.ndarray, np.ndarray]:
    origin = bounds[0] - 1e-6
    dims = np.maximum(np.ceil((bounds[1] - origin) / cell_m).astype(np.int64), 1)
    return origin, dims


def choose_cell_size(groups: list[DrawGroup], bounds: np.ndarray, chunk_size_m: float,
                     min_faces_per_chunk: int) -> float:
    """The grid cell edge (m): ``chunk_size_m``, doubled until the occupied cells hold on
    average at least ``min_faces_per_chunk`` faces (a small mesh ends up as one chunk)."""
    cents = np.concatenate([_centroids(g) for g in groups])
    extent = float(np.max(bounds[1] - bounds[0]))
    cell = float(chunk_size_m)
    while cell < 2 * extent:
        origin, dims = _grid(bounds, cell)
        occupied = len(np.unique(_cell_ids(cents, origin, cell, dims)))
        if len(cents) / occupied >= min_faces_per_chunk:
            break
        cell *= 2.0
    return max(cell, 1e-3)


def partition(levels: list[list[DrawGroup]], bounds: np.ndarray, cell_m: float) -> tuple[list[list[DrawGroup]], Chunks]:
    """Sort the faces of every level of every group (``levels[g][L]``) by chunk; returns the
    sorted groups (same nesting) and the Chunks."""
    origin, dims = _grid(bounds, cell_m)
    ids = [[_cell_ids(_centroids(g), origin, cell_m, dims) for g in per_group] for per_group in levels]
    occupied = np.unique(np.concatenate([i for per_group in ids for i in per_group]))
    C = len(occupied)
    n_levels = max(len(per_group) for per_group in levels)
    lo = np.full((C, 3), np.inf)
    hi = np.full((C, 3), -np.inf)
    area = np.zeros(C)
    tris = np.zeros((n_levels, C), dtype=np.int64)
    out_levels, offsets = [], []
    for per_group, per_ids in zip(levels, ids):
        out_g, off_g = [], []
        for L, (g, cid) in enumerate(zip(per_group, per_ids)):
            chunk = np.searchsorted(occupied, cid)
            order = np.argsort(chunk, kind="stable")
            faces = np.ascontiguousarray(g.faces[order])
            chunk = chunk[order]
            off = np.searchsorted(chunk, np.arange(C + 1)).astype(np.int64)
            tri = g.positions[faces]  # (F, 3, 3)
            fmin, fmax = tri.min(axis=1), tri.max(axis=1)
            nonempty = np.flatnonzero(off[1:] > off[:-1])
            if len(nonempty):
                starts = off[nonempty]
                lo[nonempty] = np.minimum(lo[nonempty], np.minimum.reduceat(fmin, starts, axis=0))
                hi[nonempty] = np.maximum(hi[nonempty], np.maximum.reduceat(fmax, starts, axis=0))
            if g.decimatable:
                counts = np.diff(off)
                for k in range(L, n_levels if L == len(per_group) - 1 else L + 1):
                    tris[k] += counts
                if L == 0:
                    a = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
                    area += np.bincount(chunk, weights=a, minlength=C)
            out_g.append(g.with_geometry(g.positions, faces, g.colours))
            off_g.append(off)
        out_levels.append(out_g)
        offsets.append(off_g)
    boxes = np.stack([lo, hi], axis=1)
    return out_levels, Chunks(cell_m=float(cell_m), boxes=boxes, offsets=offsets, area_m2=area, triangles=tris)


def frustum_planes(cam_from_world: np.ndarray, camera: Camera, znear: float, zfar: float) -> np.ndarray:
    """(N, 4, 4) OpenCV cam_from_world -> (N, 6, 4) world planes (n, d), inside where
    n . p + d >= 0: left, right, top, bottom (the image's outer pixel edges), near, far."""
    w, h = float(camera.width), float(camera.height)
    a0, a1 = (-0.5 - camera.cx) / camera.fx, (w - 0.5 - camera.cx) / camera.fx
    b0, b1 = (-0.5 - camera.cy) / camera.fy, (h - 0.5 - camera.cy) / camera.fy
    cam_planes = np.array([[1.0, 0.0, -a0, 0.0], [-1.0, 0.0, a1, 0.0], [0.0, 1.0, -b0, 0.0],
                           [0.0, -1.0, b1, 0.0], [0.0, 0.0, 1.0, -znear], [0.0, 0.0, -1.0, zfar]])
    R, t = cam_from_world[:, :3, :3], cam_from_world[:, :3, 3]
    n = np.einsum("pk,nkj->npj", cam_planes[:, :3], R)  # n_world = R^T n_cam
    d = cam_planes[None, :, 3] + np.einsum("pk,nk->np", cam_planes[:, :3], t)
    return np.concatenate([n, d[..., None]], axis=2)


def boxes_in_frusta(planes: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N, 6, 4) planes, (C, 2, 3) boxes -> (N, C) bool: the box is not entirely outside one
    of the view's planes (conservative: may keep a box near a frustum corner)."""
    centre = 0.5 * (boxes[:, 0] + boxes[:, 1])
    half = 0.5 * (boxes[:, 1] - boxes[:, 0])
    n, d = planes[..., :3], planes[..., 3]
    s = np.einsum("npk,ck->npc", n, centre) + np.einsum("npk,ck->npc", np.abs(n), half) + d[..., None]
    return np.all(s >= 0.0, axis=1)


def box_distances(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N, 3) points, (C, 2, 3) boxes -> (N, C) Euclidean distance to the box (0 inside)."""
    below = boxes[None, :, 0] - points[:, None]
    above = points[:, None] - boxes[None, :, 1]
    gap = np.maximum(np.maximum(below, above), 0.0)
    return np.linalg.norm(gap, axis=2)
