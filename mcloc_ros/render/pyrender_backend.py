"""The reference backend: pyrender over headless EGL, one view at a time.

Every OpenGL convention of this backend stays in here: camera axes (converted with
:func:`mcloc_ros.geometry.opengl_from_opencv_pose`), the bottom-up framebuffer rows (pyrender
flips them) and the half-pixel offset between OpenGL window coordinates (pixel centres at
``i + 0.5``) and OpenCV pixels (centres at integers). pyrender renders with 4x MSAA and reads
colour and depth back for every view.
"""
from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from ..geometry import Camera, invert_pose, opengl_from_opencv_pose
from .base import EGL_PACKAGES, RendererBase, RendererError, RenderOutput, baked_grey, scene_geometries

__all__ = ["PyrenderRenderer"]

# OffscreenRenderers of Renderers collected outside their thread (never freed, see __del__).
_ORPHANS: list[Any] = []


def _baked_mesh(geom: trimesh.Trimesh) -> trimesh.Trimesh:
    """Copy of the geometry with the grey face colours of the "baked" light rig."""
    grey = baked_grey(geom.face_normals)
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
            f"Headless rendering needs EGL: apt-get install {EGL_PACKAGES}") from err
    return pyrender


# -- pyrender internals ---------------------------------------------------------------------
def _offscreen_internals(gl: Any, op: str) -> None:
    """The one place this backend reaches into pyrender's private attributes
    (OffscreenRenderer._platform and ._renderer, EGLPlatform._egl_display and ._egl_context):
    pyrender (1.0.1) has no public call for either job.

    op "make_current": make the OffscreenRenderer ``gl``'s GL context current in this thread.
    op "delete": free its GL objects and its EGL context, but keep the EGL display: pyrender's
    own delete() calls eglTerminate on the display that every context of the process shares,
    which breaks all other live renderers (EGL_BAD_DISPLAY).
    """
    platform = gl._platform
    if op == "make_current":
        platform.make_current()
        return
    if op != "delete":
        raise ValueError(f"invalid op {op!r}: expected 'make_current' or 'delete'")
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


class PyrenderRenderer(RendererBase):
    """pyrender backend of :class:`mcloc_ros.render.Renderer` (the reference): one
    OffscreenRenderer (one EGL context) reused across calls and sizes, one view per draw."""

    backend = "pyrender"

    def __init__(
        self,
        mesh: str | Path | trimesh.Scene | trimesh.Trimesh,
        shading: str = "auto",
        bg_color: tuple[float, float, float] = (0.0, 0.0, 0.0),
        znear: float = 0.05,
        zfar: float = 1000.0,
        cull_faces: bool = False,
        backend: str = "pyrender",
    ) -> None:
        scene = self._init_common(mesh, shading, bg_color, znear, zfar)
        pyrender = _import_pyrender()
        self._pyrender = pyrender
        self._gl = None
        self._size = (0, 0)

        lit = self.shading == "lit"
        self._scene = pyrender.Scene(bg_color=np.r_[self.bg_color, 1.0], ambient_light=np.full(3, 0.1 if lit else 0.0))
        grey = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=(0.75, 0.75, 0.75, 1.0), metallicFactor=0.0, roughnessFactor=1.0,
            alphaMode="OPAQUE", doubleSided=True)
        for transform, g in scene_geometries(scene):
            if lit:
                pm = pyrender.Mesh.from_trimesh(g, material=grey, smooth=False)
            elif self.shading == "baked":
                pm = pyrender.Mesh.from_trimesh(_baked_mesh(g), smooth=False)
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
            self._scene.add(pm, pose=transform)

        self._cam = pyrender.IntrinsicsCamera(fx=1.0, fy=1.0, cx=0.0, cy=0.0, znear=self.znear, zfar=self.zfar)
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
    def _ensure_context(self, width: int, height: int) -> None:
        if self._gl is None:
            try:
                self._gl = self._pyrender.OffscreenRenderer(width, height)
            except Exception as err:
                raise RendererError(
                    f"cannot create a headless OpenGL context (PYOPENGL_PLATFORM="
                    f"{os.environ.get('PYOPENGL_PLATFORM')}): {type(err).__name__}: {err}. It needs EGL "
                    f"and Mesa (apt-get install {EGL_PACKAGES}) or an NVIDIA driver, and "
                    "PYOPENGL_PLATFORM=egl set before OpenGL is first imported") from err
        elif (width, height) != self._size:
            # Same context, new viewport: pyrender re-allocates only its framebuffers.
            self._gl.viewport_width, self._gl.viewport_height = width, height
        self._size = (width, height)

    def info(self) -> dict[str, Any]:
        self._check_thread("info")
        from OpenGL import GL

        _offscreen_internals(self._gl, "make_current")
        return {"backend": self.backend, "gl_vendor": GL.glGetString(GL.GL_VENDOR).decode(),
                "gl_renderer": GL.glGetString(GL.GL_RENDERER).decode(),
                "gl_version": GL.glGetString(GL.GL_VERSION).decode()}

    # -- rendering ---------------------------------------------------------------------------
    def _render(self, T: np.ndarray, camera: Camera, depth: bool, max_triangles_per_px: float | None) -> RenderOutput:
        # The reference draws full detail: max_triangles_per_px has no coarser level to pick.
        w, h = int(camera.width), int(camera.height)
        self._ensure_context(w, h)
        # OpenGL window coordinates put pixel centres at i + 0.5, OpenCV at i.
        self._cam.fx, self._cam.fy = float(camera.fx), float(camera.fy)
        self._cam.cx, self._cam.cy = float(camera.cx) + 0.5, float(camera.cy) + 0.5
        world_from_cam_gl = opengl_from_opencv_pose(invert_pose(T))
        n = T.shape[0]
        rgb = np.empty((n, h, w, 3), dtype=np.uint8)
        depth_m = np.empty((n, h, w), dtype=np.float32)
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
            depth_m[i] = d
        # pyrender always reads depth back; the mask is where a surface was hit.
        return RenderOutput(rgb, depth_m > 0, depth_m if depth else None)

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
            _offscreen_internals(gl, "delete")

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
