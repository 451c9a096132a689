"""Both backends render every mesh kind alike: textured GLB, textured OBJ + MTL, vertex-coloured
PLY, face-coloured geometry and raw geometry (lit and baked), on the synthetic street and on a
TSDF mesh fused from real SUN3D frames. At least 95 % of the pixels away from silhouettes and
depth steps lie within 8 grey levels of pyrender's in every channel, and the masks agree."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from mcloc_ros.render import Renderer
from render_fixtures import agreement, edges, make_street


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    return make_street(tmp_path_factory.mktemp("street"))


def _face_coloured(path) -> trimesh.Trimesh:
    """The street's raw geometry with a random colour per face (unshared vertices)."""
    m = trimesh.load(str(path), process=False)
    colours = np.random.default_rng(0).integers(30, 250, (len(m.faces), 4)).astype(np.uint8)
    colours[:, 3] = 255
    return trimesh.Trimesh(m.vertices, m.faces, face_colors=colours, process=False)


def _raw(path) -> trimesh.Trimesh:
    m = trimesh.load(str(path), process=False)
    return trimesh.Trimesh(m.vertices, m.faces, process=False)


def _compare(mesh, views, camera, shading="auto", **batched_options):
    with Renderer(mesh, backend="pyrender", shading=shading) as r:
        ref = r.render(views, camera, depth=True)
        ref_shading = r.shading
    with Renderer(mesh, backend="batched", shading=shading, **batched_options) as r:
        out = r.render(views, camera)
        assert r.shading == ref_shading
    assert out.rgb.shape == ref.rgb.shape and out.mask.shape == ref.mask.shape
    e = edges(ref.depth, ref.mask)
    assert e.mean() < 0.5  # most pixels are compared
    assert ref.mask.mean() > 0.3  # and the views show the mesh
    return agreement(ref, out, e)


STREET_KINDS = [("glb", "auto", "flat"), ("obj", "auto", "flat"), ("ply_colour", "auto", "flat"),
                ("faces", "auto", "flat"), ("ply_raw", "auto", "lit"), ("ply_raw", "baked", "baked")]


@pytest.mark.parametrize("kind, shading, resolved", STREET_KINDS)
@pytest.mark.parametrize("options", [{}, {"samples": 4, "lod": False}], ids=["defaults", "msaa4-full"])
def test_street_mesh_kinds_agree(street, kind, shading, resolved, options):
    mesh = _face_coloured(street["ply_raw"]) if kind == "faces" else street[kind]
    with Renderer(mesh, shading=shading) as r:
        assert r.shading == resolved
    colour, mask = _compare(mesh, street["views"], street["camera"], shading, **options)
    assert colour >= 0.95, f"{kind}/{shading}: {colour:.3f} of the pixels within 8 grey levels"
    assert mask >= 0.99, f"{kind}/{shading}: masks agree on {mask:.3f}"


@pytest.mark.parametrize("short_side", [120, 240])
def test_fused_real_mesh_vertex_colours_agree_with_level_of_detail(sun3d, short_side):
    """The mesh a user gets from mesh-from-rgbd, with the batched defaults (no MSAA, LOD on)."""
    cam = sun3d["camera"].with_short_side(short_side)
    colour, mask = _compare(sun3d["ply_colour"], sun3d["views"], cam)
    assert colour >= 0.95 and mask >= 0.99, (colour, mask)


@pytest.mark.parametrize("shading", ["lit", "baked"])
def test_fused_real_mesh_raw_geometry_agrees_with_the_same_antialiasing(sun3d, shading):
    """Raw TSDF geometry has several triangles per pixel, each shaded by its own normal: the
    shading is noise at pixel scale, so the backends agree when they sample pixels alike (4x
    MSAA, as pyrender); without MSAA each pixel shows one triangle's grey."""
    raw = _raw(sun3d["ply_colour"])
    cam = sun3d["camera"].with_short_side(120)
    colour, mask = _compare(raw, sun3d["views"], cam, shading, samples=4, lod=False)
    assert colour >= 0.95 and mask >= 0.99, (colour, mask)
