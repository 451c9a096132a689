"""The verdict on a refinement: winner, covariance, converged, reason and quality.

A pure function (:func:`judge`) over plain, serialisable numbers (:class:`JudgeInputs`, kept in
``diagnostics["judge_inputs"]`` of every result, so that saved results can be judged again
under other settings), and what it is built from: the score tolerance, the result's covariance
(:func:`result_covariance`), the start uncertainty's region (:func:`prior_d2`,
:func:`inside_gate`) and the poses the probes about the winner score (:func:`minimum_probes`,
:func:`covariance_probes`, :func:`ridge_probes`; scored by ``probes``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .geometry import apply_residuals, pose_residuals, validate_covariance
from .presets import RefinerConf
from .results import RefineError
from .uncertainty import image_noise_covariance

__all__ = ["CHI2_6DOF_99", "JudgeInputs", "judge", "score_tolerance", "within_join", "result_covariance",
           "prior_d2", "inside_gate", "minimum_probes", "covariance_probes", "ridge_probes"]

# 99 % quantile of the chi-square distribution with 6 degrees of freedom.
CHI2_6DOF_99 = 16.811893829770927


def prior_d2(poses: np.ndarray, T0: np.ndarray, cov_inv: np.ndarray) -> np.ndarray:
    """(N,) Mahalanobis distances squared of the poses' residuals about ``T0`` under the start
    uncertainty (inverse ``cov_inv``)."""
    r = pose_residuals(poses, T0)
    return np.einsum("ni,ij,nj->n", r, cov_inv, r)


def inside_gate(poses: np.ndarray, T0: np.ndarray, cov_inv: np.ndarray, chi2: float) -> np.ndarray:
    """(N,) bool: the poses within ``chi2`` of the start (:func:`prior_d2`; 0: no gate)."""
    if chi2 <= 0:
        return np.ones(len(poses), dtype=bool)
    return prior_d2(poses, T0, cov_inv) <= chi2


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
        if d2 <= CHI2_6DOF_99 or (joined is not None and joined[k]):
            spread += np.outer(r, r)
    if terms is not None:
        terms["image"], terms["beams"] = cov, spread / (len(others) + 1)
    return cov + spread / (len(others) + 1), d2s


@dataclass
class JudgeInputs:
    """Everything the verdict on a refinement reads (:func:`judge`), as plain numbers. The
    result keeps them in ``diagnostics["judge_inputs"]``, so that saved results can be judged
    again under other settings of the covariance and of ``converged`` without searching again
    (as the covariance was calibrated on real data; docs/DECISIONS.md)."""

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


def within_join(conf: RefinerConf, r: np.ndarray) -> bool:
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
    cov, agree = _other_beams(conf, inp, scores, w, best, tol, diag, reasons)
    _probe_reasons(conf, inp, diag, reasons)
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


def _other_beams(conf: RefinerConf, inp: JudgeInputs, scores: np.ndarray, w: int, best: np.ndarray, tol: float,
                 diag: dict[str, Any], reasons: list[str]) -> tuple[np.ndarray, int]:
    """:func:`judge`'s reading of the beams other than the winner ``w``: the result's covariance
    (6, 6, not yet symmetrised) and how many beams agree (the winner included); adds
    ``cov_terms`` and ``beams`` to ``diag`` and the ambiguities and ``min_agree`` to ``reasons``."""
    best_score = float(scores[w])
    # The other beams: one that ended inside the winner's ellipsoid agrees (and its offset is
    # evidence of the spread); one that ended outside it with a score within the tolerance is
    # a minimum as good as the winner's elsewhere, and the result is ambiguous, unless no
    # probe on the straight path between the two scores worse than the worse end: then both
    # lie in one valley of the score, the pose is loose along it, and the beam joins the
    # spread (the covariance reaches along the valley). Any rise counts as a ridge: on TUM
    # from 1 m a wrong landing's as-good neighbour lay behind a rise of 0.0046 (1/5 of the
    # score tolerance, 2 % of the score), and "ambiguous" was what kept it from being published.
    # Only such beams are probed (probes.ridge_rises): one inside the ellipsoid, or worse than the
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
    # landing (docs/DECISIONS.md).
    res = [pose_residuals(inp.poses[i], best) for i in rest]
    near = [bool(within_join(conf, r) and scores[i] - best_score <= tol) for i, r in zip(rest, res)]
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
                       "one_valley": in_valley and d2 > CHI2_6DOF_99,
                       "joined_near": close and not in_valley and d2 > CHI2_6DOF_99})
        if d2 <= CHI2_6DOF_99 or joins:
            agree += 1
        elif ds <= tol:
            reasons.append(f"beam {i} found a minimum as good {np.linalg.norm(r[:3]):.3f} m / "
                           f"{np.rad2deg(np.linalg.norm(r[3:])):.2f} deg away (score +{ds:.4f} <= {tol:.4f})")
    diag["beams"] = others
    if agree < conf.min_agree:
        reasons.append(f"only {agree} of {len(scores)} beams ended at the result (min_agree {conf.min_agree})")
    return cov, agree


def _probe_reasons(conf: RefinerConf, inp: JudgeInputs, diag: dict[str, Any], reasons: list[str]) -> None:
    """:func:`judge`'s reading of the probes about a Gauss-Newton result (``minimum_rise``,
    ``cov_probe_rise``): adds them to ``diag`` and what they refute to ``reasons``."""
    # A Gauss-Newton result whose neighbourhood scores lower somewhere is no minimum: from far
    # outside its basin the solver stalls on a flat stretch of the score (tiny steps, its starts
    # "agreeing"), and only the score around it tells (docs/DECISIONS.md).
    if conf.minimum_probe_px > 0 and inp.minimum_rise is not None:
        diag["minimum_rise"] = inp.minimum_rise
        if not inp.minimum_rise > 0:
            reasons.append(f"not a minimum: a pose {conf.minimum_probe_px:g} px of image motion away scores "
                           f"{-inp.minimum_rise:.4f} lower than the result")
    # The covariance is a promise that the truth lies about the result: a pose at one of its sigma
    # points that scores lower says the result is not the lowest pose of its own ellipsoid. On TUM
    # from 1 m / 30 deg the converged wrong landings (9-130 cm off) had such a pose at 1 std; the
    # right landings almost never did (docs/DECISIONS.md).
    if conf.cov_probe_sigma > 0 and inp.cov_probe_rise is not None:
        diag["cov_probe_rise"] = inp.cov_probe_rise
        if not inp.cov_probe_rise > 0:
            reasons.append(f"not the lowest pose of its covariance: a pose {conf.cov_probe_sigma:g} std away along "
                           f"its principal axes scores {-inp.cov_probe_rise:.4f} lower than the result")


def minimum_probes(conf: RefinerConf, inputs: JudgeInputs) -> tuple[np.ndarray, list[np.ndarray]]:
    """The winner of ``inputs`` (4, 4) and 12 poses about it (each pose axis, both ways, scaled to
    move the image by ``conf.minimum_probe_px`` at ``inputs.focal_px`` by the image-motion
    information ``inputs.info``; an axis that moves no pixel is left out)."""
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
    return best, probes


def covariance_probes(conf: RefinerConf, inputs: JudgeInputs) -> tuple[np.ndarray, list[np.ndarray]]:
    """The winner of ``inputs`` (4, 4) and the 12 sigma points of the result's covariance (as
    :func:`judge` reports it from ``inputs``): ``conf.cov_probe_sigma`` standard deviations along
    each of its principal axes, both ways, about the winner."""
    best = np.asarray(inputs.poses[int(np.argmin(inputs.scores))], dtype=float)
    ev, V = np.linalg.eigh(judge(conf, inputs)["cov"])
    probes = [apply_residuals(best, sign * conf.cov_probe_sigma * np.sqrt(max(ev[i], 0.0)) * V[:, i])
              for i in range(6) for sign in (1.0, -1.0)]
    return best, probes


def ridge_probes(conf: RefinerConf, poses: np.ndarray, scores: np.ndarray, w: int, tol: float, info: np.ndarray,
                 scale: np.ndarray, focal_px: float, depth_m: float) -> tuple[list[int], np.ndarray]:
    """The beams to probe for a ridge and the probes: of the beams' best ``poses`` (B, 4, 4) and
    ``scores``, those whose score is within ``tol`` of the winner ``w``'s and that ended outside
    the winner's 99 % ellipsoid (the one :func:`judge` reads: :func:`result_covariance` of ``info``,
    ``scale``, ``focal_px`` and ``depth_m``), and per such beam ``conf.ridge_probes`` poses evenly
    spaced on the straight path (pose residuals) between the winner and it: (indices,
    (len(indices) * ridge_probes, 4, 4)). No beams (and no probes) when ``ridge_probes`` is 0."""
    n = int(conf.ridge_probes)
    win, win_score = poses[w], float(scores[w])
    near = [i for i in range(len(poses)) if i != w and scores[i] - win_score <= tol]
    if n <= 0 or not near:
        return [], np.zeros((0, 4, 4))
    _, d2s = result_covariance(conf, np.asarray(info, dtype=float), np.asarray(scale, dtype=float),
                               float(focal_px), float(depth_m), win, [poses[i] for i in near])
    near = [i for i, d2 in zip(near, d2s) if d2 > CHI2_6DOF_99]
    if not near:
        return [], np.zeros((0, 4, 4))
    ts = np.arange(1, n + 1) / (n + 1)
    probes = np.concatenate([apply_residuals(win, ts[:, None] * pose_residuals(poses[i], win)[None])
                             for i in near])
    return near, probes
