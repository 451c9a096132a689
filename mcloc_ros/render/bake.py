"""Texture-baked levels of detail: the full mesh's vertex colours kept on decimated geometry
(unrelated to the "baked" shading of shaders.py, a fixed grey light rig).

Decimation (lod.py) averages vertex colours over the vertices it merges, so a coarser level
blurs the map's appearance, and the score reads that appearance: measured on the SUN3D mesh
fused at 1 cm (10 ground-truth views), the decimated levels that a budget of 1 triangle per
pixel picks matched the full mesh's grey within 8 levels on 45 % of the pixels at 160x120
(81 % at 320x240); the same decimated geometry coloured from the full mesh's vertices
matched on 91 % (97.5 %). Baking gives every triangle of the levels above 0 its own square
patch of one texture atlas per draw group, its texels coloured from the full-detail vertices
nearest to the texel's point on the triangle (inverse-distance weights of the 4 nearest), at
about the full mesh's own vertex spacing (the median edge length of level 0; coarser only
where the atlas would not fit). A baked level has unshared vertices (3 per triangle), white
vertex colours and texture coordinates; level 0 keeps its vertex colours and points at a
white strip of the atlas, so that every level draws with one program (vertex colour x
texture) in the same multi-draw.

The atlas (and each level's texture coordinates) is cached on disk next to the levels, named
by the group's content key and BAKE_VERSION.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from .lod import save_npz
from .meshdata import DrawGroup

__all__ = ["BAKE_VERSION", "ATLAS_WIDTH", "MAX_ATLAS_HEIGHT", "bakeable", "bake_levels"]

BAKE_VERSION = "bake-v1"  # bump when the baking changes, so old cache files are not read
ATLAS_WIDTH = 4096
MAX_ATLAS_HEIGHT = 8192  # 4096 x 8192 RGBA: 128 MiB; llvmpipe and every desktop GL take 16384
MAX_PATCH = 32  # texels along a patch's side
FIRST_BAKED_LEVEL = 1
_WHITE_ROWS = 2  # the atlas's first rows are white: level 0 samples them
_NEIGHBOURS = 4


def bakeable(levels: list[DrawGroup]) -> bool:
    """A group worth baking: vertex-coloured ("colour" kind with per-vertex colours that are not
    all the same) and decimated into at least one coarser level."""
    g = levels[0]
    if len(levels) < 2 or g.kind != "colour" or g.colours is None or g.uv is not None:
        return False
    return bool(np.any(g.colours.min(axis=0) != g.colours.max(axis=0)))


def _median_edge(g: DrawGroup) -> float:
    tri = g.positions[g.faces[:: max(1, len(g.faces) // 200_000)]].astype(np.float64)
    e = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2)
    return float(np.median(e[e > 0])) if np.any(e > 0) else 1.0


def _patch_sizes(tris: np.ndarray, texel_m: float) -> np.ndarray:
    """(N,) texels along the patch of each triangle of ``tris`` (N, 3, 3) (its two edges from
    corner 0 span the patch's sides, one texel per ``texel_m``), in [2, MAX_PATCH]."""
    longest = np.maximum(np.linalg.norm(tris[:, 1] - tris[:, 0], axis=1),
                         np.linalg.norm(tris[:, 2] - tris[:, 0], axis=1))
    return np.clip(np.ceil(longest / texel_m) + 1, 2, MAX_PATCH).astype(np.int64)


def _pack(sizes: np.ndarray, width: int) -> tuple[np.ndarray, int]:
    """Shelf packing of squares of ``sizes`` texels (largest first, one shelf height per size):
    (N, 2) texel origin (x, y) of each square, and the atlas height used."""
    origin = np.zeros((len(sizes), 2), dtype=np.int64)
    y = _WHITE_ROWS
    for s in np.unique(sizes)[::-1]:
        idx = np.flatnonzero(sizes == s)
        per_row = width // int(s)
        k = np.arange(len(idx))
        origin[idx, 0] = (k % per_row) * s
        origin[idx, 1] = y + (k // per_row) * s
        y += int(-(-len(idx) // per_row)) * int(s)
    return origin, y


def _bake(src: DrawGroup, targets: list[DrawGroup]) -> tuple[np.ndarray, list[np.ndarray]]:
    """(atlas (H, ATLAS_WIDTH, 4) uint8, rows bottom to top as OpenGL reads them; per target
    its (F, 3, 2) texture coordinates), coloured from ``src``."""
    from scipy.spatial import cKDTree

    tris = np.concatenate([g.positions[g.faces].astype(np.float64) for g in targets])  # (N, 3, 3)
    texel_m = _median_edge(src)
    while True:
        flat = _patch_sizes(tris, texel_m)
        origin, height = _pack(flat, ATLAS_WIDTH)
        if height <= MAX_ATLAS_HEIGHT:
            break
        texel_m *= 1.25  # too many texels for one atlas: coarser texels
    height = int(-(-height // 4) * 4)
    atlas = np.zeros((height, ATLAS_WIDTH, 4), dtype=np.uint8)
    atlas[:_WHITE_ROWS] = 255
    tree = cKDTree(src.positions.astype(np.float64))
    colours = src.colours.astype(np.float64)
    for s in np.unique(flat):
        idx = np.flatnonzero(flat == s)
        jj, ii = np.meshgrid(np.arange(s), np.arange(s), indexing="ij")  # texel row j, column i
        a, b = (ii.ravel() / (s - 1.0)), (jj.ravel() / (s - 1.0))  # along edge 1, along edge 2
        step = max(1, 2_000_000 // (s * s))
        for k in range(0, len(idx), step):
            sel = idx[k:k + step]
            t = tris[sel]
            P = t[:, None, 0] + a[None, :, None] * (t[:, None, 1] - t[:, None, 0]) \
                + b[None, :, None] * (t[:, None, 2] - t[:, None, 0])  # (n, s*s, 3)
            d, nn = tree.query(P.reshape(-1, 3), k=_NEIGHBOURS, workers=-1)
            w = 1.0 / (d + 1e-3 * texel_m)
            c = np.einsum("nk,nkc->nc", w, colours[nn]) / w.sum(axis=1, keepdims=True)
            ys = origin[sel, 1][:, None] + jj.ravel()[None]
            xs = origin[sel, 0][:, None] + ii.ravel()[None]
            atlas[ys.ravel(), xs.ravel()] = np.clip(np.rint(c), 0, 255).astype(np.uint8)
    # Corners at texel centres: corner 0 at the patch's first texel, 1 along x, 2 along y.
    sz = flat.astype(np.float64)[:, None]
    ox, oy = origin[:, 0:1].astype(np.float64), origin[:, 1:2].astype(np.float64)
    u = np.concatenate([ox + 0.5, ox + sz - 0.5, ox + 0.5], axis=1) / ATLAS_WIDTH
    v = np.concatenate([oy + 0.5, oy + 0.5, oy + sz - 0.5], axis=1) / height
    uv = np.stack([u, v], axis=2).astype(np.float32)  # (N, 3, 2)
    bounds = np.cumsum([0] + [len(g.faces) for g in targets])
    return atlas, [uv[bounds[i]:bounds[i + 1]] for i in range(len(targets))]


def _apply(levels: list[DrawGroup], first: int, atlas: np.ndarray, uvs: list[np.ndarray]) -> list[DrawGroup]:
    """The levels below ``first`` with their vertex colours and texture coordinates on the
    atlas's white rows; the levels from ``first`` on with unshared vertices, white colours and
    their patches; every level carries the atlas (top-down, as DrawGroup.image)."""
    image = np.ascontiguousarray(atlas[::-1])
    white = np.array([[1.0 / ATLAS_WIDTH, 1.0 / atlas.shape[0]]], dtype=np.float32)
    out = [replace(g, uv=np.repeat(white, len(g.positions), 0), image=image) for g in levels[:first]]
    for g, uv in zip(levels[first:], uvs):
        n = 3 * len(g.faces)
        out.append(replace(g, positions=np.ascontiguousarray(g.positions[g.faces].reshape(n, 3), dtype=np.float32),
                           faces=np.arange(n, dtype=np.uint32).reshape(-1, 3), colours=np.full((n, 4), 255, np.uint8),
                           uv=np.ascontiguousarray(uv.reshape(n, 2)), image=image))
    return out


def bake_levels(levels: list[DrawGroup], key: str, cache_dir: Path | None,
                first_level: int = FIRST_BAKED_LEVEL) -> list[DrawGroup]:
    """``levels`` (lod.build_levels of a :func:`bakeable` group; ``key``: its lod.content_key)
    with the levels from ``first_level`` on textured from level 0's vertex colours (see the
    module doc); unchanged when there are none."""
    first = max(1, int(first_level))
    if first >= len(levels):
        return levels
    targets = levels[first:]
    name = f"{key[:32]}_{BAKE_VERSION}_{first}_{'_'.join(str(len(g.faces)) for g in targets)}.npz"
    path = Path(cache_dir) / name if cache_dir is not None else None
    if path is not None and path.is_file():
        try:
            with np.load(path) as z:
                atlas = z["atlas"]
                uvs = [z[f"uv{k}"] for k in range(len(targets))]
            if all(len(uv) == len(g.faces) for uv, g in zip(uvs, targets)):
                return _apply(levels, first, atlas, uvs)
        except Exception:  # a partial or foreign file: bake again
            pass
    atlas, uvs = _bake(levels[0], targets)
    if path is not None:
        save_npz(path, {"atlas": atlas, **{f"uv{k}": uv for k, uv in enumerate(uvs)}}, "baked level-of-detail")
    return _apply(levels, first, atlas, uvs)
