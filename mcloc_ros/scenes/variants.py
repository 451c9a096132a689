"""Appearance variants of a textured scene: vertex colours only (as a TSDF mesh) and raw geometry."""
from __future__ import annotations

from typing import Any

import numpy as np
import trimesh
from PIL import Image


def _sample_bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """img (H, W, 3) float; u, v in [0, 1] with v up -> (n, 3)."""
    H, W = img.shape[:2]
    x = np.clip(u * W - 0.5, 0, W - 1)
    y = np.clip((1 - v) * H - 0.5, 0, H - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    bot = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    return top * (1 - fy) + bot * fy


def _texture_image(visual: Any) -> np.ndarray | None:
    mat = getattr(visual, "material", None)
    im = getattr(mat, "baseColorTexture", None) if mat is not None else None
    if im is None and mat is not None:
        im = getattr(mat, "image", None)
    return None if im is None else np.asarray(im.convert("RGB"), dtype=np.float32)


def colour_only(scene: trimesh.Scene, target_faces: int = 50000) -> trimesh.Scene:
    """Same surfaces, texture replaced by vertex colours (as a TSDF / photogrammetry mesh).

    Textured geometry is subdivided to about ``target_faces`` triangles in all (edges of
    equal length everywhere) and each vertex takes the texture averaged over its footprint
    (mip level from the texel size of its triangles). Already coloured geometry is kept.
    """
    geoms = {n: g for n, g in scene.geometry.items() if isinstance(g, trimesh.Trimesh)}
    area = sum(float(g.area) for g in geoms.values())
    # Bisection leaves edges between max_edge / 2 and max_edge: about 4 x fewer faces than
    # the equilateral estimate; the factor 2 below was measured on the street and room.
    max_edge = 2.0 * float(np.sqrt(2.0 * area / max(int(target_faces), 1)))
    out = trimesh.Scene()
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        g = geoms.get(name)
        if g is None:
            continue
        tex = _texture_image(g.visual) if g.visual.kind == "texture" else None
        if tex is None or g.visual.uv is None:
            cg = g.copy()
            if not cg.visual.defined:
                cg.visual = trimesh.visual.ColorVisuals(cg, vertex_colors=np.full((len(cg.vertices), 4), 180, np.uint8))
        else:
            uv = np.asarray(g.visual.uv, dtype=float)
            eps = 1e-4  # uv rides along the subdivision without lengthening edges
            from trimesh import remesh

            v5, faces = remesh.subdivide_to_size(np.hstack([g.vertices, uv * eps]), g.faces, max_edge, max_iter=16)
            verts, uv = v5[:, :3], v5[:, 3:] / eps
            H, W = tex.shape[:2]
            # Per-face footprint in texels -> per-vertex mip level.
            px = uv[faces] * [W, H]
            e1, e2 = px[:, 1] - px[:, 0], px[:, 2] - px[:, 0]
            uv_area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
            foot = np.zeros(len(verts))
            np.maximum.at(foot, faces.ravel(), np.repeat(np.sqrt(2 * uv_area), 3))
            level = np.clip(np.floor(np.log2(np.maximum(foot, 1.0))), 0, 10).astype(int)
            colours = np.zeros((len(verts), 3))
            pyr = Image.fromarray(tex.astype(np.uint8))
            for lv in range(int(level.max()) + 1):
                sel = level == lv
                if sel.any():
                    colours[sel] = _sample_bilinear(np.asarray(pyr, np.float32), uv[sel, 0], uv[sel, 1])
                pyr = pyr.reduce(2) if min(pyr.size) >= 2 else pyr
            rgba = np.concatenate([np.clip(colours + 0.5, 0, 255), np.full((len(verts), 1), 255)], 1).astype(np.uint8)
            cg = trimesh.Trimesh(verts, faces, vertex_colors=rgba, process=False)
        out.add_geometry(cg, geom_name=name, node_name=node, transform=transform)
    out.metadata.update(scene.metadata)
    return out


def raw_geometry(scene: trimesh.Scene) -> trimesh.Scene:
    """Same triangles, no texture and no colours (renders grey, lit, in the Renderer)."""
    out = trimesh.Scene()
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        g = scene.geometry.get(name)
        if isinstance(g, trimesh.Trimesh):
            out.add_geometry(trimesh.Trimesh(g.vertices.copy(), g.faces.copy(), process=False),
                             geom_name=name, node_name=node, transform=transform)
    out.metadata.update(scene.metadata)
    return out
