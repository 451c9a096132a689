"""Feature-metric Gauss-Newton alignment: one render per iteration (``optimizer: align``).

The beams of adaptive search (``search.ESBeam``) spend hundreds of candidates on a query,
because they only compare scores. Near the truth the pose can be solved for instead: render
once at the current pose, with depth; linearise the render's features about it, each feature
cell moving with its pixel's motion per pose offset (``uncertainty.pixel_jacobians``, from the
render's depth) times the features' image gradient; and take a damped Gauss-Newton step on
the robust (Cauchy) feature residual to the query, with the start uncertainty as a weak prior.
A step that raises the score is taken back and the damping grows (Levenberg-Marquardt). Each
stage runs one level (plus its ``extra_levels``) at its resolution, deep to shallow, for at most
``steps`` steps; a start stops early (after ``min_steps`` renders) once the next step it would take,
accepted or damped after a rejection, moves the image less than ``stop_spread_px``.

Several starts run side by side, rendered in one batch per step: the start itself and starts
that move the first stage's image by its ``start_spread_px``. A minimum that draws them
together is a basin; where they stall apart (a start outside the features' basin: on a flat
stretch of the score, Gauss-Newton barely moves), they disagree, and the judge
(``verdict.judge``, ``min_agree``) reports it. Each start is a beam there; its "spread" is the
undamped step still left at its result. The basin is that of the features: starts within a
few centimetres and degrees (odometry, a tracked pose). Wider starts belong to the beams.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from .geometry import Camera, apply_residuals, pose_residuals
from .presets import RefinerConf, StageConf
from .results import RefineError
from .scorer import Scorer
from .uncertainty import pixel_jacobians

__all__ = ["AlignResult", "StartResult", "align", "align_stages", "starts_about", "lowest_per_beam", "scores_alike"]

_MIN_CELLS = 12  # fewer cells with surface than this constrain no step


def _cells(depth: np.ndarray, mask: np.ndarray, stride: int, shape: tuple[int, int], cam: Camera):
    """Pixel centres (u, v), depth z and a validity mask of the (h, w) feature cells of a
    render: cells whose centre shows surface, the border cells excluded (no central gradient)."""
    h, w = shape
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    u = np.clip(jj * stride + (stride - 1) / 2.0, 0, cam.width - 1)
    v = np.clip(ii * stride + (stride - 1) / 2.0, 0, cam.height - 1)
    ui, vi = np.rint(u).astype(int), np.rint(v).astype(int)
    z = np.asarray(depth, dtype=float)[vi, ui]
    ok = np.asarray(mask, dtype=bool)[vi, ui] & (z > 0)
    ok[0, :] = ok[-1, :] = ok[:, 0] = ok[:, -1] = False
    return u, v, z, ok


def _normal_equations(feats: dict, query: dict, depth: np.ndarray, mask: np.ndarray, T: np.ndarray, cam: Camera,
                      strides: dict[str, int]) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, int]:
    """Gauss-Newton system of the feature residual at render pose ``T``: (H (6, 6), g (6,),
    residual scale (weighted mean squared residual per cell), M (6, 6) image-motion
    information over the cells, cells used). The render's features at T + d are
    F(u - J d) ~ F(u) - grad F(u) J d, so the step d solves H d = g."""
    H, g = np.zeros((6, 6)), np.zeros(6)
    M = np.zeros((6, 6))
    wr2, n_all, total = 0.0, 0, 0
    for lv, Fq in query.items():
        Fr = feats[lv][0].float().cpu().numpy()
        s = strides[lv]
        u, v, z, ok = _cells(depth, mask, s, Fr.shape[1:], cam)
        total += ok.size
        iv, iu = np.nonzero(ok)
        if len(iv) < _MIN_CELLS:
            continue
        J = pixel_jacobians(T, u[iv, iu], v[iv, iu], z[iv, iu], cam.K)  # (n, 2, 6) px per residual
        gx = (Fr[:, iv, iu + 1] - Fr[:, iv, iu - 1]) / (2.0 * s)  # (C, n) per px
        gy = (Fr[:, iv + 1, iu] - Fr[:, iv - 1, iu]) / (2.0 * s)
        e = Fr[:, iv, iu] - Fq[:, iv, iu]  # (C, n)
        r2 = np.einsum("cn,cn->n", e, e)
        w = 1.0 / (1.0 + r2 / (np.median(r2) + 1e-12))  # Cauchy, scale: the median residual
        # A cell's rows G = g_x J_u + g_y J_v (C, 6) enter only through its 2x2 structure tensor
        # S = [g_x g_y]^T [g_x g_y] and [g_x.e, g_y.e]: H = sum w J^T S J, g = sum w J^T (g.e).
        S = np.empty((len(iv), 2, 2))
        S[:, 0, 0] = np.einsum("cn,cn->n", gx, gx)
        S[:, 0, 1] = S[:, 1, 0] = np.einsum("cn,cn->n", gx, gy)
        S[:, 1, 1] = np.einsum("cn,cn->n", gy, gy)
        b = np.stack([np.einsum("cn,cn->n", gx, e), np.einsum("cn,cn->n", gy, e)], axis=1)  # (n, 2)
        Jw = J * w[:, None, None]
        H += np.einsum("nki,nkl,nlj->ij", Jw, S, J, optimize=True)
        g += np.einsum("nki,nk->i", Jw, b)
        M += np.einsum("nki,nkj->ij", J, J)
        wr2 += float(np.sum(w * r2))
        n_all += len(iv)
    scale = wr2 / n_all if n_all else 0.0
    return H, g, scale, M / max(total, 1), n_all


@dataclass
class StartResult:
    """One start's result at the last stage: its best pose (4, 4), score, the undamped step still
    left there (px of image motion: about 0 at a minimum), and the render's depth (H, W) m and
    mask (H, W) at that pose."""

    pose: np.ndarray
    score: float
    left_px: float
    depth: np.ndarray
    mask: np.ndarray


@dataclass
class AlignResult:
    """What :func:`align` returns: per start (in ``kept`` order) its best pose ``poses`` (B, 4, 4),
    ``scores`` (B,), ``left_px`` (B,) and the render's ``depth`` and ``mask`` there (B of (H, W)),
    all at the last stage; ``initial_score``: the initial pose's score there (nan: not scored);
    ``stages``: each stage's diagnostics; ``history``: per step the lowest score; ``steps``: steps
    run; ``kept``: the indices of the starts these are of (a start with no finite score at a
    stage is dropped)."""

    poses: np.ndarray
    scores: np.ndarray
    left_px: np.ndarray
    depth: list[np.ndarray]
    mask: list[np.ndarray]
    initial_score: float
    stages: list[dict[str, Any]]
    history: list[float]
    steps: int
    kept: list[int]

    def start(self, k: int) -> StartResult:
        """Start ``k``'s result."""
        return StartResult(self.poses[k], self.scores[k], self.left_px[k], self.depth[k], self.mask[k])


