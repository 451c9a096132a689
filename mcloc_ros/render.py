"""Off-screen mesh renderer: pyrender over headless EGL, OpenCV cameras in, images out.

The only module that touches OpenGL. Every OpenGL convention stays in here: camera axes
(converted with :func:`mcloc_ros.geometry.opengl_from_opencv_pose`), the bottom-up
framebuffer rows (pyrender flips them) and the half-pixel offset between OpenGL window
coordinates (pixel centres at ``i + 0.5``) and OpenCV pixels (centres at integers).

Threads: an EGL context is bound to the thread that created it. Create a :class:`Renderer`
in the thread that renders with it; calling it from another thread raises
:class:`RendererError` instead of failing inside EGL.
"""
from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from .geometry import Camera, invert_pose, opengl_from_opencv_pose

__all__ = ["MeshLoadError", "RendererError", "RenderOutput", "Renderer", "load_mesh", "SHADINGS"]

SHADINGS = ("auto", "flat", "lit", "baked")
# OffscreenRenderers of Renderers collected outside their thread (never freed, see __del__).
_ORPHANS: list[Any] = []
# Weights of |normal x|, |y|, |z| in the fixed light rig of "baked" shading.
_BAKED_WEIGHTS = np.array([0.5, 0.75, 1.0])
_EGL_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri"


class MeshLoadError(ValueError):
    """A mesh file is missing, unreadable or holds no triangles."""


class RendererError(RuntimeError):
    """No usable EGL / OpenGL context, or the renderer is used wrongly (thread, closed)."""


