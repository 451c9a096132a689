"""The synthetic street: a 70 m street along x with facades, cars, trees and street furniture."""
from __future__ import annotations

import numpy as np
import trimesh

import mcloc_ros.scenes.textures as tx

from .builder import Builder
from .layout import FACADE_MIN_Y_M, ROAD_HALF_WIDTH_M, STREET_LENGTH_M


def build_street(rng: np.random.Generator) -> trimesh.Scene:
    """The seeded street (see :mod:`mcloc_ros.scenes`): one textured mesh on one atlas, z up, metres."""
    B = Builder()
    L, R, F = STREET_LENGTH_M, ROAD_HALF_WIDTH_M, FACADE_MIN_Y_M
    ppm = 26.0
    kerb_h = _ground(B, rng)
    _buildings(B, rng, ppm)
    _end_buildings(B, rng, ppm)
    _furniture(B, rng, kerb_h)
    return B.build("street", {"kind": "street", "length_m": L, "road_half_width_m": R, "facade_min_y_m": F})


def _ground(B: Builder, rng: np.random.Generator) -> float:
    """The road (with a crossing), the sidewalks and the curbs; returns the kerb height (m)."""
    L, R, F = STREET_LENGTH_M, ROAD_HALF_WIDTH_M, FACADE_MIN_Y_M
    crossings = [float(rng.uniform(-L / 4, L / 4))]
    road = B.tile(tx.asphalt(rng, L, 2 * R, 22.0, [c + L / 2 for c in crossings]))
    B.quad([(-L / 2, -R, 0), (L / 2, -R, 0), (L / 2, R, 0), (-L / 2, R, 0)], road)
    curb = B.tile(tx.metal(rng, 8, 512, (0.70, 0.69, 0.66)))
    kerb_h = 0.15
    for s in (-1, 1):
        walk = B.tile(tx.pavement(rng, L, F + 2.5 - R, 20.0))
        ya, yb = sorted((s * R, s * (F + 2.5)))
        z = kerb_h
        B.quad([(-L / 2, ya, z), (L / 2, ya, z), (L / 2, yb, z), (-L / 2, yb, z)], walk)
        # The curb face looks at the road (towards y = 0).
        yc = s * R
        if s > 0:
            B.quad([(-L / 2, yc, 0), (L / 2, yc, 0), (L / 2, yc, kerb_h), (-L / 2, yc, kerb_h)], curb)
        else:
            B.quad([(L / 2, yc, 0), (-L / 2, yc, 0), (-L / 2, yc, kerb_h), (L / 2, yc, kerb_h)], curb)
    return kerb_h


def _buildings(B: Builder, rng: np.random.Generator, ppm: float) -> None:
    """The two rows of buildings along the street, with cornices, balconies and awnings."""
    stone = B.tile(tx.metal(rng, 32, 256, (0.80, 0.78, 0.72)))
    slab = B.tile(tx.metal(rng, 32, 128, (0.55, 0.55, 0.56)))
    for s, xa, xb, yf, height, floors in _plan_buildings(rng):
        _building(B, rng, stone, slab, ppm, s, xa, xb, yf, height, floors)


def _plan_buildings(rng: np.random.Generator) -> list[tuple]:
    """Per building: (side, x0, x1, facade y, height, floor heights), in metres."""
    L, F = STREET_LENGTH_M, FACADE_MIN_Y_M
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
    return buildings