@dataclass
class _Candidate:
    """A rendered pose of a start: its score, pose (4, 4), features (level -> (1, C, h, w)), the
    render's depth and mask; ``system``: its linearisation, once made (:func:`_step`)."""

    score: float
    pose: np.ndarray
    feats: dict
    depth: np.ndarray
    mask: np.ndarray
    system: tuple | None = None


@dataclass
class _Problem:
    """What every stage of one :func:`align` shares."""

    scorer: Scorer
    camera: Camera
    T0: np.ndarray
    prior_info: np.ndarray          # (6, 6) inverse start covariance
    strides: dict[str, int]         # feature stride per level (px)
    handed: bool                    # the first stage starts from poses handed over, not from T0
    score_prior: bool               # the last stage's first batch scores T0 (when not the first stage)


def _step(best: _Candidate, query: dict, cam: Camera, strides: dict[str, int], T0: np.ndarray,
          prior_info: np.ndarray, lam: float) -> tuple[np.ndarray, float] | None:
    """The damped Gauss-Newton step from ``best`` (its features, depth and mask) and the image
    motion (px, rms over the cells) it makes; None when too few cells constrain it."""
    if best.system is None:  # the linearisation at best and its offset from the prior: reused by its
        # damped retries and its step left
        best.system = (*_normal_equations(best.feats, query, best.depth, best.mask, best.pose, cam, strides),
                       pose_residuals(best.pose, T0))
    H, g, sc, M, n, rp = best.system
    if n < _MIN_CELLS:
        return None
    Hp = prior_info * max(sc, 1e-12)  # the prior weighs as much as one cell's residual
    try:
        d = np.linalg.solve(H + Hp + lam * np.diag(np.diag(H)), g - Hp @ rp)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(d)):
        return None
    return d, float(np.sqrt(max(d @ M @ d, 0.0)))


