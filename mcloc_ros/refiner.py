"""Render-and-compare pose refinement: a particle filter with beams (MCLoc, ALGORITHM.md).

Each step perturbs the elite poses of every beam, renders all candidates of all beams in one
batch, extracts their features in one batch and scores them in one tensor operation against
the query's features (computed once per level and resolution). Scores are paper eq. 2: the
mean over pixels of the squared distance of L2-normalised descriptors (lower is better).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .geometry import (Camera, invert_pose, perturb_poses, pose_errors, pose_residuals, up_vector,
                       validate_covariance, validate_pose)
from .presets import RefinerConf, get_preset

__all__ = ["RefineError", "RefineResult", "Refiner", "Localizer", "feature_distance", "resize_image",
           "covariance_from_particles"]

TIMING_KEYS = ("render", "features", "score", "other", "total")


class RefineError(ValueError):
    """Bad input to a refinement (image, intrinsics, initial pose or prior covariance)."""


@dataclass
class RefineResult:
    """Outcome of one refinement. Poses are world_from_cam (4, 4), OpenCV axes, metres.

    covariance: (6, 6) row-major over (x, y, z, rot_x, rot_y, rot_z) about the world axes,
    m^2 and rad^2, symmetric positive definite. score: eq. 2 at the last stage's level
    (lower is better); initial_score: the initial pose's score at that same level.
    timings: seconds per stage of the pipeline (render, features, score, other, total).
    """

    world_from_cam: np.ndarray
    covariance: np.ndarray
    score: float
    initial_score: float
    converged: bool
    steps: int
    n_candidates: int
    timings: dict[str, float]
    particles: np.ndarray
    reason: str = ""
    history: list[float] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        from .queries import pose_to_json

        return {
            "refined": pose_to_json(self.world_from_cam),
            "covariance": [float(v) for v in self.covariance.reshape(-1)],
            "score": float(self.score),
            "initial_score": float(self.initial_score),
            "converged": bool(self.converged),
            "reason": self.reason,
            "steps": int(self.steps),
            "candidates": int(self.n_candidates),
            "seconds": float(self.timings["total"]),
            "timings": {k: float(v) for k, v in self.timings.items()},
        }


def resize_image(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 3) uint8 -> (height, width, 3) uint8, area interpolation when shrinking."""
    if image.shape[1] == width and image.shape[0] == height:
        return image
    import cv2

    interp = cv2.INTER_AREA if width < image.shape[1] else cv2.INTER_LINEAR
    return cv2.resize(image, (width, height), interpolation=interp)


def feature_distance(query, candidates):
    """Paper eq. 2: query (C, h, w) and candidates (N, C, h, w), both L2-normalised along C
    -> (N,) mean over pixels of the squared descriptor distance (||a - b||^2 = 2 - 2 a.b)."""
    import torch

    hw = query.shape[-1] * query.shape[-2]
    dots = torch.einsum("nchw,chw->n", candidates.float(), query.float())
    return 2.0 - 2.0 * dots / hw


