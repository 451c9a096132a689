"""Renderer tests on real meshes, rendered by both backends (batched: moderngl over EGL;
pyrender, the reference) through the one Renderer interface."""
from __future__ import annotations

import threading

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy.ndimage import binary_dilation

from mcloc_ros.geometry import Camera, invert_pose, look_at
from mcloc_ros.render import BACKENDS, MeshLoadError, Renderer, RendererError, RenderOutput, load_mesh

CAM = Camera(200.0, 200.0, 80.0, 60.0, 161, 121)  # centre pixel (80, 60) on the optical axis


@pytest.fixture(params=BACKENDS)
def backend(request) -> str:
    return request.param


def _quad(center: np.ndarray, half: float, normal_axis: int = 1) -> trimesh.Trimesh:
    """Square of side 2*half centred at ``center``, perpendicular to ``normal_axis``."""
    a, b = [i for i in range(3) if i != normal_axis]
    v = np.tile(np.asarray(center, dtype=float), (4, 1))
    for k, (sa, sb) in enumerate([(-1, -1), (1, -1), (1, 1), (-1, 1)]):
        v[k, a] += sa * half
        v[k, b] += sb * half
    return trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)


def _textured_quad() -> tuple[trimesh.Trimesh, np.ndarray]:
    """Quad in the plane y = 0 (x in [-1, 1], z in [0, 2]) with a 2x2 colour checker texture."""
    colours = np.array([[[220, 40, 30], [30, 200, 60]], [[40, 60, 230], [240, 220, 30]]], dtype=np.uint8)
    tex = np.kron(colours, np.ones((32, 32, 1), dtype=np.uint8))  # (64, 64, 3), rows top to bottom
    mesh = _quad(np.array([0.0, 0.0, 1.0]), 1.0, normal_axis=1)
    # Vertex order: (x-, z-), (x+, z-), (x+, z+), (x-, z+). uv: u along x, v up along z.
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(tex))
    return mesh, colours


def _front_view() -> np.ndarray:
    """cam_from_world looking along +y at the quad of _textured_quad from 2.5 m, z up."""
    return invert_pose(look_at(np.array([0.0, -2.5, 1.0]), np.array([0.0, 0.0, 1.0])))


def _check_checker(rgb: np.ndarray, colours: np.ndarray) -> None:
    # Image x grows with world x, image y down is world z down; texture row 0 is the top (z+).
    q = 25  # pixels from the centre into each quadrant (the quad spans +-80 px)
    cx, cy = 80, 60
    got = {
        "top-left": rgb[cy - q, cx - q], "top-right": rgb[cy - q, cx + q],
        "bottom-left": rgb[cy + q, cx - q], "bottom-right": rgb[cy + q, cx + q],
    }
    want = {"top-left": colours[0, 0], "top-right": colours[0, 1],
            "bottom-left": colours[1, 0], "bottom-right": colours[1, 1]}
    for k in want:
        np.testing.assert_allclose(got[k].astype(int), want[k].astype(int), atol=3, err_msg=k)


def test_cube_depth_equals_analytic_distance(backend):
    cube = trimesh.creation.box((1.0, 1.0, 1.0))
    cube.apply_translation([2.0, 1.0, 0.5])
    eye = np.array([2.0, -3.0, 0.5])  # looking along +y at the face y = 0.5: 3.5 m away
    with Renderer(cube, backend=backend) as r:
        out = r.render(invert_pose(look_at(eye, np.array([2.0, 1.0, 0.5]))), CAM, depth=True)
        plain = r.render(invert_pose(look_at(eye, np.array([2.0, 1.0, 0.5]))), CAM)
    assert isinstance(out, RenderOutput)
    assert out.rgb.shape == (1, 121, 161, 3) and out.rgb.dtype == np.uint8
    assert out.depth.shape == (1, 121, 161) and out.depth.dtype == np.float32
    assert out.depth[0, 60, 80] == pytest.approx(3.5, abs=2e-3)
    # A pixel off-centre on the same face: depth is along the optical axis, not the ray.
    assert out.depth[0, 60, 100] == pytest.approx(3.5, abs=2e-3)
    assert out.depth[0, 0, 0] == 0.0  # nothing hit in the corner (the face spans +-29 px)
    assert out.mask.shape == (1, 121, 161) and out.mask.dtype == bool
    assert out.mask[0, 60, 80] and not out.mask[0, 0, 0]
    # Without depth=True: the same colour and mask, and no depth (asking for it says how).
    np.testing.assert_array_equal(plain.rgb, out.rgb)
    np.testing.assert_array_equal(plain.mask, out.mask)
    np.testing.assert_array_equal(out.mask, out.depth > 0)
    with pytest.raises(RendererError, match="depth=True"):
        plain.depth