def _view(scores: np.ndarray, feats: dict, out: Any, j: int, pose: np.ndarray) -> _Candidate:
    """View ``j`` of a rendered batch as a start's candidate: its score, pose, features, depth, mask."""
    return _Candidate(float(scores[j]), pose, {lv: f[j:j + 1] for lv, f in feats.items()}, out.depth[j], out.mask[j])


def starts_about(scorer: Scorer, T0: np.ndarray, start_cov: np.ndarray, n: int, spread_px: float, cam: Camera,
                 rng: np.random.Generator) -> list[np.ndarray]:
    """``T0`` and ``n - 1`` starts about it: directions drawn from the start uncertainty, each
    scaled to move the image by ``spread_px`` (rms, at ``cam``; 0: left at one standard deviation)."""
    starts = [T0]
    if n <= 1:
        return starts
    L = np.linalg.cholesky(0.5 * (start_cov + start_cov.T))
    M = scorer.image_info(T0[None], cam)[0][0] if spread_px > 0 else None
    for _ in range(n - 1):
        r = L @ rng.standard_normal(6)
        if M is not None:
            px = float(np.sqrt(max(r @ M @ r, 0.0)))
            if px > 0:
                r *= spread_px / px
        starts.append(apply_residuals(T0, r))
    return starts


def align(scorer: Scorer, camera: Camera, T0: np.ndarray, conf: RefinerConf,
          start_cov: np.ndarray, rng: np.random.Generator, starts: list[np.ndarray] | None = None,
          stages: tuple | None = None, score_prior: bool = True) -> AlignResult:
    """Align ``T0`` (4, 4) to the scorer's query over ``conf.stages`` from ``conf.total_beams``
    starts (``T0`` and starts that move the first stage's image by its ``start_spread_px``),
    rendered together in one batch per step; ``start_cov`` (6, 6): the start uncertainty (the
    prior). Each start is a beam of the judge: where they meet, the minimum attracts them.
    ``starts`` and ``stages``, when given, replace those (the beams' last stages,
    ``align_stages``: their best poses); the last stage's first batch then scores T0 too, unless
    not ``score_prior``. Checks ``scorer.cancel`` before each stage and each later step."""
    T0 = np.asarray(T0, dtype=float)
    stages_in = tuple(conf.stages if stages is None else stages)
    prob = _Problem(scorer, camera, T0, np.linalg.inv(0.5 * (start_cov + start_cov.T)),
                    {lv: scorer.extractor.stride(lv) for st in stages_in for lv in st.levels},
                    starts is not None, score_prior)
    st0 = stages_in[0]
    if starts is None:
        poses = starts_about(scorer, T0, start_cov, conf.total_beams, float(st0.start_spread_px),
                             camera.with_short_side(st0.short_side_px), rng)
    else:
        poses = [np.asarray(p, dtype=float) for p in starts]
    kept = list(range(len(poses)))  # the starts (their indices) that still run
    diags: list[dict[str, Any]] = []
    history: list[float] = []
    steps_run = 0
    bests: list[_Candidate] = []
    lefts: list[float] = []
    initial = float("nan")  # T0's score at the last stage
    for si, st in enumerate(stages_in):
        scorer.check_cancel()
        t_stage = time.perf_counter()
        last = si == len(stages_in) - 1
        found, accepted, steps, stage_initial, query_np = _solve_stage(prob, si, st, last, poses, history)
        if last:
            initial = stage_initial
        steps_run += steps
        accepted = [a for a, b in zip(accepted, found) if b is not None]
        kept = [k for k, b in zip(kept, found) if b is not None]
        bests = [b for b in found if b is not None]  # a start with no finite score is dropped
        if not bests:
            raise RefineError(f"align: no finite score at stage {si} ({st.level} at {st.short_side_px} px) "
                              f"from any of its {len(poses)} starts")
        poses = [b.pose for b in bests]
        cam = camera.with_short_side(st.short_side_px)
        lefts = []
        for b in bests:
            left = _step(b, query_np, cam, prob.strides, T0, prob.prior_info, 0.0)
            lefts.append(float("inf") if left is None else left[1])
        diags.append({"level": st.level, "short_side_px": st.short_side_px, "steps": steps,
                      "accepted": accepted, "left_px": [round(v, 4) if np.isfinite(v) else None for v in lefts],
                      "best_scores": [round(b.score, 5) for b in bests],
                      "seconds": round(time.perf_counter() - t_stage, 3)})
    return AlignResult(poses=np.stack(poses), scores=np.array([b.score for b in bests]), left_px=np.array(lefts),
                       initial_score=initial, depth=[b.depth for b in bests], mask=[b.mask for b in bests],
                       stages=diags, history=history, steps=steps_run, kept=kept)


