"""The synthetic room: 6 x 5 x 2.8 m, plain walls, a textured floor, a door, a window, furniture."""
from __future__ import annotations

import numpy as np
import trimesh

import mcloc_ros.scenes.textures as tx

from .builder import Builder
from .layout import ROOM_SIZE_M


def build_room(rng: np.random.Generator) -> trimesh.Scene:
    """The seeded room (see :mod:`mcloc_ros.scenes`): one textured mesh on one atlas, z up, metres."""
    B = Builder()
    X, Y, Z = ROOM_SIZE_M[0] / 2, ROOM_SIZE_M[1] / 2, ROOM_SIZE_M[2]
    _shell(B, rng, X, Y, Z)
    W = _Walls(B, rng, X, Y)
    order = rng.permutation(4)
    _door_and_window(B, W, rng, order)
    _posters(B, W, rng)
    _furniture(B, W, rng, order)
    _rug(B, rng)
    # Ceiling lamp.
    B.box((-0.25, -0.25, Z - 0.15), (0.25, 0.25, Z), B.plain((0.98, 0.97, 0.9)), faces="+x -x +y -y -z", solid=False)
    return B.build("room", {"kind": "room", "size_m": list(ROOM_SIZE_M)})


def _shell(B: Builder, rng: np.random.Generator, X: float, Y: float, Z: float) -> None:
    """Floor (planks or tiles), ceiling, the four walls (one maybe an accent) and the skirting."""
    wall_palette = [(0.92, 0.91, 0.87), (0.88, 0.84, 0.76), (0.82, 0.84, 0.84), (0.78, 0.84, 0.88),
                    (0.90, 0.86, 0.80), (0.80, 0.86, 0.78)]
    pick = rng.permutation(len(wall_palette))
    walls = [B.plain(tx.jitter(rng, wall_palette[pick[k % 2]], 0.01)) for k in range(4)]
    if rng.random() < 0.5:
        walls[int(rng.integers(4))] = B.plain(tx.jitter(rng, wall_palette[pick[2]], 0.02))  # accent wall
    ceiling = B.plain((0.96, 0.96, 0.95))
    # Floor: wood planks or tiles, 90 px per metre.
    fppm = 90.0
    fh, fw = int(2 * Y * fppm), int(2 * X * fppm)
    if rng.random() < 0.6:
        floor = B.tile(tx.wood(rng, fh, fw, 0.16 * fppm, tx.pick(rng, [(0.62, 0.45, 0.28), (0.75, 0.60, 0.42), (0.45, 0.30, 0.20)]),
                             (1.0 * fppm, 2.2 * fppm)))
    else:
        floor = B.tile(tx.tiles_floor(rng, fh, fw, int(0.4 * fppm)))
    B.quad([(-X, -Y, 0), (X, -Y, 0), (X, Y, 0), (-X, Y, 0)], floor)
    B.quad([(-X, Y, Z), (X, Y, Z), (X, -Y, Z), (-X, -Y, Z)], ceiling)
    # Walls face into the room: 0: y = +Y, 1: x = +X, 2: y = -Y, 3: x = -X.
    B.quad([(-X, Y, 0), (X, Y, 0), (X, Y, Z), (-X, Y, Z)], walls[0])
    B.quad([(X, Y, 0), (X, -Y, 0), (X, -Y, Z), (X, Y, Z)], walls[1])
    B.quad([(X, -Y, 0), (-X, -Y, 0), (-X, -Y, Z), (X, -Y, Z)], walls[2])
    B.quad([(-X, -Y, 0), (-X, Y, 0), (-X, Y, Z), (-X, -Y, Z)], walls[3])
    skirting = B.plain((0.97, 0.97, 0.96) if rng.random() < 0.6 else (0.45, 0.32, 0.2))
    e, sh = 0.015, 0.08
    B.box((-X, Y - e, 0), (X, Y, sh), skirting, faces="-y +z", solid=False)
    B.box((-X, -Y, 0), (X, -Y + e, sh), skirting, faces="+y +z", solid=False)
    B.box((X - e, -Y, 0), (X, Y, sh), skirting, faces="-x +z", solid=False)
    B.box((-X, -Y, 0), (-X + e, Y, sh), skirting, faces="+x +z", solid=False)


