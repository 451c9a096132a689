"""The renderer factory: ``Renderer(mesh, ..., backend="batched")`` / :func:`make_renderer` build
the backend named by ``backend``; the backends import only the interface (:mod:`.base`), never
this module, so that nothing imports in a circle.
"""
from __future__ import annotations

from typing import Any

from .base import BACKENDS, DEFAULT_BACKEND, RendererBase

__all__ = ["Renderer", "make_renderer", "backend_class"]


def backend_class(backend: str) -> type[RendererBase]:
    """The renderer class of a backend name (one of BACKENDS); ValueError for any other name.
    Imported on first use: importing the package loads no GL binding."""
    if backend == "batched":
        from .batched import BatchedRenderer

        return BatchedRenderer
    if backend == "pyrender":
        from .pyrender_backend import PyrenderRenderer

        return PyrenderRenderer
    raise ValueError(f"invalid renderer backend {backend!r}: expected one of {', '.join(BACKENDS)}")


def make_renderer(*args: Any, backend: str = DEFAULT_BACKEND, **options: Any) -> RendererBase:
    """The renderer of ``backend`` built with the given arguments (see :class:`Renderer`;
    ``backend`` is passed on too, as every backend accepts its own name)."""
    return backend_class(backend)(*args, backend=backend, **options)


class _RendererFactory(type):
    """The type of :class:`Renderer`: calling it builds a backend (make_renderer), and every
    backend's renderer counts as a Renderer (isinstance / issubclass)."""

    def __call__(cls, *args: Any, **kwargs: Any) -> RendererBase:
        return make_renderer(*args, **kwargs)

    def __instancecheck__(cls, obj: Any) -> bool:
        return isinstance(obj, RendererBase)

    def __subclasscheck__(cls, sub: type) -> bool:
        return issubclass(sub, RendererBase)


class Renderer(RendererBase, metaclass=_RendererFactory):
    """Renders a mesh at OpenCV camera poses; one GL context per renderer, reused across calls.

    ``Renderer(mesh, shading="auto", bg_color=(0, 0, 0), znear=0.05, zfar=1000.0,
    cull_faces=False, backend="batched", **backend_options)`` builds the named backend:
    "batched" (all views of a call in one instanced draw, level of detail and map chunks;
    :class:`mcloc_ros.render.batched.BatchedRenderer`) or "pyrender" (the reference, one view
    at a time; :class:`mcloc_ros.render.pyrender_backend.PyrenderRenderer`). Every backend's
    renderer is an instance of Renderer; the interface itself is :class:`.base.RendererBase`.

    mesh: path, trimesh.Scene or trimesh.Trimesh (world units, usually metres).
    shading: "flat" (unlit, the texture / vertex / face colours as they are; a material's
    colour factor is ignored where it has a texture), "lit" (uniform grey, lit by a headlight
    that follows the camera, so that the shape of raw geometry shows), "baked" (uniform grey
    shaded per face by a fixed, view-independent light rig and rendered unlit: as fast as
    "flat") or "auto" (flat when any geometry has colours, else lit).
    bg_color: RGB in [0, 1] for pixels where nothing is hit. znear, zfar: clip planes (m).
    cull_faces: skip back faces (faster; needs consistent winding). Off by default, so that
    walls seen from either side render.

    Create it in the thread that renders: EGL contexts are bound to their thread; any other
    thread gets a RendererError.
    """
