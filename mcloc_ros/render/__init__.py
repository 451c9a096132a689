"""Off-screen mesh renderers: OpenCV cameras in, images out; the only package touching OpenGL.

``Renderer(mesh, ..., backend="batched")`` (:mod:`.factory`, also :func:`make_renderer`) builds
a backend of the one interface (:class:`RendererBase`, :mod:`.base`); they sit side by side:

- ``batched`` (default, :mod:`.batched`): moderngl over headless EGL; all views of a call in
  one multi-draw per draw group into a texture array (a layer per view), level of detail per view and chunk
  (:mod:`.lod`), map chunks culled per view by its frustum (:mod:`.chunks`), planned GL-free
  (:mod:`.plan`), GL resources in :mod:`.gl_resources` and :mod:`.glcalls`, one RGBA readback.
- ``pyrender`` (:mod:`.pyrender_backend`): the reference, one view at a time.

Mesh loading and the draw groups both backends read are in :mod:`.base` and :mod:`.meshdata`.
Threads: an EGL context is bound to the thread that created it; create a renderer in the
thread that renders with it (any other thread gets a RendererError).
"""
from .base import (BACKENDS, DEFAULT_BACKEND, SHADINGS, MeshLoadError, RendererBase, RendererError, RenderOutput,
                   load_mesh)
from .factory import Renderer, make_renderer

__all__ = ["MeshLoadError", "RendererError", "RenderOutput", "Renderer", "RendererBase", "make_renderer", "load_mesh",
           "SHADINGS", "BACKENDS", "DEFAULT_BACKEND"]
