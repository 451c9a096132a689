"""Render-and-compare pose refinement with beams of adaptive search (MCLoc, ALGORITHM.md).

Each step draws candidates around every beam (``search.ESBeam``: noise that adapts its size
and shape to the scores), renders all candidates of all beams in one batch, extracts their
features in one batch and scores them in one tensor operation against the query's features
(computed once per level and resolution). Scores are paper eq. 2: the mean over pixels of the
squared distance of L2-normalised descriptors (lower is better). Stages go from deep to
shallow features; the beams stay independent, so that their agreement at the end is
evidence. The result's covariance and ``converged`` come from the score landscape around the
winner (``uncertainty``) and from the other beams. With ``optimizer: align`` (the ``align``
preset) the beams are replaced by Gauss-Newton from a few starts (``align.py``), judged the same way.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .geometry import (Camera, apply_residuals, pose_errors, pose_residuals, up_vector,
                       validate_covariance, validate_pose)
from .presets import RefinerConf, StageConf, get_preset
from .results import RefineCancelled, RefineError, RefineResult
from .scorer import Scorer
from .search import ESBeam
from .uncertainty import image_motion_information, image_noise_covariance

__all__ = ["RefineError", "RefineCancelled", "RefineResult", "Refiner", "Localizer", "JudgeInputs", "judge",
           "result_covariance", "score_tolerance", "search_space"]

# 99 % quantile of the chi-square distribution with 6 degrees of freedom.
_CHI2_6DOF_99 = 16.811893829770927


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
    """The particle filter over a renderer (render.Renderer) and features (features.FeatureExtractor).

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

    def _minimum_rise(self, conf: RefinerConf, inputs: "JudgeInputs", cam: Camera, query: dict,
                      detail: float) -> float | None:
        """The lowest score of 12 poses about the winner (each pose axis, both ways, scaled to move the
        image by ``conf.minimum_probe_px`` at ``cam`` by the image-motion information ``inputs.info``)
        less the winner's own, rendered with it in one batch at the last stage's levels (``query``;
        :meth:`_rise_above`). None when ``minimum_probe_px`` is 0."""
        if not conf.minimum_probe_px > 0:
            return None
        best = np.asarray(inputs.poses[int(np.argmin(inputs.scores))], dtype=float)
        info = np.asarray(inputs.info, dtype=float)
        probes = []
        for i in range(6):
            px_per_unit = float(np.sqrt(max(info[i, i], 0.0)))
            if not px_per_unit > 0:
                continue  # an axis that moves no pixel of the map cannot be probed
            for sign in (1.0, -1.0):
                r = np.zeros(6)
                r[i] = sign * conf.minimum_probe_px / px_per_unit
                probes.append(apply_residuals(best, r))
        return self._rise_above(best, probes, cam, query, detail)

    def _rise_above(self, best: np.ndarray, probes: list[np.ndarray], cam: Camera, query: dict,
                    detail: float) -> float | None:
        """The lowest score of the ``probes`` poses less that of ``best``, all rendered in one batch:
        ``best`` is scored again beside its probes because its stored score, from another batch,
        differs in the last digits (up to 3e-6 measured), and the judge compares against 0. None
        without probes, where ``best`` has no finite score, or where no probe shows the map."""
        if not probes:
            return None
        s = self.scorer.score(np.stack([best] + list(probes)), cam, query, detail)
        finite = s[1:][np.isfinite(s[1:])]  # a probe that shows no map has no score to compare
        return float(np.min(finite) - s[0]) if np.isfinite(s[0]) and len(finite) else None

    def _cov_probe_rise(self, conf: RefinerConf, inputs: "JudgeInputs", cam: Camera, query: dict,
                        detail: float) -> float | None:
        """The lowest score of the 12 sigma points of the result's covariance (as :func:`judge`
        reports it from ``inputs``: ``conf.cov_probe_sigma`` standard deviations along each of its
        principal axes, both ways, about the winner) less the winner's own, scored with it in one
        batch at the last stage's levels (``query``; :meth:`_rise_above`). None when
        ``cov_probe_sigma`` is 0 or no probe shows the map."""
        if not conf.cov_probe_sigma > 0:
            return None
        best = np.asarray(inputs.poses[int(np.argmin(inputs.scores))], dtype=float)
        ev, V = np.linalg.eigh(judge(conf, inputs)["cov"])
        probes = [apply_residuals(best, sign * conf.cov_probe_sigma * np.sqrt(max(ev[i], 0.0)) * V[:, i])
                  for i in range(6) for sign in (1.0, -1.0)]
        return self._rise_above(best, probes, cam, query, detail)

    def _ridges(self, conf: RefinerConf, poses: np.ndarray, scores: np.ndarray, w: int, cam: Camera, query: dict,
                detail: float, tol: float, info: np.ndarray, scale: np.ndarray, depth_m: float) -> np.ndarray:
        """(B,) per beam (best ``poses`` (B, 4, 4), their ``scores``) whose score is within ``tol`` of
        the winner ``w``'s and that ended outside
        the winner's 99 % ellipsoid, the highest score of ``conf.ridge_probes`` poses evenly spaced
        on the straight path (pose residuals) between the two, above the worse of the two ends:
        about 0 or below where one valley joins them, a ridge's height where two minima are apart.
        The ellipsoid is the one :func:`judge` reads (:func:`result_covariance` of the image-motion
        information ``info`` at the winner, ``scale``, ``cam.fx`` and ``depth_m``): a beam inside it
        agrees whatever its ridge, so it is not probed. nan for the winner and the beams not probed."""
        out = np.full(len(poses), np.nan)
        n = int(conf.ridge_probes)
        win, win_score = poses[w], float(scores[w])
        near = [i for i in range(len(poses)) if i != w and scores[i] - win_score <= tol]
        if n <= 0 or not near:
            return out
        _, d2s = result_covariance(conf, np.asarray(info, dtype=float), np.asarray(scale, dtype=float),
                                   float(cam.fx), float(depth_m), win, [poses[i] for i in near])
        near = [i for i, d2 in zip(near, d2s) if d2 > _CHI2_6DOF_99]
        if not near:
            return out
        ts = np.arange(1, n + 1) / (n + 1)
        probes = np.concatenate([apply_residuals(win, ts[:, None] * pose_residuals(poses[i], win)[None])
                                 for i in near])
        s = self.scorer.score(probes, cam, query, detail).reshape(len(near), n)
        for k, i in enumerate(near):
            out[i] = float(s[k].max() - max(win_score, float(scores[i])))
        return out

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
            return self._refine_align(image, camera, T0, conf, scale, corr * np.outer(scale, scale), gate_inv,
                                      t_start, rng)
        st0 = conf.stages[0]
        depth_m = self.scorer.scene_depth(T0, camera.with_short_side(st0.short_side_px))
        caps = conf.start_caps()
        beams = [ESBeam(T0, scale, corr, 1.0, st0.candidates_per_beam, np.random.default_rng(rng.integers(2 ** 63)),
                        conf.sigma_max, conf.step_damping, depth_m if conf.pivot_search else None)
                 for _ in range(conf.total_beams)]
        # A portfolio of start widths: group g's noise starts within caps[g] px of image motion
        # (0: the start uncertainty's width), and the success rule widens it from there. Which
        # width descends to the truth depends on the scene and the start error (RESULTS.md:
        # narrow starts land TUM from 0.3 m, wide ones SUN3D from 1 m); the lowest score wins.
        fx0 = camera.with_short_side(st0.short_side_px).fx
        for g, cap in enumerate(caps):
            if cap <= 0:
                continue
            for b in beams[g * conf.beams:(g + 1) * conf.beams]:
                px = b.spread_px(fx0, depth_m)
                if px > cap:
                    b.sigma *= cap / px
        last = len(conf.stages) - 1
        history: list[float] = []
        stages: list[dict[str, Any]] = []
        window: list[tuple[np.ndarray, np.ndarray]] = []  # per step: (B, lam, 4, 4) poses, (B, lam) scores
        path: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []  # per step: stage, each beam's best pose, score, spread
        initial_score = float("nan")
        steps_run = 0
        gated = 0  # candidates outside the prior gate (not rendered)

        for si, st in enumerate(conf.stages):
            self.scorer.check_cancel()
            if si == conf.searched_stages:
                return self._align_stages(image, camera, T0, conf, si, beams, scale, corr * np.outer(scale, scale),
                                          gate_inv, t_start, rng,
                                          {"stages": stages, "history": history, "steps": steps_run,
                                           "gated": gated, "depth_m": depth_m, "window": window, "path": path})
            t_stage = time.perf_counter()
            kept = None
            n_search = conf.stage_beams(si)
            if n_search < len(beams):
                # Only the beams with the lowest scores of the stage before go on (its level and
                # resolution score every beam alike): the other beams have had their chance, and
                # the later stages cost more per step.
                kept = _lowest_beams(beams, n_search)
                beams = [beams[i] for i in kept]
            cam = camera.with_short_side(st.short_side_px)
            merged = None
            if si > 0 and st.merge_within_px > 0 and len(beams) > 1:
                # Beams that reached one pose are one hypothesis: it is searched once, by the
                # beam with the lower score, and the stage's steps cost less.
                keep = _distinct_poses(np.stack([b.best_pose for b in beams]), np.array([b.best_score for b in beams]),
                                       st.merge_within_px, cam.fx, depth_m)
                if len(keep) < len(beams):
                    merged = {"beams_kept": keep, "of": len(beams)}
                    beams = [beams[i] for i in keep]
            query = self.scorer.query(cam, st.levels)
            # Re-score every beam's best pose at this level and resolution (and the initial pose
            # in the last stage, so that the final and initial scores compare).
            poses = [T0] if si == 0 else [b.best_pose for b in beams]
            if si == last and si > 0:
                poses.append(T0)
            s = self.scorer.score(np.stack(poses), cam, query, st.map_triangles_per_px)
            if si == last:
                initial_score = float(s[-1])
            # The last ``image_shaped_beams`` beams of each group take the image's shape: a portfolio,
            # since which shape descends better depends on the scene (RESULTS.md); the lowest score wins.
            group = conf.beams if len(beams) > conf.beams else len(beams)
            n_shaped = st.image_shaped_beams if merged is None else min(st.image_shaped_beams, group - 1)
            shaped = [i for i in range(len(beams)) if i % group >= group - n_shaped]  # (merged: one keeps its shape)
            infos = {i: m for i, (m, _) in zip(shaped, self.scorer.image_info(
                np.stack([beams[i].best_pose for i in shaped]), cam))} if shaped else {}
            for i, b in enumerate(beams):
                b.move_to(b.best_pose if si else T0, float(s[i] if si else s[0]))
                b.reset_paths()
                b.set_population(st.candidates_per_beam)
                if si or i in infos:
                    px0 = b.spread_px(cam.fx, depth_m)
                    target = max(st.widen_factor * px0, st.start_spread_px)
                    if i in infos:
                        b.shape_to_image(infos[i])
                    px = b.spread_px(cam.fx, depth_m)
                    if px > 0:
                        b.sigma = min(b.sigma * target / px, conf.sigma_max)
                    if i in infos:
                        b.cap_noise(conf.sigma_max)
            start_spreads = [b.spread_px(cam.fx, depth_m) for b in beams]
            pruned = None
            for step in range(st.steps):
                self.scorer.check_cancel()
                if 0 < st.prune_at_step == step and st.prune_to_beams < len(beams):
                    # Successive halving: the beams that have found the least so far stop here,
                    # and the stage's remaining steps go to the others.
                    keep = _lowest_beams(beams, st.prune_to_beams)
                    beams = [beams[i] for i in keep]
                    pruned = {"step": step, "beams_kept": keep}
                centres = np.stack([b.best_pose for b in beams])
                covs = np.stack([b.sampling_cov() for b in beams])
                cands = np.stack([b.ask() for b in beams])  # (B, lam, 4, 4)
                flat = cands.reshape(-1, 4, 4)
                # The prior gate: a candidate outside the start uncertainty's region is not a
                # pose the prior allows; it is not rendered and never wins.
                inside = _inside_gate(flat, T0, gate_inv, conf.search_gate_chi2)
                cs = np.full(len(flat), np.inf)
                gated += int(len(flat) - inside.sum())
                if inside.any():
                    cs[inside] = self.scorer.score(flat[inside], cam, query, st.map_triangles_per_px)
                cs = cs.reshape(len(beams), -1)
                for b, c, sc in zip(beams, cands, cs):
                    b.tell(c, sc)
                steps_run += 1
                history.append(min(b.best_score for b in beams))
                if si == conf.searched_stages - 1:  # the last stage searched
                    window.append((cands, cs, centres, covs))
                spreads = [b.spread_px(cam.fx, depth_m) for b in beams]
                path.append((si, np.stack([b.best_pose for b in beams]), np.array([b.best_score for b in beams]),
                             np.array(spreads)))
                if st.stop_spread_px > 0 and step + 1 >= st.min_steps and max(spreads) < st.stop_spread_px:
                    break
            stages.append({"level": st.level, "short_side_px": st.short_side_px, "steps": step + 1,
                           "start_spread_px": [round(v, 3) for v in start_spreads],
                           "spread_px": [round(v, 3) for v in spreads],
                           "best_scores": [round(b.best_score, 5) for b in beams],
                           "seconds": round(time.perf_counter() - t_stage, 3)})
            if kept is not None:
                stages[-1]["beams_kept"] = kept
            if merged is not None:
                stages[-1]["merged"] = merged
            if pruned is not None:
                stages[-1]["pruned"] = pruned
            if si < last and conf.restart_lost_beams:
                stages[-1]["restarted"] = _restart_lost_beams(beams, cs)

        cam = camera.with_short_side(conf.stages[-1].short_side_px)
        self.last_trace = {"window": window, "path": path, "scale": scale, "best": [b.best_pose for b in beams],
                           "best_scores": [b.best_score for b in beams], "depth_m": depth_m, "focal_px": cam.fx}
        w = int(np.argmin([b.best_score for b in beams]))
        info, coverage = self.scorer.image_info(beams[w].best_pose[None], cam)[0]
        finite = cs[w][np.isfinite(cs[w])]
        last_median = float(np.median(finite)) if len(finite) else float("nan")
        ridges = self._ridges(conf, np.stack([b.best_pose for b in beams]), np.array([b.best_score for b in beams]),
                              w, cam, query, conf.stages[-1].map_triangles_per_px,
                              score_tolerance(conf, beams[w].best_score, last_median), info, scale, depth_m)
        inputs = JudgeInputs(
            poses=np.stack([b.best_pose for b in beams]), scores=np.array([b.best_score for b in beams]),
            winner_spread_px=float(beams[w].spread_px(cam.fx, depth_m)),
            winner_last_median=last_median,
            scale=np.asarray(scale, dtype=float), focal_px=float(cam.fx), depth_m=float(depth_m),
            info=np.asarray(info, dtype=float), coverage=float(coverage),
            prior_d2=float(_prior_d2(beams[w].best_pose[None], T0, gate_inv)[0]), ridges=ridges)
        return self._result(conf, inputs, t_start, initial_score, steps_run, history,
                             {"stages": stages, "scene_depth_m": depth_m, "gated": gated})

    def _result(self, conf: RefinerConf, inputs: "JudgeInputs", t_start: float, initial_score: float, steps: int,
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

    def _refine_align(self, image: np.ndarray, camera: Camera, T0: np.ndarray, conf: RefinerConf,
                      scale: np.ndarray, start_cov: np.ndarray, gate_inv: np.ndarray, t_start: float,
                      rng: np.random.Generator) -> RefineResult:
        """``optimizer: align``: Gauss-Newton on the features from several starts (align.py),
        judged like the beams; a start's "spread" is the step still left at its result."""
        from .align import align

        out = align(self.scorer, camera, T0, conf, start_cov, rng)
        st = conf.stages[-1]
        cam = camera.with_short_side(st.short_side_px)
        inputs = self._align_inputs(out, cam, T0, scale, gate_inv)
        query = self.scorer.query(cam, st.levels)
        inputs.minimum_rise = self._minimum_rise(conf, inputs, cam, query, st.map_triangles_per_px)
        inputs.cov_probe_rise = self._cov_probe_rise(conf, inputs, cam, query, st.map_triangles_per_px)
        return self._result(conf, inputs, t_start, out["initial_score"], out["steps"], out["history"],
                            {"stages": out["stages"], "scene_depth_m": inputs.depth_m, "gated": 0,
                             "optimizer": "align"})

    def _align_stages(self, image: np.ndarray, camera: Camera, T0: np.ndarray, conf: RefinerConf, first: int,
                      beams: list[ESBeam], scale: np.ndarray, start_cov: np.ndarray, gate_inv: np.ndarray,
                      t_start: float, rng: np.random.Generator, done: dict[str, Any]) -> RefineResult:
        """``align_stages``: stages ``first`` to the last solve for the pose by Gauss-Newton
        (align.py, one stage at a time) from each beam's best pose instead of searching on (the
        beams the last search stage kept: ``RefinerConf.stage_beams``). Judged like the beams, a
        beam's "spread" being the step still left at its result, with the ridge probes between
        results that end apart. ``done``: the beams' stages so far (their diagnostics, history,
        steps, gated candidates, scene depth, and the last searched stage's samples and the path
        for ``last_trace``)."""
        from .align import align, starts_about

        last = len(conf.stages) - 1
        poses = [b.best_pose for b in beams]
        owner = list(range(len(poses)))  # the beam each start belongs to
        before: dict[int, dict[str, Any]] | None = None  # a restart's beams before it: beam -> its result
        stages, history, steps = list(done["stages"]), list(done["history"]), int(done["steps"])
        out: dict[str, Any] = {}
        for si in range(first, last + 1):
            self.scorer.check_cancel()
            st = conf.stages[si]
            restart = None
            if st.restart_starts:
                # A restart: each beam's result is searched again from starts about it, down the
                # levels from this one (a wider basin than the last level's). It keeps its result
                # before the restart where none of its starts ends lower.
                if si > first and _scores_alike(conf.stages[si - 1], conf.stages[last]):
                    before = {owner[k]: {key: out[key][k] for key in _PER_START} for k in range(len(poses))}
                cam = camera.with_short_side(st.short_side_px)
                grown: list[np.ndarray] = []
                grown_owner: list[int] = []
                for b, p in zip(owner, poses):
                    more = starts_about(self.scorer, p, start_cov, st.restart_starts + 1, float(st.start_spread_px), cam, rng)
                    grown += more
                    grown_owner += [b] * len(more)
                poses, owner = grown, grown_owner
                restart = {"starts": len(poses), "of_beams": len(set(owner))}
            out = align(self.scorer, camera, T0, conf, start_cov, rng, starts=poses, stages=(st,),
                        score_prior=si == last)
            owner = [owner[k] for k in out["kept"]]
            poses = list(out["poses"])
            stages.append(dict(out["stages"][0], optimizer="align", **({"restart": restart} if restart else {})))
            history += out["history"]
            steps += out["steps"]
        if len(set(owner)) < len(owner) or before:
            out, kept_before = _lowest_per_beam(out, owner, before)
            stages[-1]["beams_kept_before_restart"] = kept_before
        st = conf.stages[last]
        cam = camera.with_short_side(st.short_side_px)
        inputs = self._align_inputs(out, cam, T0, scale, gate_inv)
        self.last_trace.update(window=done["window"], path=done["path"])  # the beams' search before
        w = int(np.argmin(inputs.scores))
        query = self.scorer.query(cam, st.levels)
        inputs.ridges = self._ridges(conf, inputs.poses, inputs.scores, w, cam, query, st.map_triangles_per_px,
                                     score_tolerance(conf, float(inputs.scores[w]), float("nan")), inputs.info,
                                     scale, inputs.depth_m)
        inputs.minimum_rise = self._minimum_rise(conf, inputs, cam, query, st.map_triangles_per_px)
        inputs.cov_probe_rise = self._cov_probe_rise(conf, inputs, cam, query, st.map_triangles_per_px)
        return self._result(conf, inputs, t_start, out["initial_score"], steps, history,
                            {"stages": stages, "scene_depth_m": done["depth_m"], "gated": done["gated"]})

    def _align_inputs(self, out: dict[str, Any], cam: Camera, T0: np.ndarray, scale: np.ndarray,
                      gate_inv: np.ndarray) -> "JudgeInputs":
        """The judge's inputs from ``align``'s result at the last stage's camera ``cam`` (the image
        term from the render's depth at the winner); also kept as ``last_trace``."""
        w = int(np.argmin(out["scores"]))
        best = out["poses"][w]
        depth, mask = out["depth"][w], out["mask"][w]
        z = depth[mask & (depth > 0)]
        depth_m = float(np.median(z)) if len(z) else 1.0
        info, coverage = image_motion_information(best, depth, mask, cam.K)
        self.last_trace = {"window": [], "path": [], "scale": scale, "best": list(out["poses"]),
                           "best_scores": [float(v) for v in out["scores"]], "depth_m": depth_m, "focal_px": cam.fx}
        return JudgeInputs(
            poses=out["poses"], scores=out["scores"], winner_spread_px=float(out["left_px"][w]),
            winner_last_median=float("nan"), scale=np.asarray(scale, dtype=float), focal_px=float(cam.fx),
            depth_m=depth_m, info=np.asarray(info, dtype=float), coverage=float(coverage),
            prior_d2=float(_prior_d2(best[None], T0, gate_inv)[0]), ridges=None)


_PER_START = ("poses", "scores", "left_px", "depth", "mask")  # align's results, one entry per start


def _scores_alike(a: StageConf, b: StageConf) -> bool:
    """Whether stages ``a`` and ``b`` score a pose alike (levels, resolution, detail budget)."""
    return (a.levels, a.short_side_px, a.map_triangles_per_px) == (b.levels, b.short_side_px, b.map_triangles_per_px)


def _lowest_per_beam(out: dict[str, Any], owner: list[int], before: dict[int, dict[str, Any]] | None,
                     ) -> tuple[dict[str, Any], list[int]]:
    """``align``'s result over restarted starts (``owner``: each start's beam) reduced to one
    result per beam, in beam order: the lowest score among its starts and its result before
    the restart (``before``, scored as the last stage scores). Also: the beams that kept that."""
    cands: dict[int, list[dict[str, Any]]] = {}
    for k, b in enumerate(owner):
        cands.setdefault(b, []).append({key: out[key][k] for key in _PER_START})
    kept_before = []
    for b, r in (before or {}).items():
        cands.setdefault(b, [])
        if not cands[b] or r["scores"] < min(c["scores"] for c in cands[b]):
            kept_before.append(b)
        cands[b].append(r)
    best = [min(cands[b], key=lambda c: c["scores"]) for b in sorted(cands)]
    reduced = dict(out)
    for key in _PER_START:
        vals = [c[key] for c in best]
        reduced[key] = np.stack(vals) if key in ("poses", "scores", "left_px") else vals
    return reduced, sorted(kept_before)


def _lowest_beams(beams: list[ESBeam], n: int) -> list[int]:
    """Indices (ascending) of the ``n`` beams with the lowest best scores (ties: the earlier)."""
    return sorted(int(i) for i in np.argsort([b.best_score for b in beams], kind="stable")[:n])


def _distinct_poses(poses: np.ndarray, scores: np.ndarray, within_px: float, focal_px: float,
                    depth_m: float) -> list[int]:
    """Indices (ascending) of the beams' best ``poses`` (B, 4, 4) left when, from the lowest of
    their ``scores`` up, a pose that moves the image less than ``within_px`` from a kept one
    (focal x (angle + centre distance / scene depth), as :meth:`ESBeam.spread_px` measures
    noise) is dropped."""
    kept: list[int] = []
    for i in np.argsort(scores, kind="stable"):
        if kept:
            dt, dr = pose_errors(poses[kept], poses[i][None])
            if np.min(focal_px * (np.deg2rad(dr) + dt / max(float(depth_m), 1e-3))) < within_px:
                continue
        kept.append(int(i))
    return sorted(kept)


def _restart_lost_beams(beams: list[ESBeam], last_scores: np.ndarray) -> list[int]:
    """At a stage end, a beam whose best is worse than half of the winning beam's last
    candidates (random steps around the winner) has nothing left to offer: it restarts from
    the winner's pose with the winner's noise (the next stage widens it), so that it tests
    that minimum from a new draw instead of searching on where it is lost. Returns the
    restarted beams' indices."""
    w = int(np.argmin([b.best_score for b in beams]))
    bar = float(np.median(last_scores[w]))
    lost = [i for i, b in enumerate(beams) if i != w and b.best_score > bar]
    for i in lost:
        b, win = beams[i], beams[w]
        b.move_to(win.best_pose, win.best_score)
        b.C, b.sigma = win.C.copy(), win.sigma
    return lost


def _prior_d2(poses: np.ndarray, T0: np.ndarray, cov_inv: np.ndarray) -> np.ndarray:
    """(N,) Mahalanobis distances squared of the poses' residuals about ``T0`` under the start
    uncertainty (inverse ``cov_inv``)."""
    r = pose_residuals(poses, T0)
    return np.einsum("ni,ij,nj->n", r, cov_inv, r)


def _inside_gate(poses: np.ndarray, T0: np.ndarray, cov_inv: np.ndarray, chi2: float) -> np.ndarray:
    """(N,) bool: the poses within ``chi2`` of the start (:func:`_prior_d2`; 0: no gate)."""
    if chi2 <= 0:
        return np.ones(len(poses), dtype=bool)
    return _prior_d2(poses, T0, cov_inv) <= chi2


def result_covariance(conf: RefinerConf, info: np.ndarray, scale: np.ndarray, focal_px: float, depth_m: float,
                      best: np.ndarray, others: list[np.ndarray],
                      terms: dict[str, np.ndarray] | None = None,
                      joined: list[bool] | None = None) -> tuple[np.ndarray, list[float]]:
    """The result's covariance (6, 6) and the other beams' Mahalanobis distances squared from
    the winner ``best`` (4, 4) under its image term. Image term: the pose offsets that move the
    image by ``cov_image_sigma_deg`` at ``focal_px`` (``uncertainty.image_noise_covariance`` of
    the image-motion information ``info``, capped by the start uncertainty ``scale``); plus the
    map's own accuracy (a floor on position, and the turn it makes at ``depth_m``); plus the
    spread of the beams that agree (within the 99 % ellipsoid, or ``joined[k]``: in one valley
    with the winner), over all beams. ``terms``, when given, receives the two parts: "image"
    (image term plus floor) and "beams" (the spread)."""
    rot_floor = max(np.deg2rad(conf.cov_floor_rot_deg), float(np.arctan(conf.map_accuracy_m / max(depth_m, 1e-3))))
    floor = np.diag([conf.map_accuracy_m ** 2] * 3 + [rot_floor ** 2] * 3)
    sigma_px = float(np.tan(np.deg2rad(conf.cov_image_sigma_deg)) * focal_px)
    cov = image_noise_covariance(info, sigma_px, np.diag(np.asarray(scale, dtype=float) ** 2)) + floor
    cov_inv = np.linalg.inv(cov)
    spread, d2s = np.zeros((6, 6)), []
    for k, pose in enumerate(others):
        r = pose_residuals(pose, best)
        d2 = float(r @ cov_inv @ r)
        d2s.append(d2)
        if d2 <= _CHI2_6DOF_99 or (joined is not None and joined[k]):
            spread += np.outer(r, r)
    if terms is not None:
        terms["image"], terms["beams"] = cov, spread / (len(others) + 1)
    return cov + spread / (len(others) + 1), d2s


@dataclass
class JudgeInputs:
    """Everything the verdict on a refinement reads (:func:`judge`), as plain numbers. The
    result keeps them in ``diagnostics["judge_inputs"]``, so that saved results can be judged
    again under other settings of the covariance and of ``converged`` without searching again
    (a calibration on real data: ``benchmarks/rejudge.py``)."""

    poses: np.ndarray             # (B, 4, 4) each beam's best pose at the end of the last stage
    scores: np.ndarray            # (B,) their scores
    winner_spread_px: float       # the winning beam's noise at the end, px of image motion
    winner_last_median: float     # median of the winning beam's last candidates' finite scores (nan: none)
    scale: np.ndarray             # (6,) start uncertainty std (m, rad)
    focal_px: float               # focal length of the last stage's camera
    depth_m: float                # the scene's depth (median) at the start
    info: np.ndarray              # (6, 6) image-motion information at the winner
    coverage: float               # share of the image that shows surface at the winner
    prior_d2: float               # the winner's Mahalanobis distance^2 from the start, start uncertainty
    ridges: np.ndarray | None = None  # (B,) per beam, the highest score probed on the straight path from the
                                      # winner to its best pose, above the worse of the two ends (nan: not probed)
    minimum_rise: float | None = None  # Gauss-Newton results: the lowest score of the minimum probes around the
                                       # winner less the winner's own (<= 0: not a minimum; None: not probed)
    cov_probe_rise: float | None = None  # Gauss-Newton results: the lowest score of the probes at the covariance's
                                         # sigma points less the winner's own (<= 0: a lower pose inside the
                                         # covariance; None: not probed)

    def to_json(self) -> dict[str, Any]:
        return {"poses": np.asarray(self.poses, dtype=float).reshape(-1, 16).tolist(),
                "scores": [float(v) for v in self.scores], "winner_spread_px": float(self.winner_spread_px),
                "winner_last_median": None if not np.isfinite(self.winner_last_median)
                else float(self.winner_last_median),
                "scale": [float(v) for v in self.scale], "focal_px": float(self.focal_px),
                "depth_m": float(self.depth_m), "info": np.asarray(self.info, dtype=float).reshape(-1).tolist(),
                "coverage": float(self.coverage), "prior_d2": float(self.prior_d2),
                "ridges": None if self.ridges is None
                else [None if not np.isfinite(v) else float(v) for v in self.ridges],
                "minimum_rise": None if self.minimum_rise is None else float(self.minimum_rise),
                "cov_probe_rise": None if self.cov_probe_rise is None else float(self.cov_probe_rise)}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "JudgeInputs":
        med = d.get("winner_last_median")
        return cls(poses=np.asarray(d["poses"], dtype=float).reshape(-1, 4, 4),
                   scores=np.asarray(d["scores"], dtype=float), winner_spread_px=float(d["winner_spread_px"]),
                   winner_last_median=float("nan") if med is None else float(med),
                   scale=np.asarray(d["scale"], dtype=float), focal_px=float(d["focal_px"]),
                   depth_m=float(d["depth_m"]), info=np.asarray(d["info"], dtype=float).reshape(6, 6),
                   coverage=float(d["coverage"]), prior_d2=float(d["prior_d2"]),
                   ridges=None if d.get("ridges") is None
                   else np.array([np.nan if v is None else float(v) for v in d["ridges"]]),
                   minimum_rise=None if d.get("minimum_rise") is None else float(d["minimum_rise"]),
                   cov_probe_rise=None if d.get("cov_probe_rise") is None else float(d["cov_probe_rise"]))


def score_tolerance(conf: RefinerConf, best_score: float, winner_last_median: float) -> float:
    """How much the score changes between poses the winner's noise cannot tell apart (its last
    candidates' median above its best), and at least the score's own ripples (a share
    ``ambiguity_rel_score`` of the score)."""
    tol = winner_last_median - best_score if np.isfinite(winner_last_median) else 0.0
    return max(tol, conf.ambiguity_rel_score * best_score)


def _within_join(conf: RefinerConf, r: np.ndarray) -> bool:
    """Whether a pose's residuals ``r`` (6,) about the winner lie within ``join_minima_within_m``
    and ``_deg`` (both > 0)."""
    if not (conf.join_minima_within_m > 0 and conf.join_minima_within_deg > 0):
        return False
    return bool(np.linalg.norm(r[:3]) <= conf.join_minima_within_m
                and np.rad2deg(np.linalg.norm(r[3:])) <= conf.join_minima_within_deg)


def judge(conf: RefinerConf, inp: JudgeInputs) -> dict[str, Any]:
    """Winner, covariance, converged, reason and quality of the beams at the end of the last
    stage (``inp``). Not converged when: the map covers too little of the image at the
    winner; the winning beam is still searching; another beam found a minimum as good
    elsewhere (ambiguous); the score is above ``max_score``; or the result lies outside the
    start uncertainty (a run-away)."""
    scores = np.asarray(inp.scores, dtype=float)
    w = int(np.argmin(scores))
    best = np.asarray(inp.poses[w], dtype=float).copy()
    best_score = float(scores[w])
    diag: dict[str, Any] = {"winner": w, "coverage": inp.coverage}
    reasons = []
    if inp.coverage < conf.min_coverage:
        reasons.append(f"the map covers {100 * inp.coverage:.0f} % of the image at the result "
                       f"(< {100 * conf.min_coverage:.0f} %)")
    spread = inp.winner_spread_px
    diag["spread_px"] = spread
    if spread > conf.converge_spread_px:
        reasons.append(f"still searching: noise {spread:.2f} px > {conf.converge_spread_px} px")
    tol = score_tolerance(conf, best_score, inp.winner_last_median)
    diag["score_tolerance"] = tol
    # The other beams: one that ended inside the winner's ellipsoid agrees (and its offset is
    # evidence of the spread); one that ended outside it with a score within the tolerance is
    # a minimum as good as the winner's elsewhere, and the result is ambiguous, unless no
    # probe on the straight path between the two scores worse than the worse end: then both
    # lie in one valley of the score, the pose is loose along it, and the beam joins the
    # spread (the covariance reaches along the valley). Any rise counts as a ridge: on TUM
    # from 1 m a wrong landing's as-good neighbour lay behind a rise of 0.0046 (1/5 of the
    # score tolerance, 2 % of the score), and "ambiguous" was what kept it from being published.
    # Only such beams are probed (Refiner._ridges): one inside the ellipsoid, or worse than the
    # tolerance, keeps nan (not probed), and its ridge would change nothing here.
    rest = [i for i in range(len(scores)) if i != w]
    ridges = (np.full(len(scores), np.nan) if inp.ridges is None or conf.ridge_probes <= 0
              else np.asarray(inp.ridges, dtype=float))
    valley = [bool(np.isfinite(ridges[i]) and ridges[i] <= 0.0 and scores[i] - best_score <= tol) for i in rest]
    # An as-good minimum close to the winner (within join_minima_within_m and _deg; off by
    # default) joins the spread, so that the covariance reaches it, as a valley's beam does:
    # if one of the two is the truth, the result lies that close to it. On TUM's real bag such
    # pairs lay 2.6-5.2 cm / 1.8-3.6 deg apart, the results mostly 1.3-1.5 cm off; but two
    # beams can also end 3 cm apart in one wrong basin, and then the join publishes the wrong
    # landing (docs/RESULTS.md).
    res = [pose_residuals(inp.poses[i], best) for i in rest]
    near = [bool(_within_join(conf, r) and scores[i] - best_score <= tol) for i, r in zip(rest, res)]
    joined = [v or n for v, n in zip(valley, near)]
    terms: dict[str, np.ndarray] = {}
    cov, d2s = result_covariance(conf, inp.info, inp.scale, inp.focal_px, inp.depth_m, best,
                                 [inp.poses[i] for i in rest], terms, joined=joined)
    # Each part's largest std (position m, rotation deg): which part sets the covariance's size.
    diag["cov_terms"] = {name: {"std_m": float(np.sqrt(max(np.linalg.eigvalsh(C[:3, :3]).max(), 0.0))),
                                "std_deg": float(np.rad2deg(np.sqrt(max(np.linalg.eigvalsh(C[3:, 3:]).max(), 0.0))))}
                         for name, C in terms.items()}
    agree, others = 1, []
    for i, r, d2, in_valley, close, joins in zip(rest, res, d2s, valley, near, joined):
        ds = float(scores[i] - best_score)
        others.append({"d2": d2, "dscore": ds, "ridge": None if not np.isfinite(ridges[i]) else float(ridges[i]),
                       "one_valley": in_valley and d2 > _CHI2_6DOF_99,
                       "joined_near": close and not in_valley and d2 > _CHI2_6DOF_99})
        if d2 <= _CHI2_6DOF_99 or joins:
            agree += 1
        elif ds <= tol:
            reasons.append(f"beam {i} found a minimum as good {np.linalg.norm(r[:3]):.3f} m / "
                           f"{np.rad2deg(np.linalg.norm(r[3:])):.2f} deg away (score +{ds:.4f} <= {tol:.4f})")
    diag["beams"] = others
    if agree < conf.min_agree:
        reasons.append(f"only {agree} of {len(scores)} beams ended at the result (min_agree {conf.min_agree})")
    # A Gauss-Newton result whose neighbourhood scores lower somewhere is no minimum: from far
    # outside its basin the solver stalls on a flat stretch of the score (tiny steps, its starts
    # "agreeing"), and only the score around it tells (docs/RESULTS.md).
    if conf.minimum_probe_px > 0 and inp.minimum_rise is not None:
        diag["minimum_rise"] = inp.minimum_rise
        if not inp.minimum_rise > 0:
            reasons.append(f"not a minimum: a pose {conf.minimum_probe_px:g} px of image motion away scores "
                           f"{-inp.minimum_rise:.4f} lower than the result")
    # The covariance is a promise that the truth lies about the result: a pose at one of its sigma
    # points that scores lower says the result is not the lowest pose of its own ellipsoid. On TUM
    # from 1 m / 30 deg the converged wrong landings (9-130 cm off) had such a pose at 1 std; the
    # right landings almost never did (docs/RESULTS.md).
    if conf.cov_probe_sigma > 0 and inp.cov_probe_rise is not None:
        diag["cov_probe_rise"] = inp.cov_probe_rise
        if not inp.cov_probe_rise > 0:
            reasons.append(f"not the lowest pose of its covariance: a pose {conf.cov_probe_sigma:g} std away along "
                           f"its principal axes scores {-inp.cov_probe_rise:.4f} lower than the result")
    if best_score > conf.max_score:
        reasons.append(f"score {best_score:.4f} above max_score {conf.max_score}")
    # A result the start uncertainty does not allow is a run-away, not a refinement.
    diag["prior_d2"] = inp.prior_d2
    if conf.max_prior_chi2 > 0 and inp.prior_d2 > conf.max_prior_chi2:
        reasons.append(f"the result lies outside the start uncertainty: Mahalanobis distance^2 {inp.prior_d2:.1f} > "
                       f"{conf.max_prior_chi2}")
    cov = validate_covariance(0.5 * (cov + cov.T), "result covariance", error=RefineError)
    return {"pose": best, "cov": cov, "score": best_score, "converged": not reasons,
            "reason": "; ".join(reasons), "quality": agree / len(scores), "diagnostics": diag}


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
            from .render import Renderer

            renderer = Renderer(self.mesh, shading=self.shading, backend=self.renderer_backend,
                                **self.renderer_options)
            extractor = FeatureExtractor(self.backbone, device=self.device, checkpoint=self.checkpoint)
            self._refiner = Refiner(renderer, extractor)
        return self._refiner

    @property
    def scorer(self) -> Scorer:
        """The refiner's :class:`~mcloc_ros.scorer.Scorer` (renderer and features; built on first use)."""
        return self.refiner.scorer

    def refine(self, image: np.ndarray, camera: Camera, world_from_cam_init: np.ndarray,
               conf: RefinerConf | str = "standalone", seed: int = 0, prior_cov: np.ndarray | None = None,
               up: str | np.ndarray = "z") -> RefineResult:
        return self.refiner.refine(image, camera, world_from_cam_init, conf, seed=seed, prior_cov=prior_cov, up=up)

    def close(self) -> None:
        if self._refiner is not None:
            self._refiner.renderer.close()
            self._refiner = None
