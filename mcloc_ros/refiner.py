"""Render-and-compare pose refinement (MCLoc): the :class:`Localizer` entry point and the
:class:`Refiner` that runs a preset's stages.

The stages go from deep to shallow features. With ``optimizer: beams`` the first
``searched_stages`` are searched by beams of adaptive search (``beam_search``), and the last
``align_stages`` are solved by Gauss-Newton from each beam's best pose (``align``); with
``optimizer: align`` (the ``align`` preset) Gauss-Newton runs from a few starts instead. Every
render and score goes through one :class:`~mcloc_ros.scorer.Scorer` (paper eq. 2: the mean over
pixels of the squared distance of L2-normalised descriptors, lower is better). The result's
covariance and ``converged`` come from the verdict (``verdict.judge``) over the beams' or the
starts' results and the probes about the winner (``probes``).
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from .align import AlignResult, align, align_stages
from .beam_search import BeamSearch, search_beams
from .geometry import Camera, up_vector, validate_covariance, validate_pose
from .presets import RefinerConf, get_preset
from .probes import cov_probe_rise, minimum_rise, ridge_rises
from .results import RefineCancelled, RefineError, RefineResult
from .scorer import Scorer
from .uncertainty import image_motion_information
from .verdict import JudgeInputs, judge, prior_d2, result_covariance, score_tolerance

__all__ = ["RefineError", "RefineCancelled", "RefineResult", "Refiner", "Localizer", "JudgeInputs", "judge",
           "result_covariance", "score_tolerance", "search_space"]


def search_space(conf: RefinerConf, prior_cov: np.ndarray | None, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Units and initial shape of the search: ``scale`` (6,) per-component std of the start
    uncertainty (m, rad) and ``corr`` (6, 6) its correlation matrix. Without a prior
    covariance: the preset's defaults, vertical std along ``up``; with one: its stds (floored
    at the conf's minima) and correlations."""
    u = np.asarray(up, dtype=float) / np.linalg.norm(up)
    if prior_cov is None:
        P_up = np.outer(u, u)
        cov_t = conf.default_trans_std_m ** 2 * (np.eye(3) - P_up) + conf.default_vert_std_m ** 2 * P_up
        C = np.zeros((6, 6))
        C[:3, :3] = cov_t
        C[3:, 3:] = np.deg2rad(conf.default_rot_std_deg) ** 2 * np.eye(3)
    else:
        C = 0.5 * (np.asarray(prior_cov, dtype=float) + np.asarray(prior_cov, dtype=float).T)
    floor = np.array([conf.min_prior_trans_std_m] * 3 + [np.deg2rad(conf.min_prior_rot_std_deg)] * 3)
    std = np.sqrt(np.maximum(np.diag(C), 0.0))
    scale = np.maximum(std, floor)
    d = np.where(std > 0, std, 1.0)  # components without variance: no correlation
    corr = np.where(np.outer(std > 0, std > 0), C / np.outer(d, d), 0.0)
    np.fill_diagonal(corr, 1.0)
    # Keep it positive definite (a prior with perfectly correlated components).
    w, V = np.linalg.eigh(0.5 * (corr + corr.T))
    corr = (V * np.maximum(w, 1e-3)) @ V.T
    return scale, corr


