"""Geometry builder: textured quads and boxes on one texture atlas, built into one mesh."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh
from PIL import Image

from .textures import u8

_ATLAS_WIDTH = 2048
_PAD = 8


@dataclass
class Builder:
    tiles: list[np.ndarray] = field(default_factory=list)
    quads: list[tuple[np.ndarray, int, tuple[float, float, float, float]]] = field(default_factory=list)
    solids: list[list[list[float]]] = field(default_factory=list)

    def tile(self, img: np.ndarray) -> int:
        """Add an image (uint8, or float in [0, 1]) to the atlas; returns its tile index."""
        img = np.asarray(img)
        self.tiles.append(np.ascontiguousarray(img if img.dtype == np.uint8 else u8(img)))
        return len(self.tiles) - 1

    def plain(self, rgb: Any) -> int:
        return self.tile(np.full((8, 8, 3), np.clip(np.asarray(rgb) * 255 + 0.5, 0, 255), np.uint8))

    def quad(self, corners: Any, tile: int, sub: tuple[float, float, float, float] = (0, 0, 1, 1)) -> None:
        """corners (4, 3): bottom-left, bottom-right, top-right, top-left as seen from the
        front (the side the normal points to). sub: (u0, v0, u1, v1) part of the tile, v up."""
        self.quads.append((np.asarray(corners, dtype=float), tile, sub))

    def box(self, lo: Any, hi: Any, tiles: int | dict[str, int], faces: str = "+x -x +y -y +z",
            solid: bool = True, subs: dict[str, tuple] | None = None) -> None:
        """Axis-aligned box [lo, hi]; ``tiles``: one tile or per face ('+x', '-x', ... '-z')."""
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        corners = {
            "+x": [(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)],
            "-x": [(x0, y1, z0), (x0, y0, z0), (x0, y0, z1), (x0, y1, z1)],
            "+y": [(x1, y1, z0), (x0, y1, z0), (x0, y1, z1), (x1, y1, z1)],
            "-y": [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)],
            "+z": [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)],
            "-z": [(x0, y1, z0), (x1, y1, z0), (x1, y0, z0), (x0, y0, z0)],
        }
        for f in faces.split():
            t = tiles if isinstance(tiles, int) else tiles.get(f, tiles.get("*"))
            self.quad(corners[f], t, (subs or {}).get(f, (0, 0, 1, 1)))
        if solid:
            self.solids.append([list(map(float, lo)), list(map(float, hi))])

    def _pack(self) -> tuple[np.ndarray, np.ndarray]:
        """Shelf-pack the tiles (with edge padding) -> atlas (H, W, 3), rects (n, 4) x, y, w, h."""
        order = sorted(range(len(self.tiles)), key=lambda i: (-self.tiles[i].shape[0], i))
        rects = np.zeros((len(self.tiles), 4), int)
        x = y = shelf_h = 0
        for i in order:
            th, tw = self.tiles[i].shape[:2]
            if tw + 2 * _PAD > _ATLAS_WIDTH:
                raise ValueError(f"texture tile {tw}x{th} is wider than the atlas")
            if x + tw + 2 * _PAD > _ATLAS_WIDTH:
                x, y, shelf_h = 0, y + shelf_h, 0
            rects[i] = (x + _PAD, y + _PAD, tw, th)
            x += tw + 2 * _PAD
            shelf_h = max(shelf_h, th + 2 * _PAD)
        height = int(np.ceil((y + shelf_h) / 64) * 64)
        atlas = np.zeros((height, _ATLAS_WIDTH, 3), np.uint8)
        for i, (rx, ry, tw, th) in enumerate(rects):
            atlas[ry - _PAD:ry + th + _PAD, rx - _PAD:rx + tw + _PAD] = np.pad(
                self.tiles[i], ((_PAD, _PAD), (_PAD, _PAD), (0, 0)), mode="edge")
        return atlas, rects

    def build(self, name: str, metadata: dict[str, Any]) -> trimesh.Scene:
        atlas, rects = self._pack()
        H, W = atlas.shape[:2]
        n = len(self.quads)
        verts = np.zeros((4 * n, 3))
        uv = np.zeros((4 * n, 2))
        for k, (c, t, (u0, v0, u1, v1)) in enumerate(self.quads):
            rx, ry, tw, th = rects[t]
            # Tile pixel box -> atlas uv (v up; image row 0 is v = 1).
            ua, ub = (rx + u0 * tw) / W, (rx + u1 * tw) / W
            va, vb = 1 - (ry + (1 - v0) * th) / H, 1 - (ry + (1 - v1) * th) / H
            verts[4 * k:4 * k + 4] = c
            uv[4 * k:4 * k + 4] = [(ua, va), (ub, va), (ub, vb), (ua, vb)]
        base = 4 * np.arange(n)[:, None]
        faces = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], axis=1).reshape(-1, 3)
        material = trimesh.visual.material.PBRMaterial(
            name=f"{name}_atlas", baseColorTexture=Image.fromarray(atlas), baseColorFactor=[255, 255, 255, 255],
            metallicFactor=0.0, roughnessFactor=1.0, doubleSided=True)
        mesh = trimesh.Trimesh(verts, faces, visual=trimesh.visual.TextureVisuals(uv=uv, material=material),
                               process=False)
        scene = trimesh.Scene()
        scene.add_geometry(mesh, geom_name=name, node_name=name)
        scene.metadata["mcloc"] = {**metadata, "solids": self.solids}
        return scene
