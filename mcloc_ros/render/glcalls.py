"""The few raw OpenGL calls the batched backend needs beside moderngl (its GL resources,
gl_resources.py, and benchmarks/bench_gl_binding.py use them): layered (texture-array)
depth and multisample attachments, per-layer resolves and whole-array readbacks.

Functions come from eglGetProcAddress, so they dispatch to the context current in this
thread (the renderer's moderngl context, made current around every call).
"""
from __future__ import annotations

import ctypes
import ctypes.util

import numpy as np

__all__ = ["GL", "LayeredTarget"]

TEXTURE_2D_ARRAY = 0x8C1A
TEXTURE_2D_MULTISAMPLE_ARRAY = 0x9102
RGBA8 = 0x8058
RGBA = 0x1908
UNSIGNED_BYTE = 0x1401
DEPTH_COMPONENT32F = 0x8CAC
DEPTH_COMPONENT = 0x1902
FLOAT = 0x1406
FRAMEBUFFER = 0x8D40
READ_FRAMEBUFFER = 0x8CA8
DRAW_FRAMEBUFFER = 0x8CA9
COLOR_ATTACHMENT0 = 0x8CE0
DEPTH_ATTACHMENT = 0x8D00
COLOR_BUFFER_BIT = 0x4000
DEPTH_BUFFER_BIT = 0x0100
NEAREST = 0x2600
TEXTURE_MIN_FILTER = 0x2801
TEXTURE_MAG_FILTER = 0x2800
FRAMEBUFFER_COMPLETE = 0x8CD5
PACK_ALIGNMENT = 0x0D05

_u, _i, _p = ctypes.c_uint, ctypes.c_int, ctypes.c_void_p
_SIGNATURES = {
    "glGenTextures": (None, [_i, _p]),
    "glDeleteTextures": (None, [_i, _p]),
    "glBindTexture": (None, [_u, _u]),
    "glTexParameteri": (None, [_u, _u, _i]),
    "glTexImage3D": (None, [_u, _i, _i, _i, _i, _i, _i, _u, _u, _p]),
    "glTexImage3DMultisample": (None, [_u, _i, _u, _i, _i, _i, ctypes.c_ubyte]),
    "glGenFramebuffers": (None, [_i, _p]),
    "glDeleteFramebuffers": (None, [_i, _p]),
    "glBindFramebuffer": (None, [_u, _u]),
    "glFramebufferTexture": (None, [_u, _u, _u, _i]),
    "glFramebufferTextureLayer": (None, [_u, _u, _u, _i, _i]),
    "glCheckFramebufferStatus": (_u, [_u]),
    "glBlitFramebuffer": (None, [_i, _i, _i, _i, _i, _i, _i, _i, _u, _u]),
    "glGetTexImage": (None, [_u, _i, _u, _u, _p]),
    "glPixelStorei": (None, [_u, _i]),
}


class _Functions:
    """GL entry points by name, resolved once through eglGetProcAddress."""

    def __init__(self) -> None:
        egl = ctypes.CDLL(ctypes.util.find_library("EGL") or "libEGL.so.1")
        get = egl.eglGetProcAddress
        get.restype = ctypes.c_void_p
        get.argtypes = [ctypes.c_char_p]
        for name, (res, args) in _SIGNATURES.items():
            addr = get(name.encode())
            if not addr:
                raise RuntimeError(f"OpenGL function {name} not found")
            setattr(self, name[2:], ctypes.CFUNCTYPE(res, *args)(addr))


_FUNCS: _Functions | None = None


def GL() -> _Functions:
    global _FUNCS
    if _FUNCS is None:
        _FUNCS = _Functions()
    return _FUNCS


def _gen(fn, n: int = 1) -> list[int]:
    ids = (ctypes.c_uint * n)()
    fn(n, ids)
    return list(ids)


def _array_texture(w: int, h: int, layers: int, internal: int, fmt: int, typ: int, samples: int) -> int:
    gl = GL()
    (tex,) = _gen(gl.GenTextures)
    if samples > 1:
        gl.BindTexture(TEXTURE_2D_MULTISAMPLE_ARRAY, tex)
        gl.TexImage3DMultisample(TEXTURE_2D_MULTISAMPLE_ARRAY, samples, internal, w, h, layers, 1)
        gl.BindTexture(TEXTURE_2D_MULTISAMPLE_ARRAY, 0)
    else:
        gl.BindTexture(TEXTURE_2D_ARRAY, tex)
        gl.TexImage3D(TEXTURE_2D_ARRAY, 0, internal, w, h, layers, 0, fmt, typ, None)
        gl.TexParameteri(TEXTURE_2D_ARRAY, TEXTURE_MIN_FILTER, NEAREST)
        gl.TexParameteri(TEXTURE_2D_ARRAY, TEXTURE_MAG_FILTER, NEAREST)
        gl.BindTexture(TEXTURE_2D_ARRAY, 0)
    return tex


