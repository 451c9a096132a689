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

__all__ = ["Chunks", "choose_cell_size", "partition", "frustum_planes", "boxes_in_frusta", "box_distances",
           "projected_pixels"]


@dataclass
class Chunks:
    """boxes (C, 2, 3) world min / max (m); offsets[g][L] (C + 1,) face offsets of chunk c in
    level L of group g; area_m2 (C,) surface of the decimatable faces at level 0;
    triangles (n_levels, C) decimatable triangles per level (level index clamped per group);
    patches, a light stand-in for the decimatable surface to estimate the pixels a chunk covers
    in a view (``projected_pixels``): the level-0 faces of each sub-cell (a quarter of the cell
    edge) summed per sign of their normal's dominant axis, patch_centre (P, 3) the area-weighted
    centre, patch_area (P, 3) the sum of area times unit normal (m^2), float32, patch_radius_m
    the sub-cell's half diagonal, and patch_chunk (P,)."""

    cell_m: float
    boxes: np.ndarray
    offsets: list[list[np.ndarray]]
    area_m2: np.ndarray
    triangles: np.ndarray
    patch_centre: np.ndarray
    patch_area: np.ndarray
    patch_chunk: np.ndarray
    patch_radius_m: float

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
    centres, areas, patch_chunk = [], [], []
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
                    c, av, ch = _patches(tri, chunk, origin, cell_m / 4.0)
                    centres.append(c)
                    areas.append(av)
                    patch_chunk.append(ch)
            out_g.append(g.with_geometry(g.positions, faces, g.colours))
            off_g.append(off)
        out_levels.append(out_g)
        offsets.append(off_g)
    boxes = np.stack([lo, hi], axis=1)
    return out_levels, Chunks(cell_m=float(cell_m), boxes=boxes, offsets=offsets, area_m2=area, triangles=tris,
                              patch_centre=_cat(centres, (0, 3), np.float32), patch_area=_cat(areas, (0, 3), np.float32),
                              patch_chunk=_cat(patch_chunk, (0,), np.int64),
                              patch_radius_m=float(np.sqrt(3.0) * cell_m / 8.0))


def _cat(parts: list[np.ndarray], shape: tuple[int, ...], dtype) -> np.ndarray:
    return np.concatenate(parts) if parts else np.zeros(shape, dtype)


def _patches(tri: np.ndarray, chunk: np.ndarray, origin: np.ndarray, sub_m: float):
    """(F, 3, 3) faces and their chunks -> patches (centre, area vector, chunk): faces binned by
    sub-cell of edge ``sub_m`` and by the sign and axis of their normal's largest component."""
    av = 0.5 * np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # area x unit normal
    a = np.linalg.norm(av, axis=1)
    cen = tri.mean(axis=1)
    ijk = np.floor((cen - origin) / sub_m).astype(np.int64)
    ijk -= ijk.min(axis=0)
    axis = np.abs(av).argmax(axis=1)
    side = 2 * axis + (av[np.arange(len(av)), axis] < 0)
    dims = ijk.max(axis=0) + 1
    key = ((ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]) * 6 + side
    uniq, inv = np.unique(key, return_inverse=True)
    wsum = np.maximum(np.bincount(inv, weights=a, minlength=len(uniq)), 1e-30)
    centre = np.stack([np.bincount(inv, weights=a * cen[:, k], minlength=len(uniq)) for k in range(3)], 1) / wsum[:, None]
    area = np.stack([np.bincount(inv, weights=av[:, k], minlength=len(uniq)) for k in range(3)], 1)
    first = np.zeros(len(uniq), dtype=np.int64)
    first[inv[::-1]] = np.arange(len(inv))[::-1]
    return centre.astype(np.float32), area.astype(np.float32), chunk[first]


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


def projected_pixels(cam_from_world: np.ndarray, camera: Camera, znear: float, chunks: Chunks,
                     visible: np.ndarray) -> np.ndarray:
    """(N, 4, 4) OpenCV cam_from_world -> (N, C) pixels of each view that each chunk covers,
    estimated from its patches: a patch of area a and unit normal n at depth z covers
    fx * fy * a * |n . (c - eye)| / z^3 pixels (its solid angle mapped through the pinhole);
    patches behind ``znear`` or whose centre projects farther outside the image than their
    radius cover nothing, and occlusion is ignored (an upper bound up to the patches'
    fidelity). A chunk covers at most the view's pixel count; chunks a view does not see
    (``visible`` False) cover nothing."""
    n, C = cam_from_world.shape[0], len(chunks)
    w, h = float(camera.width), float(camera.height)
    keep = np.flatnonzero(visible.any(axis=0)[chunks.patch_chunk])
    if len(keep) == 0:
        return np.zeros((n, C))
    c, a, cid = chunks.patch_centre[keep], chunks.patch_area[keep], chunks.patch_chunk[keep]
    T = cam_from_world.astype(np.float32)
    eyes = -np.einsum("nji,nj->ni", T[:, :3, :3], T[:, :3, 3])  # world eye = -R^T t
    p = np.matmul(c[None], T[:, :3, :3].transpose(0, 2, 1)) + T[:, None, :3, 3]  # (N, P, 3) camera frame
    z = p[..., 2]
    zc = np.maximum(z, np.float32(znear))
    u = camera.fx * p[..., 0] / zc + camera.cx
    v = camera.fy * p[..., 1] / zc + camera.cy
    facing = np.abs(np.einsum("pk,pk->p", a, c)[None] - eyes @ a.T)  # |a n . (c - eye)|, (N, P)
    px = float(camera.fx * camera.fy) * facing / zc ** 3
    ru = camera.fx * chunks.patch_radius_m / zc
    rv = camera.fy * chunks.patch_radius_m / zc
    px[(z <= znear) | (u < -0.5 - ru) | (u > w - 0.5 + ru) | (v < -0.5 - rv) | (v > h - 0.5 + rv)] = 0.0
    rows = np.arange(n)[:, None] * C + cid[None]
    out = np.bincount(rows.ravel(), weights=px.ravel(), minlength=n * C).reshape(n, C)
    out[~visible] = 0.0
    return np.minimum(out, w * h)
