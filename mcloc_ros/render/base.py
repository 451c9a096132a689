"""The renderer interface shared by every backend: errors, the output record, mesh loading,
input checks and the EGL thread rule.

:class:`RendererBase` is the interface; ``Renderer(mesh, ..., backend="batched")``
(:mod:`.factory`) constructs the backend named by ``backend`` (see :data:`BACKENDS`); every
backend takes OpenCV cameras and returns the same :class:`RenderOutput`. OpenGL conventions
(camera axes, framebuffer rows, the half-pixel offset between OpenGL window coordinates and
OpenCV pixels) stay inside the backends.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from ..geometry import Camera

__all__ = ["MeshLoadError", "RendererError", "RenderOutput", "RendererBase", "load_mesh", "SHADINGS", "BACKENDS",
           "DEFAULT_BACKEND"]

SHADINGS = ("auto", "flat", "lit", "baked")
BACKENDS = ("batched", "pyrender")
DEFAULT_BACKEND = "batched"
EGL_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri"
# Weights of |normal x|, |y|, |z| in the fixed light rig of "baked" shading (both backends).
BAKED_WEIGHTS = np.array([0.5, 0.75, 1.0])


class MeshLoadError(ValueError):
    """A mesh file is missing, unreadable or holds no triangles."""


class RendererError(RuntimeError):
    """No usable EGL / OpenGL context, or the renderer is used wrongly (thread, closed)."""


@dataclass
class RenderOutput:
    """Renders of N views.

    rgb: (N, H, W, 3) uint8. mask: (N, H, W) bool, True where the render shows surface
    (coverage; False on the background, e.g. the holes of a fused mesh). depth: (N, H, W)
    float32, metres along the optical axis (camera z), 0 where no surface was hit; only when
    the render was asked for it (``render(..., depth=True)``), else reading it raises.
    """

    rgb: np.ndarray
    mask: np.ndarray
    depth_m: np.ndarray | None = None

    @property
    def depth(self) -> np.ndarray:
        if self.depth_m is None:
            raise RendererError("this render has no depth: call render(..., depth=True)")
        return self.depth_m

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
    if triangle_count(scene) == 0:
        raise MeshLoadError(f"mesh '{path}' holds no triangles")
    return scene


def triangle_count(scene: trimesh.Scene) -> int:
    return sum(len(g.faces) for g in scene.geometry.values() if isinstance(g, trimesh.Trimesh))


def as_scene(mesh: Any) -> trimesh.Scene:
    """A path, trimesh.Scene or trimesh.Trimesh as a trimesh.Scene (paths through load_mesh)."""
    if isinstance(mesh, (str, Path)):
        return load_mesh(mesh)
    if isinstance(mesh, trimesh.Trimesh):
        scene = trimesh.Scene(mesh)
    elif isinstance(mesh, trimesh.Scene):
        scene = mesh
    else:
        raise TypeError(f"mesh must be a path, trimesh.Scene or trimesh.Trimesh, got {type(mesh).__name__}")
    if triangle_count(scene) == 0:
        raise MeshLoadError("the given mesh holds no triangles")
    return scene


def scene_geometries(scene: trimesh.Scene) -> list[tuple[np.ndarray, trimesh.Trimesh]]:
    """(world_from_geometry (4, 4), geometry) for every instance of a non-empty triangle mesh."""
    out = []
    for node_name in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node_name]
        g = scene.geometry.get(geom_name)
        if isinstance(g, trimesh.Trimesh) and len(g.faces):
            out.append((np.asarray(transform, dtype=float), g))
    return out


def has_colour(geom: trimesh.Trimesh) -> bool:
    """Texture, vertex or face colours (anything but raw geometry)."""
    return bool(geom.visual.defined)


def baked_grey(face_normals: np.ndarray) -> np.ndarray:
    """(F, 3) unit normals -> (F,) uint8 grey of the fixed "baked" light rig (|n| weighted per axis)."""
    n = np.abs(np.asarray(face_normals, dtype=float))
    shade = 0.3 + 0.7 * np.clip(n @ BAKED_WEIGHTS / np.linalg.norm(BAKED_WEIGHTS) * 1.2, 0.0, 1.0)
    return np.clip(0.8 * shade * 255 + 0.5, 0, 255).astype(np.uint8)


class RendererBase:
    """The interface every backend implements (see :class:`mcloc_ros.render.Renderer`, the
    factory that builds one): renders a mesh at OpenCV camera poses with one GL context per
    renderer, reused across calls; the common arguments' checks and the EGL thread rule.
    """

    backend = "abstract"

    def _init_common(self, mesh: Any, shading: str, bg_color, znear: float, zfar: float) -> trimesh.Scene:
        """Validate the common arguments, load the mesh, resolve the shading; returns the scene."""
        if shading not in SHADINGS:
            raise ValueError(f"invalid shading {shading!r}: expected one of {', '.join(SHADINGS)}")
        if not (0 < znear < zfar) or not np.isfinite(zfar):
            raise ValueError(f"invalid clip planes znear={znear} zfar={zfar}: need 0 < znear < zfar < inf")
        bg = np.asarray(bg_color, dtype=float)
        if bg.shape != (3,) or not np.all((bg >= 0) & (bg <= 1)):
            raise ValueError(f"invalid bg_color {bg_color!r}: expected 3 floats in [0, 1]")
        scene = as_scene(mesh)
        geoms = scene_geometries(scene)
        coloured = any(has_colour(g) for _, g in geoms)
        self.shading = ("flat" if coloured else "lit") if shading == "auto" else shading
        self.triangle_count = sum(len(g.faces) for _, g in geoms)
        self.bounds = np.asarray(scene.bounds, dtype=float)  # (2, 3) world AABB
        self.bg_color = bg
        self.znear, self.zfar = float(znear), float(zfar)
        self._thread = threading.get_ident()
        self._closed = False
        return scene

    # -- interface ---------------------------------------------------------------------------
    def render(self, cam_from_world: np.ndarray, camera: Camera, depth: bool = False,
               max_triangles_per_px: float | None = None) -> RenderOutput:
        """Render N views.

        cam_from_world: (N, 4, 4) or (4, 4), OpenCV camera axes (x right, y down, z forward),
        world units. camera: pinhole intrinsics and image size (OpenCV pixel convention).
        depth: also return depth (metres along the optical axis, 0 = nothing), which costs a
        second readback. max_triangles_per_px: a detail budget: each view draws what it sees
        with at most about this many triangles per pixel of its image, where the backend has
        coarser levels of detail (the batched one for decimatable meshes; pyrender, the
        reference, always draws full detail); None: the backend's own rule.
        Returns RenderOutput: rgb (N, H, W, 3) uint8, mask (N, H, W) bool.
        """
        T, budget = self._check_call("render", cam_from_world, camera, max_triangles_per_px)
        return self._render(T, camera, bool(depth), budget)

    def _check_call(self, what: str, cam_from_world: np.ndarray, camera: Camera,
                    max_triangles_per_px: float | None) -> tuple[np.ndarray, float | None]:
        """The thread rule and the checks of a render call's arguments: (N, 4, 4) poses and the
        budget as a float (or None)."""
        self._check_thread(what)
        T = np.asarray(cam_from_world, dtype=float)
        if T.ndim not in (2, 3) or T.shape[-2:] != (4, 4):
            raise ValueError(f"cam_from_world must have shape (N, 4, 4) or (4, 4), got {T.shape}")
        if T.ndim == 2:
            T = T[None]
        if not np.all(np.isfinite(T)):
            raise ValueError("cam_from_world holds non-finite values")
        if not isinstance(camera, Camera):
            raise TypeError(f"camera must be a geometry.Camera, got {type(camera).__name__}")
        if int(camera.width) < 1 or int(camera.height) < 1:
            raise ValueError(f"camera size must be positive, got {camera.width}x{camera.height}")
        if max_triangles_per_px is not None and not (0 < float(max_triangles_per_px) < 1e9):
            raise ValueError(f"invalid max_triangles_per_px {max_triangles_per_px!r}: must be a finite value > 0")
        return T, None if max_triangles_per_px is None else float(max_triangles_per_px)

    def _render(self, cam_from_world: np.ndarray, camera: Camera, depth: bool,
                max_triangles_per_px: float | None) -> RenderOutput:
        raise NotImplementedError

    def info(self) -> dict[str, Any]:
        """What renders: backend name and, where known, the GL vendor / renderer / version."""
        return {"backend": self.backend}

    def close(self) -> None:
        raise NotImplementedError

    # -- thread rule ---------------------------------------------------------------------------
    def _check_thread(self, what: str) -> None:
        if self._closed:
            raise RendererError(f"Renderer.{what}: the renderer is closed")
        if threading.get_ident() != self._thread:
            raise RendererError(
                f"Renderer.{what} called from thread {threading.current_thread().name!r}, but the "
                "renderer belongs to the thread that created it (EGL contexts are bound to their "
                "thread): create the Renderer in the thread that renders")

    def __enter__(self) -> "RendererBase":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
