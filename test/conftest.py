"""Shared test setup: headless rendering over EGL (set before anything imports OpenGL), a
level-of-detail cache of the test session's own (not the user's ~/.cache), and the scenes that
several modules use, each built once a session: the synthetic street as make-scene writes it,
walks along it with their renders, and the TSDF mesh fused from real SUN3D frames.

The shared fixtures are read-only: a test that changes one copies it first (their arrays are
not writeable)."""
from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np
import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("MCLOC_CACHE_DIR", tempfile.mkdtemp(prefix="mcloc-test-cache-"))

if TYPE_CHECKING:
    import trimesh

    from mcloc_ros.geometry import Camera


@pytest.fixture(scope="session")
def street_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The synthetic street as ``mcloc make-scene`` writes it (seed 0, 8 queries at 160x120 from
    1.5 m / 10 deg): its folder, with mesh.glb, mesh_colour.ply, mesh_raw.ply, images/,
    queries.json and scene.json. Read only: copy it before writing into it."""
    from mcloc_ros.scenes import make_scene

    d = tmp_path_factory.mktemp("street")
    make_scene("street", d, n_queries=8, width=160, height=120)
    return d


@dataclass(frozen=True)
class StreetWalk:
    """A camera walking straight along the street and its renders (read-only arrays).

    scene: build_scene("street", 0) in memory (the mesh of ``mesh``); mesh: the street scene's
    mesh.glb; camera: 160x120, fx = fy = 100 px; start: world_from_cam (4, 4) of the first
    frame; poses: world_from_cam (n, 4, 4), ``step_m`` apart along the optical axis projected
    on the ground, same orientation; rgb: (n, 120, 160, 3) uint8 renders at ``poses``.
    """

    scene: trimesh.Scene
    mesh: Path
    camera: Camera
    start: np.ndarray
    poses: np.ndarray
    rgb: np.ndarray


def _read_only(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@pytest.fixture(scope="session")
def street_walk(street_scene: Path) -> Callable[..., StreetWalk]:
    """``street_walk(seed, n, step_m=0.2)``: the StreetWalk of ``n`` frames from the camera
    pose that sample_camera_poses("street", 1, default_rng(seed)) draws; each walk is built
    once a session, all on one in-memory street."""
    from mcloc_ros import scenes
    from mcloc_ros.geometry import Camera, invert_pose, make_pose
    from mcloc_ros.render import Renderer

    scene = scenes.build_scene("street", seed=0)
    cam = Camera(100.0, 100.0, 79.5, 59.5, 160, 120)
    walks: dict[tuple[int, int, float], StreetWalk] = {}

    def walk(seed: int, n: int, step_m: float = 0.2) -> StreetWalk:
        key = (seed, n, step_m)
        if key not in walks:
            start = scenes.sample_camera_poses("street", 1, np.random.default_rng(seed))[0]
            fwd = start[:3, 2].copy()
            fwd[2] = 0.0
            fwd /= np.linalg.norm(fwd)
            poses = np.stack([make_pose(start[:3, :3], start[:3, 3] + step_m * i * fwd) for i in range(n)])
            with Renderer(scene) as r:
                rgb = r.render(invert_pose(poses), cam).rgb
            walks[key] = StreetWalk(scene, street_scene / "mesh.glb", cam, _read_only(start), _read_only(poses),
                                    _read_only(rgb))
        return walks[key]

    return walk


@pytest.fixture(scope="session")
def sun3d(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """render_fixtures.fuse_sun3d: the TSDF mesh of 10 real SUN3D frames and views around the
    held-out ones, plus "frames": the folder of the 10 frames it read (skips without open3d
    or the data)."""
    from render_fixtures import fuse_sun3d

    d = tmp_path_factory.mktemp("sun3d")
    out = fuse_sun3d(d)
    _read_only(out["views"])
    return {**out, "frames": d / "frames"}
