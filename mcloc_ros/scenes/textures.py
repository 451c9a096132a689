"""Procedural textures (numpy): float32 images in [0, 1] or uint8 RGB, row 0 at the top.

Generic helpers (noise, shapes, letters, windows) and the materials of the street and room.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from PIL import Image


def fbm(rng: np.random.Generator, h: int, w: int, cell_px: float, octaves: int = 4, gain: float = 0.55,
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


def canvas(h: int, w: int, rgb: Any) -> np.ndarray:
    return np.broadcast_to(np.asarray(rgb, np.float32), (h, w, 3)).copy()


def shade(img: np.ndarray, f: np.ndarray) -> None:
    img *= f[..., None]


def rect(img: np.ndarray, x0: float, y0: float, x1: float, y1: float, rgb: Any) -> None:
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


def jitter(rng: np.random.Generator, rgb: Any, amount: float = 0.06) -> np.ndarray:
    return np.clip(np.asarray(rgb, np.float32) * (1 + rng.normal(0, amount, 3)), 0, 1)


def u8(img: np.ndarray) -> np.ndarray:
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def material(rng, h, w, rgb, grain=0.05, cell=40.0):
    """Plain material with multi-scale noise: stains at ``cell`` px, grain at 2-4 px."""
    img = canvas(h, w, rgb)
    f = 1 + grain * fbm(rng, h, w, cell, 5) + 0.5 * grain * fbm(rng, h, w, 3.0, 2)
    shade(img, f)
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
            rect(img, x, y0, x + st, y1, rgb)
            rect(img, x, y0, x + lw, y0 + st, rgb)
            rect(img, x, y1 - st, x + lw, y1, rgb)
        elif kind == 1:  # box
            rect(img, x, y0, x + lw, y0 + st, rgb)
            rect(img, x, y1 - st, x + lw, y1, rgb)
            rect(img, x, y0, x + st, y1, rgb)
            rect(img, x + lw - st, y0, x + lw, y1, rgb)
        elif kind == 2:  # H
            rect(img, x, y0, x + st, y1, rgb)
            rect(img, x + lw - st, y0, x + lw, y1, rgb)
            rect(img, x, (y0 + y1) / 2 - st / 2, x + lw, (y0 + y1) / 2 + st / 2, rgb)
        else:  # L / T
            rect(img, x + lw / 2 - st / 2, y0, x + lw / 2 + st / 2, y1, rgb)
            rect(img, x, y0 if rng.random() < 0.5 else y1 - st, x + lw, (y0 if rng.random() < 0.5 else y1 - st) + st, rgb)
        x += lw + st * 1.2


PLASTER = [(0.86, 0.80, 0.66), (0.80, 0.62, 0.42), (0.72, 0.42, 0.32), (0.88, 0.82, 0.52), (0.70, 0.70, 0.68),
            (0.84, 0.64, 0.58), (0.62, 0.70, 0.60), (0.58, 0.64, 0.72), (0.92, 0.90, 0.84), (0.66, 0.55, 0.45)]
_BRICK = [(0.55, 0.25, 0.18), (0.45, 0.28, 0.20), (0.70, 0.55, 0.38), (0.60, 0.35, 0.25)]
FRAME = [(0.95, 0.95, 0.93), (0.15, 0.30, 0.20), (0.35, 0.22, 0.12), (0.10, 0.10, 0.10), (0.45, 0.47, 0.50)]
VIVID = [(0.80, 0.10, 0.10), (0.10, 0.30, 0.70), (0.10, 0.55, 0.25), (0.90, 0.60, 0.05), (0.50, 0.15, 0.55),
          (0.05, 0.55, 0.60), (0.90, 0.90, 0.90), (0.10, 0.10, 0.12)]


def pick(rng, palette):
    return jitter(rng, palette[int(rng.integers(len(palette)))])


def glass(rng, img, x0, y0, x1, y1) -> None:
    """Window glass: dark, sky reflection gradient, noise, sometimes curtains or a lit room."""
    h, w = int(round(y1)) - int(round(y0)), int(round(x1)) - int(round(x0))
    if h <= 0 or w <= 0:
        return
    t = np.linspace(0, 1, h, dtype=np.float32)[:, None]
    base = np.asarray(jitter(rng, (0.20, 0.25, 0.32), 0.15))
    g = base * (1.35 - 0.6 * t)[..., None] * np.ones((1, w, 1), np.float32)
    g *= (1 + 0.12 * fbm(rng, h, w, max(w, 4) / 2, 3))[..., None]
    r = rng.random()
    if r < 0.3:  # curtains
        c = jitter(rng, PLASTER[int(rng.integers(len(PLASTER)))], 0.1)
        cw = int(w * rng.uniform(0.2, 0.45))
        folds = 1 + 0.15 * np.sin(np.arange(w) * rng.uniform(0.8, 1.6))[None, :, None]
        g[:, :cw] = (c * folds[:, :cw])
        g[:, w - cw:] = (c * folds[:, w - cw:])
    elif r < 0.4:  # a lit room
        g = g * 0.4 + np.asarray((0.9, 0.8, 0.5), np.float32) * 0.6
    _paste(img, int(round(x0)), int(round(y0)), g)


def _window(rng, img, x0, y0, x1, y1, frame_rgb, style) -> None:
    fw = max((x1 - x0) * 0.07, 1.0)
    sill = jitter(rng, (0.85, 0.83, 0.78), 0.05)
    rect(img, x0 - fw, y1, x1 + fw, y1 + 1.5 * fw, sill)  # sill
    if style.get("lintel"):
        rect(img, x0 - fw, y0 - 2 * fw, x1 + fw, y0, sill)
    if style.get("shutters"):
        sw = (x1 - x0) * 0.5
        sc = style["shutter_rgb"]
        for xa in (x0 - sw - fw, x1 + fw):
            rect(img, xa, y0, xa + sw, y1, sc)
            for k in range(int((y1 - y0) / 3)):
                rect(img, xa, y0 + 3 * k, xa + sw, y0 + 3 * k + 1, sc * 0.75)
    rect(img, x0, y0, x1, y1, frame_rgb)
    glass(rng, img, x0 + fw, y0 + fw, x1 - fw, y1 - fw)
    if style.get("mullions", 1):
        xm = (x0 + x1) / 2
        rect(img, xm - fw / 2, y0, xm + fw / 2, y1, frame_rgb)
        if style.get("mullions", 1) > 1:
            ym = y0 + (y1 - y0) * 0.35
            rect(img, x0, ym - fw / 2, x1, ym + fw / 2, frame_rgb)


def facade(rng, width_m: float, height_m: float, ppm: float, floors: list[float]) -> np.ndarray:
    """A building front: plaster or brick, window grid per floor, shop or door at street level."""
    h, w = max(int(round(height_m * ppm)), 8), max(int(round(width_m * ppm)), 8)
    brick = rng.random() < 0.35
    if brick:
        base = pick(rng, _BRICK)
        img = material(rng, h, w, base, 0.05, 60)
        bh, bw = 0.09 * ppm * 1.5, 0.25 * ppm * 1.5
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        row = np.floor(yy / bh)
        xs = xx + (row % 2) * bw / 2
        col = np.floor(xs / bw)
        tone = rng.normal(0, 0.08, 4096).astype(np.float32)
        idx = ((row * 131 + col * 17) % 4096).astype(int)
        shade(img, 1 + tone[idx])
        mortar = ((yy % bh) < 1.0) | ((xs % bw) < 1.0)
        img[mortar] = img[mortar] * 0.4 + 0.55
    else:
        base = pick(rng, PLASTER)
        img = material(rng, h, w, base, 0.06, 50)
    # Large stains and grime near the ground.
    shade(img, 1 - 0.06 * np.clip(fbm(rng, h, w, 120, 3), 0, None))
    zg = np.clip((np.arange(h, dtype=np.float32)[:, None] - (h - 1.0 * ppm)) / ppm, 0, 1)
    shade(img, 1 - 0.25 * zg * np.ones((1, w), np.float32))
    frame = pick(rng, FRAME)
    style = {"lintel": rng.random() < 0.5, "shutters": rng.random() < 0.3, "mullions": int(rng.integers(0, 3)),
             "shutter_rgb": pick(rng, [(0.2, 0.4, 0.25), (0.5, 0.3, 0.15), (0.3, 0.4, 0.6), (0.6, 0.6, 0.6)])}
    win_w = rng.uniform(1.0, 1.4) * ppm
    win_h = rng.uniform(1.3, 1.7) * ppm
    spacing = rng.uniform(2.4, 3.2) * ppm
    band = rng.random() < 0.6
    band_rgb = jitter(rng, np.clip(base * 1.15 + 0.05, 0, 1), 0.03)
    # Upper floors (floors[0] is the ground floor height).
    z = floors[0]
    for fh in floors[1:]:
        y_floor = h - z * ppm  # pixel row of this floor level
        if band:
            rect(img, 0, y_floor - 0.18 * ppm, w, y_floor, band_rgb)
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
    rect(img, 0, 0, w, 0.35 * ppm, jitter(rng, (0.8, 0.78, 0.72), 0.05))
    rect(img, 0, 0.35 * ppm, w, 0.42 * ppm, jitter(rng, (0.5, 0.48, 0.45), 0.05))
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
            sign = pick(rng, VIVID)
            rect(img, x, g0 + 0.3 * ppm, x + uw, g0 + 0.9 * ppm, sign)
            ink = np.ones(3, np.float32) - sign if rng.random() < 0.7 else pick(rng, VIVID)
            _letters(rng, img, x + 0.2 * ppm, g0 + 0.42 * ppm, x + uw - 0.2 * ppm, g0 + 0.78 * ppm, ink)
            fr = pick(rng, FRAME)
            rect(img, x, g0 + 1.0 * ppm, x + uw, h - 0.15 * ppm, fr)
            dw = 1.0 * ppm
            door_left = rng.random() < 0.5
            dx = x + 0.1 * ppm if door_left else x + uw - dw - 0.1 * ppm
            gx0, gx1 = (dx + dw + 0.1 * ppm, x + uw - 0.1 * ppm) if door_left else (x + 0.1 * ppm, dx - 0.1 * ppm)
            glass(rng, img, gx0, g0 + 1.1 * ppm, gx1, h - 0.6 * ppm)
            for _ in range(int(rng.integers(2, 7))):  # goods on display
                gx = rng.uniform(gx0, max(gx1 - 0.4 * ppm, gx0 + 1))
                gy = rng.uniform(h - 1.6 * ppm, h - 0.9 * ppm)
                rect(img, gx, gy, gx + rng.uniform(0.2, 0.6) * ppm, h - 0.6 * ppm, pick(rng, VIVID) * 0.8)
            rect(img, dx, g0 + 1.1 * ppm, dx + dw, h, fr * 0.7)
            glass(rng, img, dx + 0.12 * ppm, g0 + 1.25 * ppm, dx + dw - 0.12 * ppm, h - 0.3 * ppm)
        else:
            wood = jitter(rng, (0.40, 0.25, 0.14), 0.15)
            dx = x + uw / 2 - 0.6 * ppm
            rect(img, dx - 0.12 * ppm, h - 2.5 * ppm, dx + 1.32 * ppm, h, (0.85, 0.83, 0.78))
            door = material(rng, int(2.35 * ppm), int(1.2 * ppm), wood, 0.1, 6)
            dh, dw_ = door.shape[:2]
            for py, px in ((0.15, 0.12), (0.15, 0.55), (0.55, 0.12), (0.55, 0.55)):
                rect(door, px * dw_, py * dh, (px + 0.33) * dw_, (py + 0.3) * dh, wood * 0.8)
            _paste(img, int(dx), int(h - dh), door)
            for side in (-1, 1):
                wx = x + uw / 2 + side * 1.3 * ppm
                _window(rng, img, wx - 0.4 * ppm, g0 + 1.2 * ppm, wx + 0.4 * ppm, g0 + 2.4 * ppm, frame, style)
        x += uw + rng.uniform(0.2, 0.8) * ppm
    return u8(img)


def side_wall(rng, depth_m, height_m, ppm, base) -> np.ndarray:
    h, w = max(int(round(height_m * ppm)), 4), max(int(round(depth_m * ppm)), 4)
    img = material(rng, h, w, jitter(rng, base, 0.05), 0.07, 30)
    for z in np.arange(3.5, height_m - 1.5, 3.0):
        if rng.random() < 0.4:
            xc = rng.uniform(0.2, 0.8) * w
            _window(rng, img, xc - 0.4 * ppm, h - (z + 1.8) * ppm, xc + 0.4 * ppm, h - (z + 0.8) * ppm,
                    (0.9, 0.9, 0.9), {"mullions": 0})
    return u8(img)


def asphalt(rng, length_m, width_m, ppm, crossings) -> np.ndarray:
    """Road texture, x along the road (image columns), y across (rows, top = +y)."""
    h, w = int(round(width_m * ppm)), int(round(length_m * ppm))
    img = canvas(h, w, (0.30, 0.30, 0.31))
    f = 1 + 0.10 * fbm(rng, h, w, 200, 3) + 0.08 * fbm(rng, h, w, 20, 3) + 0.10 * fbm(rng, h, w, 2.0, 1)
    shade(img, f)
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
            shade(img, 1 - 0.35 * blob)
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
        rect(img, x * ppm, row(0) - lw / 2, (x + 3.0) * ppm, row(0) + lw / 2, paint)
        x += 8.0
    for s in (-1, 1):  # edge lines and parking bays
        rect(img, 0, row(s * (width_m / 2 - 2.1)) - lw / 2, w, row(s * (width_m / 2 - 2.1)) + lw / 2, paint)
        for xb in np.arange(2.0, length_m, 6.0):
            y_in, y_out = row(s * (width_m / 2 - 2.1)), row(s * (width_m / 2 - 0.2))
            rect(img, xb * ppm, min(y_in, y_out), xb * ppm + lw, max(y_in, y_out), paint)
    for xc in crossings:  # zebra crossings
        for yk in np.arange(-width_m / 2 + 0.5, width_m / 2 - 0.5, 1.0):
            rect(img, (xc - 2.0) * ppm, row(yk + 0.5), (xc + 2.0) * ppm, row(yk), paint)
    worn = 1 - 0.25 * np.clip(fbm(rng, h, w, 8, 3), 0, None)
    shade(img, worn)
    return u8(img)


def pavement(rng, length_m, width_m, ppm, tile_m=0.4) -> np.ndarray:
    h, w = int(round(width_m * ppm)), int(round(length_m * ppm))
    img = material(rng, h, w, jitter(rng, (0.62, 0.60, 0.57), 0.05), 0.05, 100)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    t = tile_m * ppm
    r, c = np.floor(yy / t), np.floor((xx + (np.floor(yy / t) % 2) * t / 2) / t)
    tone = rng.normal(0, 0.05, 8192).astype(np.float32)
    shade(img, 1 + tone[((r * 977 + c * 31) % 8192).astype(int)])
    joint = ((yy % t) < 1.0) | (((xx + (r % 2) * t / 2) % t) < 1.0)
    img[joint] *= 0.6
    shade(img, 1 - 0.2 * np.clip(fbm(rng, h, w, 30, 3), 0, None))
    return u8(img)


def leaves(rng, h, w) -> np.ndarray:
    img = canvas(h, w, jitter(rng, (0.20, 0.38, 0.15), 0.12))
    shade(img, np.clip(1 + 0.35 * fbm(rng, h, w, 24, 5, 0.7), 0.2, 2.0))
    holes = fbm(rng, h, w, 10, 3) > 1.3
    img[holes] *= 0.3
    return u8(img)


def bark(rng, h, w) -> np.ndarray:
    img = canvas(h, w, jitter(rng, (0.30, 0.22, 0.15), 0.1))
    shade(img, 1 + 0.25 * fbm(rng, h, w, 3, 3, aspect=0.15))
    return u8(img)


def metal(rng, h, w, rgb) -> np.ndarray:
    return u8(material(rng, h, w, jitter(rng, rgb, 0.05), 0.08, 10))


def stripes(rng, h, w, a, b, period_px, vertical=True) -> np.ndarray:
    img = canvas(h, w, a)
    idx = np.arange(w if vertical else h)
    mask = (idx // max(period_px // 2, 1)) % 2 == 1
    if vertical:
        img[:, mask] = b
    else:
        img[mask] = b
    shade(img, 1 + 0.04 * fbm(rng, h, w, 8, 3))
    return u8(img)


def poster(rng, h, w) -> np.ndarray:
    """A poster: background, bold shapes, a picture block, title and text lines."""
    bg = pick(rng, VIVID + PLASTER)
    img = material(rng, h, w, bg, 0.03, 20)
    yy, xx = np.mgrid[0:h, 0:w]
    for _ in range(int(rng.integers(2, 5))):
        c = pick(rng, VIVID)
        if rng.random() < 0.5:
            r = rng.uniform(0.1, 0.35) * w
            img[(yy - rng.uniform(0, h)) ** 2 + (xx - rng.uniform(0, w)) ** 2 < r ** 2] = c
        else:
            x0, y0 = rng.uniform(0, w), rng.uniform(0, h * 0.7)
            rect(img, x0, y0, x0 + rng.uniform(0.1, 0.6) * w, y0 + rng.uniform(0.05, 0.3) * h, c)
    # Picture block: a little landscape (sky gradient, hills from noise).
    py0, py1, px0, px1 = int(0.35 * h), int(0.65 * h), int(0.1 * w), int(0.9 * w)
    ph, pw = py1 - py0, px1 - px0
    sky = np.linspace(0, 1, ph, dtype=np.float32)[:, None, None] * np.array([0.3, 0.2, -0.1], np.float32)
    pic = np.asarray(jitter(rng, (0.4, 0.6, 0.9), 0.1)) + sky * np.ones((1, pw, 1), np.float32)
    hill = (0.5 + 0.15 * fbm(rng, 1, pw, pw / 3, 3)[0]) * ph
    ground = np.arange(ph)[:, None] > hill[None, :]
    pic[ground] = jitter(rng, (0.25, 0.45, 0.2), 0.1)
    shade(pic, 1 + 0.08 * fbm(rng, ph, pw, 6, 3))
    img[py0:py1, px0:px1] = pic
    ink = np.ones(3, np.float32) - np.asarray(bg) if np.mean(bg) > 0.5 else np.ones(3, np.float32) * 0.95
    ink = np.clip(ink, 0, 1) * 0.2 if np.mean(bg) > 0.5 else ink
    _letters(rng, img, 0.08 * w, 0.08 * h, 0.92 * w, 0.2 * h, ink)
    for k in range(5):
        y = 0.72 * h + k * 0.045 * h
        rect(img, 0.1 * w, y, rng.uniform(0.5, 0.9) * w, y + 0.018 * h, ink)
    return u8(img)


def wood(rng, h, w, plank_px, rgb, lengths_px) -> np.ndarray:
    """Planks along x: per-plank tone, stretched grain, joints, staggered ends, knots."""
    img = canvas(h, w, rgb)
    grain = fbm(rng, h, w, 4, 3, aspect=12)
    shade(img, 1 + 0.10 * grain)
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
    return u8(img)


def tiles_floor(rng, h, w, tile_px) -> np.ndarray:
    base = pick(rng, [(0.85, 0.84, 0.80), (0.55, 0.55, 0.58), (0.75, 0.65, 0.55)])
    img = material(rng, h, w, base, 0.04, 30)
    veins = np.abs(fbm(rng, h, w, 40, 5, 0.6)) < 0.08
    img[veins] *= 0.8
    yy, xx = np.mgrid[0:h, 0:w]
    r, c = yy // tile_px, xx // tile_px
    tone = rng.normal(0, 0.04, 4096).astype(np.float32)
    shade(img, 1 + tone[((r * 61 + c * 7) % 4096).astype(int)])
    grout = ((yy % tile_px) < 2) | ((xx % tile_px) < 2)
    img[grout] = (0.45, 0.43, 0.40)
    return u8(img)


def bookshelf(rng, h, w, ppm, shelf_m=0.36) -> np.ndarray:
    wood = jitter(rng, (0.45, 0.30, 0.18), 0.2)
    img = material(rng, h, w, wood * 0.5, 0.05, 10)  # dark back
    board = int(0.025 * ppm)
    side = int(0.02 * ppm)
    rect(img, 0, 0, side, h, wood)
    rect(img, w - side, 0, w, h, wood)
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
            c = pick(rng, VIVID + PLASTER + _BRICK)
            rect(img, x, y_next - bh, x + bw - 1, y_next, c)
            if rng.random() < 0.5:
                rect(img, x, y_next - bh * 0.8, x + bw - 1, y_next - bh * 0.75, np.clip(c * 0.5 + 0.4, 0, 1))
            x += bw
        rect(img, 0, y_next, w, y_next + board, wood)
        y = y_next + board
    rect(img, 0, 0, w, board, wood)
    return u8(img)


def drawers(rng, h, w, n, rgb) -> np.ndarray:
    img = material(rng, h, w, rgb, 0.03, 20)
    for k in range(n):
        y0, y1 = k * h / n, (k + 1) * h / n
        rect(img, 0, y0, w, y0 + 2, np.asarray(rgb) * 0.5)
        rect(img, w * 0.4, (y0 + y1) / 2 - 2, w * 0.6, (y0 + y1) / 2 + 2, (0.75, 0.75, 0.78))
    return u8(img)


def door(rng, h, w) -> np.ndarray:
    wood = jitter(rng, pick(rng, [(0.55, 0.38, 0.22), (0.9, 0.9, 0.88), (0.35, 0.22, 0.12)]), 0.05)
    img = canvas(h, w, wood)
    shade(img, 1 + 0.06 * fbm(rng, h, w, 3, 3, aspect=0.1))
    for py, ph in ((0.06, 0.38), (0.52, 0.42)):
        for px in (0.12, 0.56):
            rect(img, px * w, py * h, (px + 0.32) * w, (py + ph) * h, wood * 0.85)
            rect(img, px * w + 3, py * h + 3, (px + 0.32) * w - 3, (py + ph) * h - 3, wood * 1.05)
    rect(img, 0.84 * w, 0.5 * h, 0.95 * w, 0.53 * h, (0.8, 0.78, 0.7))
    return u8(img)


def window_view(rng, h, w) -> np.ndarray:
    """A window seen from inside: frame, sky, far buildings and a tree outside."""
    img = canvas(h, w, (0.95, 0.95, 0.93))
    fw = int(0.06 * w)
    gh, gw = h - 2 * fw, w - 2 * fw
    t = np.linspace(0, 1, gh, dtype=np.float32)[:, None, None]
    view = np.asarray((0.45, 0.65, 0.95), np.float32) * (1 - 0.4 * t) + 0.4 * t * np.ones((1, gw, 3), np.float32)
    x = 0
    while x < gw:
        bw = int(rng.uniform(0.1, 0.3) * gw)
        top = int(rng.uniform(0.3, 0.7) * gh)
        c = pick(rng, PLASTER) * 0.8
        view[top:, x:x + bw] = c
        for wy in range(top + 6, gh - 4, 12):
            for wx in range(x + 4, min(x + bw - 4, gw), 10):
                view[wy:wy + 5, wx:wx + 4] = (0.2, 0.25, 0.3)
        x += bw
    yy, xx = np.ogrid[0:gh, 0:gw]
    cx = rng.uniform(0.2, 0.8) * gw
    leaf = ((yy - 0.55 * gh) ** 2 + (xx - cx) ** 2) < (0.25 * gw) ** 2
    leaf &= fbm(rng, gh, gw, 6, 3) > -0.6
    view[leaf] = np.asarray((0.2, 0.4, 0.15)) * (1 + 0.3 * fbm(rng, gh, gw, 4, 2))[leaf][:, None]
    img[fw:fw + gh, fw:fw + gw] = view
    rect(img, w / 2 - fw / 2, 0, w / 2 + fw / 2, h, (0.95, 0.95, 0.93))
    rect(img, 0, h * 0.35 - fw / 2, w, h * 0.35 + fw / 2, (0.95, 0.95, 0.93))
    return u8(img)