def _framebuffer(colour: int, depth: int) -> int:
    gl = GL()
    (fbo,) = _gen(gl.GenFramebuffers)
    gl.BindFramebuffer(FRAMEBUFFER, fbo)
    gl.FramebufferTexture(FRAMEBUFFER, COLOR_ATTACHMENT0, colour, 0)
    gl.FramebufferTexture(FRAMEBUFFER, DEPTH_ATTACHMENT, depth, 0)
    status = gl.CheckFramebufferStatus(FRAMEBUFFER)
    gl.BindFramebuffer(FRAMEBUFFER, 0)
    if status != FRAMEBUFFER_COMPLETE:
        raise RuntimeError(f"layered framebuffer incomplete (status 0x{status:x})")
    return fbo


class LayeredTarget:
    """A w x h x layers render target: RGBA8 and 32-bit float depth texture arrays, layer i
    for view i (gl_Layer), optionally multisampled and then resolved layer by layer.
    ``draw_fbo``: the GL framebuffer to render into."""

    def __init__(self, w: int, h: int, layers: int, samples: int) -> None:
        self.w, self.h, self.layers, self.samples = w, h, layers, samples
        self.colour = _array_texture(w, h, layers, RGBA8, RGBA, UNSIGNED_BYTE, 0)
        self.depth = _array_texture(w, h, layers, DEPTH_COMPONENT32F, DEPTH_COMPONENT, FLOAT, 0)
        self.fbo = _framebuffer(self.colour, self.depth)
        self._textures = [self.colour, self.depth]
        self._fbos = [self.fbo]
        if samples > 1:
            self.ms_colour = _array_texture(w, h, layers, RGBA8, RGBA, UNSIGNED_BYTE, samples)
            self.ms_depth = _array_texture(w, h, layers, DEPTH_COMPONENT32F, DEPTH_COMPONENT, FLOAT, samples)
            self.draw_fbo = _framebuffer(self.ms_colour, self.ms_depth)
            self._read, self._write = _gen(GL().GenFramebuffers, 2)
            self._textures += [self.ms_colour, self.ms_depth]
            self._fbos += [self.draw_fbo, self._read, self._write]
        else:
            self.draw_fbo = self.fbo

    def resolve(self, n: int) -> None:
        """Resolve the first n multisampled layers into the single-sample arrays."""
        if self.samples <= 1:
            return
        gl = GL()
        gl.BindFramebuffer(READ_FRAMEBUFFER, self._read)
        gl.BindFramebuffer(DRAW_FRAMEBUFFER, self._write)
        for i in range(n):
            gl.FramebufferTextureLayer(READ_FRAMEBUFFER, COLOR_ATTACHMENT0, self.ms_colour, 0, i)
            gl.FramebufferTextureLayer(READ_FRAMEBUFFER, DEPTH_ATTACHMENT, self.ms_depth, 0, i)
            gl.FramebufferTextureLayer(DRAW_FRAMEBUFFER, COLOR_ATTACHMENT0, self.colour, 0, i)
            gl.FramebufferTextureLayer(DRAW_FRAMEBUFFER, DEPTH_ATTACHMENT, self.depth, 0, i)
            gl.BlitFramebuffer(0, 0, self.w, self.h, 0, 0, self.w, self.h, COLOR_BUFFER_BIT | DEPTH_BUFFER_BIT, NEAREST)
        gl.BindFramebuffer(READ_FRAMEBUFFER, 0)
        gl.BindFramebuffer(DRAW_FRAMEBUFFER, 0)

    def read_colour(self, out: np.ndarray) -> None:
        """All layers as (layers, h, w, 4) uint8 into ``out`` (C-contiguous), rows bottom-up."""
        self._read_array(self.colour, RGBA, UNSIGNED_BYTE, out, np.uint8, 4)

    def read_depth(self, out: np.ndarray) -> None:
        """All layers' window depth in [0, 1] as (layers, h, w) float32 into ``out``."""
        self._read_array(self.depth, DEPTH_COMPONENT, FLOAT, out, np.float32, 1)

    def _read_array(self, tex: int, fmt: int, typ: int, out: np.ndarray, dtype, comps: int) -> None:
        assert out.dtype == dtype and out.flags.c_contiguous and out.size == self.layers * self.h * self.w * comps
        gl = GL()
        gl.PixelStorei(PACK_ALIGNMENT, 1)
        gl.BindTexture(TEXTURE_2D_ARRAY, tex)
        gl.GetTexImage(TEXTURE_2D_ARRAY, 0, fmt, typ, out.ctypes.data)
        gl.BindTexture(TEXTURE_2D_ARRAY, 0)

    def release(self) -> None:
        gl = GL()
        ids = (ctypes.c_uint * len(self._fbos))(*self._fbos)
        gl.DeleteFramebuffers(len(self._fbos), ids)
        tids = (ctypes.c_uint * len(self._textures))(*self._textures)
        gl.DeleteTextures(len(self._textures), tids)
        self._fbos, self._textures = [], []
