"""Procedural synthetic scenes (street, room), query poses and a render-to-camera domain shift.

Convention: z-up world, metres (ROS ``map``). Scenes are seeded and deterministic: the same
``(kind, seed)`` gives the same geometry and textures. Each textured scene is one mesh with
one texture atlas (one draw call, the fastest case for pyrender); no sky: nothing is
rendered behind the geometry (background black).

Street: a 70 m street along x (road |y| < 4 m, sidewalks 4-7 m, facades at |y| >= 7 m with
0-2 m setbacks), closed at both ends by facing buildings, with cars, trees, lamp posts,
kiosks and benches. Room: 6 x 5 x 2.8 m (x in [-3, 3], y in [-2.5, 2.5]) with plain
flat-colour walls and ceiling, a textured floor, a door, a window, posters and furniture
along the walls.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from PIL import Image

from .geometry import Camera, invert_pose, look_at, offset_poses

__all__ = [
    "SCENE_KINDS",
    "QUERY_APPEARANCES",
    "STREET_LENGTH_M",
    "ROAD_HALF_WIDTH_M",
    "FACADE_MIN_Y_M",
    "ROOM_SIZE_M",
    "build_scene",
    "colour_only",
    "raw_geometry",
    "sample_camera_poses",
    "default_camera",
    "domain_shift",
    "is_free",
    "make_scene",
]

SCENE_KINDS = ("street", "room")
QUERY_APPEARANCES = ("textured", "colour", "raw")
STREET_LENGTH_M = 70.0
ROAD_HALF_WIDTH_M = 4.0
FACADE_MIN_Y_M = 7.0
ROOM_SIZE_M = (6.0, 5.0, 2.8)
_ATLAS_WIDTH = 2048
_PAD = 8


def _check_kind(kind: str) -> None:
    if kind not in SCENE_KINDS:
        raise ValueError(f"invalid scene kind {kind!r}: expected one of {', '.join(SCENE_KINDS)}")


# ---------------------------------------------------------------------------------------------
# Procedural textures (numpy): float32 images in [0, 1], row 0 at the top.
# ---------------------------------------------------------------------------------------------
def _fbm(rng: np.random.Generator, h: int, w: int, cell_px: float, octaves: int = 4, gain: float = 0.55,
         aspect: float = 1.0) -> np.ndarray:
    """(h, w) fractal noise, zero mean, unit std: octaves of bicubic-upsampled Gaussian grids.
    ``cell_px``: size of the coarsest features; ``aspect`` > 1 stretches them along x."""
    out = np.zeros((h, w), np.float32)
    amp = 1.0
    for o in range(octaves):
        cy = max(cell_px / 2 ** o, 1.0)
        cx = max(cell_px * aspect / 2 ** o, 1.0)
        gh, gw = int(np.ceil(h / cy)) + 3, int(np.ceil(w / cx)) + 3
        g = rng.standard_normal((gh, gw)).astype(np.float32)
        up = np.asarray(Image.fromarray(g).resize((int(gw * cx), int(gh * cy)), Image.BICUBIC))
        out += amp * up[:h, :w]
        amp *= gain
    out -= out.mean()
    return out / (out.std() + 1e-6)


def _canvas(h: int, w: int, rgb: Any) -> np.ndarray:
    return np.broadcast_to(np.asarray(rgb, np.float32), (h, w, 3)).copy()


def _shade(img: np.ndarray, f: np.ndarray) -> None:
    img *= f[..., None]


def _rect(img: np.ndarray, x0: float, y0: float, x1: float, y1: float, rgb: Any) -> None:
    """Fill pixels [x0, x1) x [y0, y1) (floats rounded, clipped)."""
    h, w = img.shape[:2]
    a, b = max(int(round(x0)), 0), min(int(round(x1)), w)
    c, d = max(int(round(y0)), 0), min(int(round(y1)), h)
    if a < b and c < d:
        img[c:d, a:b] = rgb


def _paste(img: np.ndarray, x0: int, y0: int, patch: np.ndarray) -> None:
    """Copy ``patch`` with its top-left corner at (x0, y0), clipped to the image."""
    h, w = img.shape[:2]
    ph, pw = patch.shape[:2]
    a, b, c, d = max(x0, 0), min(x0 + pw, w), max(y0, 0), min(y0 + ph, h)
    if a < b and c < d:
        img[c:d, a:b] = patch[c - y0:d - y0, a - x0:b - x0]


def _jitter(rng: np.random.Generator, rgb: Any, amount: float = 0.06) -> np.ndarray:
    return np.clip(np.asarray(rgb, np.float32) * (1 + rng.normal(0, amount, 3)), 0, 1)


def _u8(img: np.ndarray) -> np.ndarray:
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def _material(rng, h, w, rgb, grain=0.05, cell=40.0):
    """Plain material with multi-scale noise: stains at ``cell`` px, grain at 2-4 px."""
    img = _canvas(h, w, rgb)
    f = 1 + grain * _fbm(rng, h, w, cell, 5) + 0.5 * grain * _fbm(rng, h, w, 3.0, 2)
    _shade(img, f)
    return img


def _letters(rng, img, x0, y0, x1, y1, rgb) -> None:
    """Blocky 'text' inside a box: letters as stacks of strokes."""
    hgt = y1 - y0
    x = x0
    while x < x1 - hgt * 0.4:
        lw = hgt * rng.uniform(0.35, 0.7)
        if rng.random() < 0.15:
            x += lw  # a space
            continue
        kind = rng.integers(4)
        st = max(hgt * 0.15, 1.0)
        if kind == 0:  # vertical bar + top/bottom
            _rect(img, x, y0, x + st, y1, rgb)
            _rect(img, x, y0, x + lw, y0 + st, rgb)
            _rect(img, x, y1 - st, x + lw, y1, rgb)
        elif kind == 1:  # box
            _rect(img, x, y0, x + lw, y0 + st, rgb)
            _rect(img, x, y1 - st, x + lw, y1, rgb)
            _rect(img, x, y0, x + st, y1, rgb)
            _rect(img, x + lw - st, y0, x + lw, y1, rgb)
        elif kind == 2:  # H
            _rect(img, x, y0, x + st, y1, rgb)
            _rect(img, x + lw - st, y0, x + lw, y1, rgb)
            _rect(img, x, (y0 + y1) / 2 - st / 2, x + lw, (y0 + y1) / 2 + st / 2, rgb)
        else:  # L / T
            _rect(img, x + lw / 2 - st / 2, y0, x + lw / 2 + st / 2, y1, rgb)
            _rect(img, x, y0 if rng.random() < 0.5 else y1 - st, x + lw, (y0 if rng.random() < 0.5 else y1 - st) + st, rgb)
        x += lw + st * 1.2


_PLASTER = [(0.86, 0.80, 0.66), (0.80, 0.62, 0.42), (0.72, 0.42, 0.32), (0.88, 0.82, 0.52), (0.70, 0.70, 0.68),
            (0.84, 0.64, 0.58), (0.62, 0.70, 0.60), (0.58, 0.64, 0.72), (0.92, 0.90, 0.84), (0.66, 0.55, 0.45)]
_BRICK = [(0.55, 0.25, 0.18), (0.45, 0.28, 0.20), (0.70, 0.55, 0.38), (0.60, 0.35, 0.25)]
_FRAME = [(0.95, 0.95, 0.93), (0.15, 0.30, 0.20), (0.35, 0.22, 0.12), (0.10, 0.10, 0.10), (0.45, 0.47, 0.50)]
_VIVID = [(0.80, 0.10, 0.10), (0.10, 0.30, 0.70), (0.10, 0.55, 0.25), (0.90, 0.60, 0.05), (0.50, 0.15, 0.55),
          (0.05, 0.55, 0.60), (0.90, 0.90, 0.90), (0.10, 0.10, 0.12)]


def _pick(rng, palette):
    return _jitter(rng, palette[int(rng.integers(len(palette)))])


def _glass(rng, img, x0, y0, x1, y1) -> None:
    """Window glass: dark, sky reflection gradient, noise, sometimes curtains or a lit room."""
    h, w = int(round(y1)) - int(round(y0)), int(round(x1)) - int(round(x0))
    if h <= 0 or w <= 0:
        return
    t = np.linspace(0, 1, h, dtype=np.float32)[:, None]
    base = np.asarray(_jitter(rng, (0.20, 0.25, 0.32), 0.15))
    g = base * (1.35 - 0.6 * t)[..., None] * np.ones((1, w, 1), np.float32)
    g *= (1 + 0.12 * _fbm(rng, h, w, max(w, 4) / 2, 3))[..., None]
    r = rng.random()
    if r < 0.3:  # curtains
        c = _jitter(rng, _PLASTER[int(rng.integers(len(_PLASTER)))], 0.1)
        cw = int(w * rng.uniform(0.2, 0.45))
        folds = 1 + 0.15 * np.sin(np.arange(w) * rng.uniform(0.8, 1.6))[None, :, None]
        g[:, :cw] = (c * folds[:, :cw])
        g[:, w - cw:] = (c * folds[:, w - cw:])
    elif r < 0.4:  # a lit room
        g = g * 0.4 + np.asarray((0.9, 0.8, 0.5), np.float32) * 0.6
    _paste(img, int(round(x0)), int(round(y0)), g)


def _window(rng, img, x0, y0, x1, y1, frame_rgb, style) -> None:
    fw = max((x1 - x0) * 0.07, 1.0)
    sill = _jitter(rng, (0.85, 0.83, 0.78), 0.05)
    _rect(img, x0 - fw, y1, x1 + fw, y1 + 1.5 * fw, sill)  # sill
    if style.get("lintel"):
        _rect(img, x0 - fw, y0 - 2 * fw, x1 + fw, y0, sill)
    if style.get("shutters"):
        sw = (x1 - x0) * 0.5
        sc = style["shutter_rgb"]
        for xa in (x0 - sw - fw, x1 + fw):
            _rect(img, xa, y0, xa + sw, y1, sc)
            for k in range(int((y1 - y0) / 3)):
                _rect(img, xa, y0 + 3 * k, xa + sw, y0 + 3 * k + 1, sc * 0.75)
    _rect(img, x0, y0, x1, y1, frame_rgb)
    _glass(rng, img, x0 + fw, y0 + fw, x1 - fw, y1 - fw)
    if style.get("mullions", 1):
        xm = (x0 + x1) / 2
        _rect(img, xm - fw / 2, y0, xm + fw / 2, y1, frame_rgb)
        if style.get("mullions", 1) > 1:
            ym = y0 + (y1 - y0) * 0.35
            _rect(img, x0, ym - fw / 2, x1, ym + fw / 2, frame_rgb)


def _facade(rng, width_m: float, height_m: float, ppm: float, floors: list[float]) -> np.ndarray:
    """A building front: plaster or brick, window grid per floor, shop or door at street level."""
    h, w = max(int(round(height_m * ppm)), 8), max(int(round(width_m * ppm)), 8)
    brick = rng.random() < 0.35
    if brick:
        base = _pick(rng, _BRICK)
        img = _material(rng, h, w, base, 0.05, 60)
        bh, bw = 0.09 * ppm * 1.5, 0.25 * ppm * 1.5
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        row = np.floor(yy / bh)
        xs = xx + (row % 2) * bw / 2
        col = np.floor(xs / bw)
        tone = rng.normal(0, 0.08, 4096).astype(np.float32)
        idx = ((row * 131 + col * 17) % 4096).astype(int)
        _shade(img, 1 + tone[idx])
        mortar = ((yy % bh) < 1.0) | ((xs % bw) < 1.0)
        img[mortar] = img[mortar] * 0.4 + 0.55
    else:
        base = _pick(rng, _PLASTER)
        img = _material(rng, h, w, base, 0.06, 50)
    # Large stains and grime near the ground.
    _shade(img, 1 - 0.06 * np.clip(_fbm(rng, h, w, 120, 3), 0, None))
    zg = np.clip((np.arange(h, dtype=np.float32)[:, None] - (h - 1.0 * ppm)) / ppm, 0, 1)
    _shade(img, 1 - 0.25 * zg * np.ones((1, w), np.float32))
    frame = _pick(rng, _FRAME)
    style = {"lintel": rng.random() < 0.5, "shutters": rng.random() < 0.3, "mullions": int(rng.integers(0, 3)),
             "shutter_rgb": _pick(rng, [(0.2, 0.4, 0.25), (0.5, 0.3, 0.15), (0.3, 0.4, 0.6), (0.6, 0.6, 0.6)])}
    win_w = rng.uniform(1.0, 1.4) * ppm
    win_h = rng.uniform(1.3, 1.7) * ppm
    spacing = rng.uniform(2.4, 3.2) * ppm
    band = rng.random() < 0.6
    band_rgb = _jitter(rng, np.clip(base * 1.15 + 0.05, 0, 1), 0.03)
    # Upper floors (floors[0] is the ground floor height).
    z = floors[0]
    for fh in floors[1:]:
        y_floor = h - z * ppm  # pixel row of this floor level
        if band:
            _rect(img, 0, y_floor - 0.18 * ppm, w, y_floor, band_rgb)
        n = max(int((w - 0.8 * ppm) // spacing), 1)
        margin = (w - n * spacing) / 2
        for k in range(n):
            if rng.random() < 0.05:
                continue  # a blind spot
            xc = margin + (k + 0.5) * spacing
            y1 = y_floor - 0.9 * ppm
            _window(rng, img, xc - win_w / 2, y1 - win_h, xc + win_w / 2, y1, frame, style)
            if rng.random() < 0.4:  # rain streak under the sill
                sx = int(xc + rng.uniform(-0.4, 0.4) * win_w)
                ys = int(y1 + 0.1 * ppm)
                ln = int(rng.uniform(0.5, 1.5) * ppm)
                if 0 <= sx < w - 3:
                    img[ys:ys + ln, sx:sx + 3] *= np.linspace(0.8, 1.0, max(min(ln, h - ys), 0))[:, None, None]
        z += fh
    # Cornice band at the top.
    _rect(img, 0, 0, w, 0.35 * ppm, _jitter(rng, (0.8, 0.78, 0.72), 0.05))
    _rect(img, 0, 0.35 * ppm, w, 0.42 * ppm, _jitter(rng, (0.5, 0.48, 0.45), 0.05))
    # Street level: shops with signs and display windows, or doors and small windows.
    g0 = h - floors[0] * ppm
    x = 0.3 * ppm
    shop = rng.random() < 0.7
    while x < w - 1.5 * ppm:
        uw = rng.uniform(3.0, 6.0) * ppm if shop else rng.uniform(2.5, 4.0) * ppm
        uw = min(uw, w - 0.3 * ppm - x)
        if uw < 1.5 * ppm:
            break
        if shop:
            sign = _pick(rng, _VIVID)
            _rect(img, x, g0 + 0.3 * ppm, x + uw, g0 + 0.9 * ppm, sign)
            ink = np.ones(3, np.float32) - sign if rng.random() < 0.7 else _pick(rng, _VIVID)
            _letters(rng, img, x + 0.2 * ppm, g0 + 0.42 * ppm, x + uw - 0.2 * ppm, g0 + 0.78 * ppm, ink)
            fr = _pick(rng, _FRAME)
            _rect(img, x, g0 + 1.0 * ppm, x + uw, h - 0.15 * ppm, fr)
            dw = 1.0 * ppm
            door_left = rng.random() < 0.5
            dx = x + 0.1 * ppm if door_left else x + uw - dw - 0.1 * ppm
            gx0, gx1 = (dx + dw + 0.1 * ppm, x + uw - 0.1 * ppm) if door_left else (x + 0.1 * ppm, dx - 0.1 * ppm)
            _glass(rng, img, gx0, g0 + 1.1 * ppm, gx1, h - 0.6 * ppm)
            for _ in range(int(rng.integers(2, 7))):  # goods on display
                gx = rng.uniform(gx0, max(gx1 - 0.4 * ppm, gx0 + 1))
                gy = rng.uniform(h - 1.6 * ppm, h - 0.9 * ppm)
                _rect(img, gx, gy, gx + rng.uniform(0.2, 0.6) * ppm, h - 0.6 * ppm, _pick(rng, _VIVID) * 0.8)
            _rect(img, dx, g0 + 1.1 * ppm, dx + dw, h, fr * 0.7)
            _glass(rng, img, dx + 0.12 * ppm, g0 + 1.25 * ppm, dx + dw - 0.12 * ppm, h - 0.3 * ppm)
        else:
            wood = _jitter(rng, (0.40, 0.25, 0.14), 0.15)
            dx = x + uw / 2 - 0.6 * ppm
            _rect(img, dx - 0.12 * ppm, h - 2.5 * ppm, dx + 1.32 * ppm, h, (0.85, 0.83, 0.78))
            door = _material(rng, int(2.35 * ppm), int(1.2 * ppm), wood, 0.1, 6)
            dh, dw_ = door.shape[:2]
            for py, px in ((0.15, 0.12), (0.15, 0.55), (0.55, 0.12), (0.55, 0.55)):
                _rect(door, px * dw_, py * dh, (px + 0.33) * dw_, (py + 0.3) * dh, wood * 0.8)
            _paste(img, int(dx), int(h - dh), door)
            for side in (-1, 1):
                wx = x + uw / 2 + side * 1.3 * ppm
                _window(rng, img, wx - 0.4 * ppm, g0 + 1.2 * ppm, wx + 0.4 * ppm, g0 + 2.4 * ppm, frame, style)
        x += uw + rng.uniform(0.2, 0.8) * ppm
    return _u8(img)


def _side_wall(rng, depth_m, height_m, ppm, base) -> np.ndarray:
    h, w = max(int(round(height_m * ppm)), 4), max(int(round(depth_m * ppm)), 4)
    img = _material(rng, h, w, _jitter(rng, base, 0.05), 0.07, 30)
    for z in np.arange(3.5, height_m - 1.5, 3.0):
        if rng.random() < 0.4:
            xc = rng.uniform(0.2, 0.8) * w
            _window(rng, img, xc - 0.4 * ppm, h - (z + 1.8) * ppm, xc + 0.4 * ppm, h - (z + 0.8) * ppm,
                    (0.9, 0.9, 0.9), {"mullions": 0})
    return _u8(img)


def _asphalt(rng, length_m, width_m, ppm, crossings) -> np.ndarray:
    """Road texture, x along the road (image columns), y across (rows, top = +y)."""
    h, w = int(round(width_m * ppm)), int(round(length_m * ppm))
    img = _canvas(h, w, (0.30, 0.30, 0.31))
    f = 1 + 0.10 * _fbm(rng, h, w, 200, 3) + 0.08 * _fbm(rng, h, w, 20, 3) + 0.10 * _fbm(rng, h, w, 2.0, 1)
    _shade(img, f)
    for _ in range(int(length_m / 6)):  # patches, manholes, stains
        x0, y0 = rng.uniform(0, w), rng.uniform(0, h)
        kind = rng.random()
        if kind < 0.4:
            pw, ph = rng.uniform(1, 4) * ppm, rng.uniform(0.6, 2.5) * ppm
            img[int(y0):int(y0 + ph), int(x0):int(x0 + pw)] *= rng.uniform(0.75, 1.25)
        elif kind < 0.6:
            r = 0.35 * ppm
            yy, xx = np.ogrid[0:h, 0:w]
            d = np.sqrt((yy - y0) ** 2 + (xx - x0) ** 2)
            img[d < r] = (0.22, 0.21, 0.20)
            img[(d > r * 0.8) & (d < r)] = (0.35, 0.34, 0.33)
            for k in range(-2, 3):
                img[(d < r * 0.7) & (np.abs(yy - y0 - k * r * 0.25) < 0.6)] = (0.28, 0.27, 0.26)
        else:
            yy, xx = np.ogrid[0:h, 0:w]
            r = rng.uniform(0.3, 1.0) * ppm
            blob = np.clip(1 - ((yy - y0) ** 2 + ((xx - x0) * 0.6) ** 2) / r ** 2, 0, 1)
            _shade(img, 1 - 0.35 * blob)
    for _ in range(int(length_m / 4)):  # cracks: random walks
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        a = rng.uniform(0, 2 * np.pi)
        for _ in range(int(rng.integers(20, 80))):
            a += rng.normal(0, 0.4)
            x, y = x + np.cos(a), y + np.sin(a)
            if 0 <= int(y) < h and 0 <= int(x) < w:
                img[int(y), int(x)] *= 0.55
    paint = np.asarray((0.88, 0.88, 0.84), np.float32)
    lw = 0.12 * ppm

    def row(y_m):
        return (width_m / 2 - y_m) * ppm  # y = +width/2 at the top row

    x = 0.0
    while x < length_m:  # dashed centre line
        _rect(img, x * ppm, row(0) - lw / 2, (x + 3.0) * ppm, row(0) + lw / 2, paint)
        x += 8.0
    for s in (-1, 1):  # edge lines and parking bays
        _rect(img, 0, row(s * (width_m / 2 - 2.1)) - lw / 2, w, row(s * (width_m / 2 - 2.1)) + lw / 2, paint)
        for xb in np.arange(2.0, length_m, 6.0):
            y_in, y_out = row(s * (width_m / 2 - 2.1)), row(s * (width_m / 2 - 0.2))
            _rect(img, xb * ppm, min(y_in, y_out), xb * ppm + lw, max(y_in, y_out), paint)
    for xc in crossings:  # zebra crossings
        for yk in np.arange(-width_m / 2 + 0.5, width_m / 2 - 0.5, 1.0):
            _rect(img, (xc - 2.0) * ppm, row(yk + 0.5), (xc + 2.0) * ppm, row(yk), paint)
    worn = 1 - 0.25 * np.clip(_fbm(rng, h, w, 8, 3), 0, None)
    _shade(img, worn)
    return _u8(img)


def _pavement(rng, length_m, width_m, ppm, tile_m=0.4) -> np.ndarray:
    h, w = int(round(width_m * ppm)), int(round(length_m * ppm))
    img = _material(rng, h, w, _jitter(rng, (0.62, 0.60, 0.57), 0.05), 0.05, 100)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    t = tile_m * ppm
    r, c = np.floor(yy / t), np.floor((xx + (np.floor(yy / t) % 2) * t / 2) / t)
    tone = rng.normal(0, 0.05, 8192).astype(np.float32)
    _shade(img, 1 + tone[((r * 977 + c * 31) % 8192).astype(int)])
    joint = ((yy % t) < 1.0) | (((xx + (r % 2) * t / 2) % t) < 1.0)
    img[joint] *= 0.6
    _shade(img, 1 - 0.2 * np.clip(_fbm(rng, h, w, 30, 3), 0, None))
    return _u8(img)


def _leaves(rng, h, w) -> np.ndarray:
    img = _canvas(h, w, _jitter(rng, (0.20, 0.38, 0.15), 0.12))
    _shade(img, np.clip(1 + 0.35 * _fbm(rng, h, w, 24, 5, 0.7), 0.2, 2.0))
    holes = _fbm(rng, h, w, 10, 3) > 1.3
    img[holes] *= 0.3
    return _u8(img)


def _bark(rng, h, w) -> np.ndarray:
    img = _canvas(h, w, _jitter(rng, (0.30, 0.22, 0.15), 0.1))
    _shade(img, 1 + 0.25 * _fbm(rng, h, w, 3, 3, aspect=0.15))
    return _u8(img)


def _metal(rng, h, w, rgb) -> np.ndarray:
    return _u8(_material(rng, h, w, _jitter(rng, rgb, 0.05), 0.08, 10))


def _stripes(rng, h, w, a, b, period_px, vertical=True) -> np.ndarray:
    img = _canvas(h, w, a)
    idx = np.arange(w if vertical else h)
    mask = (idx // max(period_px // 2, 1)) % 2 == 1
    if vertical:
        img[:, mask] = b
    else:
        img[mask] = b
    _shade(img, 1 + 0.04 * _fbm(rng, h, w, 8, 3))
    return _u8(img)


def _poster(rng, h, w) -> np.ndarray:
    """A poster: background, bold shapes, a picture block, title and text lines."""
    bg = _pick(rng, _VIVID + _PLASTER)
    img = _material(rng, h, w, bg, 0.03, 20)
    yy, xx = np.mgrid[0:h, 0:w]
    for _ in range(int(rng.integers(2, 5))):
        c = _pick(rng, _VIVID)
        if rng.random() < 0.5:
            r = rng.uniform(0.1, 0.35) * w
            img[(yy - rng.uniform(0, h)) ** 2 + (xx - rng.uniform(0, w)) ** 2 < r ** 2] = c
        else:
            x0, y0 = rng.uniform(0, w), rng.uniform(0, h * 0.7)
            _rect(img, x0, y0, x0 + rng.uniform(0.1, 0.6) * w, y0 + rng.uniform(0.05, 0.3) * h, c)
    # Picture block: a little landscape (sky gradient, hills from noise).
    py0, py1, px0, px1 = int(0.35 * h), int(0.65 * h), int(0.1 * w), int(0.9 * w)
    ph, pw = py1 - py0, px1 - px0
    sky = np.linspace(0, 1, ph, dtype=np.float32)[:, None, None] * np.array([0.3, 0.2, -0.1], np.float32)
    pic = np.asarray(_jitter(rng, (0.4, 0.6, 0.9), 0.1)) + sky * np.ones((1, pw, 1), np.float32)
    hill = (0.5 + 0.15 * _fbm(rng, 1, pw, pw / 3, 3)[0]) * ph
    ground = np.arange(ph)[:, None] > hill[None, :]
    pic[ground] = _jitter(rng, (0.25, 0.45, 0.2), 0.1)
    _shade(pic, 1 + 0.08 * _fbm(rng, ph, pw, 6, 3))
    img[py0:py1, px0:px1] = pic
    ink = np.ones(3, np.float32) - np.asarray(bg) if np.mean(bg) > 0.5 else np.ones(3, np.float32) * 0.95
    ink = np.clip(ink, 0, 1) * 0.2 if np.mean(bg) > 0.5 else ink
    _letters(rng, img, 0.08 * w, 0.08 * h, 0.92 * w, 0.2 * h, ink)
    for k in range(5):
        y = 0.72 * h + k * 0.045 * h
        _rect(img, 0.1 * w, y, rng.uniform(0.5, 0.9) * w, y + 0.018 * h, ink)
    return _u8(img)


# ---------------------------------------------------------------------------------------------
# Geometry builder: textured quads and boxes on one atlas.
# ---------------------------------------------------------------------------------------------
@dataclass
class _Builder:
    tiles: list[np.ndarray] = field(default_factory=list)
    quads: list[tuple[np.ndarray, int, tuple[float, float, float, float]]] = field(default_factory=list)
    solids: list[list[list[float]]] = field(default_factory=list)

    def tile(self, img: np.ndarray) -> int:
        """Add an image (uint8, or float in [0, 1]) to the atlas; returns its tile index."""
        img = np.asarray(img)
        self.tiles.append(np.ascontiguousarray(img if img.dtype == np.uint8 else _u8(img)))
        return len(self.tiles) - 1

    def plain(self, rgb: Any) -> int:
        return self.tile(np.full((8, 8, 3), np.clip(np.asarray(rgb) * 255 + 0.5, 0, 255), np.uint8))

    def quad(self, corners: Any, tile: int, sub: tuple[float, float, float, float] = (0, 0, 1, 1)) -> None:
        """corners (4, 3): bottom-left, bottom-right, top-right, top-left as seen from the
        front (the side the normal points to). sub: (u0, v0, u1, v1) part of the tile, v up."""
        self.quads.append((np.asarray(corners, dtype=float), tile, sub))

    def box(self, lo: Any, hi: Any, tiles: int | dict[str, int], faces: str = "+x -x +y -y +z",
            solid: bool = True, subs: dict[str, tuple] | None = None) -> None:
        """Axis-aligned box [lo, hi]; ``tiles``: one tile or per face ('+x', '-x', ... '-z')."""
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        corners = {
            "+x": [(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)],
            "-x": [(x0, y1, z0), (x0, y0, z0), (x0, y0, z1), (x0, y1, z1)],
            "+y": [(x1, y1, z0), (x0, y1, z0), (x0, y1, z1), (x1, y1, z1)],
            "-y": [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)],
            "+z": [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)],
            "-z": [(x0, y1, z0), (x1, y1, z0), (x1, y0, z0), (x0, y0, z0)],
        }
        for f in faces.split():
            t = tiles if isinstance(tiles, int) else tiles.get(f, tiles.get("*"))
            self.quad(corners[f], t, (subs or {}).get(f, (0, 0, 1, 1)))
        if solid:
            self.solids.append([list(map(float, lo)), list(map(float, hi))])

    def _pack(self) -> tuple[np.ndarray, np.ndarray]:
        """Shelf-pack the tiles (with edge padding) -> atlas (H, W, 3), rects (n, 4) x, y, w, h."""
        order = sorted(range(len(self.tiles)), key=lambda i: (-self.tiles[i].shape[0], i))
        rects = np.zeros((len(self.tiles), 4), int)
        x = y = shelf_h = 0
        for i in order:
            th, tw = self.tiles[i].shape[:2]
            if tw + 2 * _PAD > _ATLAS_WIDTH:
                raise ValueError(f"texture tile {tw}x{th} is wider than the atlas")
            if x + tw + 2 * _PAD > _ATLAS_WIDTH:
                x, y, shelf_h = 0, y + shelf_h, 0
            rects[i] = (x + _PAD, y + _PAD, tw, th)
            x += tw + 2 * _PAD
            shelf_h = max(shelf_h, th + 2 * _PAD)
        height = int(np.ceil((y + shelf_h) / 64) * 64)
        atlas = np.zeros((height, _ATLAS_WIDTH, 3), np.uint8)
        for i, (rx, ry, tw, th) in enumerate(rects):
            atlas[ry - _PAD:ry + th + _PAD, rx - _PAD:rx + tw + _PAD] = np.pad(
                self.tiles[i], ((_PAD, _PAD), (_PAD, _PAD), (0, 0)), mode="edge")
        return atlas, rects

    def build(self, name: str, metadata: dict[str, Any]) -> trimesh.Scene:
        atlas, rects = self._pack()
        H, W = atlas.shape[:2]
        n = len(self.quads)
        verts = np.zeros((4 * n, 3))
        uv = np.zeros((4 * n, 2))
        for k, (c, t, (u0, v0, u1, v1)) in enumerate(self.quads):
            rx, ry, tw, th = rects[t]
            # Tile pixel box -> atlas uv (v up; image row 0 is v = 1).
            ua, ub = (rx + u0 * tw) / W, (rx + u1 * tw) / W
            va, vb = 1 - (ry + (1 - v0) * th) / H, 1 - (ry + (1 - v1) * th) / H
            verts[4 * k:4 * k + 4] = c
            uv[4 * k:4 * k + 4] = [(ua, va), (ub, va), (ub, vb), (ua, vb)]
        base = 4 * np.arange(n)[:, None]
        faces = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], axis=1).reshape(-1, 3)
        material = trimesh.visual.material.PBRMaterial(
            name=f"{name}_atlas", baseColorTexture=Image.fromarray(atlas), baseColorFactor=[255, 255, 255, 255],
            metallicFactor=0.0, roughnessFactor=1.0, doubleSided=True)
        mesh = trimesh.Trimesh(verts, faces, visual=trimesh.visual.TextureVisuals(uv=uv, material=material),
                               process=False)
        scene = trimesh.Scene()
        scene.add_geometry(mesh, geom_name=name, node_name=name)
        scene.metadata["mcloc"] = {**metadata, "solids": self.solids}
        return scene


# ---------------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------------
def _street(rng: np.random.Generator) -> trimesh.Scene:
    B = _Builder()
    L, R, F = STREET_LENGTH_M, ROAD_HALF_WIDTH_M, FACADE_MIN_Y_M
    ppm = 26.0
    crossings = [float(rng.uniform(-L / 4, L / 4))]
    road = B.tile(_asphalt(rng, L, 2 * R, 22.0, [c + L / 2 for c in crossings]))
    B.quad([(-L / 2, -R, 0), (L / 2, -R, 0), (L / 2, R, 0), (-L / 2, R, 0)], road)
    curb = B.tile(_metal(rng, 8, 512, (0.70, 0.69, 0.66)))
    kerb_h = 0.15
    for s in (-1, 1):
        walk = B.tile(_pavement(rng, L, F + 2.5 - R, 20.0))
        ya, yb = sorted((s * R, s * (F + 2.5)))
        z = kerb_h
        B.quad([(-L / 2, ya, z), (L / 2, ya, z), (L / 2, yb, z), (-L / 2, yb, z)], walk)
        # The curb face looks at the road (towards y = 0).
        yc = s * R
        if s > 0:
            B.quad([(-L / 2, yc, 0), (L / 2, yc, 0), (L / 2, yc, kerb_h), (-L / 2, yc, kerb_h)], curb)
        else:
            B.quad([(L / 2, yc, 0), (-L / 2, yc, 0), (-L / 2, yc, kerb_h), (L / 2, yc, kerb_h)], curb)
    stone = B.tile(_metal(rng, 32, 256, (0.80, 0.78, 0.72)))
    slab = B.tile(_metal(rng, 32, 128, (0.55, 0.55, 0.56)))
    buildings = []
    for s in (-1, 1):  # side: -1 south (faces +y), +1 north (faces -y)
        x = -L / 2
        while x < L / 2 - 0.1:
            bw = float(min(rng.uniform(8.0, 15.0), L / 2 - x))
            if L / 2 - (x + bw) < 5.0:
                bw = L / 2 - x
            floors = [float(rng.uniform(3.6, 4.4))] + [float(rng.uniform(2.8, 3.3))] * int(rng.integers(1, 6))
            height = sum(floors) + 0.6
            setback = float(rng.choice([0.0, 0.0, rng.uniform(0.3, 2.0)]))
            buildings.append((s, x, x + bw, F + setback, height, floors))
            x += bw
    for s, xa, xb, yf, height, floors in buildings:
        depth = 10.0
        front = B.tile(_facade(rng, xb - xa, height, ppm, floors))
        base_rgb = _PLASTER[int(rng.integers(len(_PLASTER)))]
        side = B.tile(_side_wall(rng, depth, height, 10.0, base_rgb))
        if s > 0:
            lo, hi = (xa, yf, 0.0), (xb, yf + depth, height)
            B.box(lo, hi, {"-y": front, "+x": side, "-x": side}, faces="-y +x -x")
            out = -1.0
        else:
            lo, hi = (xa, -yf - depth, 0.0), (xb, -yf, height)
            B.box(lo, hi, {"+y": front, "+x": side, "-x": side}, faces="+y +x -x")
            out = 1.0
        yfront = s * yf
        # Cornice: a ledge along the top of the facade.
        y0, y1 = sorted((yfront, yfront + out * 0.35))
        B.box((xa, y0, height - 0.45), (xb, y1, height - 0.1), stone, faces="+x -x +y -y -z +z", solid=False)
        # Balconies on some upper floors.
        if rng.random() < 0.5:
            z = floors[0]
            for fh in floors[1:]:
                if rng.random() < 0.6:
                    bx = float(rng.uniform(xa + 1.0, max(xb - 4.0, xa + 1.1)))
                    y0, y1 = sorted((yfront, yfront + out * 0.9))
                    B.box((bx, y0, z - 0.05), (bx + 2.5, y1, z + 0.12), slab, faces="+x -x +y -y -z +z", solid=False)
                    rail = B.tile(_stripes(rng, 16, 64, (0.15, 0.15, 0.15), (0.0, 0.0, 0.0), 6))
                    yr = yfront + out * 0.9
                    q = [(bx, yr, z + 0.12), (bx + 2.5, yr, z + 0.12), (bx + 2.5, yr, z + 1.0), (bx, yr, z + 1.0)]
                    B.quad(q if out > 0 else [q[1], q[0], q[3], q[2]], rail)
                z += fh
        # Awning over a shop.
        if rng.random() < 0.5:
            aw = B.tile(_stripes(rng, 32, 128, _pick(rng, _VIVID), (0.95, 0.95, 0.92), 32))
            ax = float(rng.uniform(xa + 0.5, max(xb - 4.5, xa + 0.6)))
            y0, y1 = sorted((yfront, yfront + out * 1.2))
            B.box((ax, y0, 2.7), (ax + 3.5, y1, 2.9), aw, faces="+x -x +y -y -z +z", solid=False)
    # End buildings closing the street.
    for s in (-1, 1):
        height = float(rng.uniform(10.0, 18.0))
        floors = [4.0] + [3.0] * int((height - 4.6) // 3.0)
        height = sum(floors) + 0.6
        w = 2 * (F + 2.5)
        front = B.tile(_facade(rng, w, height, ppm * 0.8, floors))
        xf = s * L / 2
        lo, hi = ((xf, -w / 2, 0.0), (xf + 10.0, w / 2, height)) if s > 0 else ((xf - 10.0, -w / 2, 0.0), (xf, w / 2, height))
        B.box(lo, hi, {("-x" if s > 0 else "+x"): front}, faces="-x" if s > 0 else "+x")
        # Ground in front of the end buildings is the road/sidewalk already (they meet at x = +-L/2).
    # Street furniture on the sidewalks (|y| in 4.3 .. 6.8) and parked cars (|y| in 2.2 .. 3.9).
    pole = B.tile(_metal(rng, 64, 16, (0.18, 0.19, 0.20)))
    for s in (-1, 1):
        for x in np.arange(-L / 2 + 6.0 + rng.uniform(0, 4), L / 2 - 4.0, 14.0):
            y = s * 4.5
            B.box((x - 0.08, y - 0.08, kerb_h), (x + 0.08, y + 0.08, 5.0), pole)
            B.box((x - 0.08, min(y, y - s * 1.2), 4.85), (x + 0.08, max(y, y - s * 1.2), 5.0), pole, solid=False)
            lamp = B.plain((0.95, 0.92, 0.75))
            B.box((x - 0.2, y - s * 1.2 - 0.15, 4.7), (x + 0.2, y - s * 1.2 + 0.15, 4.85), lamp, faces="+x -x +y -y -z", solid=False)
        for x in np.arange(-L / 2 + 12.0 + rng.uniform(0, 4), L / 2 - 6.0, 14.0):
            y = s * 5.2
            B.box((x - 0.15, y - 0.15, kerb_h), (x + 0.15, y + 0.15, 2.6), B.tile(_bark(rng, 96, 16)))
            canopy = B.tile(_leaves(rng, 96, 96))
            c = rng.uniform(1.0, 1.5)
            B.box((x - c, y - c, 2.5), (x + c, y + c, 2.5 + rng.uniform(2.0, 3.0)), canopy,
                  faces="+x -x +y -y +z -z", solid=False)
        # Kiosk / bus shelter and benches.
        x = float(rng.uniform(-L / 3, L / 3))
        y0, y1 = sorted((s * 5.0, s * 6.8))
        kiosk_tiles = {f: B.tile(_poster(rng, 96, 96)) for f in ("+x", "-x", "+y", "-y")}
        kiosk_tiles["+z"] = B.plain(_pick(rng, _VIVID))
        B.box((x, y0, kerb_h), (x + 2.4, y1, 2.6), kiosk_tiles)
        for _ in range(2):
            x = float(rng.uniform(-L / 2 + 5, L / 2 - 5))
            y0, y1 = sorted((s * 6.0, s * 6.5))
            B.box((x, y0, kerb_h), (x + 1.8, y1, 0.6), B.tile(_stripes(rng, 16, 64, (0.45, 0.3, 0.18), (0.25, 0.15, 0.08), 8, False)))
        x = float(rng.uniform(-L / 2 + 5, L / 2 - 5))
        B.box((x, s * 4.6 - 0.25, kerb_h), (x + 0.5, s * 4.6 + 0.25, 1.0), B.tile(_metal(rng, 32, 32, (0.15, 0.35, 0.2))))
        # Parked cars.
        for x in np.arange(-L / 2 + 4.0, L / 2 - 6.0, 6.0):
            if rng.random() < 0.45:
                continue
            _car(B, rng, float(x + rng.uniform(0.3, 1.2)), s * 3.05)
    return B.build("street", {"kind": "street", "length_m": L, "road_half_width_m": R, "facade_min_y_m": F})


def _car(B: _Builder, rng, x0: float, yc: float) -> None:
    body = _pick(rng, _VIVID + [(0.6, 0.6, 0.62), (0.1, 0.1, 0.1), (0.9, 0.9, 0.9)])
    ln, wd = 4.2, 1.8
    side = _material(rng, 36, 168, body, 0.03, 10)
    for wx in (0.18, 0.82):  # wheels
        yy, xx = np.ogrid[0:36, 0:168]
        side[(yy - 36) ** 2 + (xx - wx * 168) ** 2 < 17 ** 2] = (0.05, 0.05, 0.05)
        side[(yy - 36) ** 2 + (xx - wx * 168) ** 2 < 8 ** 2] = (0.55, 0.55, 0.55)
    _rect(side, 70, 4, 71, 26, body * 0.5)
    _rect(side, 110, 4, 111, 26, body * 0.5)
    end = _material(rng, 36, 72, body, 0.03, 10)
    _rect(end, 4, 6, 16, 14, (0.9, 0.2, 0.1))
    _rect(end, 56, 6, 68, 14, (0.9, 0.2, 0.1))
    _rect(end, 26, 18, 46, 26, (0.9, 0.9, 0.85))
    cab = _canvas(24, 96, body)
    _glass(rng, cab, 4, 3, 44, 22)
    _glass(rng, cab, 50, 3, 90, 22)
    cab_end = _canvas(24, 72, body)
    _glass(rng, cab_end, 5, 3, 67, 22)
    t_side, t_end, t_cab, t_cab_end = B.tile(side), B.tile(end), B.tile(_u8(cab)), B.tile(_u8(cab_end))
    t_top = B.plain(body)
    y0, y1 = yc - wd / 2, yc + wd / 2
    B.box((x0, y0, 0.0), (x0 + ln, y1, 1.0), {"+y": t_side, "-y": t_side, "+x": t_end, "-x": t_end, "+z": t_top})
    B.box((x0 + 1.0, y0 + 0.1, 1.0), (x0 + 3.2, y1 - 0.1, 1.5),
          {"+y": t_cab, "-y": t_cab, "+x": t_cab_end, "-x": t_cab_end, "+z": t_top})


def _wood(rng, h, w, plank_px, rgb, lengths_px) -> np.ndarray:
    """Planks along x: per-plank tone, stretched grain, joints, staggered ends, knots."""
    img = _canvas(h, w, rgb)
    grain = _fbm(rng, h, w, 4, 3, aspect=12)
    _shade(img, 1 + 0.10 * grain)
    rows = int(np.ceil(h / plank_px))
    for r in range(rows):
        y0, y1 = int(r * plank_px), min(int((r + 1) * plank_px), h)
        x = -rng.uniform(0, lengths_px[1])
        while x < w:
            ln = rng.uniform(*lengths_px)
            a, b = max(int(x), 0), min(int(x + ln), w)
            if a < b:
                img[y0:y1, a:b] *= np.clip(1 + rng.normal(0, 0.12) + rng.normal(0, 0.02, 3), 0.6, 1.4)
                img[y0:y1, a:min(a + 1, w)] *= 0.55
                if rng.random() < 0.3:
                    ky, kx = rng.uniform(y0, y1), rng.uniform(a, b)
                    yy, xx = np.ogrid[0:h, 0:w]
                    img[((yy - ky) ** 2 + ((xx - kx) / 2.5) ** 2) < (plank_px * 0.18) ** 2] *= 0.7
            x += ln
        img[y0:min(y0 + 1, h)] *= 0.55
    return _u8(img)


def _tiles_floor(rng, h, w, tile_px) -> np.ndarray:
    base = _pick(rng, [(0.85, 0.84, 0.80), (0.55, 0.55, 0.58), (0.75, 0.65, 0.55)])
    img = _material(rng, h, w, base, 0.04, 30)
    veins = np.abs(_fbm(rng, h, w, 40, 5, 0.6)) < 0.08
    img[veins] *= 0.8
    yy, xx = np.mgrid[0:h, 0:w]
    r, c = yy // tile_px, xx // tile_px
    tone = rng.normal(0, 0.04, 4096).astype(np.float32)
    _shade(img, 1 + tone[((r * 61 + c * 7) % 4096).astype(int)])
    grout = ((yy % tile_px) < 2) | ((xx % tile_px) < 2)
    img[grout] = (0.45, 0.43, 0.40)
    return _u8(img)


def _bookshelf(rng, h, w, ppm, shelf_m=0.36) -> np.ndarray:
    wood = _jitter(rng, (0.45, 0.30, 0.18), 0.2)
    img = _material(rng, h, w, wood * 0.5, 0.05, 10)  # dark back
    board = int(0.025 * ppm)
    side = int(0.02 * ppm)
    _rect(img, 0, 0, side, h, wood)
    _rect(img, w - side, 0, w, h, wood)
    y = board
    while y < h - board:
        y_next = min(y + shelf_m * ppm, h - board)
        x = side
        while x < w - side - 2:
            bw = rng.uniform(0.02, 0.06) * ppm
            if rng.random() < 0.08:
                x += rng.uniform(0.05, 0.15) * ppm  # gap
                continue
            bh = rng.uniform(0.55, 0.92) * (y_next - y)
            c = _pick(rng, _VIVID + _PLASTER + _BRICK)
            _rect(img, x, y_next - bh, x + bw - 1, y_next, c)
            if rng.random() < 0.5:
                _rect(img, x, y_next - bh * 0.8, x + bw - 1, y_next - bh * 0.75, np.clip(c * 0.5 + 0.4, 0, 1))
            x += bw
        _rect(img, 0, y_next, w, y_next + board, wood)
        y = y_next + board
    _rect(img, 0, 0, w, board, wood)
    return _u8(img)


def _drawers(rng, h, w, n, rgb) -> np.ndarray:
    img = _material(rng, h, w, rgb, 0.03, 20)
    for k in range(n):
        y0, y1 = k * h / n, (k + 1) * h / n
        _rect(img, 0, y0, w, y0 + 2, np.asarray(rgb) * 0.5)
        _rect(img, w * 0.4, (y0 + y1) / 2 - 2, w * 0.6, (y0 + y1) / 2 + 2, (0.75, 0.75, 0.78))
    return _u8(img)


def _door(rng, h, w) -> np.ndarray:
    wood = _jitter(rng, _pick(rng, [(0.55, 0.38, 0.22), (0.9, 0.9, 0.88), (0.35, 0.22, 0.12)]), 0.05)
    img = _canvas(h, w, wood)
    _shade(img, 1 + 0.06 * _fbm(rng, h, w, 3, 3, aspect=0.1))
    for py, ph in ((0.06, 0.38), (0.52, 0.42)):
        for px in (0.12, 0.56):
            _rect(img, px * w, py * h, (px + 0.32) * w, (py + ph) * h, wood * 0.85)
            _rect(img, px * w + 3, py * h + 3, (px + 0.32) * w - 3, (py + ph) * h - 3, wood * 1.05)
    _rect(img, 0.84 * w, 0.5 * h, 0.95 * w, 0.53 * h, (0.8, 0.78, 0.7))
    return _u8(img)


def _window_view(rng, h, w) -> np.ndarray:
    """A window seen from inside: frame, sky, far buildings and a tree outside."""
    img = _canvas(h, w, (0.95, 0.95, 0.93))
    fw = int(0.06 * w)
    gh, gw = h - 2 * fw, w - 2 * fw
    t = np.linspace(0, 1, gh, dtype=np.float32)[:, None, None]
    view = np.asarray((0.45, 0.65, 0.95), np.float32) * (1 - 0.4 * t) + 0.4 * t * np.ones((1, gw, 3), np.float32)
    x = 0
    while x < gw:
        bw = int(rng.uniform(0.1, 0.3) * gw)
        top = int(rng.uniform(0.3, 0.7) * gh)
        c = _pick(rng, _PLASTER) * 0.8
        view[top:, x:x + bw] = c
        for wy in range(top + 6, gh - 4, 12):
            for wx in range(x + 4, min(x + bw - 4, gw), 10):
                view[wy:wy + 5, wx:wx + 4] = (0.2, 0.25, 0.3)
        x += bw
    yy, xx = np.ogrid[0:gh, 0:gw]
    cx = rng.uniform(0.2, 0.8) * gw
    leaf = ((yy - 0.55 * gh) ** 2 + (xx - cx) ** 2) < (0.25 * gw) ** 2
    leaf &= _fbm(rng, gh, gw, 6, 3) > -0.6
    view[leaf] = np.asarray((0.2, 0.4, 0.15)) * (1 + 0.3 * _fbm(rng, gh, gw, 4, 2))[leaf][:, None]
    img[fw:fw + gh, fw:fw + gw] = view
    _rect(img, w / 2 - fw / 2, 0, w / 2 + fw / 2, h, (0.95, 0.95, 0.93))
    _rect(img, 0, h * 0.35 - fw / 2, w, h * 0.35 + fw / 2, (0.95, 0.95, 0.93))
    return _u8(img)


def _room(rng: np.random.Generator) -> trimesh.Scene:
    B = _Builder()
    X, Y, Z = ROOM_SIZE_M[0] / 2, ROOM_SIZE_M[1] / 2, ROOM_SIZE_M[2]
    wall_palette = [(0.92, 0.91, 0.87), (0.88, 0.84, 0.76), (0.82, 0.84, 0.84), (0.78, 0.84, 0.88),
                    (0.90, 0.86, 0.80), (0.80, 0.86, 0.78)]
    pick = rng.permutation(len(wall_palette))
    walls = [B.plain(_jitter(rng, wall_palette[pick[k % 2]], 0.01)) for k in range(4)]
    if rng.random() < 0.5:
        walls[int(rng.integers(4))] = B.plain(_jitter(rng, wall_palette[pick[2]], 0.02))  # accent wall
    ceiling = B.plain((0.96, 0.96, 0.95))
    # Floor: wood planks or tiles, 90 px per metre.
    fppm = 90.0
    fh, fw = int(2 * Y * fppm), int(2 * X * fppm)
    if rng.random() < 0.6:
        floor = B.tile(_wood(rng, fh, fw, 0.16 * fppm, _pick(rng, [(0.62, 0.45, 0.28), (0.75, 0.60, 0.42), (0.45, 0.30, 0.20)]),
                             (1.0 * fppm, 2.2 * fppm)))
    else:
        floor = B.tile(_tiles_floor(rng, fh, fw, int(0.4 * fppm)))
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

    # Wall frames: wall k -> (origin, along, inward normal, length).
    frames = [
        (np.array([-X, Y, 0.0]), np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), 2 * X),
        (np.array([X, Y, 0.0]), np.array([0, -1.0, 0]), np.array([-1.0, 0, 0]), 2 * Y),
        (np.array([X, -Y, 0.0]), np.array([-1.0, 0, 0]), np.array([0, 1.0, 0]), 2 * X),
        (np.array([-X, -Y, 0.0]), np.array([0, 1.0, 0]), np.array([1.0, 0, 0]), 2 * Y),
    ]
    used: list[list[tuple[float, float]]] = [[] for _ in range(4)]

    def slot(k: int, width: float, margin: float = 0.15, tries: int = 50) -> float | None:
        length = frames[k][3]
        for _ in range(tries):
            s = float(rng.uniform(0.2, length - width - 0.2))
            if all(s + width + margin <= a or s >= b + margin for a, b in used[k]):
                used[k].append((s, s + width))
                return s
        return None

    def wall_quad(k: int, s: float, width: float, z0: float, z1: float, off: float, tile: int) -> None:
        o, a, nrm, _ = frames[k]
        p0 = o + a * s + nrm * off
        p1 = p0 + a * width
        B.quad([p0 + [0, 0, z0], p1 + [0, 0, z0], p1 + [0, 0, z1], p0 + [0, 0, z1]], tile)

    def wall_box(k: int, s: float, width: float, d0: float, d1: float, z0: float, z1: float, tiles,
                 faces: str = "front left right top", solid: bool = True) -> None:
        """Box against wall k: along [s, s + width], from d0 to d1 m off the wall, z in [z0, z1]."""
        o, a, nrm, _ = frames[k]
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
        B.box(tuple(lo), tuple(hi), tmap, faces=" ".join(names[f] for f in faces.split()), solid=solid)

    order = rng.permutation(4)
    # Door (on a long or short wall) and window (on another wall).
    kd = int(order[0])
    s = slot(kd, 1.1)
    door = B.tile(_door(rng, 270, 120))
    frame_t = B.plain((0.96, 0.96, 0.95))
    if s is not None:
        wall_box(kd, s, 1.1, 0.0, 0.03, 0.0, 2.2, frame_t, solid=False)
        wall_quad(kd, s + 0.08, 0.94, 0.0, 2.12, 0.035, door)
    kw = int(order[1])
    s = slot(kw, 1.5)
    if s is not None:
        wall_quad(kw, s, 1.5, 0.9, 2.2, 0.01, B.tile(_window_view(rng, 180, 200)))
        wall_box(kw, s - 0.05, 1.6, 0.0, 0.18, 0.85, 0.9, frame_t, solid=False)
        rad = B.tile(_stripes(rng, 64, 128, (0.95, 0.95, 0.95), (0.78, 0.78, 0.78), 6))
        wall_box(kw, s + 0.2, 1.1, 0.03, 0.11, 0.2, 0.7, rad, solid=False)
    # Posters and a framed picture.
    for _ in range(int(rng.integers(1, 3)) + 1):
        k = int(rng.integers(4))
        pw, ph = float(rng.uniform(0.5, 0.8)), float(rng.uniform(0.7, 1.0))
        s = slot(k, pw)
        if s is not None:
            z0 = float(rng.uniform(1.2, 1.5))
            wall_quad(k, s, pw, z0, z0 + ph, 0.01, B.tile(_poster(rng, int(ph * 220), int(pw * 220))))
    # Furniture along the walls (depth <= 1.05 m, so the centre stays free for cameras).
    wood_t = B.tile(_wood(rng, 64, 256, 16, _pick(rng, [(0.6, 0.45, 0.3), (0.8, 0.7, 0.55), (0.3, 0.2, 0.12)]), (200, 400)))
    metal_t = B.tile(_metal(rng, 16, 16, (0.2, 0.2, 0.22)))
    k = int(order[2])
    s = slot(k, 1.0)
    if s is not None:  # bookshelf
        shelf = B.tile(_bookshelf(rng, 380, 200, 200.0))
        wall_box(k, s, 1.0, 0.0, 0.35, 0.0, 1.9, {"front": shelf, "*": wood_t})
    kc = k if rng.random() < 0.5 else int(order[3])
    s = slot(kc, 0.8)
    if s is not None:  # cabinet with drawers
        cab = B.tile(_drawers(rng, 160, 140, int(rng.integers(2, 5)), _pick(rng, _PLASTER + _FRAME)))
        wall_box(kc, s, 0.8, 0.0, 0.5, 0.0, 0.9, {"front": cab, "*": wood_t})
    kdsk = int(order[3])
    s = slot(kdsk, 1.4)
    if s is not None:  # desk, monitor, chair
        wall_box(kdsk, s, 1.4, 0.0, 0.7, 0.72, 0.76, wood_t, "front left right top bottom")
        for ls in (s + 0.02, s + 1.33):
            wall_box(kdsk, ls, 0.05, 0.02, 0.68, 0.0, 0.72, metal_t, "front left right back", solid=False)
        screen = _canvas(70, 110, (0.05, 0.05, 0.06))
        screen[5:65, 5:105] = np.asarray((0.15, 0.35, 0.6), np.float32) * (1 + 0.1 * _fbm(rng, 60, 100, 20, 3))[..., None]
        for _ in range(3):
            x0, y0 = rng.uniform(8, 60), rng.uniform(8, 35)
            _rect(screen, x0, y0, x0 + rng.uniform(20, 40), y0 + rng.uniform(15, 25), (0.92, 0.92, 0.92))
            _rect(screen, x0, y0, x0 + 40, y0 + 3, (0.3, 0.3, 0.35))
        wall_box(kdsk, s + 0.4, 0.6, 0.2, 0.25, 0.9, 1.25, {"front": B.tile(_u8(screen)), "*": metal_t},
                 "front left right top back", solid=False)
        wall_box(kdsk, s + 0.6, 0.2, 0.21, 0.24, 0.76, 0.9, metal_t, "front left right back", solid=False)
        fabric = B.tile(_u8(_material(rng, 32, 32, _pick(rng, _VIVID), 0.08, 3)))
        wall_box(kdsk, s + 0.45, 0.5, 0.75, 1.2, 0.42, 0.48, fabric, "front left right top back")  # seat
        wall_box(kdsk, s + 0.45, 0.5, 1.15, 1.2, 0.48, 0.95, fabric, "front left right top back")  # backrest
        for ls in (s + 0.47, s + 0.9):
            for d in (0.77, 1.15):
                wall_box(kdsk, ls, 0.03, d, d + 0.03, 0.0, 0.42, metal_t, "front left right back", solid=False)
    # Sofa on a remaining free stretch of the first wall with room.
    for k in order:
        s = slot(int(k), 1.8)
        if s is not None:
            sofa = B.tile(_u8(_material(rng, 64, 128, _pick(rng, [(0.3, 0.35, 0.45), (0.5, 0.4, 0.3), (0.35, 0.45, 0.35)]),
                                        0.08, 4)))
            wall_box(int(k), s, 1.8, 0.0, 0.85, 0.0, 0.45, sofa)
            wall_box(int(k), s, 1.8, 0.0, 0.2, 0.45, 0.85, sofa)
            break
    # A rug in the middle (flat, does not block cameras).
    rug = _canvas(140, 200, _pick(rng, _VIVID) * 0.7)
    _rect(rug, 10, 10, 190, 130, _pick(rng, _PLASTER))
    _rect(rug, 25, 25, 175, 115, _pick(rng, _VIVID) * 0.8)
    yy, xx = np.mgrid[0:140, 0:200]
    rug[((xx // 15 + yy // 15) % 2 == 0) & (np.abs(yy - 70) < 35) & (np.abs(xx - 100) < 60)] *= 0.6
    _shade(rug, 1 + 0.08 * _fbm(rng, 140, 200, 3, 2))
    rx, ry = float(rng.uniform(-1.0, 0.0)), float(rng.uniform(-0.8, -0.4))
    B.box((rx, ry, 0.0), (rx + 2.0, ry + 1.4, 0.012), B.tile(_u8(rug)), faces="+x -x +y -y +z", solid=False)
    # Ceiling lamp.
    B.box((-0.25, -0.25, Z - 0.15), (0.25, 0.25, Z), B.plain((0.98, 0.97, 0.9)), faces="+x -x +y -y -z", solid=False)
    return B.build("room", {"kind": "room", "size_m": list(ROOM_SIZE_M)})


def build_scene(kind: str = "street", seed: int = 0) -> trimesh.Scene:
    """Seeded textured scene (one mesh, one texture atlas), z-up, metres.

    ``scene.metadata["mcloc"]`` holds the kind, layout sizes and the axis-aligned boxes of
    solid objects (``solids``: [[min xyz], [max xyz]], used to keep cameras out of them).
    """
    _check_kind(kind)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0 if kind == "street" else 1]))
    return _street(rng) if kind == "street" else _room(rng)


# ---------------------------------------------------------------------------------------------
# Appearance variants
# ---------------------------------------------------------------------------------------------
def _sample_bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """img (H, W, 3) float; u, v in [0, 1] with v up -> (n, 3)."""
    H, W = img.shape[:2]
    x = np.clip(u * W - 0.5, 0, W - 1)
    y = np.clip((1 - v) * H - 0.5, 0, H - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    bot = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    return top * (1 - fy) + bot * fy


def _texture_image(visual: Any) -> np.ndarray | None:
    mat = getattr(visual, "material", None)
    im = getattr(mat, "baseColorTexture", None) if mat is not None else None
    if im is None and mat is not None:
        im = getattr(mat, "image", None)
    return None if im is None else np.asarray(im.convert("RGB"), dtype=np.float32)


def colour_only(scene: trimesh.Scene, target_faces: int = 50000) -> trimesh.Scene:
    """Same surfaces, texture replaced by vertex colours (as a TSDF / photogrammetry mesh).

    Textured geometry is subdivided to about ``target_faces`` triangles in all (edges of
    equal length everywhere) and each vertex takes the texture averaged over its footprint
    (mip level from the texel size of its triangles). Already coloured geometry is kept.
    """
    geoms = {n: g for n, g in scene.geometry.items() if isinstance(g, trimesh.Trimesh)}
    area = sum(float(g.area) for g in geoms.values())
    # Bisection leaves edges between max_edge / 2 and max_edge: about 4 x fewer faces than
    # the equilateral estimate; the factor 2 below was measured on the street and room.
    max_edge = 2.0 * float(np.sqrt(2.0 * area / max(int(target_faces), 1)))
    out = trimesh.Scene()
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        g = geoms.get(name)
        if g is None:
            continue
        tex = _texture_image(g.visual) if g.visual.kind == "texture" else None
        if tex is None or g.visual.uv is None:
            cg = g.copy()
            if not cg.visual.defined:
                cg.visual = trimesh.visual.ColorVisuals(cg, vertex_colors=np.full((len(cg.vertices), 4), 180, np.uint8))
        else:
            uv = np.asarray(g.visual.uv, dtype=float)
            eps = 1e-4  # uv rides along the subdivision without lengthening edges
            from trimesh import remesh

            v5, faces = remesh.subdivide_to_size(np.hstack([g.vertices, uv * eps]), g.faces, max_edge, max_iter=16)
            verts, uv = v5[:, :3], v5[:, 3:] / eps
            H, W = tex.shape[:2]
            # Per-face footprint in texels -> per-vertex mip level.
            px = uv[faces] * [W, H]
            e1, e2 = px[:, 1] - px[:, 0], px[:, 2] - px[:, 0]
            uv_area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
            foot = np.zeros(len(verts))
            np.maximum.at(foot, faces.ravel(), np.repeat(np.sqrt(2 * uv_area), 3))
            level = np.clip(np.floor(np.log2(np.maximum(foot, 1.0))), 0, 10).astype(int)
            colours = np.zeros((len(verts), 3))
            pyr = Image.fromarray(tex.astype(np.uint8))
            for lv in range(int(level.max()) + 1):
                sel = level == lv
                if sel.any():
                    colours[sel] = _sample_bilinear(np.asarray(pyr, np.float32), uv[sel, 0], uv[sel, 1])
                pyr = pyr.reduce(2) if min(pyr.size) >= 2 else pyr
            rgba = np.concatenate([np.clip(colours + 0.5, 0, 255), np.full((len(verts), 1), 255)], 1).astype(np.uint8)
            cg = trimesh.Trimesh(verts, faces, vertex_colors=rgba, process=False)
        out.add_geometry(cg, geom_name=name, node_name=node, transform=transform)
    out.metadata.update(scene.metadata)
    return out


def raw_geometry(scene: trimesh.Scene) -> trimesh.Scene:
    """Same triangles, no texture and no colours (renders grey, lit, in the Renderer)."""
    out = trimesh.Scene()
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        g = scene.geometry.get(name)
        if isinstance(g, trimesh.Trimesh):
            out.add_geometry(trimesh.Trimesh(g.vertices.copy(), g.faces.copy(), process=False),
                             geom_name=name, node_name=node, transform=transform)
    out.metadata.update(scene.metadata)
    return out


# ---------------------------------------------------------------------------------------------
# Cameras, free space, domain shift
# ---------------------------------------------------------------------------------------------
def default_camera(width: int = 320, height: int = 240, hfov_deg: float = 65.0) -> Camera:
    """Square-pixel pinhole camera with the principal point at the image centre."""
    fx = (width / 2) / np.tan(np.deg2rad(hfov_deg) / 2)
    return Camera(float(fx), float(fx), (width - 1) / 2, (height - 1) / 2, int(width), int(height))


def sample_camera_poses(kind: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 4, 4) world_from_cam, OpenCV axes, for a robot or handheld camera (1.2-1.8 m high).

    Street: on the road (|y| <= 1.8 m, clear of parked cars), |x| <= 25 m, looking mostly
    along the street (yaw within about +-50 deg of +-x), pitch -3..8 deg. Room: within
    |x| <= 1.5, |y| <= 1.0 (clear of furniture), looking across the room at least 2.5 m
    towards the walls and furniture, pitch about -20..5 deg.
    """
    _check_kind(kind)
    if int(n) < 0:
        raise ValueError(f"invalid number of poses {n}")
    n = int(n)
    eyes = np.zeros((n, 3))
    targets = np.zeros((n, 3))
    if kind == "street":
        eyes[:, 0] = rng.uniform(-STREET_LENGTH_M / 2 + 10, STREET_LENGTH_M / 2 - 10, n)
        eyes[:, 1] = rng.uniform(-1.8, 1.8, n)
        eyes[:, 2] = rng.uniform(1.2, 1.8, n)
        yaw = np.where(rng.random(n) < 0.5, 0.0, np.pi) + np.clip(rng.normal(0, np.deg2rad(22), n),
                                                                  -np.deg2rad(50), np.deg2rad(50))
        pitch = rng.uniform(np.deg2rad(-3), np.deg2rad(8), n)
        d = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], -1)
        targets = eyes + 10.0 * d
    else:
        X, Y, _ = (s / 2 for s in ROOM_SIZE_M)
        for i in range(n):
            eye = np.array([rng.uniform(-1.5, 1.5), rng.uniform(-1.0, 1.0), rng.uniform(1.2, 1.8)])
            for _ in range(100):
                yaw = rng.uniform(0, 2 * np.pi)
                d = np.array([np.cos(yaw), np.sin(yaw)])
                # Distance to the walls along d.
                with np.errstate(divide="ignore"):
                    t = np.min(np.where(d != 0, (np.sign(d) * np.array([X, Y]) - eye[:2]) / d, np.inf))
                if t >= 2.5:
                    break
            target_z = rng.uniform(0.4, 1.6)
            eyes[i] = eye
            targets[i] = [eye[0] + 0.9 * t * d[0], eye[1] + 0.9 * t * d[1], target_z]
    return look_at(eyes, targets, "z")