def covariance_from_particles(
    poses: np.ndarray, scores: np.ndarray, best: np.ndarray, temperature: float,
    floor_trans_m: float, floor_rot_rad: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Score-weighted spread of particles (N, 4, 4) around ``best`` (4, 4) -> (6, 6)
    covariance with a diagonal floor (SPD), and the same without the floor.

    Weights are exp(-(s - s_min) / (temperature * spread)), spread being the median score
    excess of the sample, so the covariance does not depend on the score's absolute scale.
    """
    r = pose_residuals(poses, best[None])  # (N, 6)
    excess = np.asarray(scores, dtype=float) - float(np.min(scores))
    spread = float(np.median(excess))
    w = np.exp(-excess / max(temperature * spread, 1e-12))
    w /= w.sum()
    raw = (r * w[:, None]).T @ r
    raw = 0.5 * (raw + raw.T)
    floor = np.diag([floor_trans_m**2] * 3 + [floor_rot_rad**2] * 3)
    cov = raw + floor
    return 0.5 * (cov + cov.T), raw


class Refiner:
    """The particle filter over a renderer (render.Renderer) and features (features.FeatureExtractor).

    Not thread-safe; use it from the thread that created the renderer (EGL contexts are
    bound to their thread).
    """

    def __init__(self, renderer, extractor) -> None:
        self.renderer = renderer
        self.extractor = extractor
        self._t = dict.fromkeys(TIMING_KEYS, 0.0)
        self._n = 0

    # -- scoring ------------------------------------------------------------------------
    def _query_features(self, image: np.ndarray, cam: Camera, level: str, cache: dict):
        key = (level, cam.width, cam.height)
        if key not in cache:
            t0 = time.perf_counter()
            small = resize_image(image, cam.width, cam.height)
            cache[key] = self.extractor.extract(small[None], level)[0]
            self._t["features"] += time.perf_counter() - t0
        return cache[key]

    def _score(self, world_from_cam: np.ndarray, cam: Camera, level: str, query) -> np.ndarray:
        t0 = time.perf_counter()
        out = self.renderer.render(invert_pose(world_from_cam), cam)
        t1 = time.perf_counter()
        feats = self.extractor.extract(out.rgb, level)
        t2 = time.perf_counter()
        scores = feature_distance(query, feats).cpu().numpy().astype(np.float64)
        t3 = time.perf_counter()
        self._t["render"] += t1 - t0
        self._t["features"] += t2 - t1
        self._t["score"] += t3 - t2
        self._n += len(world_from_cam)
        return scores

    # -- main loop ----------------------------------------------------------------------
    def refine(
        self,
        image: np.ndarray,
        camera: Camera,
        world_from_cam_init: np.ndarray,
        conf: RefinerConf | str = "standalone",
        seed: int = 0,
        prior_cov: np.ndarray | None = None,
        up: str | np.ndarray = "z",
    ) -> RefineResult:
        """Refine ``world_from_cam_init`` (4, 4) for ``image`` (H, W, 3) uint8 RGB.

        ``prior_cov`` (6, 6), when given and ``conf.prior_scaled_noise``, rescales the
        stages' noise to the prior's uncertainty. Raises RefineError on bad input.
        """
        conf = get_preset(conf) if isinstance(conf, str) else conf
        T0 = _check_inputs(image, camera, world_from_cam_init, prior_cov)
        up_v = up_vector(up) if isinstance(up, str) else np.asarray(up, dtype=float)
        k_t, k_r = _noise_scales(conf, prior_cov, up_v)
        rng = np.random.default_rng(seed)
        self._t = dict.fromkeys(TIMING_KEYS, 0.0)
        self._n = 0
        t_start = time.perf_counter()
        cache: dict = {}
        B = conf.beams
        elites = scores = None
        best_history: list[np.ndarray] = []
        score_history: list[float] = []
        cov_poses: list[np.ndarray] = []
        cov_scores: list[np.ndarray] = []
        initial_score = float("nan")
        last = len(conf.stages) - 1

        for si, st in enumerate(conf.stages):
            cam = camera.with_short_side(st.short_side_px)
            query = self._query_features(image, cam, st.level, cache)
            M, K = st.kept_per_beam, st.new_per_kept
            # (Re-)score the elites at this stage's level and resolution; the last stage also
            # scores the initial pose so that the final and initial scores compare.
            if elites is None:
                s0 = self._score(T0[None], cam, st.level, query)
                elites = np.broadcast_to(T0, (B, M, 4, 4)).copy()
                scores = np.full((B, M), s0[0])
                if si == last:
                    initial_score = float(s0[0])
            else:
                flat = elites.reshape(-1, 4, 4)
                extra = [T0[None]] if si == last else []
                s = self._score(np.concatenate([flat] + extra), cam, st.level, query)
                if si == last:
                    initial_score = float(s[-1])
                    s = s[:-1]
                elites, scores = _keep_best(elites, s.reshape(elites.shape[:2]), M)
            cycle = st.restart_every or st.steps
            for step in range(st.steps):
                f = max(conf.decay_floor, 1.0 - (step % cycle) / cycle)
                parents = np.repeat(elites, K, axis=1).reshape(-1, 4, 4)
                children = perturb_poses(parents, rng, st.trans_std_m * f * k_t, st.vert_std_m * f * k_t,
                                         st.rot_max_deg * f * k_r, up_v)
                cs = self._score(children, cam, st.level, query)
                all_p = np.concatenate([elites, children.reshape(B, M * K, 4, 4)], axis=1)
                all_s = np.concatenate([scores, cs.reshape(B, M * K)], axis=1)
                elites, scores = _keep_best(all_p, all_s, M)
                if B > 1 and ((step + 1) % conf.pool_every == 0 or step == st.steps - 1):
                    _pool(elites, scores)
                b = np.unravel_index(np.argmin(scores), scores.shape)
                best_history.append(elites[b].copy())
                score_history.append(float(scores[b]))
                if si == last and step >= st.steps - conf.cov_window_steps:
                    cov_poses.append(children)
                    cov_scores.append(cs)

        b = np.unravel_index(np.argmin(scores), scores.shape)
        best = elites[b].copy()
        cov, raw = covariance_from_particles(
            np.concatenate(cov_poses), np.concatenate(cov_scores), best, conf.cov_temperature,
            conf.cov_floor_trans_m, np.deg2rad(conf.cov_floor_rot_deg))
        converged, reason = _convergence(conf, best_history, raw, float(scores[b]), best, cov)
        self._t["total"] = time.perf_counter() - t_start
        self._t["other"] = self._t["total"] - self._t["render"] - self._t["features"] - self._t["score"]
        return RefineResult(
            world_from_cam=best, covariance=cov, score=float(scores[b]), initial_score=initial_score,
            converged=converged, steps=conf.total_steps, n_candidates=self._n, timings=dict(self._t),
            particles=elites.reshape(-1, 4, 4).copy(), reason=reason, history=score_history,
        )


def _keep_best(poses: np.ndarray, scores: np.ndarray, M: int) -> tuple[np.ndarray, np.ndarray]:
    """Per beam, the M lowest-scoring of (B, N, 4, 4) poses; ties resolved by order."""
    idx = np.argsort(scores, axis=1, kind="stable")[:, :M]
    if idx.shape[1] < M:  # fewer candidates than elites wanted: repeat the best
        idx = np.concatenate([idx, np.repeat(idx[:, :1], M - idx.shape[1], axis=1)], axis=1)
    return (np.take_along_axis(poses, idx[:, :, None, None], axis=1),
            np.take_along_axis(scores, idx, axis=1))


def _pool(elites: np.ndarray, scores: np.ndarray) -> None:
    """Pool the beams: the worst beam dies and is re-seeded from the best one (in place)."""
    best_per_beam = scores.min(axis=1)
    order = np.argsort(best_per_beam, kind="stable")
    best, worst = order[0], order[-1]
    if best_per_beam[worst] > best_per_beam[best]:
        elites[worst] = elites[best]
        scores[worst] = scores[best]


def _convergence(conf: RefinerConf, best_history, raw_cov, score, best, cov) -> tuple[bool, str]:
    if not (np.all(np.isfinite(best)) and np.all(np.isfinite(cov))):
        return False, "non-finite pose or covariance"
    if np.min(np.linalg.eigvalsh(cov)) <= 0:
        return False, "covariance not positive definite"
    w = min(conf.converge_window_steps, len(best_history) - 1)
    dt, dr = pose_errors(best_history[-1 - w], best_history[-1]) if w > 0 else (0.0, 0.0)
    if dt > conf.converge_trans_m or dr > conf.converge_rot_deg:
        return False, f"still moving: {dt:.3f} m / {dr:.2f} deg over the last {w} steps"
    pos_std = float(np.sqrt(max(np.linalg.eigvalsh(raw_cov[:3, :3]).max(), 0.0)))
    rot_std = float(np.rad2deg(np.sqrt(max(np.linalg.eigvalsh(raw_cov[3:, 3:]).max(), 0.0))))
    if pos_std > conf.converge_trans_m or rot_std > conf.converge_rot_deg:
        return False, f"particles spread: {pos_std:.3f} m / {rot_std:.2f} deg"
    if score > conf.max_score:
        return False, f"score {score:.4f} above max_score {conf.max_score}"
    return True, ""


def _check_inputs(image, camera: Camera, T, prior_cov) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise RefineError(f"image must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
    if (image.shape[1], image.shape[0]) != (camera.width, camera.height):
        raise RefineError(f"image is {image.shape[1]}x{image.shape[0]} but the camera is "
                          f"{camera.width}x{camera.height}")
    T = validate_pose(T, "initial world_from_cam", tol=1e-4, error=RefineError)
    if prior_cov is not None:
        validate_covariance(prior_cov, "prior covariance", rtol=1e-9, error=RefineError)
    return T


def _noise_scales(conf: RefinerConf, prior_cov, up: np.ndarray) -> tuple[float, float]:
    """Factors on the stages' translation and rotation noise from the prior's uncertainty:
    horizontal position std vs the first stage's trans_std_m, rms rotation angle vs its
    rot_max_deg; (1, 1) without a prior covariance."""
    if prior_cov is None or not conf.prior_scaled_noise:
        return 1.0, 1.0
    C = np.asarray(prior_cov, dtype=float)
    u = up / np.linalg.norm(up)
    P = np.eye(3) - np.outer(u, u)
    sig_h = float(np.sqrt(np.trace(P @ C[:3, :3] @ P) / 2.0))
    rot_rms_deg = float(np.rad2deg(np.sqrt(np.trace(C[3:, 3:]))))
    st = conf.stages[0]
    lo, hi = conf.prior_scale_min, conf.prior_scale_max
    k_t = float(np.clip(sig_h / st.trans_std_m, lo, hi)) if st.trans_std_m > 0 else 1.0
    k_r = float(np.clip(rot_rms_deg / st.rot_max_deg, lo, hi)) if st.rot_max_deg > 0 else 1.0
    return k_t, k_r


class Localizer:
    """Mesh + backbone + refiner, built lazily in the thread that first refines (EGL rule).

    mesh: a path or a trimesh object; backbone, device, checkpoint: see features.py.
    """

    def __init__(self, mesh: str | Path | Any, backbone: str = "efficientnet-lite0", device: str = "cpu",
                 checkpoint: str | None = None, shading: str = "auto") -> None:
        self.mesh = mesh
        self.backbone, self.device, self.checkpoint, self.shading = backbone, device, checkpoint, shading
        self._refiner: Refiner | None = None

    @property
    def refiner(self) -> Refiner:
        if self._refiner is None:
            from .features import FeatureExtractor
            from .render import Renderer

            renderer = Renderer(self.mesh, shading=self.shading)
            extractor = FeatureExtractor(self.backbone, device=self.device, checkpoint=self.checkpoint)
            self._refiner = Refiner(renderer, extractor)
        return self._refiner

    def refine(self, image: np.ndarray, camera: Camera, world_from_cam_init: np.ndarray,
               conf: RefinerConf | str = "standalone", seed: int = 0, prior_cov: np.ndarray | None = None,
               up: str | np.ndarray = "z") -> RefineResult:
        return self.refiner.refine(image, camera, world_from_cam_init, conf, seed=seed, prior_cov=prior_cov, up=up)

    def close(self) -> None:
        if self._refiner is not None:
            self._refiner.renderer.close()
            self._refiner = None
