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
    """boxes (C, 2, 3) world min / max (m) of everything the chunk draws at any level (what
    culling tests); surface_boxes (C, 2, 3) those of its own faces at level 0, the surface as
    loaded (what the level of detail measures distances to: coarse levels' large triangles and
    the halo reach out of the cell); offsets[g][L] (C + 1,) face offsets of chunk c in level L
    of group g; area_m2 (C,) surface of the decimatable faces at level 0; triangles
    (n_levels, C) decimatable triangles per level (level index clamped per group)."""

    cell_m: float
    boxes: np.ndarray
    offsets: list[list[np.ndarray]]
    area_m2: np.ndarray
    triangles: np.ndarray
    surface_boxes: np.ndarray

    def __len__(self) -> int:
        return len(self.boxes)


def _centroids(g: DrawGroup) -> np.ndarray:
    return g.positions[g.faces].mean(axis=1, dtype=np.float64)


def _cell_ijk(points: np.ndarray, origin: np.ndarray, cell_m: float, dims: np.ndarray) -> np.ndarray:
    return np.clip(np.floor((points - origin) / cell_m).astype(np.int64), 0, dims - 1)


def _flat_ids(ijk: np.ndarray, dims: np.ndarray) -> np.ndarray:
    return ijk[:, 0] + dims[0] * (ijk[:, 1] + dims[1] * ijk[:, 2])


def _cell_ids(points: np.ndarray, origin: np.ndarray, cell_m: float, dims: np.ndarray) -> np.ndarray:
    return _flat_ids(_cell_ijk(points, origin, cell_m, dims), dims)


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


def _halo_pairs(g: DrawGroup, cid: np.ndarray, origin: np.ndarray, cell_m: float, dims: np.ndarray,
                occupied: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(face, cell) pairs: every face in the cell of its centroid, and also in every other
    occupied cell that its bounding box meets (the halo), so that a chunk drawn at one level
    covers its whole cell even where its neighbour is drawn at another (no cracks between them)."""
    tri = g.positions[g.faces]
    lo = _cell_ijk(tri.min(axis=1), origin, cell_m, dims)
    hi = _cell_ijk(tri.max(axis=1), origin, cell_m, dims)
    multi = np.flatnonzero(np.any(hi > lo, axis=1))  # faces whose box crosses a cell border
    span = hi[multi] - lo[multi] + 1  # (M, 3) cells along each axis
    n = np.prod(span, axis=1)
    which = np.repeat(np.arange(len(multi)), n)  # one row per (face, cell of its box)
    k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
    sx, sy = span[which, 0], span[which, 1]
    ijk = lo[multi[which]] + np.stack([k % sx, (k // sx) % sy, k // (sx * sy)], axis=1)
    c = _flat_ids(ijk, dims)
    keep = (c != cid[multi[which]]) & np.isin(c, occupied)
    return np.concatenate([np.arange(len(cid)), multi[which[keep]]]), np.concatenate([cid, c[keep]])


def partition(levels: list[list[DrawGroup]], bounds: np.ndarray, cell_m: float,
              halo: bool = False) -> tuple[list[list[DrawGroup]], Chunks]:
    """Sort the faces of every level of every group (``levels[g][L]``) by chunk; returns the
    sorted groups (same nesting) and the Chunks. ``halo``: in a group with levels of detail, a
    face whose bounding box meets other occupied cells is also listed in their chunks (see
    _halo_pairs; a group of one level has no cracks to close: every face in one chunk, that of
    its centroid, as without the halo)."""
    origin, dims = _grid(bounds, cell_m)
    ids = [[_cell_ids(_centroids(g), origin, cell_m, dims) for g in per_group] for per_group in levels]
    occupied = np.unique(np.concatenate([i for per_group in ids for i in per_group]))
    C = len(occupied)
    n_levels = max(len(per_group) for per_group in levels)
    lo = np.full((C, 3), np.inf)
    hi = np.full((C, 3), -np.inf)
    lo0 = np.full((C, 3), np.inf)
    hi0 = np.full((C, 3), -np.inf)
    area = np.zeros(C)
    tris = np.zeros((n_levels, C), dtype=np.int64)
    out_levels, offsets = [], []
    for per_group, per_ids in zip(levels, ids):
        out_g, off_g = [], []
        for L, (g, cid) in enumerate(zip(per_group, per_ids)):
            fidx, cells = (_halo_pairs(g, cid, origin, cell_m, dims, occupied) if halo and len(per_group) > 1
                           else (np.arange(len(cid)), cid))
            chunk = np.searchsorted(occupied, cells)
            order = np.argsort(chunk, kind="stable")
            faces = np.ascontiguousarray(g.faces[fidx[order]])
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
            if L == 0 and len(cid):  # the chunk's own faces (those of its centroid cell): the surface as loaded
                own = np.searchsorted(occupied, cid)
                srt = np.argsort(own, kind="stable")
                t0 = g.positions[g.faces[srt]]
                firsts = np.flatnonzero(np.r_[True, own[srt][1:] != own[srt][:-1]])
                cs = own[srt][firsts]
                lo0[cs] = np.minimum(lo0[cs], np.minimum.reduceat(t0.min(axis=1), firsts, axis=0))
                hi0[cs] = np.maximum(hi0[cs], np.maximum.reduceat(t0.max(axis=1), firsts, axis=0))
                if g.decimatable:
                    a = 0.5 * np.linalg.norm(np.cross(t0[:, 1] - t0[:, 0], t0[:, 2] - t0[:, 0]), axis=1)
                    area += np.bincount(own[srt], weights=a, minlength=C)
            out_g.append(g.with_geometry(g.positions, faces, g.colours))
            off_g.append(off)
        out_levels.append(out_g)
        offsets.append(off_g)
    boxes = np.stack([lo, hi], axis=1)
    empty = ~np.all(np.isfinite(lo0), axis=1)  # no face of its own at level 0: its drawn bounds
    lo0[empty], hi0[empty] = lo[empty], hi[empty]
    surface = np.stack([lo0, hi0], axis=1)
    return out_levels, Chunks(cell_m=float(cell_m), boxes=boxes, offsets=offsets, area_m2=area, triangles=tris,
                              surface_boxes=surface)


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