def test_projection_matches_opencv_with_asymmetric_principal_point(backend):
    cam = Camera(310.0, 290.0, 123.4, 148.6, 320, 240)
    world_from_cam = look_at(np.array([0.5, -1.0, 1.4]), np.array([1.0, 6.0, 1.2]))
    cam_from_world = invert_pose(world_from_cam)
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    for X in [np.array([1.7, 5.0, 2.0]), np.array([-0.4, 4.0, 0.6]), np.array([1.0, 6.0, 1.2])]:
        # A small quad facing the camera (perpendicular to the optical axis) centred at X.
        Xc = R @ X + t
        half = 0.06 * Xc[2] / 5.0
        corners_cam = Xc + half * np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]])
        corners_world = (corners_cam - t) @ R  # R^T (p - t)
        quad = trimesh.Trimesh(corners_world, [[0, 1, 2], [0, 2, 3]], process=False)
        quad.visual.face_colors = [255, 255, 255, 255]
        # Anti-aliased edges weight the pixels by coverage, which makes the centroid sub-pixel
        # accurate (the batched backend renders without MSAA by default).
        aa = {"samples": 4} if backend == "batched" else {}
        with Renderer(quad, backend=backend, **aa) as r:
            img = r.render(cam_from_world, cam).rgb[0, ..., 0].astype(float)
        ys, xs = np.nonzero(img)
        w = img[ys, xs]
        uvw = cam.K @ Xc
        u, v = uvw[:2] / uvw[2]
        assert (w * xs).sum() / w.sum() == pytest.approx(u, abs=0.25)
        assert (w * ys).sum() / w.sum() == pytest.approx(v, abs=0.25)


def test_opencv_axes_y_down_x_right(backend):
    cam_from_world = np.eye(4)  # camera = world: x right, y down, z forward
    for centre, where in [((0.0, 0.8, 4.0), "lower"), ((0.0, -0.8, 4.0), "upper"),
                          ((0.8, 0.0, 4.0), "right"), ((-0.8, 0.0, 4.0), "left")]:
        quad = _quad(np.array(centre), 0.2, normal_axis=2)
        quad.visual.face_colors = [255, 255, 255, 255]
        with Renderer(quad, backend=backend) as r:
            img = r.render(cam_from_world, CAM).rgb[0, ..., 0]
        ys, xs = np.nonzero(img)
        assert len(xs) > 0
        if where == "lower":
            assert ys.min() > 60
        elif where == "upper":
            assert ys.max() < 60
        elif where == "right":
            assert xs.min() > 80
        else:
            assert xs.max() < 80


def test_batch_returns_one_distinct_frame_per_pose(backend):
    mesh, _ = _textured_quad()
    base = look_at(np.array([0.0, -2.5, 1.0]), np.array([0.0, 0.0, 1.0]))
    poses = np.repeat(base[None], 4, axis=0)
    poses[:, 0, 3] += np.array([-0.3, -0.1, 0.1, 0.3])
    with Renderer(mesh, backend=backend) as r:
        out = r.render(invert_pose(poses), CAM)
        singles = [r.render(invert_pose(p), CAM) for p in poses]
    assert out.rgb.shape == (4, 121, 161, 3) and out.mask.shape == (4, 121, 161) and len(out) == 4
    for i in range(4):
        np.testing.assert_array_equal(out.rgb[i], singles[i].rgb[0])
        for j in range(i):
            assert np.abs(out.rgb[i].astype(int) - out.rgb[j]).mean() > 1.0