class _Walls:
    """The room's four walls as frames (origin, along, inward normal, length; m) and the
    stretches already used on each, to place things against them."""

    def __init__(self, B: Builder, rng: np.random.Generator, X: float, Y: float) -> None:
        self.B, self.rng = B, rng
        # Wall frames: wall k -> (origin, along, inward normal, length).
        self.frames = [
            (np.array([-X, Y, 0.0]), np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), 2 * X),
            (np.array([X, Y, 0.0]), np.array([0, -1.0, 0]), np.array([-1.0, 0, 0]), 2 * Y),
            (np.array([X, -Y, 0.0]), np.array([-1.0, 0, 0]), np.array([0, 1.0, 0]), 2 * X),
            (np.array([-X, -Y, 0.0]), np.array([0, 1.0, 0]), np.array([1.0, 0, 0]), 2 * Y),
        ]
        self.used: list[list[tuple[float, float]]] = [[] for _ in range(4)]

    def slot(self, k: int, width: float, margin: float = 0.15, tries: int = 50) -> float | None:
        """Start (m along wall k) of a free stretch ``width`` long, ``margin`` clear of the used ones
        (marked used), or None after ``tries`` draws."""
        length = self.frames[k][3]
        for _ in range(tries):
            s = float(self.rng.uniform(0.2, length - width - 0.2))
            if all(s + width + margin <= a or s >= b + margin for a, b in self.used[k]):
                self.used[k].append((s, s + width))
                return s
        return None

    def quad(self, k: int, s: float, width: float, z0: float, z1: float, off: float, tile: int) -> None:
        """Quad on wall k along [s, s + width], ``off`` m off the wall, z in [z0, z1]."""
        o, a, nrm, _ = self.frames[k]
        p0 = o + a * s + nrm * off
        p1 = p0 + a * width
        self.B.quad([p0 + [0, 0, z0], p1 + [0, 0, z0], p1 + [0, 0, z1], p0 + [0, 0, z1]], tile)

    def box(self, k: int, s: float, width: float, d0: float, d1: float, z0: float, z1: float, tiles,
            faces: str = "front left right top", solid: bool = True) -> None:
        """Box against wall k: along [s, s + width], from d0 to d1 m off the wall, z in [z0, z1]."""
        o, a, nrm, _ = self.frames[k]
        p0 = o + a * s + nrm * d0
        p1 = o + a * (s + width) + nrm * d1
        lo, hi = np.minimum(p0, p1), np.maximum(p0, p1)
        lo[2], hi[2] = z0, z1
        # Names relative to the wall -> world face names.
        front = ("+" if nrm.sum() > 0 else "-") + ("x" if abs(nrm[0]) > 0 else "y")
        ax = "x" if abs(a[0]) > 0 else "y"
        names = {"front": front, "left": ("-" if a.sum() > 0 else "+") + ax, "right": ("+" if a.sum() > 0 else "-") + ax,
                 "top": "+z", "bottom": "-z", "back": ("-" if nrm.sum() > 0 else "+") + ("x" if abs(nrm[0]) > 0 else "y")}
        tmap = {names[f]: (tiles if isinstance(tiles, int) else tiles.get(f, tiles.get("*"))) for f in faces.split()}
        self.B.box(tuple(lo), tuple(hi), tmap, faces=" ".join(names[f] for f in faces.split()), solid=solid)


def _door_and_window(B: Builder, W: _Walls, rng: np.random.Generator, order: np.ndarray) -> None:
    """The door on wall ``order[0]``, the window (with a radiator) on wall ``order[1]``."""
    kd = int(order[0])
    s = W.slot(kd, 1.1)
    door = B.tile(tx.door(rng, 270, 120))
    frame_t = B.plain((0.96, 0.96, 0.95))
    if s is not None:
        W.box(kd, s, 1.1, 0.0, 0.03, 0.0, 2.2, frame_t, solid=False)
        W.quad(kd, s + 0.08, 0.94, 0.0, 2.12, 0.035, door)
    kw = int(order[1])
    s = W.slot(kw, 1.5)
    if s is not None:
        W.quad(kw, s, 1.5, 0.9, 2.2, 0.01, B.tile(tx.window_view(rng, 180, 200)))
        W.box(kw, s - 0.05, 1.6, 0.0, 0.18, 0.85, 0.9, frame_t, solid=False)
        rad = B.tile(tx.stripes(rng, 64, 128, (0.95, 0.95, 0.95), (0.78, 0.78, 0.78), 6))
        W.box(kw, s + 0.2, 1.1, 0.03, 0.11, 0.2, 0.7, rad, solid=False)


def _posters(B: Builder, W: _Walls, rng: np.random.Generator) -> None:
    """Two or three posters on random walls."""
    for _ in range(int(rng.integers(1, 3)) + 1):
        k = int(rng.integers(4))
        pw, ph = float(rng.uniform(0.5, 0.8)), float(rng.uniform(0.7, 1.0))
        s = W.slot(k, pw)
        if s is not None:
            z0 = float(rng.uniform(1.2, 1.5))
            W.quad(k, s, pw, z0, z0 + ph, 0.01, B.tile(tx.poster(rng, int(ph * 220), int(pw * 220))))


