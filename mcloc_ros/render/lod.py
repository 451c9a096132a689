"""Level of detail: decimated copies of a draw group, built once and cached on disk.

Level 0 is the group as loaded; level L has about 1/2^L of its triangles (quadric
decimation by fast-simplification, each level from the one before). Vertex colours are kept:
each new vertex takes the mean colour of the original vertices nearest to it (its Voronoi
cell), a low-pass that does not alias. Only decimatable groups (vertex or uniform colours,
raw geometry) get levels; textured and face-coloured geometry stays at full detail.

The cache holds one ``.npz`` per level, named by the SHA-256 of the group's content
(positions, faces, colours) and the level's triangle budget, so that a changed mesh or
budget never reads a stale file.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np

from .meshdata import DrawGroup

__all__ = ["LOD_VERSION", "default_cache_dir", "content_key", "build_levels", "decimate"]

LOD_VERSION = "lod-v1"  # bump when the decimation changes, so old cache files are not read
MIN_LEVEL_TRIANGLES = 2000  # no level coarser than this
MAX_LEVELS = 7  # level 0 (full) and up to 6 halvings (1/64), by default


def default_cache_dir() -> Path:
    """$MCLOC_CACHE_DIR/lod, else $XDG_CACHE_HOME/mcloc_ros/lod, else ~/.cache/mcloc_ros/lod."""
    if os.environ.get("MCLOC_CACHE_DIR"):
        return Path(os.environ["MCLOC_CACHE_DIR"]) / "lod"
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "mcloc_ros" / "lod"


def content_key(group: DrawGroup) -> str:
    """SHA-256 hex of what decimation reads: positions, faces and colours."""
    h = hashlib.sha256(LOD_VERSION.encode())
    for a in (group.positions, group.faces, group.colours):
        if a is not None:
            h.update(str(a.shape).encode())
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def decimate(group: DrawGroup, target_faces: int) -> DrawGroup:
    """Quadric decimation of ``group`` to about ``target_faces`` triangles, colours kept."""
    import fast_simplification
    from scipy.spatial import cKDTree

    V = group.positions.astype(np.float64)
    F = group.faces.astype(np.int64)
    V2, F2 = fast_simplification.simplify(V, F, target_count=int(target_faces))
    colours = None
    if group.colours is not None:
        # Mean colour of the original vertices whose nearest new vertex this is; a new vertex
        # that no original is nearest to takes the colour of its nearest original.
        _, near_new = cKDTree(V2).query(V, workers=-1)
        counts = np.bincount(near_new, minlength=len(V2)).astype(np.float64)
        sums = np.stack([np.bincount(near_new, weights=group.colours[:, k].astype(np.float64), minlength=len(V2))
                         for k in range(group.colours.shape[1])], 1)
        empty = counts == 0
        if np.any(empty):
            _, near_old = cKDTree(V).query(V2[empty], workers=-1)
            sums[empty] = group.colours[near_old]
            counts[empty] = 1.0
        colours = np.clip(np.round(sums / counts[:, None]), 0, 255).astype(np.uint8)
    return group.with_geometry(np.ascontiguousarray(V2, dtype=np.float32),
                               np.ascontiguousarray(F2, dtype=np.uint32), colours)


def _load(path: Path, group: DrawGroup) -> DrawGroup | None:
    try:
        with np.load(path) as z:
            colours = z["colours"] if "colours" in z.files else None
            return group.with_geometry(z["positions"], z["faces"], colours)
    except Exception:  # a partial or foreign file: rebuild it
        return None


def save_npz(path: Path, arrays: dict[str, np.ndarray], what: str = "level-of-detail") -> None:
    """Write ``arrays`` to the cache file ``path`` atomically (readers never see half a file);
    a failure to write only warns (the cache is an optimisation)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp.npz")
        os.close(fd)
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    except OSError as err:
        warnings.warn(f"{what} cache not written to '{path}': {err}", stacklevel=3)


def _save(path: Path, g: DrawGroup) -> None:
    arrays = {"positions": g.positions, "faces": g.faces}
    if g.colours is not None:
        arrays["colours"] = g.colours
    save_npz(path, arrays)


def build_levels(group: DrawGroup, min_triangles: int, cache_dir: Path | None,
                 max_levels: int = MAX_LEVELS) -> list[DrawGroup]:
    """[level 0 (the group itself), level 1 (~1/2 of the triangles), ...] for a decimatable
    group of at least ``min_triangles`` triangles, else [group]. Levels stop at
    MIN_LEVEL_TRIANGLES or ``max_levels`` levels. ``cache_dir``: where levels are read and
    written (None: no disk cache)."""
    n0 = len(group.faces)
    if not group.decimatable or n0 < max(min_triangles, 2 * MIN_LEVEL_TRIANGLES):
        return [group]
    key = content_key(group) if cache_dir is not None else ""
    levels = [group]
    for L in range(1, int(max_levels)):
        target = n0 >> L
        if target < MIN_LEVEL_TRIANGLES:
            break
        path = Path(cache_dir) / f"{key[:32]}_{target}.npz" if cache_dir is not None else None
        g = _load(path, group) if path is not None and path.is_file() else None
        if g is None:
            g = decimate(levels[-1], target)
            if path is not None:
                _save(path, g)
        levels.append(g)
    return levels
