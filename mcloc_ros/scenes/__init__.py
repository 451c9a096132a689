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

Where things are:

==================  ===================================================================
``layout``          scene kinds, sizes, query appearances
``textures``        procedural textures (noise, facades, asphalt, wood, posters, ...)
``builder``         textured quads and boxes on one atlas -> one trimesh mesh
``street``, ``room``  the two scenes' geometry
``variants``        colour-only (vertex colours, as a TSDF mesh) and raw-geometry copies
``cameras``         default intrinsics, query poses, free space
``appearance``      render-to-photo domain shift
``make``            ``build_scene`` and ``make_scene`` (``mcloc make-scene``)
``fused``           street-fused / room-fused: the scenes TSDF-fused back from their own
                    rendered depth through a sensor model (holes, noise, a depth cut-off)
==================  ===================================================================
"""
from __future__ import annotations

from .appearance import domain_shift
from .cameras import default_camera, is_free, sample_camera_poses
from .fused import FUSED_KINDS, SENSORS, SensorConf, fusion_trajectory, make_fused_scene, sensor_depth
from .layout import FACADE_MIN_Y_M, QUERY_APPEARANCES, ROAD_HALF_WIDTH_M, ROOM_SIZE_M, SCENE_KINDS, STREET_LENGTH_M
from .make import build_scene, make_scene
from .variants import colour_only, raw_geometry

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
    "FUSED_KINDS",
    "SensorConf",
    "SENSORS",
    "sensor_depth",
    "fusion_trajectory",
    "make_fused_scene",
]
