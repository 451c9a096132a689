"""The benchmark's experiments. Each returns a JSON-able dict that the plots and the report
read; poses are world_from_cam (4, 4), OpenCV axes, metres; errors in metres and degrees."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ..geometry import invert_pose, offset_poses, pose_errors, rotvec_to_matrix, up_vector
from ..metrics import THRESHOLDS, summarize_errors, summarize_set
from ..presets import RefinerConf, StageConf, get_preset
from ..queries import load_image, prior_covariance
from ..features import feature_distance, resize_image
from ..refiner import Refiner
from .scene import BenchScene

__all__ = [
    "BenchConf",
    "QUICK",
    "FULL",
    "PhotometricExtractor",
    "bench_schedule",
    "scaled_preset",
    "run_accuracy",
    "run_convergence",
    "run_basin",
    "run_score_ablation",
    "run_beams_ablation",
    "run_backbone_ablation",
    "run_cost",
    "run_views",
    "QuerySet",
    "QUERY_SETS",
    "run_sets",
]

LEVELS = ("coarse", "mid", "fine")


@dataclass(frozen=True)
class QuerySet:
    """A set of refinements: ``preset`` from starts exactly ``trans_m`` / ``rot_deg`` from the
    truth (seeded directions), with a matched ``prior_covariance`` or none (as a user with a
    retrieval prior runs it)."""

    name: str
    preset: str
    trans_m: float
    rot_deg: float
    prior_cov: bool


# The query sets of issue 7, on every scene.
QUERY_SETS: tuple[QuerySet, ...] = tuple(
    QuerySet(f"standalone {t:g} m / {r:g} deg {'cov' if c else 'no cov'}", "standalone", t, r, c)
    for t, r in ((0.3, 10.0), (0.6, 20.0), (1.0, 30.0)) for c in (False, True)
) + (QuerySet("refine 0.1 m / 5 deg no cov", "refine", 0.1, 5.0, False),)
_STRIDES = {"coarse": 16, "mid": 8, "fine": 4}


@dataclass(frozen=True)
class BenchConf:
    """Sizes of the experiments. Translations of the convergence grid are multiplied by the
    scene's scale; ``steps_scale`` shrinks the presets' step counts and ``short_side_px`` caps
    their working resolution (CPU budget), both stated in the report."""

    n_queries: int = 4
    presets: tuple[str, ...] = ("standalone", "tracking", "refine")
    steps_scale: float = 0.5
    short_side_px: int = 120
    grid_trans_m: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 5.0)
    grid_rot_deg: tuple[float, ...] = (5.0, 10.0, 20.0, 30.0)
    seeds: int = 2
    conv_steps: tuple[int, int, int] = (8, 4, 4)   # coarse, mid, fine steps of the bench schedule
    conv_beams: int = 2
    conv_new_per_kept: int = 8
    basin_points: int = 21
    basin_yaw_deg: float = 30.0
    basin_trans_m: float = 5.0                       # x scene scale
    basin_queries: int = 2
    ablation_queries: int = 3
    beams_list: tuple[int, ...] = (1, 2, 3, 5)
    cand_list: tuple[int, ...] = (8, 16, 32, 64)
    res_list: tuple[int, ...] = (60, 120, 240, 480)
    cost_repeats: int = 2
    sets: tuple[str, ...] = tuple(q.name for q in QUERY_SETS)
    extras: dict[str, Any] = field(default_factory=dict)


QUICK = BenchConf(n_queries=1, steps_scale=0.15, seeds=1, conv_steps=(2, 1, 1), conv_new_per_kept=4,
                  basin_points=9, basin_queries=1, ablation_queries=1, cand_list=(8, 32), res_list=(60, 120, 240),
                  cost_repeats=1)
# The full run: sized to about 12k candidate renders per scene (about 15 min per scene on
# the 2 shared cores of the development machine).
FULL = BenchConf(n_queries=5, steps_scale=0.4, conv_steps=(4, 3, 3), conv_new_per_kept=6,
                 ablation_queries=2, cand_list=(8, 16, 32), seeds=2, basin_queries=2)


class PhotometricExtractor:
    """A pixel-intensity "feature" for the score ablation, usable in place of FeatureExtractor.

    Grey level g in [0, 1] (mean of RGB, averaged over stride x stride cells of the level)
    maps to the unit 2-vector (cos(g pi/2), sin(g pi/2)); eq. 2 on it is then
    2 - 2 cos(pi/2 (g_a - g_b)), about (pi/2)^2 (g_a - g_b)^2: a photometric squared error.
    """

    def __init__(self, device: str = "cpu") -> None:
        self.device = device

    def stride(self, level: str) -> int:
        return _STRIDES[level]

    def extract(self, images, level: str):
        import torch

        x = torch.as_tensor(np.array(images), device=self.device).float()  # (N, H, W, 3)
        g = x.mean(dim=-1, keepdim=True).permute(0, 3, 1, 2) / 255.0
        s = _STRIDES[level]
        g = torch.nn.functional.avg_pool2d(g, s, s)
        a = g * (np.pi / 2)
        return torch.cat([torch.cos(a), torch.sin(a)], dim=1)

    def extract_levels(self, images, levels: tuple[str, ...]):
        """Level -> features, like FeatureExtractor.extract_levels."""
        return {lv: self.extract(images, lv) for lv in dict.fromkeys(levels)}


def _cap(conf: RefinerConf, short_side_px: int, steps_scale: float) -> RefinerConf:
    upd: dict[str, Any] = {}
    for i, st in enumerate(conf.stages):
        steps = max(1, int(round(st.steps * steps_scale)))
        upd[f"stages.{i}.short_side_px"] = min(st.short_side_px, short_side_px)
        upd[f"stages.{i}.steps"] = steps
        upd[f"stages.{i}.min_steps"] = min(st.min_steps, steps)
    return conf.replace_flat(upd)


def scaled_preset(name: str, bc: BenchConf) -> RefinerConf:
    """A named preset with its steps scaled by ``bc.steps_scale`` and resolution capped."""
    return _cap(get_preset(name), bc.short_side_px, bc.steps_scale)


def bench_schedule(bc: BenchConf, beams: int | None = None) -> RefinerConf:
    """The convergence / ablation schedule: the standalone preset's three beam stages (coarse,
    mid, fine; without the stage it solves for after them, ``align_stages``: these analyses
    measure the particle filter's search) with ``bc.conv_steps`` steps and ``conv_new_per_kept``
    candidates per beam and step, at ``bc.short_side_px``."""
    base = get_preset("standalone").beams_only()
    upd: dict[str, Any] = {"beams": int(beams or bc.conv_beams)}
    for i, n in enumerate(bc.conv_steps):
        upd[f"stages.{i}.steps"] = int(n)
        upd[f"stages.{i}.short_side_px"] = bc.short_side_px
        upd[f"stages.{i}.candidates_per_beam"] = max(4, int(bc.conv_new_per_kept))
        upd[f"stages.{i}.min_steps"] = min(base.stages[i].min_steps, int(n))
    return base.replace_flat(upd)


def _images(scene: BenchScene, n: int | None = None) -> list[np.ndarray]:
    qs = scene.queries if n is None else scene.queries[:n]
    return [load_image(q.image, q.camera) for q in qs]


def _timing_summary(results: list) -> dict:
    keys = ("render", "features", "score", "other", "total")
    n_cand = sum(r.n_candidates for r in results)
    per_q = {k: float(np.mean([r.timings[k] for r in results])) for k in keys}
    per_c = {k: float(sum(r.timings[k] for r in results) / max(n_cand, 1)) for k in keys}
    return {"per_query_s": per_q, "per_candidate_s": per_c,
            "candidates_per_query": float(n_cand / max(len(results), 1))}


def run_accuracy(scene: BenchScene, refiner: Refiner, bc: BenchConf, progress: Callable) -> dict:
    """Each preset on each query from the scene's initial poses (prior covariance matched to
    the start error): median errors before / after, recall, timings."""
    images = _images(scene)
    gt = scene.gt
    cov = prior_covariance(scene.start_trans_m, scene.start_rot_deg, scene.up)
    before = summarize_errors(scene.initial, gt)
    out: dict[str, Any] = {"start_trans_m": scene.start_trans_m, "start_rot_deg": scene.start_rot_deg,
                           "thresholds": [list(t) for t in THRESHOLDS], "before": before, "presets": {}}
    for name in bc.presets:
        conf = scaled_preset(name, bc)
        res = []
        for i, (q, img) in enumerate(zip(scene.queries, images)):
            res.append(refiner.refine(img, q.camera, scene.initial[i], conf, seed=i, prior_cov=cov, up=scene.up))
            progress()
        est = np.stack([r.world_from_cam for r in res])
        out["presets"][name] = {
            "after": summarize_errors(est, gt),
            "steps": conf.total_steps,
            "converged": float(np.mean([r.converged for r in res])),
            "timing": _timing_summary(res),
            "config": conf.to_flat(),
        }
    return out


def run_convergence(scene: BenchScene, refiner: Refiner, bc: BenchConf, progress: Callable) -> dict:
    """Paper supplementary: initial error grid (translation x scene scale, rotation), several
    seeds per cell, median final error of the bench schedule."""
    conf = bench_schedule(bc)
    images = _images(scene)
    gt = scene.gt
    T = [t * scene.scale for t in bc.grid_trans_m]
    R = list(bc.grid_rot_deg)
    med_t = np.zeros((len(T), len(R)))
    med_r = np.zeros_like(med_t)
    succ = np.zeros_like(med_t)
    tol_t = 0.25 * scene.scale
    for i, t0 in enumerate(T):
        for j, r0 in enumerate(R):
            et, er = [], []
            for s in range(bc.seeds):
                k = s % len(images)
                rng = np.random.default_rng(10_000 + 97 * i + 13 * j + s)
                init = offset_poses(gt[k][None], rng, t0, r0, up=scene.up)[0]
                res = refiner.refine(images[k], scene.queries[k].camera, init, conf, seed=s,
                                     prior_cov=prior_covariance(t0, r0, scene.up), up=scene.up)
                a, b = pose_errors(res.world_from_cam, gt[k])
                et.append(float(a))
                er.append(float(b))
                progress()
            med_t[i, j], med_r[i, j] = np.median(et), np.median(er)
            succ[i, j] = np.mean((np.array(et) <= tol_t) & (np.array(er) <= 2.0))
    return {"trans_m": T, "rot_deg": R, "median_trans_m": med_t.tolist(), "median_rot_deg": med_r.tolist(),
            "success": succ.tolist(), "success_def": [tol_t, 2.0], "seeds": bc.seeds,
            "steps": conf.total_steps, "candidates_per_step": conf.total_beams * bc.conv_new_per_kept,
            "config": conf.to_flat()}


def _yaw_poses(T: np.ndarray, up: np.ndarray, angles_deg: np.ndarray) -> np.ndarray:
    """(N, 4, 4): world_from_cam T rotated about the world vertical through its centre."""
    R = rotvec_to_matrix(up[None] * np.deg2rad(angles_deg)[:, None])
    out = np.repeat(T[None], len(angles_deg), 0)
    out[:, :3, :3] = R @ T[:3, :3]
    return out


def _slide_poses(T: np.ndarray, up: np.ndarray, offsets_m: np.ndarray) -> np.ndarray:
    """(N, 4, 4): world_from_cam T moved sideways (camera x made horizontal) by offsets_m."""
    x = T[:3, 0] - (T[:3, 0] @ up) * up
    x /= max(np.linalg.norm(x), 1e-12)
    out = np.repeat(T[None], len(offsets_m), 0)
    out[:, :3, 3] = T[:3, 3] + offsets_m[:, None] * x
    return out


def run_basin(scene: BenchScene, renderers: dict, extractor, bc: BenchConf, progress: Callable) -> dict:
    """Papers' Fig. 3 / 4: eq. 2 score against yaw and sideways offsets from the true pose,
    per feature level and per mesh variant (textured / colour-only / raw), averaged over
    ``bc.basin_queries`` queries; also the score at the true pose (the domain gap)."""
    up = up_vector(scene.up)
    yaw = np.linspace(-bc.basin_yaw_deg, bc.basin_yaw_deg, bc.basin_points)
    tr = np.linspace(-bc.basin_trans_m, bc.basin_trans_m, bc.basin_points) * scene.scale
    images = _images(scene, bc.basin_queries)
    out: dict[str, Any] = {"yaw_deg": yaw.tolist(), "trans_m": tr.tolist(), "variants": {}}
    for variant, r in renderers.items():
        curves = {lv: {"yaw": np.zeros(len(yaw)), "trans": np.zeros(len(tr))} for lv in LEVELS}
        for q, img in zip(scene.queries, images):
            cam = q.camera.with_short_side(bc.short_side_px)
            small = resize_image(img, cam.width, cam.height)
            Tgt = q.gt_world_from_cam
            for kind, poses in (("yaw", _yaw_poses(Tgt, up, yaw)), ("trans", _slide_poses(Tgt, up, tr))):
                rgb = r.render(invert_pose(poses), cam).rgb
                for lv in LEVELS:
                    fq = extractor.extract(small[None], lv)[0]
                    s = feature_distance(fq, extractor.extract(rgb, lv)).cpu().numpy()
                    curves[lv][kind] += s / len(images)
                progress()
        out["variants"][variant] = {lv: {k: v.tolist() for k, v in c.items()} for lv, c in curves.items()}
        mid = len(yaw) // 2
        out["variants"][variant]["at_true_pose"] = {lv: float(curves[lv]["yaw"][mid]) for lv in LEVELS}
    return out


def _refine_set(scene: BenchScene, refiner: Refiner, conf: RefinerConf, n: int, progress: Callable) -> dict:
    images = _images(scene, n)
    cov = prior_covariance(scene.start_trans_m, scene.start_rot_deg, scene.up)
    res = []
    for i, (q, img) in enumerate(zip(scene.queries, images)):
        res.append(refiner.refine(img, q.camera, scene.initial[i], conf, seed=i, prior_cov=cov, up=scene.up))
        progress()
    s = summarize_errors(np.stack([r.world_from_cam for r in res]), scene.gt[:len(res)])
    return {"median_trans_m": s["median_trans_m"], "median_rot_deg": s["median_rot_deg"],
            "recall": s["recall"], "trans_m": s["trans_m"], "rot_deg": s["rot_deg"],
            "seconds_per_query": float(np.mean([r.timings["total"] for r in res])),
            "candidates_per_query": float(np.mean([r.n_candidates for r in res]))}


def run_score_ablation(scene: BenchScene, renderer, extractor, bc: BenchConf, progress: Callable) -> dict:
    """Dense CNN features (eq. 2) against a photometric grey-level score, same schedule."""
    conf = bench_schedule(bc)
    n = bc.ablation_queries
    return {"features": _refine_set(scene, Refiner(renderer, extractor), conf, n, progress),
            "photometric": _refine_set(scene, Refiner(renderer, PhotometricExtractor()), conf, n, progress),
            "n_queries": min(n, len(scene.queries)), "steps": conf.total_steps}


def run_beams_ablation(scene: BenchScene, refiner: Refiner, bc: BenchConf, progress: Callable) -> dict:
    """Number of beams (independent particle sets), same per-beam candidates and steps."""
    out = {}
    for b in bc.beams_list:
        out[str(b)] = _refine_set(scene, refiner, bench_schedule(bc, beams=b), bc.ablation_queries, progress)
    return {"beams": out, "n_queries": min(bc.ablation_queries, len(scene.queries)),
            "steps": bench_schedule(bc).total_steps}


def run_backbone_ablation(scene: BenchScene, renderer, extractors: dict, bc: BenchConf,
                          progress: Callable) -> dict:
    """Each available backbone on the same queries and schedule."""
    conf = bench_schedule(bc)
    return {name: _refine_set(scene, Refiner(renderer, fx), conf, bc.ablation_queries, progress)
            for name, fx in extractors.items()}


def run_cost(scene: BenchScene, refiner: Refiner, bc: BenchConf, progress: Callable) -> dict:
    """Seconds per step against candidates per step (one beam, fixed short side) and
    against the working resolution (fixed candidates), split into render / features /
    score / rest; one 2-step mid-level stage per measurement."""
    q = scene.queries[0]
    img = load_image(q.image, q.camera)
    steps = 2

    def one_stage(n_steps: int, candidates: int, short: int) -> RefinerConf:
        return RefinerConf(stages=(StageConf(steps=n_steps, level="mid", short_side_px=short,
                                             candidates_per_beam=max(4, int(candidates)), min_steps=n_steps),),
                           beams=1)

    def measure(new: int, short: int) -> dict:
        conf = one_stage(steps, new, short)
        acc = {k: 0.0 for k in ("render", "features", "score", "other", "total")}
        n = 0
        for rep in range(bc.cost_repeats):
            r = refiner.refine(img, q.camera, scene.initial[0], conf, seed=rep, up=scene.up)
            for k in acc:
                acc[k] += r.timings[k]
            n += r.n_candidates
            progress()
        return {"per_candidate_s": {k: v / n for k, v in acc.items()},
                "per_step_s": {k: v / (steps * bc.cost_repeats) for k, v in acc.items()}}

    # Warm-up at every resolution (first calls pay for allocations and lazy initialisation).
    for s in bc.res_list:
        refiner.refine(img, q.camera, scene.initial[0], one_stage(1, 4, s), seed=0, up=scene.up)
    cand = {str(c): measure(c, bc.short_side_px) for c in bc.cand_list}
    res = {}
    for s in bc.res_list:
        cam = q.camera.with_short_side(s)
        res[f"{cam.width}x{cam.height}"] = measure(16, s)
    return {"candidates": cand, "resolution": res, "resolution_candidates": 16,
            "short_side_px": bc.short_side_px, "time_s": time.time()}


def run_views(scene: BenchScene, renderers: dict, bc: BenchConf) -> dict:
    """Pictures for the report: the first query's photo and each mesh variant rendered at its
    true and its initial pose, at the working resolution. Returns {"images": {name: (H, W, 3)
    uint8}} (not JSON: the caller plots and drops them) and the initial error."""
    q = scene.queries[0]
    cam = q.camera.with_short_side(max(bc.short_side_px, 240))
    images = {"query photo": resize_image(load_image(q.image, q.camera), cam.width, cam.height)}
    for variant, r in renderers.items():
        out = r.render(invert_pose(np.stack([q.gt_world_from_cam, scene.initial[0]])), cam).rgb
        images[f"{variant} @ true pose"] = out[0]
        images[f"{variant} @ initial pose"] = out[1]
    t, rdeg = pose_errors(scene.initial[0], q.gt_world_from_cam)
    return {"images": images, "initial_trans_m": float(t), "initial_rot_deg": float(rdeg)}


def _free_offsets(gt: np.ndarray, rng: np.random.Generator, trans_m: float, rot_deg: float, up: str,
                  is_free: Callable | None, tries: int = 200) -> np.ndarray:
    """offset_poses per pose, redrawing the direction until the start lies in free space."""
    if is_free is None:
        return offset_poses(gt, rng, trans_m, rot_deg, up=up)
    out = np.zeros_like(gt)
    for i, T in enumerate(gt):
        for _ in range(tries):
            cand = offset_poses(T[None], rng, trans_m, rot_deg, up=up)[0]
            if is_free(cand[:3, 3]):
                break
        out[i] = cand
    return out


def run_sets(scene: BenchScene, refiner: Refiner, bc: BenchConf, progress: Callable) -> dict:
    """Each query set of ``bc.sets`` (:data:`QUERY_SETS` by name) on the scene's queries: the
    metrics of :func:`mcloc_ros.metrics.summarize_set` (medians, recalls, calibration of the
    published results, flags, farther than the start, time) and the per-result JSON."""
    by_name = {q.name: q for q in QUERY_SETS}
    unknown = [n for n in bc.sets if n not in by_name]
    if unknown:
        raise ValueError(f"unknown query set {unknown[0]!r}; choose from: {'; '.join(by_name)}")
    images = _images(scene)
    gt = scene.gt
    out: dict[str, Any] = {"sets": {}}
    for k, name in enumerate(bc.sets):
        qs = by_name[name]
        conf = scaled_preset(qs.preset, bc)
        rng = np.random.default_rng(20_000 + 101 * k)
        init = _free_offsets(gt, rng, qs.trans_m, qs.rot_deg, scene.up, scene.is_free)
        cov = prior_covariance(qs.trans_m, qs.rot_deg, scene.up) if qs.prior_cov else None
        results = []
        for i, (q, img) in enumerate(zip(scene.queries, images)):
            r = refiner.refine(img, q.camera, init[i], conf, seed=i, prior_cov=cov, up=scene.up)
            results.append(r.to_json())
            progress()
        summ = summarize_set(init, results, gt)
        summ.update({"preset": qs.preset, "start_trans_m": qs.trans_m, "start_rot_deg": qs.rot_deg,
                     "prior_cov": qs.prior_cov, "steps": conf.total_steps,
                     "results": [{k2: v for k2, v in r.items() if k2 != "timings"} for r in results]})
        out["sets"][name] = summ
    return out
