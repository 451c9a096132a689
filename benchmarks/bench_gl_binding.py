"""Which GL binding for the batched renderer: moderngl (own EGL context) or PyOpenGL inside
pyrender's EGL context. The same shaders, mesh, views and layered target (one texture-array
layer per view) in both; prints per view the time of one instanced draw of all views plus one
RGBA readback of the array, and the cost of one small draw call (API overhead), medians over
interleaved rounds.

    python benchmarks/bench_gl_binding.py --mesh runs/sun3d/mesh.ply [--short-side 120] [--views 48]
"""
from __future__ import annotations

import argparse
import ctypes
import os
import time

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402
import trimesh  # noqa: E402

from mcloc_ros.geometry import Camera, invert_pose, look_at, perturb_poses  # noqa: E402
from mcloc_ros.render import shaders  # noqa: E402
from mcloc_ros.render.batched import MAX_VIEWS_PER_DRAW  # noqa: E402
from mcloc_ros.render.gl_resources import clip_from_cam  # noqa: E402
from mcloc_ros.render.meshdata import draw_groups  # noqa: E402

SMALL_DRAWS = 400


def _views(mesh: trimesh.Trimesh, n: int, seed: int = 0) -> np.ndarray:
    """n cam_from_world around a camera 1.5 m from the mesh's centre looking at it."""
    c = mesh.bounds.mean(0)
    eye = c + np.array([0.0, 0.0, -1.5])
    base = look_at(eye, c, up=np.array([0.0, -1.0, 0.0]))
    return invert_pose(perturb_poses(np.repeat(base[None], n, 0), np.random.default_rng(seed), 0.1, 0.03, 5.0, "y"))


def _block(T: np.ndarray, cam: Camera) -> np.ndarray:
    """The per-view uniform block of shaders.py (std140)."""
    n = len(T)
    M = np.einsum("ij,njk->nik", clip_from_cam(cam, 0.05, 1000.0), T)
    wfc = invert_pose(T)
    mv = MAX_VIEWS_PER_DRAW
    b = np.zeros(mv * 24, np.float32)
    b[: n * 16] = M.transpose(0, 2, 1).reshape(-1)
    b[mv * 16: mv * 16 + n * 4] = np.c_[wfc[:, :3, 3], np.ones(n)].reshape(-1)
    b[mv * 20: mv * 20 + n * 4] = np.c_[wfc[:, :3, 2], np.zeros(n)].reshape(-1)
    return b


class ModernGL:
    name = "moderngl (own EGL context)"

    def __init__(self, g, size, n):
        import moderngl

        from mcloc_ros.render import glcalls

        self.mgl = moderngl
        self.ctx = moderngl.create_standalone_context(backend="egl", require=430)
        ctx = self.ctx
        self.prog = ctx.program(vertex_shader=shaders.vertex_shader("colour", MAX_VIEWS_PER_DRAW),
                                fragment_shader=shaders.fragment_shader("colour", "flat", MAX_VIEWS_PER_DRAW))
        self.prog["Views"].binding = 0
        self.prog["factor"].value = (1.0, 1.0, 1.0, 1.0)
        self.vbo = ctx.buffer(g.positions.tobytes())
        self.cbo = ctx.buffer(g.colours.tobytes())
        self.views = ctx.buffer(np.arange(n, dtype="i4").tobytes())
        self.ibo = ctx.buffer(g.faces.tobytes())
        self.vao = ctx.vertex_array(self.prog, [(self.vbo, "3f", "in_pos"), (self.cbo, "4f1", "in_colour"),
                                                (self.views, "1i/i", "in_view")], index_buffer=self.ibo,
                                    index_element_size=4)
        self.ubo = ctx.buffer(reserve=MAX_VIEWS_PER_DRAW * 96)
        # moderngl has no depth texture arrays: the layered target's textures come from raw GL
        # (allocation only; every per-frame call below goes through moderngl).
        self.target = glcalls.LayeredTarget(size[0], size[1], n, 0)
        self.fbo = ctx.detect_framebuffer(self.target.fbo)
        self.size = size
        self.buf = np.empty((n, size[1], size[0], 4), np.uint8)

    def frame(self, block, n, n_indices):
        ctx, mgl = self.ctx, self.mgl
        self.ubo.write(block.tobytes())
        self.ubo.bind_to_uniform_block(0)
        self.fbo.use()
        ctx.viewport = (0, 0) + self.size
        ctx.clear(0, 0, 0, 0, depth=1.0)
        ctx.enable_only(mgl.DEPTH_TEST)
        ctx.front_face = "cw"
        self.vao.render(mgl.TRIANGLES, vertices=n_indices, instances=n)
        self.target.read_colour(self.buf)
        return self.buf

    def small_draws(self):
        for i in range(SMALL_DRAWS):
            self.vao.render(self.mgl.TRIANGLES, vertices=300, first=300 * i, instances=1)
        self.target.read_colour(self.buf)