def _building(B: Builder, rng: np.random.Generator, stone: int, slab: int, ppm: float, s: int, xa: float,
              xb: float, yf: float, height: float, floors: list[float]) -> None:
    """One building: its box with facade and side walls, a cornice, maybe balconies and an awning."""
    depth = 10.0
    front = B.tile(tx.facade(rng, xb - xa, height, ppm, floors))
    base_rgb = tx.PLASTER[int(rng.integers(len(tx.PLASTER)))]
    side = B.tile(tx.side_wall(rng, depth, height, 10.0, base_rgb))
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
                rail = B.tile(tx.stripes(rng, 16, 64, (0.15, 0.15, 0.15), (0.0, 0.0, 0.0), 6))
                yr = yfront + out * 0.9
                q = [(bx, yr, z + 0.12), (bx + 2.5, yr, z + 0.12), (bx + 2.5, yr, z + 1.0), (bx, yr, z + 1.0)]
                B.quad(q if out > 0 else [q[1], q[0], q[3], q[2]], rail)
            z += fh
    # Awning over a shop.
    if rng.random() < 0.5:
        aw = B.tile(tx.stripes(rng, 32, 128, tx.pick(rng, tx.VIVID), (0.95, 0.95, 0.92), 32))
        ax = float(rng.uniform(xa + 0.5, max(xb - 4.5, xa + 0.6)))
        y0, y1 = sorted((yfront, yfront + out * 1.2))
        B.box((ax, y0, 2.7), (ax + 3.5, y1, 2.9), aw, faces="+x -x +y -y -z +z", solid=False)


