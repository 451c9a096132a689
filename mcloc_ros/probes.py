"""The verdict's probes scored: poses about the winner rendered through the :class:`Scorer`.

The poses come from ``verdict`` (pure); here they are scored, in one batch each, at the last
stage's levels (``query``, from :meth:`Scorer.query`) and detail budget, and reduced to the
numbers :class:`verdict.JudgeInputs` carries (``minimum_rise``, ``cov_probe_rise``, ``ridges``).
"""
from __future__ import annotations

import numpy as np

from .geometry import Camera
from .presets import RefinerConf
from .scorer import Scorer
from .verdict import JudgeInputs, covariance_probes, minimum_probes, ridge_probes

__all__ = ["minimum_rise", "cov_probe_rise", "rise_above", "ridge_rises"]


def minimum_rise(scorer: Scorer, conf: RefinerConf, inputs: JudgeInputs, cam: Camera, query: dict,
                 detail: float) -> float | None:
    """The lowest score of 12 poses about the winner (:func:`verdict.minimum_probes`, at ``cam``)
    less the winner's own, rendered with it in one batch (:func:`rise_above`). None when
    ``minimum_probe_px`` is 0."""
    if not conf.minimum_probe_px > 0:
        return None
    best, probes = minimum_probes(conf, inputs)
    return rise_above(scorer, best, probes, cam, query, detail)


def cov_probe_rise(scorer: Scorer, conf: RefinerConf, inputs: JudgeInputs, cam: Camera, query: dict,
                   detail: float) -> float | None:
    """The lowest score of the 12 sigma points of the result's covariance
    (:func:`verdict.covariance_probes`) less the winner's own, scored with it in one batch
    (:func:`rise_above`). None when ``cov_probe_sigma`` is 0 or no probe shows the map."""
    if not conf.cov_probe_sigma > 0:
        return None
    best, probes = covariance_probes(conf, inputs)
    return rise_above(scorer, best, probes, cam, query, detail)


def rise_above(scorer: Scorer, best: np.ndarray, probes: list[np.ndarray], cam: Camera, query: dict,
               detail: float) -> float | None:
    """The lowest score of the ``probes`` poses less that of ``best``, all rendered in one batch:
    ``best`` is scored again beside its probes because its stored score, from another batch,
    differs in the last digits (up to 3e-6 measured), and the judge compares against 0. None
    without probes, where ``best`` has no finite score, or where no probe shows the map."""
    if not probes:
        return None
    s = scorer.score(np.stack([best] + list(probes)), cam, query, detail)
    finite = s[1:][np.isfinite(s[1:])]  # a probe that shows no map has no score to compare
    return float(np.min(finite) - s[0]) if np.isfinite(s[0]) and len(finite) else None


def ridge_rises(scorer: Scorer, conf: RefinerConf, poses: np.ndarray, scores: np.ndarray, w: int, cam: Camera,
                query: dict, detail: float, tol: float, info: np.ndarray, scale: np.ndarray,
                depth_m: float) -> np.ndarray:
    """(B,) per beam (best ``poses`` (B, 4, 4), their ``scores``) that :func:`verdict.ridge_probes`
    probes (within ``tol`` of the winner ``w``, outside its 99 % ellipsoid), the highest score of
    its probes on the straight path from the winner, above the worse of the two ends: about 0 or
    below where one valley joins them, a ridge's height where two minima are apart. nan for the
    winner and the beams not probed."""
    out = np.full(len(poses), np.nan)
    near, probes = ridge_probes(conf, poses, scores, w, tol, info, scale, cam.fx, depth_m)
    if not near:
        return out
    win_score = float(scores[w])
    s = scorer.score(probes, cam, query, detail).reshape(len(near), int(conf.ridge_probes))
    for k, i in enumerate(near):
        out[i] = float(s[k].max() - max(win_score, float(scores[i])))
    return out