def test_glb_with_texture_survives_round_trip(tmp_path, backend):
    mesh, colours = _textured_quad()
    path = tmp_path / "quad.glb"
    mesh.export(path)
    scene = load_mesh(path)
    assert isinstance(scene, trimesh.Scene)
    with Renderer(path, backend=backend) as r:
        assert r.shading == "flat"
        rgb = r.render(_front_view(), CAM).rgb[0]
    _check_checker(rgb, colours)


def test_obj_with_mtl_texture(tmp_path, backend):
    mesh, colours = _textured_quad()
    path = tmp_path / "quad.obj"
    mesh.export(path)
    assert list(tmp_path.glob("*.mtl")) and list(tmp_path.glob("*.png"))
    with Renderer(path, backend=backend) as r:
        assert r.shading == "flat"
        rgb = r.render(_front_view(), CAM).rgb[0]
    _check_checker(rgb, colours)


def test_ply_vertex_colours_render_as_they_are(tmp_path, backend):
    cube = trimesh.creation.box((1.0, 1.0, 1.0))
    cube.apply_translation([0.0, 1.0, 1.0])
    cube.visual.vertex_colors = [200, 30, 40, 255]
    path = tmp_path / "cube.ply"
    cube.export(path)
    with Renderer(path, backend=backend) as r:
        assert r.shading == "flat"
        rgb = r.render(_front_view(), CAM).rgb[0]
    np.testing.assert_allclose(rgb[60, 80].astype(int), [200, 30, 40], atol=1)