def _end_buildings(B: Builder, rng: np.random.Generator, ppm: float) -> None:
    """The two buildings closing the street at x = +-L/2."""
    L, F = STREET_LENGTH_M, FACADE_MIN_Y_M
    for s in (-1, 1):
        height = float(rng.uniform(10.0, 18.0))
        floors = [4.0] + [3.0] * int((height - 4.6) // 3.0)
        height = sum(floors) + 0.6
        w = 2 * (F + 2.5)
        front = B.tile(tx.facade(rng, w, height, ppm * 0.8, floors))
        xf = s * L / 2
        lo, hi = ((xf, -w / 2, 0.0), (xf + 10.0, w / 2, height)) if s > 0 else ((xf - 10.0, -w / 2, 0.0), (xf, w / 2, height))
        B.box(lo, hi, {("-x" if s > 0 else "+x"): front}, faces="-x" if s > 0 else "+x")
        # Ground in front of the end buildings is the road/sidewalk already (they meet at x = +-L/2).


def _furniture(B: Builder, rng: np.random.Generator, kerb_h: float) -> None:
    """Street furniture on the sidewalks (|y| in 4.3 .. 6.8) and parked cars (|y| in 2.2 .. 3.9)."""
    pole = B.tile(tx.metal(rng, 64, 16, (0.18, 0.19, 0.20)))
    for s in (-1, 1):
        _side_furniture(B, rng, s, pole, kerb_h)


def _side_furniture(B: Builder, rng: np.random.Generator, s: int, pole: int, kerb_h: float) -> None:
    """Lamp posts, trees, a kiosk, benches, a bin and parked cars on side ``s`` (-1 south, +1 north)."""
    L = STREET_LENGTH_M
    for x in np.arange(-L / 2 + 6.0 + rng.uniform(0, 4), L / 2 - 4.0, 14.0):
        y = s * 4.5
        B.box((x - 0.08, y - 0.08, kerb_h), (x + 0.08, y + 0.08, 5.0), pole)
        B.box((x - 0.08, min(y, y - s * 1.2), 4.85), (x + 0.08, max(y, y - s * 1.2), 5.0), pole, solid=False)
        lamp = B.plain((0.95, 0.92, 0.75))
        B.box((x - 0.2, y - s * 1.2 - 0.15, 4.7), (x + 0.2, y - s * 1.2 + 0.15, 4.85), lamp, faces="+x -x +y -y -z", solid=False)
    for x in np.arange(-L / 2 + 12.0 + rng.uniform(0, 4), L / 2 - 6.0, 14.0):
        y = s * 5.2
        B.box((x - 0.15, y - 0.15, kerb_h), (x + 0.15, y + 0.15, 2.6), B.tile(tx.bark(rng, 96, 16)))
        canopy = B.tile(tx.leaves(rng, 96, 96))
        c = rng.uniform(1.0, 1.5)
        B.box((x - c, y - c, 2.5), (x + c, y + c, 2.5 + rng.uniform(2.0, 3.0)), canopy,
              faces="+x -x +y -y +z -z", solid=False)
    # Kiosk / bus shelter and benches.
    x = float(rng.uniform(-L / 3, L / 3))
    y0, y1 = sorted((s * 5.0, s * 6.8))
    kiosk_tiles = {f: B.tile(tx.poster(rng, 96, 96)) for f in ("+x", "-x", "+y", "-y")}
    kiosk_tiles["+z"] = B.plain(tx.pick(rng, tx.VIVID))
    B.box((x, y0, kerb_h), (x + 2.4, y1, 2.6), kiosk_tiles)
    for _ in range(2):
        x = float(rng.uniform(-L / 2 + 5, L / 2 - 5))
        y0, y1 = sorted((s * 6.0, s * 6.5))
        B.box((x, y0, kerb_h), (x + 1.8, y1, 0.6), B.tile(tx.stripes(rng, 16, 64, (0.45, 0.3, 0.18), (0.25, 0.15, 0.08), 8, False)))
    x = float(rng.uniform(-L / 2 + 5, L / 2 - 5))
    B.box((x, s * 4.6 - 0.25, kerb_h), (x + 0.5, s * 4.6 + 0.25, 1.0), B.tile(tx.metal(rng, 32, 32, (0.15, 0.35, 0.2))))
    # Parked cars.
    for x in np.arange(-L / 2 + 4.0, L / 2 - 6.0, 6.0):
        if rng.random() < 0.45:
            continue
        _car(B, rng, float(x + rng.uniform(0.3, 1.2)), s * 3.05)


def _car(B: Builder, rng, x0: float, yc: float) -> None:
    body = tx.pick(rng, tx.VIVID + [(0.6, 0.6, 0.62), (0.1, 0.1, 0.1), (0.9, 0.9, 0.9)])
    ln, wd = 4.2, 1.8
    side = tx.material(rng, 36, 168, body, 0.03, 10)
    for wx in (0.18, 0.82):  # wheels
        yy, xx = np.ogrid[0:36, 0:168]
        side[(yy - 36) ** 2 + (xx - wx * 168) ** 2 < 17 ** 2] = (0.05, 0.05, 0.05)
        side[(yy - 36) ** 2 + (xx - wx * 168) ** 2 < 8 ** 2] = (0.55, 0.55, 0.55)
    tx.rect(side, 70, 4, 71, 26, body * 0.5)
    tx.rect(side, 110, 4, 111, 26, body * 0.5)
    end = tx.material(rng, 36, 72, body, 0.03, 10)
    tx.rect(end, 4, 6, 16, 14, (0.9, 0.2, 0.1))
    tx.rect(end, 56, 6, 68, 14, (0.9, 0.2, 0.1))
    tx.rect(end, 26, 18, 46, 26, (0.9, 0.9, 0.85))
    cab = tx.canvas(24, 96, body)
    tx.glass(rng, cab, 4, 3, 44, 22)
    tx.glass(rng, cab, 50, 3, 90, 22)
    cab_end = tx.canvas(24, 72, body)
    tx.glass(rng, cab_end, 5, 3, 67, 22)
    t_side, t_end, t_cab, t_cab_end = B.tile(side), B.tile(end), B.tile(tx.u8(cab)), B.tile(tx.u8(cab_end))
    t_top = B.plain(body)
    y0, y1 = yc - wd / 2, yc + wd / 2
    B.box((x0, y0, 0.0), (x0 + ln, y1, 1.0), {"+y": t_side, "-y": t_side, "+x": t_end, "-x": t_end, "+z": t_top})
    B.box((x0 + 1.0, y0 + 0.1, 1.0), (x0 + 3.2, y1 - 0.1, 1.5),
          {"+y": t_cab, "-y": t_cab, "+x": t_cab_end, "-x": t_cab_end, "+z": t_top})
