"""Scene kinds, layout sizes and query appearances, shared by the scene modules."""
from __future__ import annotations

SCENE_KINDS = ("street", "room")
QUERY_APPEARANCES = ("textured", "colour", "raw")
STREET_LENGTH_M = 70.0
ROAD_HALF_WIDTH_M = 4.0
FACADE_MIN_Y_M = 7.0
ROOM_SIZE_M = (6.0, 5.0, 2.8)


def check_kind(kind: str) -> None:
    if kind not in SCENE_KINDS:
        raise ValueError(f"invalid scene kind {kind!r}: expected one of {', '.join(SCENE_KINDS)}")
