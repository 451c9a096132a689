"""A trimesh.Scene flattened into world-space draw groups for the batched backend.

A group is one vertex layout and one material: "colour" (per-vertex RGBA, also used for
uniform material colours), "texture" (uv + one RGBA image) or "plain" (positions only: the
lit and baked shadings compute their grey per fragment from the face normal). Only "colour"
groups from vertex colours (or uniform colours) and "plain" groups may be decimated for
level of detail; textured and face-coloured geometry stays at full detail.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import trimesh

from .base import scene_geometries

__all__ = ["DrawGroup", "draw_groups"]


@dataclass
class DrawGroup:
    """positions (V, 3) float32 world; faces (F, 3) uint32; colours (V, 4) uint8 or None;
    uv (V, 2) float32 or None; image (h, w, 4) uint8 (rows top to bottom) or None;
    factor (4,) float32 multiplied into the colour; decimatable: LOD may simplify it."""

    kind: str
    positions: np.ndarray
    faces: np.ndarray
    colours: np.ndarray | None = None
    uv: np.ndarray | None = None
    image: np.ndarray | None = None
    factor: np.ndarray = field(default_factory=lambda: np.ones(4, np.float32))
    decimatable: bool = False

    def with_geometry(self, positions: np.ndarray, faces: np.ndarray, colours: np.ndarray | None) -> "DrawGroup":
        return replace(self, positions=positions, faces=faces, colours=colours)


def _world_vertices(transform: np.ndarray, g: trimesh.Trimesh) -> np.ndarray:
    v = np.asarray(g.vertices, dtype=float)
    return (v @ transform[:3, :3].T + transform[:3, 3]).astype(np.float32)


def _faces(transform: np.ndarray, g: trimesh.Trimesh) -> np.ndarray:
    f = np.asarray(g.faces, dtype=np.int64)
    if np.linalg.det(transform[:3, :3]) < 0:  # a mirroring transform flips the winding
        f = f[:, ::-1]
    return f


def _colour_factor(material) -> np.ndarray:
    """A trimesh material's main colour as RGBA floats in [0, 1] (white without one)."""
    c = None
    for name in ("baseColorFactor", "diffuse", "main_color"):
        c = getattr(material, name, None)
        if c is not None:
            break
    if c is None:
        return np.ones(4, np.float32)
    raw = np.asarray(c).reshape(-1)
    c = raw.astype(float)
    if np.issubdtype(raw.dtype, np.integer) or c.max() > 1.0:  # trimesh keeps colours as uint8
        c = c / 255.0
    if c.size == 3:
        c = np.r_[c, 1.0]
    return np.clip(c[:4], 0.0, 1.0).astype(np.float32)


def _texture_image(material) -> np.ndarray | None:
    img = getattr(material, "baseColorTexture", None)
    if img is None:
        img = getattr(material, "image", None)
    if img is None:
        return None
    return np.asarray(img.convert("RGBA"), dtype=np.uint8)


def _merge(groups: list[DrawGroup]) -> DrawGroup:
    if len(groups) == 1:
        return groups[0]
    offsets = np.cumsum([0] + [len(g.positions) for g in groups[:-1]])
    pos = np.concatenate([g.positions for g in groups])
    faces = np.concatenate([g.faces + o for g, o in zip(groups, offsets)])
    colours = np.concatenate([g.colours for g in groups]) if groups[0].colours is not None else None
    return replace(groups[0], positions=pos, faces=faces, colours=colours)


def draw_groups(scene: trimesh.Scene, shading: str) -> list[DrawGroup]:
    """The scene's geometry as draw groups for ``shading`` ("flat", "lit" or "baked").

    lit / baked: one "plain" group (every geometry, grey). flat: textured geometry one
    "texture" group each; vertex colours and uniform material colours one decimatable
    "colour" group; face colours (unshared vertices) one "colour" group at full detail;
    geometry without any colour renders white (as pyrender's default material does).
    """
    geoms = scene_geometries(scene)
    if shading in ("lit", "baked"):
        parts = [DrawGroup("plain", _world_vertices(T, g), _faces(T, g), decimatable=True) for T, g in geoms]
        return [_finish(_merge(parts))]
    smooth: list[DrawGroup] = []
    per_face: list[DrawGroup] = []
    textured: list[DrawGroup] = []
    for T, g in geoms:
        v, f = _world_vertices(T, g), _faces(T, g)
        vis = g.visual
        kind = vis.kind if vis.defined else None
        if kind == "texture":
            mat = vis.material
            img = _texture_image(mat)
            uv = None if vis.uv is None else np.asarray(vis.uv, dtype=np.float32)
            if img is not None and uv is not None and len(uv) == len(v):
                # The colour factor is ignored beside a texture, as in the pyrender backend.
                textured.append(DrawGroup("texture", v, f, uv=uv, image=img))
                continue
            col = np.tile(np.round(_colour_factor(mat) * 255).astype(np.uint8), (len(v), 1))
            smooth.append(DrawGroup("colour", v, f, colours=col, decimatable=True))
        elif kind == "vertex":
            col = np.asarray(vis.vertex_colors, dtype=np.uint8)[:, :4]
            smooth.append(DrawGroup("colour", v, f, colours=col, decimatable=True))
        elif kind == "face":
            fc = np.asarray(vis.face_colors, dtype=np.uint8)[:, :4]
            vv = v[f.reshape(-1)]
            per_face.append(DrawGroup("colour", vv, np.arange(len(vv)).reshape(-1, 3), colours=np.repeat(fc, 3, 0)))
        else:
            col = np.full((len(v), 4), 255, np.uint8)
            smooth.append(DrawGroup("colour", v, f, colours=col, decimatable=True))
    out = []
    if smooth:
        out.append(_merge(smooth))
    if per_face:
        out.append(_merge(per_face))
    out.extend(textured)
    return [_finish(g) for g in out]


def _finish(g: DrawGroup) -> DrawGroup:
    g.positions = np.ascontiguousarray(g.positions, dtype=np.float32)
    g.faces = np.ascontiguousarray(g.faces, dtype=np.uint32)
    return g