def _solve_stage(prob: _Problem, si: int, st: StageConf, last: bool, poses: list[np.ndarray],
                 history: list[float]) -> tuple[list[_Candidate | None], list[int], int, float, dict]:
    """Stage ``si`` (``last``: the last one) from ``poses``: damped Gauss-Newton steps of every
    start, rendered in one batch per step, for at most ``st.steps`` steps. Appends each step's
    lowest score to ``history``. Returns per start its best candidate (None: no finite score),
    its accepted steps, the steps run, T0's score (nan: not scored) and the query's features."""
    scorer, T0 = prob.scorer, prob.T0
    B = len(poses)
    cam = prob.camera.with_short_side(st.short_side_px)
    query = scorer.query(cam, st.levels)
    query_np = {lv: f.float().cpu().numpy() for lv, f in query.items()}
    lam = [1e-3] * B
    bests: list[_Candidate | None] = [None] * B
    pending = list(poses)
    active = list(range(B))
    accepted = [0] * B
    steps = 0
    initial = float("nan")
    while active and steps < st.steps:
        if steps:
            scorer.check_cancel()
        # The last stage's first render also scores the prior T0 (after the first stage, which
        # starts there): the initial score of the result, and start 0 resumes from T0 where it
        # scores better than the pose handed over (the deeper levels can pull a start off a
        # pose that the last level prefers, e.g. one that already was right).
        with_T0 = last and (si > 0 or prob.handed) and prob.score_prior and steps == 0
        batch = [pending[k] for k in active] + ([T0] if with_T0 else [])
        scores, feats, out = scorer.render_scored(np.stack(batch), cam, query, st.map_triangles_per_px)
        if last and steps == 0 and (with_T0 or not prob.handed):
            initial = float(scores[-1] if with_T0 else scores[0])  # stage 0 renders T0 first (starts_about)
        steps += 1
        still = []
        for j, k in enumerate(active):
            cand = _view(scores, feats, out, j, pending[k])
            if with_T0 and k == active[0] and np.isfinite(initial) and not initial >= cand.score:
                cand = _view(scores, feats, out, len(batch) - 1, T0)
            score = cand.score
            if not np.isfinite(score):
                continue
            b = bests[k]
            if b is None or score <= b.score:
                bests[k] = b = cand
                lam[k] = max(lam[k] / 10.0, 1e-6)
                accepted[k] += 1
            else:
                lam[k] *= 10.0  # the step raised the score: take it back, damp more
            if lam[k] > 1e3:
                continue
            with scorer.timed("score"):
                step = _step(b, query_np, cam, prob.strides, T0, prob.prior_info, lam[k])
            if step is None or (step[1] < st.stop_spread_px and steps >= st.min_steps):
                continue  # settled: its next step would move the image less than stop_spread_px
            pending[k] = apply_residuals(b.pose, step[0])
            still.append(k)
        active = still
        if any(b is not None for b in bests):
            history.append(min(b.score for b in bests if b is not None))
    return bests, accepted, steps, initial, query_np


