"""How sure a refinement is: the score landscape around the found pose.

The last stage's candidates sample the score (paper eq. 2) around the winning pose. A
weighted quadratic fit of score against pose offset gives the landscape's curvature ``H``
(6 x 6, per m^2 / rad^2) and the fit's noise ``sigma_res`` (how rough the score is at that
scale). Poses whose predicted score lies within the noise of the minimum are about equally
likely, so the covariance of the pose is ``temperature * sigma_res * H^-1`` (a Laplace
approximation whose temperature is calibrated on real data), plus the map's own accuracy
(a floor) and, where several beams found comparable minima, their disagreement.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["QuadraticFit", "fit_quadratic", "landscape_covariance"]

_IU = np.triu_indices(6)


@dataclass
class QuadraticFit:
    """score(r) ~ c + g.r + r^T H r / 2 for residuals r (6,) about a reference pose.

    H: (6, 6) symmetric curvature, g: (6,) gradient, c: score at the reference; sigma_res:
    weighted rms residual of the fit; n: samples used; r_min: (6,) offset of the fitted
    minimum (-H^-1 g, with H made positive definite); pd: whether H was positive definite.
    """

    H: np.ndarray
    g: np.ndarray
    c: float
    sigma_res: float
    n: int
    r_min: np.ndarray
    pd: bool


def _design(u: np.ndarray) -> np.ndarray:
    quad = u[:, _IU[0]] * u[:, _IU[1]]
    # Off-diagonal terms appear twice in r^T H r / 2; diagonal ones carry the 1/2.
    quad = quad * np.where(_IU[0] == _IU[1], 0.5, 1.0)
    return np.concatenate([np.ones((len(u), 1)), u, quad], axis=1)


def fit_quadratic(residuals: np.ndarray, scores: np.ndarray, scale: np.ndarray) -> QuadraticFit | None:
    """Fit (N, 6) residuals (m, rad) and (N,) scores; ``scale`` (6,) normalises the residuals
    for conditioning. Samples are weighted down with their score rank (the quadratic model
    holds near the minimum). None with fewer than 40 samples."""
    r = np.asarray(residuals, dtype=float)
    s = np.asarray(scores, dtype=float)
    if len(r) < 40:
        return None
    scale = np.asarray(scale, dtype=float)
    u = r / scale
    rank = np.argsort(np.argsort(s, kind="stable"), kind="stable") / max(len(s) - 1, 1)
    w = np.clip(1.5 - 1.5 * rank, 0.05, 1.0)  # the worst third counts little
    X = _design(u)
    sw = np.sqrt(w)
    beta, *_ = np.linalg.lstsq(X * sw[:, None], s * sw, rcond=None)
    res = s - X @ beta
    dof = max(len(s) - X.shape[1], 1)
    sigma_res = float(np.sqrt(np.sum(w * res ** 2) / dof * len(s) / np.sum(w)))
    Hu = np.zeros((6, 6))
    Hu[_IU] = beta[7:]
    Hu = Hu + Hu.T - np.diag(np.diag(Hu))
    gu = beta[1:7]
    ev, V = np.linalg.eigh(Hu)
    pd = bool(ev.min() > 0)
    ev_pd = np.maximum(ev, max(ev.max(), 1e-9) * 1e-3)
    u_min = -(V / ev_pd) @ V.T @ gu
    inv_s = 1.0 / scale
    H = Hu * np.outer(inv_s, inv_s)
    g = gu * inv_s
    return QuadraticFit(H=H, g=g, c=float(beta[0]), sigma_res=sigma_res, n=len(s), r_min=u_min * scale, pd=pd)


def landscape_covariance(fit: QuadraticFit, temperature: float, max_cov: np.ndarray) -> np.ndarray:
    """(6, 6) covariance temperature * sigma_res * H^-1, each principal variance capped by
    ``max_cov`` (6, 6; e.g. the search's start uncertainty) where the landscape is flat or
    curves down."""
    ev, V = np.linalg.eigh(0.5 * (fit.H + fit.H.T))
    k = float(temperature) * fit.sigma_res
    # Variance along each principal direction; flat / negative directions get the cap.
    cap = np.einsum("ij,jk,ki->i", V.T, max_cov, V)
    var = np.where(ev > 0, k / np.where(ev > 0, ev, 1.0), np.inf)
    var = np.minimum(var, cap)
    cov = (V * var) @ V.T
    return 0.5 * (cov + cov.T)


def posterior_moments(residuals: np.ndarray, scores: np.ndarray, centres: np.ndarray, covs: np.ndarray,
                      temperature: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Mean (6,), covariance (6, 6) and effective sample size of p(r) ~ exp(-score(r) / T)
    from the search's own samples, by self-normalised importance sampling.

    residuals: (N, 6) samples about the winner (m, rad); scores: (N,); each sample was drawn
    from one of K Gaussians, ``centres`` (K, 6) and ``covs`` (K, 6, 6) (the beam's proposal at
    each step, in the same residual coordinates); sample i came from step i * K // N.
    The proposal density of every sample is the mixture of the K steps' Gaussians.
    """
    r = np.asarray(residuals, dtype=float)
    s = np.asarray(scores, dtype=float)
    K = len(centres)
    logq = np.empty((K, len(r)))
    for k in range(K):
        L = np.linalg.cholesky(covs[k] + 1e-18 * np.eye(6))
        z = np.linalg.solve(L, (r - centres[k]).T)
        logq[k] = -0.5 * np.sum(z * z, axis=0) - np.sum(np.log(np.diag(L)))
    m = logq.max(axis=0)
    log_mix = m + np.log(np.mean(np.exp(logq - m), axis=0))
    logw = -(s - s.min()) / float(temperature) - log_mix
    w = np.exp(logw - logw.max())
    w /= w.sum()
    mean = w @ r
    d = r - mean
    cov = (d * w[:, None]).T @ d
    ess = float(1.0 / np.sum(w ** 2))
    return mean, 0.5 * (cov + cov.T), ess