def _furniture(B: Builder, W: _Walls, rng: np.random.Generator, order: np.ndarray) -> None:
    """Furniture along the walls: bookshelf, cabinet, desk with monitor and chair, sofa."""
    # Furniture along the walls (depth <= 1.05 m, so the centre stays free for cameras).
    wood_t = B.tile(tx.wood(rng, 64, 256, 16, tx.pick(rng, [(0.6, 0.45, 0.3), (0.8, 0.7, 0.55), (0.3, 0.2, 0.12)]), (200, 400)))
    metal_t = B.tile(tx.metal(rng, 16, 16, (0.2, 0.2, 0.22)))
    k = int(order[2])
    s = W.slot(k, 1.0)
    if s is not None:  # bookshelf
        shelf = B.tile(tx.bookshelf(rng, 380, 200, 200.0))
        W.box(k, s, 1.0, 0.0, 0.35, 0.0, 1.9, {"front": shelf, "*": wood_t})
    kc = k if rng.random() < 0.5 else int(order[3])
    s = W.slot(kc, 0.8)
    if s is not None:  # cabinet with drawers
        cab = B.tile(tx.drawers(rng, 160, 140, int(rng.integers(2, 5)), tx.pick(rng, tx.PLASTER + tx.FRAME)))
        W.box(kc, s, 0.8, 0.0, 0.5, 0.0, 0.9, {"front": cab, "*": wood_t})
    _desk(B, W, rng, int(order[3]), wood_t, metal_t)
    # Sofa on a remaining free stretch of the first wall with room.
    for k in order:
        s = W.slot(int(k), 1.8)
        if s is not None:
            sofa = B.tile(tx.u8(tx.material(rng, 64, 128, tx.pick(rng, [(0.3, 0.35, 0.45), (0.5, 0.4, 0.3), (0.35, 0.45, 0.35)]),
                                        0.08, 4)))
            W.box(int(k), s, 1.8, 0.0, 0.85, 0.0, 0.45, sofa)
            W.box(int(k), s, 1.8, 0.0, 0.2, 0.45, 0.85, sofa)
            break


def _desk(B: Builder, W: _Walls, rng: np.random.Generator, kdsk: int, wood_t: int, metal_t: int) -> None:
    """A desk, a monitor and a chair against wall ``kdsk``, where there is room."""
    s = W.slot(kdsk, 1.4)
    if s is not None:  # desk, monitor, chair
        W.box(kdsk, s, 1.4, 0.0, 0.7, 0.72, 0.76, wood_t, "front left right top bottom")
        for ls in (s + 0.02, s + 1.33):
            W.box(kdsk, ls, 0.05, 0.02, 0.68, 0.0, 0.72, metal_t, "front left right back", solid=False)
        screen = tx.canvas(70, 110, (0.05, 0.05, 0.06))
        screen[5:65, 5:105] = np.asarray((0.15, 0.35, 0.6), np.float32) * (1 + 0.1 * tx.fbm(rng, 60, 100, 20, 3))[..., None]
        for _ in range(3):
            x0, y0 = rng.uniform(8, 60), rng.uniform(8, 35)
            tx.rect(screen, x0, y0, x0 + rng.uniform(20, 40), y0 + rng.uniform(15, 25), (0.92, 0.92, 0.92))
            tx.rect(screen, x0, y0, x0 + 40, y0 + 3, (0.3, 0.3, 0.35))
        W.box(kdsk, s + 0.4, 0.6, 0.2, 0.25, 0.9, 1.25, {"front": B.tile(tx.u8(screen)), "*": metal_t},
              "front left right top back", solid=False)
        W.box(kdsk, s + 0.6, 0.2, 0.21, 0.24, 0.76, 0.9, metal_t, "front left right back", solid=False)
        fabric = B.tile(tx.u8(tx.material(rng, 32, 32, tx.pick(rng, tx.VIVID), 0.08, 3)))
        W.box(kdsk, s + 0.45, 0.5, 0.75, 1.2, 0.42, 0.48, fabric, "front left right top back")  # seat
        W.box(kdsk, s + 0.45, 0.5, 1.15, 1.2, 0.48, 0.95, fabric, "front left right top back")  # backrest
        for ls in (s + 0.47, s + 0.9):
            for d in (0.77, 1.15):
                W.box(kdsk, ls, 0.03, d, d + 0.03, 0.0, 0.42, metal_t, "front left right back", solid=False)


def _rug(B: Builder, rng: np.random.Generator) -> None:
    """A rug in the middle (flat, does not block cameras)."""
    rug = tx.canvas(140, 200, tx.pick(rng, tx.VIVID) * 0.7)
    tx.rect(rug, 10, 10, 190, 130, tx.pick(rng, tx.PLASTER))
    tx.rect(rug, 25, 25, 175, 115, tx.pick(rng, tx.VIVID) * 0.8)
    yy, xx = np.mgrid[0:140, 0:200]
    rug[((xx // 15 + yy // 15) % 2 == 0) & (np.abs(yy - 70) < 35) & (np.abs(xx - 100) < 60)] *= 0.6
    tx.shade(rug, 1 + 0.08 * tx.fbm(rng, 140, 200, 3, 2))
    rx, ry = float(rng.uniform(-1.0, 0.0)), float(rng.uniform(-0.8, -0.4))
    B.box((rx, ry, 0.0), (rx + 2.0, ry + 1.4, 0.012), B.tile(tx.u8(rug)), faces="+x -x +y -y +z", solid=False)