class Refiner:
    """Runs a preset's stages over a renderer (render.Renderer) and features
    (features.FeatureExtractor), through one :class:`~mcloc_ros.scorer.Scorer`.

    Not thread-safe; use it from the thread that created the renderer (EGL contexts are
    bound to their thread).
    """

    def __init__(self, renderer, extractor) -> None:
        self.scorer = Scorer(renderer, extractor)
        self.last_trace: dict[str, Any] = {}  # the last refinement's final-stage samples and path, for analysis

    @property
    def renderer(self):
        return self.scorer.renderer

    @property
    def extractor(self):
        return self.scorer.extractor

    @property
    def cancel(self) -> Any:
        """An event (anything with ``is_set()``): once set, a running refinement raises
        RefineCancelled before its next step, so that its owner can stop within one step (a
        node's shutdown or cleanup) instead of waiting out a relocalization of a minute."""
        return self.scorer.cancel

    @cancel.setter
    def cancel(self, event: Any) -> None:
        self.scorer.cancel = event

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

        ``prior_cov`` (6, 6): the start's uncertainty (same convention as the result's
        covariance); without it the preset's default uncertainty. ``up``: the scene's
        vertical axis (name or (3,) vector). Raises RefineError on bad input.
        """
        conf = get_preset(conf) if isinstance(conf, str) else conf
        T0 = _check_inputs(image, camera, world_from_cam_init, prior_cov)
        up_v = up_vector(up) if isinstance(up, str) else np.asarray(up, dtype=float)
        scale, corr = search_space(conf, prior_cov, up_v)
        gate_inv = np.linalg.inv(corr * np.outer(scale, scale))
        rng = np.random.default_rng(seed)
        self.scorer.start(image)
        t_start = time.perf_counter()
        if conf.optimizer == "align":
            return self._refine_align(camera, T0, conf, scale, corr * np.outer(scale, scale), gate_inv, t_start, rng)
        run = search_beams(self.scorer, camera, T0, conf, scale, corr, gate_inv, rng)
        if conf.searched_stages < len(conf.stages):
            return self._align_stages(camera, T0, conf, run, scale, corr * np.outer(scale, scale), gate_inv,
                                      t_start, rng)
        return self._judge_beams(camera, T0, conf, run, scale, gate_inv, t_start)

    def _judge_beams(self, camera: Camera, T0: np.ndarray, conf: RefinerConf, run: BeamSearch, scale: np.ndarray,
                     gate_inv: np.ndarray, t_start: float) -> RefineResult:
        """The beams' verdict at the last stage (each beam's best pose, the ridge probes between
        results that end apart); the beams' search is kept as ``last_trace``."""
        beams, depth_m, st = run.beams, run.depth_m, conf.stages[-1]
        cam = camera.with_short_side(st.short_side_px)
        self.last_trace = {"window": run.window, "path": run.path, "scale": scale,
                           "best": [b.best_pose for b in beams], "best_scores": [b.best_score for b in beams],
                           "depth_m": depth_m, "focal_px": cam.fx}
        w = int(np.argmin([b.best_score for b in beams]))
        info, coverage = self.scorer.image_info(beams[w].best_pose[None], cam)[0]
        cs = run.last_scores
        finite = cs[w][np.isfinite(cs[w])]
        last_median = float(np.median(finite)) if len(finite) else float("nan")
        ridges = ridge_rises(self.scorer, conf, np.stack([b.best_pose for b in beams]),
                             np.array([b.best_score for b in beams]), w, cam, self.scorer.query(cam, st.levels),
                             st.map_triangles_per_px, score_tolerance(conf, beams[w].best_score, last_median), info,
                             scale, depth_m)
        inputs = JudgeInputs(
            poses=np.stack([b.best_pose for b in beams]), scores=np.array([b.best_score for b in beams]),
            winner_spread_px=float(beams[w].spread_px(cam.fx, depth_m)),
            winner_last_median=last_median,
            scale=np.asarray(scale, dtype=float), focal_px=float(cam.fx), depth_m=float(depth_m),
            info=np.asarray(info, dtype=float), coverage=float(coverage),
            prior_d2=float(prior_d2(beams[w].best_pose[None], T0, gate_inv)[0]), ridges=ridges)
        return self._result(conf, inputs, t_start, run.initial_score, run.steps, run.history,
                            {"stages": run.stages, "scene_depth_m": depth_m, "gated": run.gated})

    def _refine_align(self, camera: Camera, T0: np.ndarray, conf: RefinerConf, scale: np.ndarray,
                      start_cov: np.ndarray, gate_inv: np.ndarray, t_start: float,
                      rng: np.random.Generator) -> RefineResult:
        """``optimizer: align``: Gauss-Newton on the features from several starts (align.py),
        judged like the beams; a start's "spread" is the step still left at its result."""
        out = align(self.scorer, camera, T0, conf, start_cov, rng)
        st = conf.stages[-1]
        cam = camera.with_short_side(st.short_side_px)
        inputs = self._align_inputs(out, cam, T0, scale, gate_inv)
        query = self.scorer.query(cam, st.levels)
        inputs.minimum_rise = minimum_rise(self.scorer, conf, inputs, cam, query, st.map_triangles_per_px)
        inputs.cov_probe_rise = cov_probe_rise(self.scorer, conf, inputs, cam, query, st.map_triangles_per_px)
        return self._result(conf, inputs, t_start, out.initial_score, out.steps, out.history,
                            {"stages": out.stages, "scene_depth_m": inputs.depth_m, "gated": 0,
                             "optimizer": "align"})

    def _align_stages(self, camera: Camera, T0: np.ndarray, conf: RefinerConf, run: BeamSearch,
                      scale: np.ndarray, start_cov: np.ndarray, gate_inv: np.ndarray, t_start: float,
                      rng: np.random.Generator) -> RefineResult:
        """``align_stages``: the stages after the searched ones solve for the pose by Gauss-Newton
        (``align.align_stages``) from each beam's best pose (the beams the last search stage kept:
        ``RefinerConf.stage_beams``). Judged like the beams, a beam's "spread" being the step
        still left at its result, with the ridge probes between results that end apart. ``run``:
        the beams' search so far (its diagnostics, history, steps, gated candidates, scene depth,
        and the last searched stage's samples and the path for ``last_trace``)."""
        out = align_stages(self.scorer, camera, T0, conf, conf.searched_stages, [b.best_pose for b in run.beams],
                           start_cov, rng)
        st = conf.stages[-1]
        cam = camera.with_short_side(st.short_side_px)
        inputs = self._align_inputs(out, cam, T0, scale, gate_inv)
        self.last_trace.update(window=run.window, path=run.path)  # the beams' search before
        w = int(np.argmin(inputs.scores))
        query = self.scorer.query(cam, st.levels)
        inputs.ridges = ridge_rises(self.scorer, conf, inputs.poses, inputs.scores, w, cam, query,
                                    st.map_triangles_per_px,
                                    score_tolerance(conf, float(inputs.scores[w]), float("nan")), inputs.info,
                                    scale, inputs.depth_m)
        inputs.minimum_rise = minimum_rise(self.scorer, conf, inputs, cam, query, st.map_triangles_per_px)
        inputs.cov_probe_rise = cov_probe_rise(self.scorer, conf, inputs, cam, query, st.map_triangles_per_px)
        return self._result(conf, inputs, t_start, out.initial_score, run.steps + out.steps,
                            run.history + out.history,
                            {"stages": run.stages + out.stages, "scene_depth_m": run.depth_m, "gated": run.gated})

    def _align_inputs(self, out: AlignResult, cam: Camera, T0: np.ndarray, scale: np.ndarray,
                      gate_inv: np.ndarray) -> JudgeInputs:
        """The judge's inputs from ``align``'s result at the last stage's camera ``cam`` (the image
        term from the render's depth at the winner); also kept as ``last_trace``."""
        w = int(np.argmin(out.scores))
        best = out.poses[w]
        depth, mask = out.depth[w], out.mask[w]
        z = depth[mask & (depth > 0)]
        depth_m = float(np.median(z)) if len(z) else 1.0
        info, coverage = image_motion_information(best, depth, mask, cam.K)
        self.last_trace = {"window": [], "path": [], "scale": scale, "best": list(out.poses),
                           "best_scores": [float(v) for v in out.scores], "depth_m": depth_m, "focal_px": cam.fx}
        return JudgeInputs(
            poses=out.poses, scores=out.scores, winner_spread_px=float(out.left_px[w]),
            winner_last_median=float("nan"), scale=np.asarray(scale, dtype=float), focal_px=float(cam.fx),
            depth_m=depth_m, info=np.asarray(info, dtype=float), coverage=float(coverage),
            prior_d2=float(prior_d2(best[None], T0, gate_inv)[0]), ridges=None)

    def _result(self, conf: RefinerConf, inputs: JudgeInputs, t_start: float, initial_score: float, steps: int,
                history: list[float], diagnostics: dict[str, Any]) -> RefineResult:
        """Judge ``inputs`` and wrap the verdict, the timings and ``diagnostics`` into the result."""
        judged = judge(conf, inputs)
        judged["diagnostics"]["judge_inputs"] = inputs.to_json()
        timings = self.scorer.finish(t_start)
        judged["diagnostics"].update(diagnostics)
        return RefineResult(
            world_from_cam=judged["pose"], covariance=judged["cov"], score=judged["score"],
            initial_score=initial_score, converged=judged["converged"], steps=steps, n_candidates=self.scorer.n_scored,
            timings=timings, particles=np.array(inputs.poses), reason=judged["reason"],
            history=history, quality=judged["quality"], diagnostics=judged["diagnostics"],
        )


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