def is_free(scene: trimesh.Scene, centre: np.ndarray, margin_m: float = 0.2) -> bool:
    """Whether a camera centre (3,) lies in the free space of a scene built here: inside the
    street / room volume and outside every solid box (grown by ``margin_m``)."""
    meta = scene.metadata.get("mcloc", {})
    c = np.asarray(centre, dtype=float)
    if meta.get("kind") == "street":
        if abs(c[0]) > meta["length_m"] / 2 - 1.0 or abs(c[1]) > meta["facade_min_y_m"] - margin_m:
            return False
        if not (0.2 < c[2] < 3.0):
            return False
    elif meta.get("kind") == "room":
        sx, sy, sz = (s / 2 for s in meta["size_m"])
        if abs(c[0]) > sx - margin_m or abs(c[1]) > sy - margin_m or not (margin_m < c[2] < 2 * sz - margin_m):
            return False
    for lo, hi in meta.get("solids", []):
        if np.all(c > np.asarray(lo) - margin_m) and np.all(c < np.asarray(hi) + margin_m):
            return False
    return True


def domain_shift(rgb: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """A render made to look like a camera image: exposure, gamma, colour cast, vignetting,
    slight blur, sensor noise. rgb: (H, W, 3) or (N, H, W, 3) uint8 -> same shape, uint8."""
    from scipy.ndimage import gaussian_filter

    img = np.asarray(rgb)
    if img.dtype != np.uint8 or img.ndim not in (3, 4) or img.shape[-1] != 3:
        raise ValueError(f"rgb must be (H, W, 3) or (N, H, W, 3) uint8, got {img.shape} {img.dtype}")
    if not (np.isfinite(strength) and strength >= 0):
        raise ValueError(f"invalid strength {strength}: expected a finite value >= 0")
    if img.ndim == 4:
        return np.stack([domain_shift(im, rng, strength) for im in img])
    s = float(strength)
    x = img.astype(np.float32) / 255.0
    h, w = x.shape[:2]
    gamma = float(np.exp(rng.normal(0, 0.12 * s)))
    gain = float(np.exp(rng.normal(0, 0.20 * s)))
    cast = np.exp(rng.normal(0, 0.06 * s, 3)).astype(np.float32)
    x = np.power(x, gamma) * gain * cast + 0.015 * s  # black level
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
    x *= (1 - 0.12 * s * r2 / 2)[..., None]
    sigma = float(rng.uniform(0.4, 0.9) * s)
    if sigma > 0.05:
        x = gaussian_filter(x, sigma=(sigma, sigma, 0))
    noise_std = float(rng.uniform(0.008, 0.02) * s)
    x = x + rng.normal(0, 1, x.shape).astype(np.float32) * noise_std * np.sqrt(np.clip(x, 0.02, 1.0) + 0.05)
    return (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8)


# ---------------------------------------------------------------------------------------------
# make_scene
# ---------------------------------------------------------------------------------------------
def _free_offsets(scene, true_wfc, rng, trans_m, rot_deg, tries: int = 200) -> np.ndarray:
    """offset_poses one query at a time, redrawing the direction until the start is in free space."""
    out = np.zeros_like(true_wfc)
    for i, T in enumerate(true_wfc):
        for _ in range(tries):
            cand = offset_poses(T[None], rng, trans_m, rot_deg, "z")[0]
            if is_free(scene, cand[:3, 3], 0.1):
                break
        out[i] = cand
    return out


def make_scene(
    kind: str,
    out_dir: str | Path,
    n_queries: int = 20,
    seed: int = 0,
    width: int = 320,
    height: int = 240,
    fx: float | None = None,
    init_trans_m: float = 1.5,
    init_rot_deg: float = 10.0,
    query_appearance: str = "textured",
    overwrite: bool = False,
    domain_shift_strength: float = 1.0,
    progress: bool = False,
) -> Path:
    """Write a synthetic scene and its queries; returns the path of queries.json.

    out_dir gets mesh.glb (textured), mesh_colour.ply (vertex colours), mesh_raw.ply
    (geometry only), images/query_NNN.png (rendered at the true pose from the mesh of
    ``query_appearance``, then domain_shift), queries.json (initial world_from_cam exactly
    ``init_trans_m`` / ``init_rot_deg`` from the truth, plus "name" and "gt_world_from_cam")
    and scene.json (kind, seed, up axis, triangle counts, camera). fx: default 65 deg
    horizontal field of view. Raises FileExistsError when outputs exist and not overwrite.
    """
    from .queries import Query, pose_to_json, save_queries
    from .render import Renderer

    _check_kind(kind)
    if query_appearance not in QUERY_APPEARANCES:
        raise ValueError(f"invalid query_appearance {query_appearance!r}: expected one of {', '.join(QUERY_APPEARANCES)}")
    if int(n_queries) < 1:
        raise ValueError(f"invalid n_queries {n_queries}: need at least 1")
    if init_trans_m < 0 or init_rot_deg < 0:
        raise ValueError(f"invalid initial error {init_trans_m} m / {init_rot_deg} deg: must be >= 0")
    out = Path(out_dir)
    files = ["mesh.glb", "mesh_colour.ply", "mesh_raw.ply", "queries.json", "scene.json", "images"]
    existing = [f for f in files if (out / f).exists()]
    if existing and not overwrite:
        raise FileExistsError(f"'{out}' already holds {', '.join(existing)}; pass overwrite=True (--overwrite) to replace them")
    (out / "images").mkdir(parents=True, exist_ok=True)
    if overwrite:
        for old in (out / "images").glob("query_*.png"):
            old.unlink()

    camera = default_camera(width, height)
    if fx is not None:
        camera = Camera(float(fx), float(fx), camera.cx, camera.cy, camera.width, camera.height)
    ss = np.random.SeedSequence([int(seed), 0 if kind == "street" else 1, 7])
    rng_pose, rng_init, rng_shift = (np.random.default_rng(s) for s in ss.spawn(3))

    scene = build_scene(kind, seed)
    colour = colour_only(scene)
    raw = raw_geometry(scene)
    scene.export(out / "mesh.glb")
    colour.to_mesh().export(out / "mesh_colour.ply")
    raw.to_mesh().export(out / "mesh_raw.ply")

    gt = sample_camera_poses(kind, int(n_queries), rng_pose)
    init = _free_offsets(scene, gt, rng_init, init_trans_m, init_rot_deg)
    mesh_file = {"textured": "mesh.glb", "colour": "mesh_colour.ply", "raw": "mesh_raw.ply"}[query_appearance]
    queries = []
    iterator = range(len(gt))
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc=f"rendering {kind} queries", unit="image")
    with Renderer(out / mesh_file) as renderer:
        for i in iterator:
            rgb = renderer.render(invert_pose(gt[i]), camera).rgb[0]
            img = domain_shift(rgb, rng_shift, domain_shift_strength)
            path = out / "images" / f"query_{i:03d}.png"
            Image.fromarray(img).save(path)
            queries.append(Query(path, camera, init[i], {"name": f"{kind}_{i:03d}", "gt_world_from_cam": pose_to_json(gt[i])}))
    qpath = out / "queries.json"
    save_queries(qpath, queries)
    meta = {
        "kind": kind, "seed": int(seed), "up": "z", "units": "m",
        "triangles": {"textured": int(sum(len(g.faces) for g in scene.geometry.values())),
                      "colour": int(sum(len(g.faces) for g in colour.geometry.values())),
                      "raw": int(sum(len(g.faces) for g in raw.geometry.values()))},
        "bounds": np.asarray(scene.bounds).tolist(),
        "camera": {"K": [camera.fx, camera.fy, camera.cx, camera.cy], "width": camera.width, "height": camera.height},
        "n_queries": int(n_queries), "init_trans_m": float(init_trans_m), "init_rot_deg": float(init_rot_deg),
        "query_appearance": query_appearance, "domain_shift_strength": float(domain_shift_strength),
        "files": {"textured": "mesh.glb", "colour": "mesh_colour.ply", "raw": "mesh_raw.ply", "queries": "queries.json"},
    }
    (out / "scene.json").write_text(json.dumps(meta, indent=1))
    return qpath
