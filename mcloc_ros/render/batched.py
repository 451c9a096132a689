"""The batched backend: every view of a call drawn with one multi-draw per draw group into a
texture array (one layer per view), one colour readback (moderngl over headless EGL).

Per call: the views' frusta select the map chunks they meet (per view); each (chunk, view)
pair picks the coarsest level of detail whose triangles still put ``lod_triangles_per_pixel``
triangles on each pixel of a surface facing the view at the chunk's nearest point (coarser
where a view must meet a detail budget). Every level of a group lives in one vertex and index buffer, so
one glMultiDrawElementsIndirect draws all (chunk, level) ranges of the call front to back
(in the chunks' fixed order with the experimental halo); each command's instances are the views
that see the chunk at that level (a per-instance view index), and each view draws
into its own layer of a texture-array target (see shaders.py), so that a view renders the
same whatever else is in its batch. Colour and coverage come back in one RGBA readback of the
whole array (alpha = coverage); depth only when asked. The same plan can draw, instead of
colour, the index of the chunk each pixel shows (chunk_ids: a measuring tool).

OpenGL conventions stay in here, in shaders.py and in _gl.py: the projection maps OpenCV
pixels (centres at integers) to window coordinates (centres at i + 0.5) with image rows
counted from the bottom of the framebuffer, so the readback is top-down as it comes.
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
from ._gl import LayeredTarget
from .base import EGL_PACKAGES, RendererBase, RendererError, RenderOutput
from .chunks import box_distances, boxes_in_frusta, choose_cell_size, frustum_planes, partition
from .bake import bake_levels, bakeable
from .lod import MAX_LEVELS, build_levels, content_key, default_cache_dir
from .meshdata import DrawGroup, draw_groups
from .shaders import fragment_shader, id_fragment_shader, id_vertex_shader, vertex_shader

__all__ = ["BatchedRenderer"]

BUDGET_RULES = ("floor", "density")
REGULAR_LEVELS = 7  # "density": levels 0..6 (to 1/64) for a view that fits in them; the deeper ones for maps
MAX_VIEWS_PER_DRAW = 256  # per-view block: 256 x 96 bytes, well inside a 64 KiB uniform block
MAX_PIXELS_PER_DRAW = 8 << 20  # a bigger batch is drawn in several
# Contexts of renderers collected outside their thread (released at process exit).
_ORPHANS: list[Any] = []


def _import_moderngl():
    try:
        import moderngl
    except Exception as err:
        raise RendererError(f"cannot import moderngl ({err}): pip install moderngl, or use backend='pyrender'") from err
    return moderngl


def clip_from_cam(camera: Camera, znear: float, zfar: float) -> np.ndarray:
    """(4, 4) OpenCV camera coordinates -> clip coordinates whose NDC put pixel (u, v) of
    OpenCV (centre at integers) at window (u + 0.5, v + 0.5), rows counted from the bottom."""
    w, h = float(camera.width), float(camera.height)
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * camera.fx / w
    P[0, 2] = 2.0 * (camera.cx + 0.5) / w - 1.0
    P[1, 1] = 2.0 * camera.fy / h
    P[1, 2] = 2.0 * (camera.cy + 0.5) / h - 1.0
    P[2, 2] = (zfar + znear) / (zfar - znear)
    P[2, 3] = -2.0 * zfar * znear / (zfar - znear)
    P[3, 2] = 1.0
    return P


class _Target:
    """The render target of one batch shape: a LayeredTarget of w x h x n, the moderngl
    framebuffer that draws into it, and the readback buffer."""

    def __init__(self, ctx, w: int, h: int, n: int, samples: int) -> None:
        self.layers = LayeredTarget(w, h, n, samples)
        self.fbo = ctx.detect_framebuffer(self.layers.draw_fbo)
        self.size = (w, h)
        self.buffer = np.empty((n, h, w, 4), dtype=np.uint8)

    def release(self) -> None:
        self.layers.release()


class _GroupGPU:
    """One draw group's buffers: every level of detail in one vertex and one index buffer
    (level L's indices start at index_offset[L] and are relative to vertex_offset[L]), the
    per-instance view indices and the indirect draw commands of the current call."""

    def __init__(self, ctx, prog, levels: list[DrawGroup]) -> None:
        g = levels[0]
        self.vertex_offset = np.cumsum([0] + [len(lv.positions) for lv in levels[:-1]]).astype(np.int64)
        self.index_offset = 3 * np.cumsum([0] + [len(lv.faces) for lv in levels[:-1]]).astype(np.int64)
        self.buffers = [ctx.buffer(np.concatenate([lv.positions for lv in levels]).astype("f4").tobytes())]
        content = [(self.buffers[0], "3f", "in_pos")]
        if g.kind == "colour":
            self.buffers.append(ctx.buffer(np.concatenate([lv.colours for lv in levels]).astype("u1").tobytes()))
            content.append((self.buffers[-1], "4f1", "in_colour"))
        if g.kind == "texture" or g.uv is not None:  # a texture, or a vertex-coloured group's baked atlas
            self.buffers.append(ctx.buffer(np.concatenate([lv.uv for lv in levels]).astype("f4").tobytes()))
            content.append((self.buffers[-1], "2f", "in_uv"))
        self.views = ctx.buffer(reserve=4096)
        self.commands = ctx.buffer(reserve=4096)
        self.chunk_of = ctx.buffer(reserve=4096)  # per instance: the chunk (the id pass only)
        content.append((self.views, "1i/i", "in_view"))
        self.ibo = ctx.buffer(np.concatenate([lv.faces for lv in levels]).astype("u4").tobytes())
        self.vao = ctx.vertex_array(prog, content, index_buffer=self.ibo, index_element_size=4)
        self.id_vao = None

    def id_array(self, ctx, prog):
        """The vertex array of the chunk-id pass (built on first use)."""
        if self.id_vao is None:
            self.id_vao = ctx.vertex_array(prog, [(self.buffers[0], "3f", "in_pos"), (self.views, "1i/i", "in_view"),
                                                  (self.chunk_of, "1i/i", "in_chunk")],
                                           index_buffer=self.ibo, index_element_size=4)
        return self.id_vao

    def upload(self, views: np.ndarray, commands: np.ndarray, chunks: np.ndarray | None = None) -> None:
        pairs = [(self.views, views.astype("i4")), (self.commands, commands.astype("u4"))]
        if chunks is not None:
            pairs.append((self.chunk_of, chunks.astype("i4")))
        for buf, data in pairs:
            if buf.size < data.nbytes:
                buf.orphan(max(data.nbytes, 2 * buf.size))
            buf.write(data.tobytes())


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
    preset; docs/RESULTS.md, "A detail budget spent where the view needs it"): a view that would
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
        self.n_levels = max(len(lv) for lv in self._levels)
        self.level_triangles = [sum(len(lv[min(L, len(lv) - 1)].faces) for lv in self._levels)
                                for L in range(self.n_levels)]

        # -- GL
        moderngl = _import_moderngl()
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
        self._gpu: list[_GroupGPU] = []
        self._textures: list[Any] = []
        for per_level in self._levels:
            g = per_level[0]
            baked = g.kind == "colour" and g.uv is not None
            self._gpu.append(_GroupGPU(ctx, self._program("colour_texture" if baked else g.kind), per_level))
            tex = None
            if baked or g.kind == "texture":
                img = np.ascontiguousarray(np.flip(g.image, axis=0))  # OpenGL rows start at the bottom
                if self.max_texture_px is not None and max(img.shape[:2]) > self.max_texture_px:
                    raise RendererError(f"the mesh's texture is {img.shape[1]}x{img.shape[0]} px, larger than "
                                        f"this OpenGL's GL_MAX_TEXTURE_SIZE {self.max_texture_px}: downscale it")
                tex = ctx.texture((img.shape[1], img.shape[0]), 4, img.tobytes())
                if baked:  # bake.py: one patch per triangle, sampled inside it; no mipmaps (they would mix patches)
                    tex.filter = (self._mgl.LINEAR, self._mgl.LINEAR)
                    tex.repeat_x = tex.repeat_y = False
                else:
                    tex.build_mipmaps()
                    tex.filter = (self._mgl.LINEAR_MIPMAP_LINEAR, self._mgl.LINEAR)
                    tex.repeat_x = tex.repeat_y = True
            self._textures.append(tex)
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

    def _target(self, w: int, h: int, n: int, samples: int | None = None) -> _Target:
        samples = self.samples if samples is None else samples
        key = (w, h, n, samples)
        if key in self._targets:
            self._targets.move_to_end(key)
            return self._targets[key]
        target = _Target(self._ctx, w, h, n, samples)
        self._targets[key] = target
        while len(self._targets) > 4:
            _, old = self._targets.popitem(last=False)
            old.release()
        return target

    # -- planning --------------------------------------------------------------------------------
    def _levels_for(self, eyes: np.ndarray, camera: Camera, visible: np.ndarray,
                    max_triangles_per_px: float | None = None) -> np.ndarray:
        """(N, C) level of detail per view and chunk; ``visible`` (N, C): the chunks each view's
        frustum meets (what the detail budget counts)."""
        C = len(self.chunks)
        if self.n_levels == 1:
            return np.zeros((len(eyes), C), dtype=np.int64)
        # A surface facing the view at distance d covers area * f^2 / d^2 pixels, and level L
        # puts n_L of its triangles on them: draw the coarsest level that keeps at least
        # lod_triangles_per_pixel triangles on each of those pixels.
        # Distances: "density" to the chunk's own surface, "floor" (the rule until stop 31) to the
        # bounds of all it draws.
        boxes = self.chunks.boxes if self.budget_rule == "floor" else self.chunks.surface_boxes
        d2 = box_distances(eyes, boxes) ** 2  # (N, C) m^2
        need = self.lod_triangles_per_pixel * self.chunks.area_m2 * float(camera.fx) * float(camera.fy)  # (C,)
        regular = min(self.n_levels, REGULAR_LEVELS) - 1
        top = self.n_levels - 1 if self.budget_rule == "floor" else regular
        level = self._coarsest_with(d2, need[None], top)
        if max_triangles_per_px is None:
            return level
        cap = max_triangles_per_px * float(camera.width) * float(camera.height)
        tri = self.chunks.triangles  # (L, C)
        if self.budget_rule == "floor":
            # No finer than the finest level at which all the chunks the view sees hold at most
            # the budget's triangles (the coarsest level if none does).
            seen = visible.astype(np.float64) @ tri.T.astype(np.float64)  # (N, L)
            fits = seen <= cap
            floor = np.where(fits.any(axis=1), np.argmax(fits, axis=1), self.n_levels - 1)
            return np.maximum(level, floor[:, None])
        # "density": a view that would draw more than the budget lowers the density target for
        # all its chunks until it fits. Over the regular levels (to 1/64) first; a view that does
        # not fit even with every chunk at 1/64 (a map's other rooms in view) is planned over all
        # the levels, down to 1/512, and everything at the coarsest if nothing fits.
        cols = np.arange(C)[None]
        drawn = lambda rows: (visible[rows] * tri[level[rows], cols]).sum(axis=1)  # noqa: E731
        over = np.flatnonzero(drawn(slice(None)) > cap)
        deep = over[(visible[over] * tri[regular][None]).sum(axis=1) > cap]
        for rows, coarsest in ((np.setdiff1d(over, deep), regular), (deep, self.n_levels - 1)):
            # The regular rows are over at scale 1 already (planned over the same levels above).
            step = 0.5 ** 0.5
            scale = 1.0 if coarsest > regular else step
            while len(rows) and scale > 1e-6 * step:
                level[rows] = self._coarsest_with(d2[rows], scale * need[None], coarsest)
                rows = rows[drawn(rows) > cap]
                scale *= step
            level[rows] = coarsest
        return level

    def _coarsest_with(self, d2: np.ndarray, need: np.ndarray, top: int) -> np.ndarray:
        """(N, C) squared distances, (N or 1, C) density targets -> the coarsest level L <= top
        whose n_L triangles keep d2 * n_L >= need (level 0 where none does)."""
        level = np.zeros(d2.shape, dtype=np.int64)
        for L in range(1, top + 1):
            n_L = self.chunks.triangles[L][None]
            level[(d2 * n_L >= need) & (n_L > 0)] = L
        return level

    def _plan(self, T: np.ndarray, camera: Camera, eyes: np.ndarray,
              max_triangles_per_px: float | None = None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per group: (views (M,) int32, commands (K, 5) uint32, chunks (M,) int32) of the
        multi-draw: one command (count, instances, first index, base vertex, base instance) per
        (chunk, level) that some view draws, nearest chunk first (with the halo: in the chunks'
        fixed order); its instances are views[base : base + instances], each drawing chunk
        chunks[base + i] (the chunk-id pass's per-instance attribute)."""
        planes = frustum_planes(T, camera, self.znear, self.zfar)
        visible = boxes_in_frusta(planes, self.chunks.boxes)  # (N, C)
        level = self._levels_for(eyes, camera, visible, max_triangles_per_px)
        if self.chunk_halo:
            # The chunks some view sees, in their fixed order: a view's draw order, and so how the
            # halo's overlaps (near depth ties) resolve, does not depend on the rest of its batch
            # (front to back per call was measured no faster on llvmpipe).
            order = np.flatnonzero(visible.any(axis=0))
        else:
            dist = np.where(visible, box_distances(eyes, self.chunks.boxes), np.inf).min(axis=0)
            order = np.argsort(dist, kind="stable")  # front to back (early depth test)
        out = []
        for gi, per_level in enumerate(self._levels):
            gpu = self._gpu[gi]
            lv = np.minimum(level, len(per_level) - 1)[:, order]  # (N, C') in drawing order
            nl = len(per_level)
            # One-hot (C', L, N): view n draws chunk order[c'] at level L.
            sel = np.zeros((len(order), nl, len(eyes)), dtype=bool)
            cc, nn = np.nonzero(visible[:, order].T)
            sel[cc, lv[nn, cc], nn] = True
            offs = np.stack([self.chunks.offsets[gi][L] for L in range(nl)])  # (L, C + 1)
            faces = (offs[:, 1:] - offs[:, :-1])[:, order].T  # (C', L)
            sel &= (faces > 0)[:, :, None]
            c_idx, l_idx, views = np.nonzero(sel)
            if len(views) == 0:
                out.append((np.zeros(0, np.int32), np.zeros((0, 5), np.uint32), np.zeros(0, np.int32)))
                continue
            key = c_idx * nl + l_idx
            starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
            counts = np.diff(np.r_[starts, len(key)])
            c_cmd, l_cmd = c_idx[starts], l_idx[starts]
            first = gpu.index_offset[l_cmd] + 3 * offs[l_cmd, order[c_cmd]]
            cmds = np.stack([3 * faces[c_cmd, l_cmd], counts, first, gpu.vertex_offset[l_cmd], starts], axis=1)
            out.append((views.astype(np.int32), cmds.astype(np.uint32), np.repeat(order[c_cmd], counts).astype(np.int32)))
        return out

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
        plans = self._plan(T, camera, world_from_cam[:, :3, 3], max_triangles_per_px)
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

    def _draw(self, T: np.ndarray, world_from_cam: np.ndarray, camera: Camera, target: _Target, plans: list,
              stats: dict | None, ids: bool = False) -> None:
        """Draw a batch's plans (_plan) into ``target``: colour, or chunk ids (``ids``).
        ``world_from_cam``: the inverse of the batch's poses ``T``."""
        ctx, mgl = self._ctx, self._mgl
        n = T.shape[0]
        w, h = int(camera.width), int(camera.height)
        eyes = world_from_cam[:, :3, 3]

        # Per-view block (std140): clip_from_world, eye, optical axis.
        M = np.einsum("ij,njk->nik", clip_from_cam(camera, self.znear, self.zfar), T)
        mv = self.max_views
        block = np.zeros((mv * 24,), dtype=np.float32)
        block[: n * 16] = M.transpose(0, 2, 1).reshape(-1)  # mat4 columns
        block[mv * 16: mv * 16 + n * 4] = np.c_[eyes, np.ones(n)].reshape(-1)
        block[mv * 20: mv * 20 + n * 4] = np.c_[world_from_cam[:, :3, 2], np.zeros(n)].reshape(-1)
        self._ubo.write(block.tobytes())
        self._ubo.bind_to_uniform_block(0)

        target.fbo.use()
        ctx.viewport = (0, 0, w, h)
        ctx.clear(*(0.0, 0.0, 0.0) if ids else self.bg_color, 0.0, depth=1.0)
        ctx.enable_only(mgl.DEPTH_TEST | (mgl.CULL_FACE if self._cull else 0))
        ctx.front_face = "cw"  # image rows run up the framebuffer: front faces wind clockwise
        ctx.cull_face = "back"
        for gi, (views, cmds, chunk_of) in enumerate(plans):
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
            plans = self._plan(T[s:e], camera, world_from_cam[:, :3, 3], budget)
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
