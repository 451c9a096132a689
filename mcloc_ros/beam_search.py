"""The beams of adaptive search over a preset's searched stages (``optimizer: beams``).

Each step draws candidates around every beam (``search.ESBeam``: noise that adapts its size
and shape to the scores), renders all candidates of all beams in one batch through the
:class:`~mcloc_ros.scorer.Scorer` and scores them against the query's features. Stages go from
deep to shallow features; the beams stay independent, so that their agreement at the end is
evidence (``verdict``). :func:`search_beams` runs the stages the beams search
(``RefinerConf.searched_stages``) and returns a :class:`BeamSearch`.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .geometry import Camera, pose_errors
from .presets import RefinerConf, StageConf
from .scorer import Scorer
from .search import ESBeam
from .verdict import inside_gate

__all__ = ["BeamSearch", "search_beams", "start_beams", "lowest_beams", "distinct_poses", "restart_lost_beams"]


@dataclass
class BeamSearch:
    """The beams after the searched stages, and what the search saw on the way.

    ``beams``: the beams left (each with its best pose (4, 4) and score); ``depth_m``: the
    scene's median depth at the start (m); ``stages``: per stage its diagnostics; ``history``:
    per step the lowest score; ``steps``: steps run; ``gated``: candidates outside the prior gate
    (not rendered); ``window``: per step of the last searched stage (candidates (B, lam, 4, 4),
    scores (B, lam), centres (B, 4, 4), sampling covariances (B, 6, 6)); ``path``: per step
    (stage, each beam's best pose, score, spread px); ``initial_score``: the initial pose's score
    at the last stage (nan unless the beams searched it); ``last_scores``: (B, lam) the last
    step's candidates' scores (inf: gated)."""

    beams: list[ESBeam]
    depth_m: float
    stages: list[dict[str, Any]] = field(default_factory=list)
    history: list[float] = field(default_factory=list)
    steps: int = 0
    gated: int = 0
    window: list[tuple[np.ndarray, ...]] = field(default_factory=list)
    path: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)
    initial_score: float = float("nan")
    last_scores: np.ndarray | None = None


def search_beams(scorer: Scorer, camera: Camera, T0: np.ndarray, conf: RefinerConf, scale: np.ndarray,
                 corr: np.ndarray, gate_inv: np.ndarray, rng: np.random.Generator) -> BeamSearch:
    """Search ``conf``'s first ``searched_stages`` stages from ``T0`` (4, 4): ``scale`` (6,) and
    ``corr`` (6, 6) the search's units and shape (``refiner.search_space``), ``gate_inv`` the
    inverse start covariance of the prior gate. Checks ``scorer.cancel`` before each stage (also
    before the first stage not searched) and each step."""
    run = BeamSearch(*start_beams(scorer, camera, T0, conf, scale, corr, rng))
    for si, st in enumerate(conf.stages):
        scorer.check_cancel()
        if si == conf.searched_stages:
            break
        _search_stage(scorer, camera, T0, conf, si, st, gate_inv, run)
    return run


def start_beams(scorer: Scorer, camera: Camera, T0: np.ndarray, conf: RefinerConf, scale: np.ndarray,
                corr: np.ndarray, rng: np.random.Generator) -> tuple[list[ESBeam], float]:
    """``conf.total_beams`` beams at ``T0`` (each its own generator, drawn from ``rng``) and the
    scene's depth (m) at the first stage, the start widths capped by ``conf.start_caps``."""
    st0 = conf.stages[0]
    depth_m = scorer.scene_depth(T0, camera.with_short_side(st0.short_side_px))
    caps = conf.start_caps()
    beams = [ESBeam(T0, scale, corr, 1.0, st0.candidates_per_beam, np.random.default_rng(rng.integers(2 ** 63)),
                    conf.sigma_max, conf.step_damping, depth_m if conf.pivot_search else None)
             for _ in range(conf.total_beams)]
    # A portfolio of start widths: group g's noise starts within caps[g] px of image motion
    # (0: the start uncertainty's width), and the success rule widens it from there. Which
    # width descends to the truth depends on the scene and the start error (docs/DECISIONS.md:
    # narrow starts land TUM from 0.3 m, wide ones SUN3D from 1 m); the lowest score wins.
    fx0 = camera.with_short_side(st0.short_side_px).fx
    for g, cap in enumerate(caps):
        if cap <= 0:
            continue
        for b in beams[g * conf.beams:(g + 1) * conf.beams]:
            px = b.spread_px(fx0, depth_m)
            if px > cap:
                b.sigma *= cap / px
    return beams, depth_m


def _search_stage(scorer: Scorer, camera: Camera, T0: np.ndarray, conf: RefinerConf, si: int, st: StageConf,
                  gate_inv: np.ndarray, run: BeamSearch) -> None:
    """Stage ``si``: narrow the beams, restart them at its level and resolution, search, and
    record its diagnostics in ``run``."""
    t_stage = time.perf_counter()
    cam = camera.with_short_side(st.short_side_px)
    kept, merged = _narrow_beams(conf, si, st, cam, run)
    query = scorer.query(cam, st.levels)
    start_spreads = _restart_beams(scorer, conf, si, st, cam, query, T0, merged is not None, run)
    pruned, n_steps, spreads = _search_steps(scorer, conf, si, st, cam, query, T0, gate_inv, run)
    beams = run.beams
    record: dict[str, Any] = {"level": st.level, "short_side_px": st.short_side_px, "steps": n_steps,
                              "start_spread_px": [round(v, 3) for v in start_spreads],
                              "spread_px": [round(v, 3) for v in spreads],
                              "best_scores": [round(b.best_score, 5) for b in beams],
                              "seconds": round(time.perf_counter() - t_stage, 3)}
    if kept is not None:
        record["beams_kept"] = kept
    if merged is not None:
        record["merged"] = merged
    if pruned is not None:
        record["pruned"] = pruned
    run.stages.append(record)
    if si < len(conf.stages) - 1 and conf.restart_lost_beams:
        record["restarted"] = restart_lost_beams(beams, run.last_scores)


def _narrow_beams(conf: RefinerConf, si: int, st: StageConf, cam: Camera,
                  run: BeamSearch) -> tuple[list[int] | None, dict[str, Any] | None]:
    """At stage ``si``'s start: keep the ``stage_beams`` lowest beams, then merge those that
    reached one pose. Returns the kept indices (None: all) and the merge (None: none)."""
    kept = None
    n_search = conf.stage_beams(si)
    if n_search < len(run.beams):
        # Only the beams with the lowest scores of the stage before go on (its level and
        # resolution score every beam alike): the other beams have had their chance, and
        # the later stages cost more per step.
        kept = lowest_beams(run.beams, n_search)
        run.beams = [run.beams[i] for i in kept]
    merged = None
    beams = run.beams
    if si > 0 and st.merge_within_px > 0 and len(beams) > 1:
        # Beams that reached one pose are one hypothesis: it is searched once, by the
        # beam with the lower score, and the stage's steps cost less.
        keep = distinct_poses(np.stack([b.best_pose for b in beams]), np.array([b.best_score for b in beams]),
                              st.merge_within_px, cam.fx, run.depth_m)
        if len(keep) < len(beams):
            merged = {"beams_kept": keep, "of": len(beams)}
            run.beams = [beams[i] for i in keep]
    return kept, merged


def _restart_beams(scorer: Scorer, conf: RefinerConf, si: int, st: StageConf, cam: Camera, query: dict,
                   T0: np.ndarray, merged: bool, run: BeamSearch) -> list[float]:
    """Re-score the beams' best poses at stage ``si``'s level (and T0 at the last stage), reset
    their noise to the stage's start spread (some to the image's shape). Returns the spreads (px)."""
    beams, depth_m, last = run.beams, run.depth_m, len(conf.stages) - 1
    # Re-score every beam's best pose at this level and resolution (and the initial pose
    # in the last stage, so that the final and initial scores compare).
    poses = [T0] if si == 0 else [b.best_pose for b in beams]
    if si == last and si > 0:
        poses.append(T0)
    s = scorer.score(np.stack(poses), cam, query, st.map_triangles_per_px)
    if si == last:
        run.initial_score = float(s[-1])
    # The last ``image_shaped_beams`` beams of each group take the image's shape: a portfolio,
    # since which shape descends better depends on the scene (docs/DECISIONS.md); the lowest score wins.
    group = conf.beams if len(beams) > conf.beams else len(beams)
    n_shaped = st.image_shaped_beams if not merged else min(st.image_shaped_beams, group - 1)
    shaped = [i for i in range(len(beams)) if i % group >= group - n_shaped]  # (merged: one keeps its shape)
    infos = {i: m for i, (m, _) in zip(shaped, scorer.image_info(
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
    return [b.spread_px(cam.fx, depth_m) for b in beams]


def _search_steps(scorer: Scorer, conf: RefinerConf, si: int, st: StageConf, cam: Camera, query: dict,
                  T0: np.ndarray, gate_inv: np.ndarray, run: BeamSearch,
                  ) -> tuple[dict[str, Any] | None, int, list[float]]:
    """Stage ``si``'s steps (at most ``st.steps``, until the spread stops). Returns the pruning
    (None: none), the steps run and the beams' last spreads (px)."""
    pruned, n_steps, spreads = None, 0, []
    for step in range(st.steps):
        scorer.check_cancel()
        if 0 < st.prune_at_step == step and st.prune_to_beams < len(run.beams):
            # Successive halving: the beams that have found the least so far stop here,
            # and the stage's remaining steps go to the others.
            keep = lowest_beams(run.beams, st.prune_to_beams)
            run.beams = [run.beams[i] for i in keep]
            pruned = {"step": step, "beams_kept": keep}
        beams = run.beams
        centres = np.stack([b.best_pose for b in beams])
        covs = np.stack([b.sampling_cov() for b in beams])
        cands = np.stack([b.ask() for b in beams])  # (B, lam, 4, 4)
        flat = cands.reshape(-1, 4, 4)
        # The prior gate: a candidate outside the start uncertainty's region is not a
        # pose the prior allows; it is not rendered and never wins.
        inside = inside_gate(flat, T0, gate_inv, conf.search_gate_chi2)
        cs = np.full(len(flat), np.inf)
        run.gated += int(len(flat) - inside.sum())
        if inside.any():
            cs[inside] = scorer.score(flat[inside], cam, query, st.map_triangles_per_px)
        cs = cs.reshape(len(beams), -1)
        for b, c, sc in zip(beams, cands, cs):
            b.tell(c, sc)
        run.last_scores = cs
        run.steps += 1
        n_steps = step + 1
        run.history.append(min(b.best_score for b in beams))
        if si == conf.searched_stages - 1:  # the last stage searched
            run.window.append((cands, cs, centres, covs))
        spreads = [b.spread_px(cam.fx, run.depth_m) for b in beams]
        run.path.append((si, np.stack([b.best_pose for b in beams]), np.array([b.best_score for b in beams]),
                         np.array(spreads)))
        if st.stop_spread_px > 0 and step + 1 >= st.min_steps and max(spreads) < st.stop_spread_px:
            break
    return pruned, n_steps, spreads


def lowest_beams(beams: list[ESBeam], n: int) -> list[int]:
    """Indices (ascending) of the ``n`` beams with the lowest best scores (ties: the earlier)."""
    return sorted(int(i) for i in np.argsort([b.best_score for b in beams], kind="stable")[:n])


def distinct_poses(poses: np.ndarray, scores: np.ndarray, within_px: float, focal_px: float,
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


def restart_lost_beams(beams: list[ESBeam], last_scores: np.ndarray) -> list[int]:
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