def test_raw_geometry_renders_lit_grey_with_shape(tmp_path, backend):
    cube = trimesh.creation.box((1.0, 1.0, 1.0))
    cube.apply_translation([0.0, 1.0, 1.0])
    path = tmp_path / "raw.ply"
    cube.export(path)
    # Seen from a corner direction: three faces at different angles to the headlight.
    eye = np.array([2.0, -1.5, 2.6])
    with Renderer(path, backend=backend) as r:
        assert r.shading == "lit"
        out = r.render(invert_pose(look_at(eye, np.array([0.0, 1.0, 1.0]))), CAM, depth=True)
    rgb, depth = out.rgb[0].astype(int), out.depth[0]
    hit = depth > 0
    assert hit.sum() > 1000
    px = rgb[hit]
    assert px.min() > 20  # nothing on the object is black
    assert np.all(np.abs(px[:, 0] - px[:, 1]) <= 2) and np.all(np.abs(px[:, 1] - px[:, 2]) <= 2)  # grey
    levels = np.unique(px[:, 0] // 8)
    assert len(levels) >= 3  # different faces, different brightness: the shape shows
    assert np.all(rgb[~binary_dilation(hit, iterations=2)] == 0)  # background (edges are anti-aliased)


def test_shading_can_be_forced_and_is_validated(backend):
    cube = trimesh.creation.box()
    cube.visual.vertex_colors = [10, 200, 10, 255]
    with Renderer(cube, shading="lit", backend=backend) as r:
        assert r.shading == "lit"
    with pytest.raises(ValueError, match="shading 'shiny'"):
        Renderer(cube, shading="shiny", backend=backend)


def test_mesh_load_errors_name_the_path(tmp_path):
    missing = tmp_path / "nope.glb"
    with pytest.raises(MeshLoadError, match="nope.glb"):
        load_mesh(missing)
    garbage = tmp_path / "garbage.glb"
    garbage.write_bytes(b"this is not a mesh \x00\x01\x02" * 10)
    with pytest.raises(MeshLoadError, match="garbage.glb") as info:
        Renderer(garbage)
    assert info.value.__cause__ is not None
    assert isinstance(info.value, ValueError)
    empty = tmp_path / "empty.ply"
    trimesh.PointCloud(np.random.default_rng(0).random((10, 3))).export(empty)
    with pytest.raises(MeshLoadError, match="empty.ply"):
        load_mesh(empty)


def _context(r: Renderer):
    """The backend's GL context object (pyrender: its OffscreenRenderer; batched: moderngl's)."""
    return r._gl if r.backend == "pyrender" else r._ctx


def test_one_context_reused_across_resolutions(backend):
    mesh, colours = _textured_quad()
    big = Camera(400.0, 400.0, 160.0, 120.0, 321, 241)
    with Renderer(mesh, backend=backend) as r:
        first = r.render(_front_view(), CAM)
        gl = _context(r)
        second = r.render(_front_view(), big)
        third = r.render(_front_view(), CAM)
        assert _context(r) is gl  # the same EGL context
    assert first.rgb.shape == (1, 121, 161, 3) and second.rgb.shape == (1, 241, 321, 3)
    np.testing.assert_array_equal(first.rgb, third.rgb)
    _check_checker(second.rgb[0, ::2, ::2], colours)  # same view at twice the resolution


def test_use_from_another_thread_raises(backend):
    with Renderer(trimesh.creation.box(), backend=backend) as r:
        r.render(np.eye(4), CAM)
        errors = []

        def work():
            try:
                r.render(np.eye(4), CAM)
            except RendererError as err:
                errors.append(err)

        t = threading.Thread(target=work)
        t.start()
        t.join()
        assert len(errors) == 1 and "thread" in str(errors[0])
    with pytest.raises(RendererError, match="closed"):
        r.render(np.eye(4), CAM)


def test_bad_inputs_raise_naming_the_value(backend):
    with Renderer(trimesh.creation.box(), backend=backend) as r:
        with pytest.raises(ValueError, match=r"\(3, 4\)"):
            r.render(np.eye(4)[:3], CAM)
    with pytest.raises(TypeError, match="int"):
        Renderer(42, backend=backend)


def test_batched_render_larger_than_the_gl_texture_limit_names_it():
    # Its layered targets are GL textures: a render wider than GL_MAX_TEXTURE_SIZE is refused
    # with the size and the limit, and the renderer keeps working at a size it can draw.
    with Renderer(trimesh.creation.box(), backend="batched") as r:
        limit = r.max_texture_px
        assert limit is not None and limit >= 1024
        wide = Camera(200.0, 200.0, 80.0, 4.0, limit + 1, 8)
        with pytest.raises(RendererError, match=rf"{limit + 1}x8 px .*GL_MAX_TEXTURE_SIZE {limit}"):
            r.render(_front_view()[None], wide)
        assert r.render(_front_view()[None], CAM).mask.any()


def test_baked_shading_is_grey_view_independent_and_matches_lit_silhouette(tmp_path, backend):
    cube = trimesh.creation.box((1.0, 1.0, 1.0))
    cube.apply_translation([0.0, 1.0, 1.0])
    view = invert_pose(look_at(np.array([2.0, -1.5, 2.6]), np.array([0.0, 1.0, 1.0])))
    with Renderer(cube, shading="baked", backend=backend) as r:
        baked = r.render(view, CAM, depth=True)
    with Renderer(cube, shading="lit", backend=backend) as r:
        lit = r.render(view, CAM, depth=True)
    hit = baked.depth[0] > 0
    assert np.mean(hit == (lit.depth[0] > 0)) > 0.995
    np.testing.assert_allclose(baked.depth[0][hit], lit.depth[0][hit], atol=1e-4)
    px = baked.rgb[0][binary_dilation(~hit, iterations=2) == 0].astype(int)
    assert np.all(px[:, 0] == px[:, 1]) and np.all(px[:, 1] == px[:, 2])
    values, counts = np.unique(px[:, 0], return_counts=True)
    top3 = np.sort(counts)[-3:]
    assert top3.sum() > 0.95 * len(px) and top3.min() > 0.1 * len(px)  # three faces, three uniform shades


def test_failed_egl_context_raises_renderer_error_naming_packages(backend):
    """A real EGL failure (no such device) in a fresh process, not a mock."""
    import os
    import subprocess
    import sys

    code = ("import trimesh\nfrom mcloc_ros.render import Renderer, RendererError\n"
            f"try:\n    Renderer(trimesh.creation.box(), backend={backend!r})\nexcept RendererError as err:\n"
            "    print('ERR', err)\n")
    # No such EGL device: pyrender reads EGL_DEVICE_ID, moderngl's glcontext GLCONTEXT_DEVICE_INDEX.
    env = {**os.environ, "PYOPENGL_PLATFORM": "egl", "EGL_DEVICE_ID": "97", "GLCONTEXT_DEVICE_INDEX": "97"}
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("ERR") and "libegl1 libegl-mesa0 libgl1-mesa-dri" in out.stdout


def test_import_has_no_gl_side_effects_and_first_renderer_picks_egl(backend):
    import os
    import subprocess
    import sys

    code = ("import os, sys, numpy as np, trimesh\nimport mcloc_ros.render as R\n"
            "print('before', os.environ.get('PYOPENGL_PLATFORM'), 'pyrender' in sys.modules, 'OpenGL' in sys.modules,\n"
            "      'moderngl' in sys.modules)\n"
            "from mcloc_ros.geometry import Camera\n"
            f"r = R.Renderer(trimesh.creation.box(), backend={backend!r})\n"
            "out = r.render(np.eye(4), Camera(50.0, 50.0, 15.5, 11.5, 32, 24))\n"
            "print('after', os.environ.get('PYOPENGL_PLATFORM'), out.rgb.shape)\n")
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "before None False False False" in out.stdout
    # pyrender's PyOpenGL needs the platform chosen before its import; moderngl asks for EGL itself.
    assert f"after {'egl' if backend == 'pyrender' else None} (1, 24, 32, 3)" in out.stdout


def test_closing_one_renderer_keeps_the_others_working(backend):
    mesh, colours = _textured_quad()
    a, b = Renderer(mesh, backend=backend), Renderer(mesh, backend=backend)
    first = a.render(_front_view(), CAM).rgb
    b.render(_front_view(), CAM)
    b.close()
    np.testing.assert_array_equal(a.render(_front_view(), CAM).rgb, first)
    with Renderer(mesh, backend=backend) as c:  # a new one after a close
        np.testing.assert_array_equal(c.render(_front_view(), CAM).rgb, first)
    np.testing.assert_array_equal(a.render(_front_view(), CAM).rgb, first)
    a.close()
    _check_checker(first[0], colours)


def test_renderer_dropped_in_another_thread_leaves_others_working(backend):
    mesh, _ = _textured_quad()
    keep = Renderer(mesh, backend=backend)
    first = keep.render(_front_view(), CAM).rgb
    holder = []

    def work():
        r = Renderer(mesh, backend=backend)
        r.render(_front_view(), CAM)
        holder.append(r)  # not closed: collected later, in the main thread

    t = threading.Thread(target=work)
    t.start()
    t.join()
    holder.clear()
    import gc

    gc.collect()
    np.testing.assert_array_equal(keep.render(_front_view(), CAM).rgb, first)
    keep.close()


def test_cull_faces_skips_back_faces(backend):
    """A closed box (outward winding): seen from outside its front faces render; from inside
    every face is a back face, so with culling nothing renders and without it the walls do."""
    box = trimesh.creation.box((2.0, 2.0, 2.0))
    box.visual.face_colors = [200, 200, 200, 255]
    inside = np.eye(4)  # camera at the box centre, looking along +z at the wall z = 1
    outside = invert_pose(look_at(np.array([0.0, -4.0, 0.0]), np.zeros(3)))
    with Renderer(box, cull_faces=True, backend=backend) as r:
        assert r.render(outside, CAM).mask[0].mean() > 0.05
        assert not r.render(inside, CAM).mask[0].any()
    with Renderer(box, backend=backend) as r:
        assert r.render(inside, CAM).mask[0].all()
