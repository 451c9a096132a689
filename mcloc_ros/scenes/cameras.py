"""Camera intrinsics and poses in the synthetic scenes, and their free space."""
from __future__ import annotations

import numpy as np
import trimesh

from ..geometry import Camera, look_at
from .layout import ROOM_SIZE_M, STREET_LENGTH_M, check_kind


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
    check_kind(kind)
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