def align_stages(scorer: Scorer, camera: Camera, T0: np.ndarray, conf: RefinerConf, first: int,
                 poses: list[np.ndarray], start_cov: np.ndarray, rng: np.random.Generator) -> AlignResult:
    """``align_stages``: stages ``first`` to the last solved by Gauss-Newton (:func:`align`, one
    stage at a time) from ``poses`` (each beam's best pose, one start per beam); a stage with
    ``restart_starts`` searches each beam's result again from starts about it (a wider basin
    than the last level's), and each beam keeps its lowest result (:func:`lowest_per_beam`).
    Returns one result per beam; its ``stages``, ``history`` and ``steps`` are those of these
    stages (each stage marked ``optimizer: align``)."""
    last = len(conf.stages) - 1
    owner = list(range(len(poses)))  # the beam each start belongs to
    before: dict[int, StartResult] | None = None  # a restart's beams before it: beam -> its result
    stages: list[dict[str, Any]] = []
    history: list[float] = []
    steps = 0
    out: AlignResult | None = None
    for si in range(first, last + 1):
        scorer.check_cancel()
        st = conf.stages[si]
        restart = None
        if st.restart_starts:
            # A restart: each beam's result is searched again from starts about it, down the
            # levels from this one (a wider basin than the last level's). It keeps its result
            # before the restart where none of its starts ends lower.
            if si > first and scores_alike(conf.stages[si - 1], conf.stages[last]):
                before = {owner[k]: out.start(k) for k in range(len(poses))}
            poses, owner = _restart_starts(scorer, camera, st, poses, owner, start_cov, rng)
            restart = {"starts": len(poses), "of_beams": len(set(owner))}
        out = align(scorer, camera, T0, conf, start_cov, rng, starts=poses, stages=(st,), score_prior=si == last)
        owner = [owner[k] for k in out.kept]
        poses = list(out.poses)
        stages.append(dict(out.stages[0], optimizer="align", **({"restart": restart} if restart else {})))
        history += out.history
        steps += out.steps
    if len(set(owner)) < len(owner) or before:
        out, kept_before = lowest_per_beam(out, owner, before)
        stages[-1]["beams_kept_before_restart"] = kept_before
    return replace(out, stages=stages, history=history, steps=steps)


def _restart_starts(scorer: Scorer, camera: Camera, st: StageConf, poses: list[np.ndarray], owner: list[int],
                    start_cov: np.ndarray, rng: np.random.Generator) -> tuple[list[np.ndarray], list[int]]:
    """Each pose and ``st.restart_starts`` starts about it (:func:`starts_about` at ``st``'s
    camera), with the beam (``owner``) each belongs to."""
    cam = camera.with_short_side(st.short_side_px)
    grown: list[np.ndarray] = []
    grown_owner: list[int] = []
    for b, p in zip(owner, poses):
        more = starts_about(scorer, p, start_cov, st.restart_starts + 1, float(st.start_spread_px), cam, rng)
        grown += more
        grown_owner += [b] * len(more)
    return grown, grown_owner


def scores_alike(a: StageConf, b: StageConf) -> bool:
    """Whether stages ``a`` and ``b`` score a pose alike (levels, resolution, detail budget)."""
    return (a.levels, a.short_side_px, a.map_triangles_per_px) == (b.levels, b.short_side_px, b.map_triangles_per_px)


def lowest_per_beam(out: AlignResult, owner: list[int], before: dict[int, StartResult] | None,
                    ) -> tuple[AlignResult, list[int]]:
    """``align``'s result over restarted starts (``owner``: each start's beam) reduced to one
    result per beam, in beam order: the lowest score among its starts and its result before
    the restart (``before``, scored as the last stage scores). Also: the beams that kept that."""
    cands: dict[int, list[StartResult]] = {}
    for k, b in enumerate(owner):
        cands.setdefault(b, []).append(out.start(k))
    kept_before = []
    for b, r in (before or {}).items():
        cands.setdefault(b, [])
        if not cands[b] or r.score < min(c.score for c in cands[b]):
            kept_before.append(b)
        cands[b].append(r)
    best = [min(cands[b], key=lambda c: c.score) for b in sorted(cands)]
    reduced = replace(out, poses=np.stack([c.pose for c in best]), scores=np.stack([c.score for c in best]),
                      left_px=np.stack([c.left_px for c in best]), depth=[c.depth for c in best],
                      mask=[c.mask for c in best])
    return reduced, sorted(kept_before)
