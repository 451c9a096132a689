"""The batched backend's draw plan, GL-free: which map chunks each view draws, at which level
of detail, and the indirect draw commands that draw them.

Per call: the views' frusta select the chunks they meet (per view); each (chunk, view) pair
picks the coarsest level of detail whose triangles still put ``lod_triangles_per_pixel``
triangles on each pixel of a surface facing the view at the chunk's nearest point (coarser
where a view must meet a detail budget, by the budget rule). Every level of a group lives in
one vertex and index buffer (level L's indices start at index_offset[L] and are relative to
vertex_offset[L]), so one multi-draw per group draws all (chunk, level) ranges of the call,
front to back (in the chunks' fixed order with the experimental halo).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import Camera
from .chunks import Chunks, box_distances, boxes_in_frusta, frustum_planes
from .meshdata import DrawGroup

__all__ = ["BUDGET_RULES", "REGULAR_LEVELS", "GroupDraws", "DrawPlanner", "level_offsets"]

BUDGET_RULES = ("floor", "density")
REGULAR_LEVELS = 7  # "density": levels 0..6 (to 1/64) for a view that fits in them; the deeper ones for maps


@dataclass
class GroupDraws:
    """One draw group's multi-draw of a batch: views (M,) int32, commands (K, 5) uint32 (count,
    instances, first index, base vertex, base instance: one per (chunk, level) that some view
    draws), chunks (M,) int32; command k's instances are views[base : base + instances], each
    drawing chunk chunks[base + i] (the chunk-id pass's per-instance attribute)."""

    views: np.ndarray
    commands: np.ndarray
    chunks: np.ndarray


def level_offsets(levels: list[DrawGroup]) -> tuple[np.ndarray, np.ndarray]:
    """(vertex_offset (L,) int64, index_offset (L,) int64) of a group's levels of detail laid
    one after the other in one vertex and one index buffer (3 indices a face)."""
    vertex_offset = np.cumsum([0] + [len(lv.positions) for lv in levels[:-1]]).astype(np.int64)
    index_offset = 3 * np.cumsum([0] + [len(lv.faces) for lv in levels[:-1]]).astype(np.int64)
    return vertex_offset, index_offset


class DrawPlanner:
    """The level-of-detail and chunk planner of a partitioned mesh.

    levels: per draw group, its levels of detail (chunks.partition's output); chunks: their
    chunks; lod_triangles_per_pixel: the distance rule's density target; budget_rule: one of
    BUDGET_RULES (see BatchedRenderer); halo: the chunks carry the experimental halo (drawn in
    their fixed order, not front to back).
    """

    def __init__(self, levels: list[list[DrawGroup]], chunks: Chunks, lod_triangles_per_pixel: float,
                 budget_rule: str, halo: bool) -> None:
        self.levels = levels
        self.chunks = chunks
        self.lod_triangles_per_pixel = float(lod_triangles_per_pixel)
        self.budget_rule = budget_rule
        self.halo = bool(halo)
        self.n_levels = max(len(lv) for lv in levels)
        self.offsets = [level_offsets(lv) for lv in levels]  # per group: (vertex_offset, index_offset)

    def visible(self, cam_from_world: np.ndarray, camera: Camera, znear: float, zfar: float) -> np.ndarray:
        """(N, 4, 4) OpenCV cam_from_world -> (N, C) bool: the chunks whose boxes meet each view's frustum."""
        return boxes_in_frusta(frustum_planes(cam_from_world, camera, znear, zfar), self.chunks.boxes)

    def levels_for(self, eyes: np.ndarray, camera: Camera, visible: np.ndarray,
                   max_triangles_per_px: float | None = None) -> np.ndarray:
        """(N, C) level of detail per view and chunk; ``eyes`` (N, 3) world camera centres (m);
        ``visible`` (N, C): the chunks each view's frustum meets (what the detail budget counts)."""
        C = len(self.chunks)
        if self.n_levels == 1:
            return np.zeros((len(eyes), C), dtype=np.int64)
        # A surface facing the view at distance d covers area * f^2 / d^2 pixels, and level L
        # puts n_L of its triangles on them: draw the coarsest level that keeps at least
        # lod_triangles_per_pixel triangles on each of those pixels.
        # Distances: "density" to the chunk's own surface, "floor" (the rule until stop 31) to the
        # bounds of all it draws.
        boxes = self.chunks.boxes if self.budget_rule == "floor" else self.chunks.surface_boxes
        d2 = box_distances(eyes, boxes) ** 2  # (N, C) m^2
        need = self.lod_triangles_per_pixel * self.chunks.area_m2 * float(camera.fx) * float(camera.fy)  # (C,)
        regular = min(self.n_levels, REGULAR_LEVELS) - 1
        top = self.n_levels - 1 if self.budget_rule == "floor" else regular
        level = self._coarsest_with(d2, need[None], top)
        if max_triangles_per_px is None:
            return level
        cap = max_triangles_per_px * float(camera.width) * float(camera.height)
        tri = self.chunks.triangles  # (L, C)
        if self.budget_rule == "floor":
            # No finer than the finest level at which all the chunks the view sees hold at most
            # the budget's triangles (the coarsest level if none does).
            seen = visible.astype(np.float64) @ tri.T.astype(np.float64)  # (N, L)
            fits = seen <= cap
            floor = np.where(fits.any(axis=1), np.argmax(fits, axis=1), self.n_levels - 1)
            return np.maximum(level, floor[:, None])
        # "density": a view that would draw more than the budget lowers the density target for
        # all its chunks until it fits. Over the regular levels (to 1/64) first; a view that does
        # not fit even with every chunk at 1/64 (a map's other rooms in view) is planned over all
        # the levels, down to 1/512, and everything at the coarsest if nothing fits.
        cols = np.arange(C)[None]
        drawn = lambda rows: (visible[rows] * tri[level[rows], cols]).sum(axis=1)  # noqa: E731
        over = np.flatnonzero(drawn(slice(None)) > cap)
        deep = over[(visible[over] * tri[regular][None]).sum(axis=1) > cap]
        for rows, coarsest in ((np.setdiff1d(over, deep), regular), (deep, self.n_levels - 1)):
            # The regular rows are over at scale 1 already (planned over the same levels above).
            step = 0.5 ** 0.5
            scale = 1.0 if coarsest > regular else step
            while len(rows) and scale > 1e-6 * step:
                level[rows] = self._coarsest_with(d2[rows], scale * need[None], coarsest)
                rows = rows[drawn(rows) > cap]
                scale *= step
            level[rows] = coarsest
        return level

    def _coarsest_with(self, d2: np.ndarray, need: np.ndarray, top: int) -> np.ndarray:
        """(N, C) squared distances, (N or 1, C) density targets -> the coarsest level L <= top
        whose n_L triangles keep d2 * n_L >= need (level 0 where none does)."""
        level = np.zeros(d2.shape, dtype=np.int64)
        for L in range(1, top + 1):
            n_L = self.chunks.triangles[L][None]
            level[(d2 * n_L >= need) & (n_L > 0)] = L
        return level

    def triangles_drawn(self, level: np.ndarray, selected: np.ndarray) -> np.ndarray:
        """(N, C) levels (levels_for) and (N, C) bool chunks drawn -> (N,) the decimatable
        triangles each view draws over the selected chunks at those levels (a measure: e.g. over
        the chunks a view shows, BatchedRenderer.chunk_ids, against those its frustum meets)."""
        cols = np.arange(len(self.chunks))[None]
        return (selected * self.chunks.triangles[level, cols]).sum(axis=1)

    def plan(self, cam_from_world: np.ndarray, camera: Camera, eyes: np.ndarray, znear: float, zfar: float,
             max_triangles_per_px: float | None = None) -> list[GroupDraws]:
        """Per group, the multi-draw (GroupDraws) of a batch of views: (N, 4, 4) OpenCV
        cam_from_world, ``eyes`` (N, 3) their world centres (m), the clip planes (m) and the
        detail budget (None: the distance rule alone); nearest chunk first (with the halo: in
        the chunks' fixed order)."""
        visible = self.visible(cam_from_world, camera, znear, zfar)  # (N, C)
        level = self.levels_for(eyes, camera, visible, max_triangles_per_px)
        if self.halo:
            # The chunks some view sees, in their fixed order: a view's draw order, and so how the
            # halo's overlaps (near depth ties) resolve, does not depend on the rest of its batch
            # (front to back per call was measured no faster on llvmpipe).
            order = np.flatnonzero(visible.any(axis=0))
        else:
            dist = np.where(visible, box_distances(eyes, self.chunks.boxes), np.inf).min(axis=0)
            order = np.argsort(dist, kind="stable")  # front to back (early depth test)
        return [self._group_draws(gi, visible, level, order, len(eyes)) for gi in range(len(self.levels))]

    def _group_draws(self, gi: int, visible: np.ndarray, level: np.ndarray, order: np.ndarray,
                     n_views: int) -> GroupDraws:
        """Group gi's commands for (N, C) visible chunks at (N, C) levels, chunks in ``order``."""
        per_level = self.levels[gi]
        vertex_offset, index_offset = self.offsets[gi]
        lv = np.minimum(level, len(per_level) - 1)[:, order]  # (N, C') in drawing order
        nl = len(per_level)
        # One-hot (C', L, N): view n draws chunk order[c'] at level L.
        sel = np.zeros((len(order), nl, n_views), dtype=bool)
        cc, nn = np.nonzero(visible[:, order].T)
        sel[cc, lv[nn, cc], nn] = True
        offs = np.stack([self.chunks.offsets[gi][L] for L in range(nl)])  # (L, C + 1)
        faces = (offs[:, 1:] - offs[:, :-1])[:, order].T  # (C', L)
        sel &= (faces > 0)[:, :, None]
        c_idx, l_idx, views = np.nonzero(sel)
        if len(views) == 0:
            return GroupDraws(np.zeros(0, np.int32), np.zeros((0, 5), np.uint32), np.zeros(0, np.int32))
        key = c_idx * nl + l_idx
        starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
        counts = np.diff(np.r_[starts, len(key)])
        c_cmd, l_cmd = c_idx[starts], l_idx[starts]
        first = index_offset[l_cmd] + 3 * offs[l_cmd, order[c_cmd]]
        cmds = np.stack([3 * faces[c_cmd, l_cmd], counts, first, vertex_offset[l_cmd], starts], axis=1)
        chunk_of = np.repeat(order[c_cmd], counts).astype(np.int32)
        return GroupDraws(views.astype(np.int32), cmds.astype(np.uint32), chunk_of)