class Localizer:
    """Mesh + backbone + refiner, built lazily in the thread that first refines (EGL rule).

    mesh: a path or a trimesh object; backbone, device, checkpoint: see features.py.
    renderer: the render backend, "batched" (default) or "pyrender" (the reference);
    renderer_options: extra keyword arguments of that backend (e.g. {"samples": 4}). On a CUDA
    device the batched renderer returns its images in pinned memory (non-blocking copies).
    """

    def __init__(self, mesh: str | Path | Any, backbone: str = "efficientnet-lite0", device: str = "cpu",
                 checkpoint: str | None = None, shading: str = "auto", renderer: str = "batched",
                 renderer_options: dict[str, Any] | None = None) -> None:
        from .render import BACKENDS

        if renderer not in BACKENDS:
            raise ValueError(f"invalid renderer {renderer!r}: expected one of {', '.join(BACKENDS)}")
        self.mesh = mesh
        self.backbone, self.device, self.checkpoint, self.shading = backbone, device, checkpoint, shading
        self.renderer_backend = renderer
        self.renderer_options = dict(renderer_options or {})
        if renderer == "batched" and str(device).startswith("cuda"):
            self.renderer_options.setdefault("pinned_memory", True)
        self._refiner: Refiner | None = None

    @property
    def refiner(self) -> Refiner:
        if self._refiner is None:
            from .features import FeatureExtractor

            extractor = FeatureExtractor(self.backbone, device=self.device, checkpoint=self.checkpoint)
            self._refiner = Refiner(self._new_renderer(), extractor)
        return self._refiner

    def _new_renderer(self):
        """A renderer of this localizer's mesh, shading, backend and options (in the calling thread)."""
        from .render import Renderer

        return Renderer(self.mesh, shading=self.shading, backend=self.renderer_backend, **self.renderer_options)

    @property
    def scorer(self) -> Scorer:
        """The refiner's :class:`~mcloc_ros.scorer.Scorer` (renderer and features; built on first use)."""
        return self.refiner.scorer

    def refine(self, image: np.ndarray, camera: Camera, world_from_cam_init: np.ndarray,
               conf: RefinerConf | str = "standalone", seed: int = 0, prior_cov: np.ndarray | None = None,
               up: str | np.ndarray = "z") -> RefineResult:
        return self.refiner.refine(image, camera, world_from_cam_init, conf, seed=seed, prior_cov=prior_cov, up=up)

    def renew_renderer(self) -> None:
        """Replace the renderer by a new one of the same mesh and options (the network stays), in
        the calling thread. A software GL driver keeps, per context, the memory of the largest
        draws it served (llvmpipe: +300 MB after one standalone refinement on the fused street,
        given back only when the context closes; a new one takes 1.3 s there)."""
        if self._refiner is None:
            return
        old = self._refiner.scorer.renderer
        self._refiner.scorer.renderer = self._new_renderer()
        old.close()

    def close(self) -> None:
        if self._refiner is not None:
            self._refiner.renderer.close()
            self._refiner = None