@dataclass
class RenderOutput:
    """Renders of N views.

    rgb: (N, H, W, 3) uint8. depth: (N, H, W) float32, metres along the optical axis
    (camera z), 0 where no surface was hit. mask: (N, H, W) bool, True where the render shows
    surface (coverage; False on the background, e.g. the holes of a fused mesh).
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray

    def __len__(self) -> int:
        return int(self.rgb.shape[0])


def load_mesh(path: str | Path) -> trimesh.Scene:
    """Read a mesh file (glTF/GLB, OBJ with MTL textures, PLY with vertex colours, STL, OFF,
    ...) into a trimesh.Scene in the file's own units and axes.

    Raises MeshLoadError naming the path when the file is missing, unreadable, or has no
    triangles.
    """
    path = Path(path)
    if not path.is_file():
        raise MeshLoadError(f"cannot read mesh '{path}': no such file")
    try:
        scene = trimesh.load_scene(str(path))
    except Exception as err:  # trimesh raises many types for unreadable data
        raise MeshLoadError(f"cannot read mesh '{path}': {type(err).__name__}: {err}") from err
    if _triangle_count(scene) == 0:
        raise MeshLoadError(f"mesh '{path}' holds no triangles")
    return scene


def _triangle_count(scene: trimesh.Scene) -> int:
    return sum(len(g.faces) for g in scene.geometry.values() if isinstance(g, trimesh.Trimesh))


def _as_scene(mesh: Any) -> trimesh.Scene:
    if isinstance(mesh, (str, Path)):
        return load_mesh(mesh)
    if isinstance(mesh, trimesh.Trimesh):
        scene = trimesh.Scene(mesh)
    elif isinstance(mesh, trimesh.Scene):
        scene = mesh
    else:
        raise TypeError(f"mesh must be a path, trimesh.Scene or trimesh.Trimesh, got {type(mesh).__name__}")
    if _triangle_count(scene) == 0:
        raise MeshLoadError("the given mesh holds no triangles")
    return scene


def _has_colour(geom: trimesh.Trimesh) -> bool:
    """Texture, vertex or face colours (anything but raw geometry)."""
    return bool(geom.visual.defined)


def _baked_grey(geom: trimesh.Trimesh) -> trimesh.Trimesh:
    """Copy of the geometry with grey face colours from a fixed light rig (|n| weighted per
    axis), so that faces of different orientation differ in brightness."""
    n = np.abs(np.asarray(geom.face_normals, dtype=float))
    shade = 0.3 + 0.7 * np.clip(n @ _BAKED_WEIGHTS / np.linalg.norm(_BAKED_WEIGHTS) * 1.2, 0.0, 1.0)
    grey = np.clip(0.8 * shade * 255 + 0.5, 0, 255).astype(np.uint8)
    colours = np.concatenate([np.repeat(grey[:, None], 3, 1), np.full((len(grey), 1), 255, np.uint8)], 1)
    return trimesh.Trimesh(geom.vertices, geom.faces, face_colors=colours, process=False)


def _import_pyrender():
    # PyOpenGL picks its platform when first imported: choose headless EGL before that.
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    try:
        import pyrender
    except Exception as err:
        raise RendererError(
            f"cannot import pyrender with PYOPENGL_PLATFORM={os.environ['PYOPENGL_PLATFORM']}: {err}. "
            f"Headless rendering needs EGL: apt-get install {_EGL_PACKAGES}") from err
    return pyrender


def _delete_context(gl: Any) -> None:
    """Free an OffscreenRenderer's GL objects and its EGL context, but keep the EGL display:
    pyrender's own delete() calls eglTerminate on the display that every context of the
    process shares, which breaks all other live renderers (EGL_BAD_DISPLAY)."""
    platform = gl._platform
    if type(platform).__name__ != "EGLPlatform":
        gl.delete()
        return
    from OpenGL.EGL import EGL_NO_CONTEXT, EGL_NO_SURFACE, eglDestroyContext, eglMakeCurrent

    platform.make_current()
    gl._renderer.delete()
    eglMakeCurrent(platform._egl_display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)
    eglDestroyContext(platform._egl_display, platform._egl_context)
    # The platform's and the OffscreenRenderer's __del__ would terminate the display: disarm.
    platform._egl_context = None
    platform._egl_display = None
    gl._renderer = gl._platform = None


class Renderer:
    """Renders a mesh at OpenCV camera poses; one GL context reused across calls and sizes.

    mesh: path, trimesh.Scene or trimesh.Trimesh (world units, usually metres).
    shading: "flat" (unlit, the texture / vertex / face colours as they are; a material's
    colour factor is ignored where it has a texture), "lit" (uniform
    grey, lit by a headlight that follows the camera, so that the shape of raw geometry
    shows), "baked" (uniform grey shaded per face by a fixed, view-independent light rig and
    rendered unlit: as fast as "flat", where "lit" costs several times more on CPU / llvmpipe)
    or "auto" (flat when any geometry has colours, else lit).
    bg_color: RGB in [0, 1] for pixels where nothing is hit. znear, zfar: clip planes (m).
    cull_faces: skip back faces (faster; needs consistent winding). Off by default, so that
    walls seen from either side render.

    Create it in the thread that renders: EGL contexts are bound to their thread.
    """

    def __init__(
        self,
        mesh: str | Path | trimesh.Scene | trimesh.Trimesh,
        shading: str = "auto",
        bg_color: tuple[float, float, float] = (0.0, 0.0, 0.0),
        znear: float = 0.05,
        zfar: float = 1000.0,
        cull_faces: bool = False,
    ) -> None:
        if shading not in SHADINGS:
            raise ValueError(f"invalid shading {shading!r}: expected one of {', '.join(SHADINGS)}")
        if not (0 < znear < zfar) or not np.isfinite(zfar):
            raise ValueError(f"invalid clip planes znear={znear} zfar={zfar}: need 0 < znear < zfar < inf")
        bg = np.asarray(bg_color, dtype=float)
        if bg.shape != (3,) or not np.all((bg >= 0) & (bg <= 1)):
            raise ValueError(f"invalid bg_color {bg_color!r}: expected 3 floats in [0, 1]")
        scene = _as_scene(mesh)
        geoms = [(name, g) for name, g in scene.geometry.items() if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        coloured = any(_has_colour(g) for _, g in geoms)
        self.shading = ("flat" if coloured else "lit") if shading == "auto" else shading
        self.triangle_count = sum(len(g.faces) for _, g in geoms)
        self.bounds = np.asarray(scene.bounds, dtype=float)  # (2, 3) world AABB

        pyrender = _import_pyrender()
        self._pyrender = pyrender
        self._thread = threading.get_ident()
        self._closed = False
        self._gl = None
        self._size = (0, 0)

        lit = self.shading == "lit"
        self._scene = pyrender.Scene(bg_color=np.r_[bg, 1.0], ambient_light=np.full(3, 0.1 if lit else 0.0))
        grey = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=(0.75, 0.75, 0.75, 1.0), metallicFactor=0.0, roughnessFactor=1.0,
            alphaMode="OPAQUE", doubleSided=True)
        for node_name in scene.graph.nodes_geometry:
            transform, geom_name = scene.graph[node_name]
            g = scene.geometry.get(geom_name)
            if not isinstance(g, trimesh.Trimesh) or len(g.faces) == 0:
                continue
            if lit:
                pm = pyrender.Mesh.from_trimesh(g, material=grey, smooth=False)
            elif self.shading == "baked":
                pm = pyrender.Mesh.from_trimesh(_baked_grey(g), smooth=False)
                for prim in pm.primitives:
                    prim.material.alphaMode = "OPAQUE"
            else:
                # Flat shading ignores normals: keep indexed vertices (cheaper) unless the
                # colours are per face, which need unshared vertices.
                pm = pyrender.Mesh.from_trimesh(g, smooth=g.visual.kind != "face")
                for prim in pm.primitives:
                    # Opaque: no blending and no transparency sorting.
                    prim.material.alphaMode = "OPAQUE"
                    if prim.material.baseColorTexture is not None:
                        # The texture as it is: trimesh and many OBJ exporters write a grey
                        # Kd / baseColorFactor (0.4) beside a texture, which would darken it.
                        prim.material.baseColorFactor = np.ones(4)
            self._scene.add(pm, pose=np.asarray(transform, dtype=float))

        self._znear, self._zfar = float(znear), float(zfar)
        self._cam = pyrender.IntrinsicsCamera(fx=1.0, fy=1.0, cx=0.0, cy=0.0, znear=self._znear, zfar=self._zfar)
        self._cam_node = self._scene.add(self._cam, pose=np.eye(4))
        self._light_nodes = []
        if lit:
            # Headlight along the view direction, and one against it so that back faces (seen
            # through double-sided rendering) are lit as if their normal were flipped.
            self._light_nodes.append(self._scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=2.0)))
            self._light_nodes.append(self._scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=2.0)))
            self._flip = np.diag([-1.0, 1.0, -1.0, 1.0])  # rotates the light to look backwards
        flags = pyrender.RenderFlags
        self._flags = flags.NONE if lit else flags.FLAT
        if not cull_faces:
            self._flags |= flags.SKIP_CULL_FACES
        # Create the context now, so that a missing EGL fails here and not at the first render.
        self._ensure_context(64, 64)

    # -- context -----------------------------------------------------------------------------
    def _check_thread(self, what: str) -> None:
        if self._closed:
            raise RendererError(f"Renderer.{what}: the renderer is closed")
        if threading.get_ident() != self._thread:
            raise RendererError(
                f"Renderer.{what} called from thread {threading.current_thread().name!r}, but the "
                "renderer belongs to the thread that created it (EGL contexts are bound to their "
                "thread): create the Renderer in the thread that renders")

    def _ensure_context(self, width: int, height: int) -> None:
        if self._gl is None:
            try:
                self._gl = self._pyrender.OffscreenRenderer(width, height)
            except Exception as err:
                raise RendererError(
                    f"cannot create a headless OpenGL context (PYOPENGL_PLATFORM="
                    f"{os.environ.get('PYOPENGL_PLATFORM')}): {type(err).__name__}: {err}. It needs EGL "
                    f"and Mesa (apt-get install {_EGL_PACKAGES}) or an NVIDIA driver, and "
                    "PYOPENGL_PLATFORM=egl set before OpenGL is first imported") from err
        elif (width, height) != self._size:
            # Same context, new viewport: pyrender re-allocates only its framebuffers.
            self._gl.viewport_width, self._gl.viewport_height = width, height
        self._size = (width, height)

    # -- rendering ---------------------------------------------------------------------------
    def render(self, cam_from_world: np.ndarray, camera: Camera, depth: bool = True) -> RenderOutput:
        """Render N views.

        cam_from_world: (N, 4, 4) or (4, 4), OpenCV camera axes (x right, y down, z forward),
        world units. camera: pinhole intrinsics and image size (OpenCV pixel convention).
        Returns RenderOutput with rgb (N, H, W, 3) uint8, depth (N, H, W) float32 and the
        coverage mask (N, H, W) bool (depth > 0). ``depth``: whether the caller needs the
        depth (pyrender reads it back in any case, to make the mask).
        """
        self._check_thread("render")
        T = np.asarray(cam_from_world, dtype=float)
        if T.ndim not in (2, 3) or T.shape[-2:] != (4, 4):
            raise ValueError(f"cam_from_world must have shape (N, 4, 4) or (4, 4), got {T.shape}")
        if T.ndim == 2:
            T = T[None]
        if not np.all(np.isfinite(T)):
            raise ValueError("cam_from_world holds non-finite values")
        if not isinstance(camera, Camera):
            raise TypeError(f"camera must be a geometry.Camera, got {type(camera).__name__}")
        w, h = int(camera.width), int(camera.height)
        self._ensure_context(w, h)
        # OpenGL window coordinates put pixel centres at i + 0.5, OpenCV at i.
        self._cam.fx, self._cam.fy = float(camera.fx), float(camera.fy)
        self._cam.cx, self._cam.cy = float(camera.cx) + 0.5, float(camera.cy) + 0.5
        world_from_cam_gl = opengl_from_opencv_pose(invert_pose(T))
        n = T.shape[0]
        rgb = np.empty((n, h, w, 3), dtype=np.uint8)
        depth_out = np.empty((n, h, w), dtype=np.float32)
        for i in range(n):
            pose = world_from_cam_gl[i]
            self._scene.set_pose(self._cam_node, pose)
            if self._light_nodes:
                self._scene.set_pose(self._light_nodes[0], pose)
                self._scene.set_pose(self._light_nodes[1], pose @ self._flip)
            try:
                color, d = self._gl.render(self._scene, flags=self._flags)
            except Exception as err:
                raise RendererError(f"rendering failed: {type(err).__name__}: {err}") from err
            rgb[i] = color
            depth_out[i] = d
        return RenderOutput(rgb, depth_out, depth_out > 0)

    # -- lifetime ----------------------------------------------------------------------------
    def close(self) -> None:
        """Free the GL context (in the creating thread). Idempotent."""
        if self._closed:
            return
        if threading.get_ident() != self._thread and self._gl is not None:
            raise RendererError("Renderer.close must run in the thread that created the renderer "
                                "(EGL contexts are bound to their thread)")
        self._closed = True
        if self._gl is not None:
            gl, self._gl = self._gl, None
            _delete_context(gl)

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        # Free GL resources only from the owning thread. Collected elsewhere, leak the context
        # (freed at process exit) rather than let pyrender terminate the shared EGL display.
        try:
            if getattr(self, "_closed", True) or self._gl is None:
                return
            if threading.get_ident() == self._thread:
                self.close()
            else:
                # pyrender's own __del__ methods would delete GL objects in whatever context
                # is current in this thread, and terminate the shared display: keep it alive.
                _ORPHANS.append(self._gl)
                self._gl = None
        except Exception:
            pass
