"""The queries and results JSON files of the offline CLI (``mcloc refine``).

Queries: ``{"queries": [{"image": "rel/path.png", "K": [fx, fy, cx, cy], "width": W,
"height": H, "world_from_cam": {"position": [x, y, z], "orientation_xyzw": [qx, qy, qz, qw]}}]}``
with the camera in OpenCV optical axes; image paths are relative to the JSON file. Optional
per-query keys are kept as they are (e.g. ``"name"``, ``"gt_world_from_cam"``).
Results repeat each entry and add ``refined`` (same form as ``world_from_cam``),
``covariance`` (36 floats, row-major, x y z rot_x rot_y rot_z), ``score``, ``converged``,
``steps`` and ``seconds``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .geometry import Camera, pose_from_pq, pose_to_pq, up_vector

__all__ = ["QueryError", "Query", "load_queries", "save_queries", "pose_to_json", "pose_from_json", "load_image",
           "prior_covariance", "bag_up_axis"]


def prior_covariance(trans_m: float, rot_deg: float, up: str, vert_ratio: float = 0.1) -> np.ndarray:
    """(6, 6) covariance (x, y, z, rot_x, rot_y, rot_z; m^2, rad^2) matching an offset of
    ``trans_m`` (mostly horizontal, vertical std ``vert_ratio`` of horizontal) and ``rot_deg``
    about a random axis: the std per horizontal axis is trans_m / sqrt(2), per rotation axis
    rot / sqrt(3), so that the expected norms equal the offsets."""
    u = up_vector(up)
    s_h = trans_m / np.sqrt(2.0)
    P_up = np.outer(u, u)
    cov_t = s_h ** 2 * (np.eye(3) - P_up) + (vert_ratio * s_h) ** 2 * P_up
    s_r = np.deg2rad(rot_deg) / np.sqrt(3.0)
    cov = np.zeros((6, 6))
    cov[:3, :3] = cov_t
    cov[3:, 3:] = s_r ** 2 * np.eye(3)
    # Keep it invertible when trans_m or rot_deg is zero.
    return cov + 1e-12 * np.eye(6)


class QueryError(ValueError):
    """A queries file or one of its entries is malformed."""


@dataclass
class Query:
    """One query: image path, intrinsics, initial world_from_cam (4, 4), OpenCV axes."""

    image: Path
    camera: Camera
    world_from_cam: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def gt_world_from_cam(self) -> np.ndarray | None:
        gt = self.extra.get("gt_world_from_cam")
        return None if gt is None else pose_from_json(gt, "gt_world_from_cam")


def pose_to_json(world_from_cam: np.ndarray) -> dict[str, list[float]]:
    p, q = pose_to_pq(world_from_cam)
    return {"position": [float(v) for v in p], "orientation_xyzw": [float(v) for v in q]}


def pose_from_json(d: Any, what: str = "world_from_cam") -> np.ndarray:
    try:
        p = np.asarray(d["position"], dtype=float)
        q = np.asarray(d["orientation_xyzw"], dtype=float)
    except (KeyError, TypeError, ValueError) as err:
        raise QueryError(f"{what}: expected {{'position': [x, y, z], 'orientation_xyzw': [qx, qy, qz, qw]}}, got {d!r}") from err
    if p.shape != (3,) or q.shape != (4,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise QueryError(f"{what}: position must be 3 finite floats and orientation_xyzw 4, got {d!r}")
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > 1e-3:
        raise QueryError(f"{what}: orientation_xyzw {q.tolist()} is not a unit quaternion (norm {n:.4f})")
    return pose_from_pq(p, q / n)


def _parse_query(entry: Any, base: Path, i: int) -> Query:
    if not isinstance(entry, dict):
        raise QueryError(f"query {i}: expected an object, got {entry!r}")
    try:
        image = base / str(entry["image"])
        K = [float(v) for v in entry["K"]]
        width, height = int(entry["width"]), int(entry["height"])
    except (KeyError, TypeError, ValueError) as err:
        raise QueryError(f"query {i}: needs 'image', 'K' [fx, fy, cx, cy], 'width', 'height': {err}") from err
    if len(K) != 4:
        raise QueryError(f"query {i}: K must be [fx, fy, cx, cy], got {entry['K']!r}")
    try:
        camera = Camera(*K, width, height)
    except ValueError as err:
        raise QueryError(f"query {i}: {err}") from err
    if "world_from_cam" not in entry:
        raise QueryError(f"query {i}: missing 'world_from_cam'")
    pose = pose_from_json(entry["world_from_cam"], f"query {i} world_from_cam")
    extra = {k: v for k, v in entry.items() if k not in ("image", "K", "width", "height", "world_from_cam")}
    return Query(image, camera, pose, extra)


def bag_up_axis(bag: str | Path, default: str = "z") -> str:
    """The up axis that ``mcloc make-queries`` wrote beside its bag (queries.json), else ``default``."""
    q = Path(bag).parent / "queries.json"
    if q.is_file():
        qs = json.loads(q.read_text()).get("queries", [])
        if qs and qs[0].get("up_axis"):
            return str(qs[0]["up_axis"])
    return default


def load_queries(path: str | Path) -> list[Query]:
    """Read a queries JSON file; raises QueryError naming the bad entry or value."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as err:
        raise QueryError(f"cannot read queries file '{path}': {err}") from err
    except json.JSONDecodeError as err:
        raise QueryError(f"queries file '{path}' is not valid JSON: {err}") from err
    if not isinstance(data, dict) or not isinstance(data.get("queries"), list):
        raise QueryError(f"queries file '{path}': expected {{\"queries\": [...]}}")
    return [_parse_query(e, path.parent, i) for i, e in enumerate(data["queries"])]


def query_to_json(q: Query, base: Path) -> dict[str, Any]:
    try:
        image = str(q.image.relative_to(base))
    except ValueError:
        image = str(q.image)
    c = q.camera
    return {"image": image, "K": [c.fx, c.fy, c.cx, c.cy], "width": c.width, "height": c.height,
            "world_from_cam": pose_to_json(q.world_from_cam), **q.extra}


def save_queries(path: str | Path, queries: list[Query]) -> None:
    """Write queries (image paths made relative to the JSON file's folder where possible)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    base = path.parent.resolve()
    entries = [query_to_json(Query(q.image.resolve(), q.camera, q.world_from_cam, q.extra), base) for q in queries]
    path.write_text(json.dumps({"queries": entries}, indent=1))


def load_image(path: str | Path, camera: Camera | None = None) -> np.ndarray:
    """Read an image as (H, W, 3) uint8 RGB; checks its size against ``camera`` if given."""
    from PIL import Image

    path = Path(path)
    try:
        with Image.open(path) as im:
            rgb = np.asarray(im.convert("RGB"))
    except (OSError, ValueError) as err:
        raise QueryError(f"cannot read image '{path}': {err}") from err
    if camera is not None and (rgb.shape[1], rgb.shape[0]) != (camera.width, camera.height):
        raise QueryError(f"image '{path}' is {rgb.shape[1]}x{rgb.shape[0]} but the query says "
                         f"{camera.width}x{camera.height}")
    return rgb
