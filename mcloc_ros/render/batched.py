"""The batched backend: every view of a call drawn with one multi-draw per draw group into a
texture array (one layer per view), one colour readback (moderngl over headless EGL).

Per call, the draw plan (plan.py, GL-free): the views' frusta select the map chunks they meet,
each (chunk, view) pair picks a level of detail, and one glMultiDrawElementsIndirect per group
draws all (chunk, level) ranges of the call; each command's instances are the views that see
the chunk at that level (a per-instance view index), and each view draws into its own layer
of a texture-array target (see shaders.py), so that a view renders the same whatever else is
in its batch. Colour and coverage come back in one RGBA readback of the whole array (alpha =
coverage); depth only when asked. The same plan can draw, instead of colour, the index of the
chunk each pixel shows (chunk_ids: a measuring tool).

OpenGL conventions stay in here, in shaders.py, gl_resources.py and glcalls.py (see
gl_resources.py for the projection and the framebuffer rows).
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import trimesh

from ..geometry import Camera, invert_pose
from .bake import bake_levels, bakeable
from .base import EGL_PACKAGES, RendererBase, RendererError, RenderOutput
from .chunks import choose_cell_size, partition
from .gl_resources import GroupBuffers, RenderTarget, group_texture, import_moderngl, views_block
from .lod import MAX_LEVELS, build_levels, content_key, default_cache_dir
from .meshdata import draw_groups
from .plan import BUDGET_RULES, DrawPlanner, GroupDraws
from .shaders import fragment_shader, id_fragment_shader, id_vertex_shader, vertex_shader

__all__ = ["BatchedRenderer"]

MAX_VIEWS_PER_DRAW = 256  # per-view block: 256 x 96 bytes, well inside a 64 KiB uniform block
MAX_PIXELS_PER_DRAW = 8 << 20  # a bigger batch is drawn in several
# Contexts of renderers collected outside their thread (released at process exit).
_ORPHANS: list[Any] = []


class BatchedRenderer(RendererBase):
    """Batched backend of :class:`mcloc_ros.render.Renderer` (the default; built by it).

    Options beyond the common ones (see Renderer):
    samples: MSAA samples per pixel (0 = none, the default: 4x MSAA costs about 2.5x on
    llvmpipe; pyrender uses 4). The mask is the pixels that at least half of their samples cover.
    lod: level of detail for decimatable geometry (vertex-coloured or raw meshes of at least
    ``lod_min_triangles`` triangles; textured and face-coloured geometry stays at full detail).
    lod_triangles_per_pixel: a chunk is drawn at the coarsest level that still puts this many
    triangles on each pixel of a surface facing the view at the chunk's nearest point.
    lod_cache: keep decimated levels on disk, in ``lod_cache_dir`` (default
    lod.default_cache_dir()).
    lod_texture: bake the full mesh's vertex colours into a texture on the decimated levels of
    a vertex-coloured group (bake.py), so that coarser geometry keeps the map's appearance
    (False: the levels' own averaged vertex colours). lod_texture_from: the first level baked
    (the finer ones keep their averaged colours and shared vertices).
    lod_max_levels: level 0 and up to this many - 1 halvings (7, the default: down to 1/64),
    each of at least lod.MIN_LEVEL_TRIANGLES triangles. Under the "density" budget rule the
    levels past REGULAR_LEVELS (1/64) serve only the views that would not fit even with every
    chunk at 1/64 (a map's other rooms in view); the distance rule alone never draws them.
    budget_rule: how a detail budget (render's max_triangles_per_px) is met. "floor" (the
    default): one floor level per view, the finest at which all the chunks its frustum meets fit
    (the coarsest if none does), where the distance rule would draw finer; whatever else is in
    view (a map's other rooms) coarsens the room itself. "density" (experimental, not used by any
    preset; docs/DECISIONS.md, "The floor budget rule stays the default"): a view that would
    draw more than the budget lowers the distance rule's density target for all its chunks, by
    factors of sqrt(2), until what it draws fits; near chunks keep the detail their size on
    screen asks for and far ones reach the coarsest level first, distances measured to the
    chunk's own surface (Chunks.surface_boxes). With lod_max_levels=10 it holds the 3x3 map to
    the room's cost, but on the real TUM set one hard query then converged 30 cm off.
    chunk_size_m: edge of the map chunks' grid cells (m), doubled until chunks hold at least
    ``min_chunk_triangles`` triangles on average; small meshes are one chunk. chunk_halo
    (experimental, default off): a chunk of a group with levels of detail also draws its
    neighbours' faces that reach into its cell (chunks.partition), so that neighbours drawn at
    different levels (the density rule mixes them within a view) leave no cracks between them;
    the chunks are then drawn in a fixed order, not front to back, so that the overlaps resolve
    the same whatever else is in the batch.
    pinned_memory: return rgb in page-locked (pinned) host memory (torch), so that a copy
    to CUDA can be non-blocking. device_index: EGL device (None: the default display).
    """

    backend = "batched"

    def __init__(
        self,
        mesh: str | Path | trimesh.Scene | trimesh.Trimesh,
        shading: str = "auto",
        bg_color: tuple[float, float, float] = (0.0, 0.0, 0.0),
        znear: float = 0.05,
        zfar: float = 1000.0,
        cull_faces: bool = False,
        backend: str = "batched",
        samples: int = 0,
        lod: bool = True,
        lod_triangles_per_pixel: float = 1.0,
        lod_min_triangles: int = 50_000,
        lod_cache: bool = True,
        lod_cache_dir: str | Path | None = None,
        lod_texture: bool = True,
        lod_texture_from: int = 1,
        lod_max_levels: int = MAX_LEVELS,
        budget_rule: str = "floor",
        chunk_size_m: float = 0.5,
        min_chunk_triangles: int = 500,
        chunk_halo: bool = False,
        pinned_memory: bool = False,
        device_index: int | None = None,
    ) -> None:
        if samples not in (0, 1, 2, 4, 8):
            raise ValueError(f"invalid samples {samples!r}: expected 0, 1, 2, 4 or 8")
        if not lod_triangles_per_pixel > 0:
            raise ValueError(f"invalid lod_triangles_per_pixel {lod_triangles_per_pixel!r}: must be > 0")
        if not chunk_size_m > 0:
            raise ValueError(f"invalid chunk_size_m {chunk_size_m!r}: must be > 0")
        if budget_rule not in BUDGET_RULES:
            raise ValueError(f"invalid budget_rule {budget_rule!r}: expected one of {', '.join(BUDGET_RULES)}")
        if not (isinstance(lod_max_levels, int) and 1 <= lod_max_levels <= 16):
            raise ValueError(f"invalid lod_max_levels {lod_max_levels!r}: expected an integer in 1..16")
        scene = self._init_common(mesh, shading, bg_color, znear, zfar)
        self._ctx = None
        self._targets: OrderedDict = OrderedDict()
        self.samples = int(samples)
        self.lod_triangles_per_pixel = float(lod_triangles_per_pixel)
        self.budget_rule = budget_rule
        self.chunk_halo = bool(chunk_halo)
        self.pinned_memory = bool(pinned_memory)
        self.last_stats: dict[str, Any] = {}

        # -- geometry: groups -> levels of detail -> chunks (all on the CPU, before any GL)
        groups = draw_groups(scene, self.shading)
        cache_dir = (Path(lod_cache_dir) if lod_cache_dir is not None else default_cache_dir()) if lod_cache else None
        levels = [build_levels(g, lod_min_triangles, cache_dir, lod_max_levels) if lod else [g] for g in groups]
        if lod_texture:
            levels = [bake_levels(lv, content_key(lv[0]), cache_dir, lod_texture_from) if bakeable(lv) else lv
                      for lv in levels]
        cell = choose_cell_size(groups, self.bounds, chunk_size_m, min_chunk_triangles)
        self._levels, self.chunks = partition(levels, self.bounds, cell, halo=bool(chunk_halo))
        self.planner = DrawPlanner(self._levels, self.chunks, self.lod_triangles_per_pixel, budget_rule, chunk_halo)
        self.n_levels = self.planner.n_levels
        self.level_triangles = [sum(len(lv[min(L, len(lv) - 1)].faces) for lv in self._levels)
                                for L in range(self.n_levels)]

        # -- GL
        moderngl = import_moderngl()
        self._mgl = moderngl
        kwargs: dict[str, Any] = {"backend": "egl", "require": 330}
        if device_index is not None:
            kwargs["device_index"] = int(device_index)
        try:
            self._ctx = moderngl.create_standalone_context(**kwargs)
        except Exception as err:
            raise RendererError(
                f"cannot create a headless OpenGL context (moderngl, EGL): {type(err).__name__}: {err}. "
                f"It needs EGL and Mesa (apt-get install {EGL_PACKAGES}) or an NVIDIA driver") from err
        try:
            with self._ctx:
                self._build_gl(cull_faces)
        except Exception as err:
            self.close()
            raise RendererError(f"cannot set up the batched renderer: {type(err).__name__}: {err}") from err

    # -- set-up --------------------------------------------------------------------------------
    def _build_gl(self, cull_faces: bool) -> None:
        ctx = self._ctx
        layered = ("GL_ARB_shader_viewport_layer_array" in ctx.extensions
                   or "GL_AMD_vertex_shader_layer" in ctx.extensions)
        if ctx.version_code < 430 or not layered:
            raise RendererError(f"the batched renderer needs OpenGL 4.3 (multi-draw indirect) and "
                                f"GL_ARB_shader_viewport_layer_array, got {ctx.info['GL_VERSION']}: "
                                "use backend='pyrender'")
        self.max_layers = int(ctx.info.get("GL_MAX_ARRAY_TEXTURE_LAYERS", 256))
        # The render targets and the mesh's textures are GL textures: say which is too big
        # instead of failing later on an opaque GL error.
        self.max_texture_px = int(ctx.info.get("GL_MAX_TEXTURE_SIZE", 0)) or None
        self.max_views = MAX_VIEWS_PER_DRAW
        self._progs: dict[str, Any] = {}
        self._gpu: list[GroupBuffers] = []
        self._textures: list[Any] = []
        for per_level in self._levels:
            g = per_level[0]
            baked = g.kind == "colour" and g.uv is not None
            self._gpu.append(GroupBuffers(ctx, self._program("colour_texture" if baked else g.kind), per_level))
            self._textures.append(group_texture(ctx, self._mgl, g, self.max_texture_px))
        self._ubo = ctx.buffer(reserve=self.max_views * 96)
        self._cull = bool(cull_faces)
        self.gl_info = {k: ctx.info[k] for k in ("GL_VENDOR", "GL_RENDERER", "GL_VERSION")}

    def _program(self, kind: str):
        if kind not in self._progs:
            prog = self._ctx.program(vertex_shader=vertex_shader(kind, MAX_VIEWS_PER_DRAW),
                                     fragment_shader=fragment_shader(kind, self.shading, MAX_VIEWS_PER_DRAW))
            prog["Views"].binding = 0
            self._progs[kind] = prog
        return self._progs[kind]

    def _id_program(self):
        if "id" not in self._progs:
            prog = self._ctx.program(vertex_shader=id_vertex_shader(MAX_VIEWS_PER_DRAW),
                                     fragment_shader=id_fragment_shader())
            prog["Views"].binding = 0
            self._progs["id"] = prog
        return self._progs["id"]

    def info(self) -> dict[str, Any]:
        return {"backend": self.backend, "gl_vendor": self.gl_info["GL_VENDOR"],
                "gl_renderer": self.gl_info["GL_RENDERER"], "gl_version": self.gl_info["GL_VERSION"],
                "samples": self.samples, "chunks": len(self.chunks), "chunk_cell_m": self.chunks.cell_m,
                "level_triangles": list(self.level_triangles)}

    def _target(self, w: int, h: int, n: int, samples: int | None = None) -> RenderTarget:
        samples = self.samples if samples is None else samples
        key = (w, h, n, samples)
        if key in self._targets:
            self._targets.move_to_end(key)
            return self._targets[key]
        target = RenderTarget(self._ctx, w, h, n, samples)
        self._targets[key] = target
        while len(self._targets) > 4:
            _, old = self._targets.popitem(last=False)
            old.release()
        return target

    # -- rendering --------------------------------------------------------------------------------
    def _render(self, T: np.ndarray, camera: Camera, depth: bool, max_triangles_per_px: float | None) -> RenderOutput:
        w, h = int(camera.width), int(camera.height)
        if self.max_texture_px is not None and max(w, h) > self.max_texture_px:
            raise RendererError(f"a {w}x{h} px render is larger than this OpenGL's GL_MAX_TEXTURE_SIZE "
                                f"{self.max_texture_px}")
        n = T.shape[0]
        rgb = self._alloc_rgb((n, h, w, 3))
        mask = np.empty((n, h, w), dtype=bool)
        depth_m = np.empty((n, h, w), dtype=np.float32) if depth else None
        stats = {"views": n, "commands": 0, "triangles": 0, "chunks": len(self.chunks)}
        def batch(s: int, e: int) -> None:
            self._render_batch(T[s:e], camera, rgb[s:e], mask[s:e], None if depth_m is None else depth_m[s:e], stats,
                               max_triangles_per_px)

        self._in_batches(n, w, h, batch, "rendering")
        self.last_stats = stats
        return RenderOutput(rgb, mask, depth_m)

    def _in_batches(self, n: int, w: int, h: int, batch, what: str) -> None:
        """batch(s, e) for consecutive ranges of the n views, each as many as one draw holds, in
        the renderer's context; errors other than RendererError come back as RendererError."""
        per_draw = max(1, min(self.max_views, self.max_layers, MAX_PIXELS_PER_DRAW // (w * h)))
        try:
            with self._ctx:
                for s in range(0, n, per_draw):
                    batch(s, min(n, s + per_draw))
        except RendererError:
            raise
        except Exception as err:
            raise RendererError(f"{what} failed: {type(err).__name__}: {err}") from err

    def _alloc_rgb(self, shape: tuple[int, ...]) -> np.ndarray:
        if self.pinned_memory:
            import torch

            return torch.empty(shape, dtype=torch.uint8, pin_memory=True).numpy()
        return np.empty(shape, dtype=np.uint8)

    def _render_batch(self, T: np.ndarray, camera: Camera, rgb: np.ndarray, mask: np.ndarray,
                      depth_m: np.ndarray | None, stats: dict, max_triangles_per_px: float | None = None) -> None:
        n = T.shape[0]
        w, h = int(camera.width), int(camera.height)
        world_from_cam = invert_pose(T)
        plans = self.planner.plan(T, camera, world_from_cam[:, :3, 3], self.znear, self.zfar, max_triangles_per_px)
        target = self._target(w, h, n)
        self._draw(T, world_from_cam, camera, target, plans, stats)

        target.layers.resolve(n)
        target.layers.read_colour(target.buffer)  # (n, h, w, 4): all views in one readback
        out = cv2.cvtColor(target.buffer.reshape(n * h, w, 4), cv2.COLOR_RGBA2RGB, dst=rgb.reshape(n * h, w, 3))
        assert out.ctypes.data == rgb.ctypes.data  # written in place (pinned memory stays pinned)
        np.greater_equal(target.buffer[..., 3], 128, out=mask)
        if depth_m is not None:
            d = np.empty((n, h, w), dtype=np.float32)
            target.layers.read_depth(d)
            zn, zf = self.znear, self.zfar
            with np.errstate(divide="ignore", invalid="ignore"):
                z = 2.0 * zn * zf / (zf + zn - (2.0 * d - 1.0) * (zf - zn))
            depth_m[...] = np.where(d < 1.0, z, 0.0)

    def _draw(self, T: np.ndarray, world_from_cam: np.ndarray, camera: Camera, target: RenderTarget,
              plans: list[GroupDraws], stats: dict | None, ids: bool = False) -> None:
        """Draw a batch's plans (DrawPlanner.plan) into ``target``: colour, or chunk ids (``ids``).
        ``world_from_cam``: the inverse of the batch's poses ``T``."""
        ctx, mgl = self._ctx, self._mgl
        w, h = int(camera.width), int(camera.height)

        # Per-view block (std140): clip_from_world, eye, optical axis.
        self._ubo.write(views_block(T, world_from_cam, camera, self.znear, self.zfar, self.max_views).tobytes())
        self._ubo.bind_to_uniform_block(0)

        target.fbo.use()
        ctx.viewport = (0, 0, w, h)
        ctx.clear(*(0.0, 0.0, 0.0) if ids else self.bg_color, 0.0, depth=1.0)
        ctx.enable_only(mgl.DEPTH_TEST | (mgl.CULL_FACE if self._cull else 0))
        ctx.front_face = "cw"  # image rows run up the framebuffer: front faces wind clockwise
        ctx.cull_face = "back"
        for gi, draws in enumerate(plans):
            views, cmds, chunk_of = draws.views, draws.commands, draws.chunks
            if len(cmds) == 0:
                continue
            gpu = self._gpu[gi]
            if ids:
                gpu.upload(views, cmds, chunk_of)
                gpu.id_array(ctx, self._id_program()).render_indirect(gpu.commands, mgl.TRIANGLES, count=len(cmds))
                continue
            gpu.upload(views, cmds)
            prog = gpu.vao.program
            if prog.get("factor", None) is not None:
                prog["factor"].value = tuple(float(x) for x in self._levels[gi][0].factor)
            if self._textures[gi] is not None:
                self._textures[gi].use(location=0)
                prog["tex"].value = 0
            gpu.vao.render_indirect(gpu.commands, mgl.TRIANGLES, count=len(cmds))
            if stats is not None:
                stats["commands"] += len(cmds)
                stats["triangles"] += int((cmds[:, 0].astype(np.int64) // 3 * cmds[:, 1]).sum())

    # -- chunk ids -----------------------------------------------------------------------------
    def chunk_ids(self, cam_from_world: np.ndarray, camera: Camera,
                  max_triangles_per_px: float | None = None) -> np.ndarray:
        """(N, 4, 4) OpenCV cam_from_world -> (N, H, W) int32: the map chunk (index into
        ``chunks``) whose surface each pixel shows, -1 on the background. The chunks and their
        levels of detail are those :meth:`render` draws at the same budget, so the ids cover
        exactly the pixels of its mask (that of a render without MSAA: the ids are drawn with
        one sample). What a view actually sees of the map, chunk by chunk: the measure of
        occlusion culling (benchmarks/bench_render.py --visibility)."""
        T, budget = self._check_call("chunk_ids", cam_from_world, camera, max_triangles_per_px)
        w, h = int(camera.width), int(camera.height)
        out = np.empty((len(T), h, w), dtype=np.int32)

        def batch(s: int, e: int) -> None:
            world_from_cam = invert_pose(T[s:e])
            target = self._target(w, h, e - s, samples=0)  # ids must not be averaged
            plans = self.planner.plan(T[s:e], camera, world_from_cam[:, :3, 3], self.znear, self.zfar, budget)
            self._draw(T[s:e], world_from_cam, camera, target, plans, None, ids=True)
            target.layers.read_colour(target.buffer)
            b = target.buffer.astype(np.int32)
            out[s:e] = (b[..., 0] | (b[..., 1] << 8) | (b[..., 2] << 16)) - 1

        self._in_batches(len(T), w, h, batch, "rendering chunk ids")
        return out

    # -- lifetime ----------------------------------------------------------------------------
    def close(self) -> None:
        """Free the GL context (in the creating thread). Idempotent."""
        if self._closed:
            return
        if threading.get_ident() != self._thread and self._ctx is not None:
            raise RendererError("Renderer.close must run in the thread that created the renderer "
                                "(EGL contexts are bound to their thread)")
        self._closed = True
        ctx, self._ctx = self._ctx, None
        if ctx is not None:
            ctx.release()  # frees every object of the context with it

    def __del__(self) -> None:
        try:
            if getattr(self, "_closed", True) or self._ctx is None:
                return
            if threading.get_ident() == self._thread:
                self.close()
            else:
                _ORPHANS.append(self._ctx)
                self._ctx = None
        except Exception:
            pass