class PyOpenGLInPyrender:
    name = "PyOpenGL in pyrender's EGL context"

    def __init__(self, g, size, n):
        import pyrender
        from OpenGL import GL

        self.GL = GL
        self.r = pyrender.OffscreenRenderer(64, 64)
        self.r._platform.make_current()

        def compile_(src, kind):
            s = GL.glCreateShader(kind)
            GL.glShaderSource(s, src)
            GL.glCompileShader(s)
            if not GL.glGetShaderiv(s, GL.GL_COMPILE_STATUS):
                raise RuntimeError(GL.glGetShaderInfoLog(s))
            return s

        self.prog = GL.glCreateProgram()
        GL.glAttachShader(self.prog, compile_(shaders.vertex_shader("colour", MAX_VIEWS_PER_DRAW), GL.GL_VERTEX_SHADER))
        GL.glAttachShader(self.prog, compile_(shaders.fragment_shader("colour", "flat", MAX_VIEWS_PER_DRAW),
                                              GL.GL_FRAGMENT_SHADER))
        GL.glLinkProgram(self.prog)
        GL.glUseProgram(self.prog)
        GL.glUniformBlockBinding(self.prog, GL.glGetUniformBlockIndex(self.prog, "Views"), 0)
        GL.glUniform4f(GL.glGetUniformLocation(self.prog, "factor"), 1, 1, 1, 1)
        self.vao = GL.glGenVertexArrays(1)
        GL.glBindVertexArray(self.vao)

        def attrib(data, name, size, gltype, normalized=False, integer=False, divisor=0):
            buf = GL.glGenBuffers(1)
            GL.glBindBuffer(GL.GL_ARRAY_BUFFER, buf)
            GL.glBufferData(GL.GL_ARRAY_BUFFER, data.nbytes, data, GL.GL_STATIC_DRAW)
            loc = GL.glGetAttribLocation(self.prog, name)
            GL.glEnableVertexAttribArray(loc)
            if integer:
                GL.glVertexAttribIPointer(loc, size, gltype, 0, None)
            else:
                GL.glVertexAttribPointer(loc, size, gltype, normalized, 0, None)
            GL.glVertexAttribDivisor(loc, divisor)

        attrib(g.positions, "in_pos", 3, GL.GL_FLOAT)
        attrib(g.colours, "in_colour", 4, GL.GL_UNSIGNED_BYTE, normalized=True)
        attrib(np.arange(n, dtype=np.int32), "in_view", 1, GL.GL_INT, integer=True, divisor=1)
        ibo = GL.glGenBuffers(1)
        GL.glBindBuffer(GL.GL_ELEMENT_ARRAY_BUFFER, ibo)
        GL.glBufferData(GL.GL_ELEMENT_ARRAY_BUFFER, g.faces.nbytes, g.faces, GL.GL_STATIC_DRAW)
        self.ubo = GL.glGenBuffers(1)
        GL.glBindBuffer(GL.GL_UNIFORM_BUFFER, self.ubo)
        GL.glBufferData(GL.GL_UNIFORM_BUFFER, MAX_VIEWS_PER_DRAW * 96, None, GL.GL_DYNAMIC_DRAW)
        self.fbo = GL.glGenFramebuffers(1)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, self.fbo)
        col, dep = GL.glGenTextures(2)
        layers = ((col, GL.GL_RGBA8, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE, GL.GL_COLOR_ATTACHMENT0),
                  (dep, GL.GL_DEPTH_COMPONENT32F, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT, GL.GL_DEPTH_ATTACHMENT))
        for tex, internal, fmt, typ, att in layers:
            GL.glBindTexture(GL.GL_TEXTURE_2D_ARRAY, tex)
            GL.glTexImage3D(GL.GL_TEXTURE_2D_ARRAY, 0, internal, size[0], size[1], n, 0, fmt, typ, None)
            GL.glTexParameteri(GL.GL_TEXTURE_2D_ARRAY, GL.GL_TEXTURE_MIN_FILTER, GL.GL_NEAREST)
            GL.glFramebufferTexture(GL.GL_FRAMEBUFFER, att, tex, 0)
        self.col = col
        self.size = size
        self.buf = np.empty((n, size[1], size[0], 4), np.uint8)

    def frame(self, block, n, n_indices):
        GL = self.GL
        self.r._platform.make_current()
        GL.glUseProgram(self.prog)
        GL.glBindVertexArray(self.vao)
        GL.glBindBuffer(GL.GL_UNIFORM_BUFFER, self.ubo)
        GL.glBufferSubData(GL.GL_UNIFORM_BUFFER, 0, block.nbytes, block)
        GL.glBindBufferBase(GL.GL_UNIFORM_BUFFER, 0, self.ubo)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, self.fbo)
        GL.glViewport(0, 0, *self.size)
        GL.glClearColor(0, 0, 0, 0)
        GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
        GL.glEnable(GL.GL_DEPTH_TEST)
        GL.glDisable(GL.GL_CULL_FACE)
        GL.glFrontFace(GL.GL_CW)
        GL.glDrawElementsInstanced(GL.GL_TRIANGLES, n_indices, GL.GL_UNSIGNED_INT, None, n)
        self._read()
        return self.buf

    def _read(self):
        GL = self.GL
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        GL.glBindTexture(GL.GL_TEXTURE_2D_ARRAY, self.col)
        GL.glGetTexImage(GL.GL_TEXTURE_2D_ARRAY, 0, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE,
                         self.buf.ctypes.data_as(ctypes.c_void_p))

    def small_draws(self):
        GL = self.GL
        for i in range(SMALL_DRAWS):
            GL.glDrawElementsInstanced(GL.GL_TRIANGLES, 300, GL.GL_UNSIGNED_INT, ctypes.c_void_p(1200 * i), 1)
        self._read()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mesh", required=True, help="a vertex-coloured mesh (e.g. mesh-from-rgbd output)")
    p.add_argument("--short-side", type=int, default=120)
    p.add_argument("--views", type=int, default=48)
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args()
    mesh = trimesh.load(args.mesh, process=False)
    (g,) = draw_groups(trimesh.Scene(mesh), "flat")
    cam = Camera(570.3, 570.3, 320.0, 240.0, 640, 480).with_short_side(args.short_side)
    n = args.views
    size = (cam.width, cam.height)
    T = _views(mesh, n)
    block = _block(T, cam)
    backends = [ModernGL(g, size, n), PyOpenGLInPyrender(g, size, n)]
    images = [b.frame(block, n, 3 * len(g.faces)).copy() for b in backends]
    same = float(np.mean(np.all(images[0] == images[1], axis=-1)))
    times = {b.name: {"frame": [], "small": []} for b in backends}
    for _ in range(args.rounds):
        for b in backends:
            t0 = time.perf_counter()
            b.frame(block, n, 3 * len(g.faces))
            t1 = time.perf_counter()
            b.small_draws()
            t2 = time.perf_counter()
            times[b.name]["frame"].append((t1 - t0) / n)
            times[b.name]["small"].append((t2 - t1) / SMALL_DRAWS)
    print(f"{len(g.faces)} triangles, {n} views at {cam.width}x{cam.height} (one layer each), "
          f"{args.rounds} interleaved rounds; identical pixels between the two: {same:.4f}")
    for name, t in times.items():
        print(f"{name:38s} one instanced draw + readback: {1e3 * np.median(t['frame']):7.2f} ms/view; "
              f"one small draw call: {1e6 * np.median(t['small']):6.1f} us")


if __name__ == "__main__":
    main()
