"""The scorer: render candidate poses, extract their features, score them against the query.

One :class:`Scorer` holds the renderer (``render.Renderer``) and the feature extractor
(``features.FeatureExtractor``) and does every render-and-compare of a refinement: the query's
features (cached per level and resolution), batches of candidates rendered, extracted and
scored by paper eq. 2 (``features.feature_distance``), the image-motion information of a
render, the time spent in each part and the count of candidates scored, and the cancel check.
The beam search (``beam_search``), Gauss-Newton (``align``), the verdict's probes (``refiner``)
and the tracker's yaw search all score through it.
"""
from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from .geometry import Camera, invert_pose
from .results import RefineCancelled
from .uncertainty import image_motion_information

__all__ = ["TIMING_KEYS", "Scorer"]

TIMING_KEYS = ("render", "features", "score", "other", "total")


class Scorer:
    """Scores poses for one query image at a time (:meth:`start`).

    Not thread-safe; use it from the thread that created the renderer (EGL contexts are bound
    to their thread). ``cancel``: an event (anything with ``is_set()``): once set,
    :meth:`check_cancel` raises RefineCancelled, so that the owner of a running refinement can
    stop it within one step (a node's shutdown or cleanup).
    """

    def __init__(self, renderer, extractor) -> None:
        self.renderer = renderer
        self.extractor = extractor
        self.cancel: Any = None
        self._t = dict.fromkeys(TIMING_KEYS, 0.0)
        self._n = 0
        self._image: np.ndarray | None = None
        self._cache: dict = {}

    @property
    def timings(self) -> dict[str, float]:
        """Seconds per part (``TIMING_KEYS``) since :meth:`start` (a copy)."""
        return dict(self._t)

    @property
    def n_scored(self) -> int:
        """Candidates rendered and scored since :meth:`start`."""
        return self._n

    def start(self, image: np.ndarray) -> None:
        """A new query ``image`` (H, W, 3) uint8: timings, count and the query's features reset."""
        self._t = dict.fromkeys(TIMING_KEYS, 0.0)
        self._n = 0
        self._image = image
        self._cache = {}

    def finish(self, t_start: float) -> dict[str, float]:
        """The timings with ``total`` (since ``t_start``, perf_counter s) and ``other`` (the rest)."""
        self._t["total"] = time.perf_counter() - t_start
        self._t["other"] = self._t["total"] - self._t["render"] - self._t["features"] - self._t["score"]
        return dict(self._t)

    def check_cancel(self) -> None:
        """Raise RefineCancelled when ``cancel`` is set."""
        if self.cancel is not None and self.cancel.is_set():
            raise RefineCancelled("refinement cancelled")

    @contextmanager
    def timed(self, key: str) -> Iterator[None]:
        """Add the time spent in the ``with`` block to timing ``key``."""
        t0 = time.perf_counter()
        yield
        self._t[key] += time.perf_counter() - t0

    def query(self, cam: Camera, levels: tuple[str, ...]) -> dict:
        """The query's features at ``levels`` and the camera's resolution: level -> (C, h, w)
        (cached per query)."""
        key = (levels, cam.width, cam.height)
        if key not in self._cache:
            t0 = time.perf_counter()
            self._cache[key] = self.features_of(self._image, cam, levels)
            self._t["features"] += time.perf_counter() - t0
        return self._cache[key]

    def features_of(self, image: np.ndarray, cam: Camera, levels: tuple[str, ...]) -> dict:
        """The features of ``image`` (H, W, 3) uint8 resized to ``cam``: level -> (C, h, w) (not cached)."""
        from .features import resize_image

        small = resize_image(image, cam.width, cam.height)
        return {lv: f[0] for lv, f in self.extractor.extract_levels(small[None], levels).items()}

    def score(self, world_from_cam: np.ndarray, cam: Camera, query: dict, detail: float = 0.0) -> np.ndarray:
        """(N, 4, 4) poses -> (N,) score: eq. 2 summed over the levels of ``query``; ``detail``:
        the renders' budget in triangles per pixel (0: the renderer's own rule)."""
        from .features import feature_distance

        _, feats = self._render_features(world_from_cam, cam, query, False, detail)
        t0 = time.perf_counter()
        scores = sum(feature_distance(query[lv], feats[lv]) for lv in query).cpu().numpy().astype(np.float64)
        self._t["score"] += time.perf_counter() - t0
        return scores

    def render_scored(self, world_from_cam: np.ndarray, cam: Camera, query: dict,
                      detail: float = 0.0) -> tuple[np.ndarray, dict, Any]:
        """(N, 4, 4) poses rendered with depth -> their (N,) scores (as :meth:`score`), their
        features (level -> (N, C, h, w)) and the render (rgb, depth, mask), for Gauss-Newton."""
        from .features import feature_distance

        out, feats = self._render_features(world_from_cam, cam, query, True, detail)
        scores = sum(feature_distance(query[lv], feats[lv]) for lv in query).cpu().numpy().astype(np.float64)
        return scores, feats, out

    def _render_features(self, world_from_cam: np.ndarray, cam: Camera, query: dict, depth: bool,
                         detail: float) -> tuple[Any, dict]:
        """Render (N, 4, 4) poses and extract the levels of ``query``: timed, counted."""
        t0 = time.perf_counter()
        out = self.renderer.render(invert_pose(world_from_cam), cam, depth=depth, max_triangles_per_px=detail or None)
        t1 = time.perf_counter()
        feats = self.extractor.extract_levels(out.rgb, tuple(query))
        self._t["render"] += t1 - t0
        self._t["features"] += time.perf_counter() - t1
        self._n += len(world_from_cam)
        return out, feats

    def scene_depth(self, world_from_cam: np.ndarray, cam: Camera) -> float:
        """Median depth (m) of the mesh seen from ``world_from_cam`` (4, 4): turns pose noise into
        pixels for the stop rule. Half the mesh's extent where nothing is seen."""
        t0 = time.perf_counter()
        out = self.renderer.render(invert_pose(world_from_cam[None]), cam, depth=True)
        self._t["render"] += time.perf_counter() - t0
        hit = out.depth[0][out.mask[0]]
        if hit.size:
            return float(np.median(hit))
        bounds = np.asarray(getattr(self.renderer, "bounds", [[-1.0] * 3, [1.0] * 3]), dtype=float)
        return max(0.5 * float(np.linalg.norm(bounds[1] - bounds[0])), 0.1)

    def image_info(self, world_from_cam: np.ndarray, cam: Camera) -> list[tuple[np.ndarray, float]]:
        """(N, 4, 4) poses -> N (image-motion information (6, 6), coverage) of the mesh's render
        at each pose at ``cam`` (uncertainty.image_motion_information)."""
        t0 = time.perf_counter()
        out = self.renderer.render(invert_pose(world_from_cam), cam, depth=True)
        self._t["render"] += time.perf_counter() - t0
        return [image_motion_information(T, out.depth[k], out.mask[k], cam.K) for k, T in enumerate(world_from_cam)]

    def score_level(self, image: np.ndarray, cam: Camera, level: str, world_from_cam: np.ndarray) -> np.ndarray:
        """Eq. 2 at one ``level`` of (N, 4, 4) poses against ``image`` (resized to ``cam``), outside
        a refinement (no cache, not timed): (N,) float32 (the yaw search, diagnostics)."""
        from .features import feature_distance, resize_image

        query = self.extractor.extract(resize_image(image, cam.width, cam.height)[None], level)[0]
        renders = self.renderer.render(invert_pose(world_from_cam), cam)
        return feature_distance(query, self.extractor.extract(renders.rgb, level)).cpu().numpy()
