"""The batched backend's GL resources (moderngl, plus glcalls.py for the layered targets):
render targets, one draw group's buffers and texture, the per-view uniform block, the
projection.

OpenGL conventions: the projection maps OpenCV pixels (centres at integers) to window
coordinates (centres at i + 0.5) with image rows counted from the bottom of the framebuffer,
so the readback is top-down as it comes; textures are uploaded bottom row first.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from ..geometry import Camera
from .base import RendererError
from .glcalls import LayeredTarget
from .meshdata import DrawGroup

__all__ = ["import_moderngl", "clip_from_cam", "views_block", "RenderTarget", "GroupBuffers", "group_texture"]


def import_moderngl():
    """The moderngl module (RendererError naming the fix where it does not import)."""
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


def views_block(cam_from_world: np.ndarray, world_from_cam: np.ndarray, camera: Camera, znear: float, zfar: float,
                max_views: int) -> np.ndarray:
    """The per-view uniform block (std140) of N <= max_views views, (max_views * 24,) float32:
    clip_from_world (mat4 columns), eye (world, m) and optical axis of each view.
    ``world_from_cam``: the inverse of the (N, 4, 4) OpenCV ``cam_from_world``."""
    n = cam_from_world.shape[0]
    eyes = world_from_cam[:, :3, 3]
    M = np.einsum("ij,njk->nik", clip_from_cam(camera, znear, zfar), cam_from_world)
    mv = max_views
    block = np.zeros((mv * 24,), dtype=np.float32)
    block[: n * 16] = M.transpose(0, 2, 1).reshape(-1)  # mat4 columns
    block[mv * 16: mv * 16 + n * 4] = np.c_[eyes, np.ones(n)].reshape(-1)
    block[mv * 20: mv * 20 + n * 4] = np.c_[world_from_cam[:, :3, 2], np.zeros(n)].reshape(-1)
    return block


class RenderTarget:
    """The render target of one batch shape: a LayeredTarget of w x h x n, the moderngl
    framebuffer that draws into it, and the readback buffer."""

    def __init__(self, ctx, w: int, h: int, n: int, samples: int) -> None:
        self.layers = LayeredTarget(w, h, n, samples)
        self.fbo = ctx.detect_framebuffer(self.layers.draw_fbo)
        self.size = (w, h)
        self.buffer = np.empty((n, h, w, 4), dtype=np.uint8)

    def release(self) -> None:
        self.layers.release()


class GroupBuffers:
    """One draw group's buffers: every level of detail in one vertex and one index buffer
    (laid out as plan.level_offsets says), the per-instance view indices and the indirect draw
    commands of the current call."""

    def __init__(self, ctx, prog, levels: list[DrawGroup]) -> None:
        g = levels[0]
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


def group_texture(ctx, mgl: Any, g: DrawGroup, max_texture_px: int | None):
    """The moderngl texture of a draw group (its image, or a vertex-coloured group's baked
    atlas), None for a group without one; RendererError where the image exceeds
    ``max_texture_px`` (GL_MAX_TEXTURE_SIZE)."""
    baked = g.kind == "colour" and g.uv is not None
    if not (baked or g.kind == "texture"):
        return None
    img = np.ascontiguousarray(np.flip(g.image, axis=0))  # OpenGL rows start at the bottom
    if max_texture_px is not None and max(img.shape[:2]) > max_texture_px:
        raise RendererError(f"the mesh's texture is {img.shape[1]}x{img.shape[0]} px, larger than "
                            f"this OpenGL's GL_MAX_TEXTURE_SIZE {max_texture_px}: downscale it")
    tex = ctx.texture((img.shape[1], img.shape[0]), 4, img.tobytes())
    if baked:  # bake.py: one patch per triangle, sampled inside it; no mipmaps (they would mix patches)
        tex.filter = (mgl.LINEAR, mgl.LINEAR)
        tex.repeat_x = tex.repeat_y = False
    else:
        tex.build_mipmaps()
        tex.filter = (mgl.LINEAR_MIPMAP_LINEAR, mgl.LINEAR)
        tex.repeat_x = tex.repeat_y = True
    return tex
