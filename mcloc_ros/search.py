"""One beam of the particle filter: an elitist evolution strategy with adaptive noise.

MCLoc perturbs the elite poses of each beam with noise whose size follows a fixed schedule.
On real meshes a fixed schedule is either too wide (the search drifts into wrong minima of a
room-sized scene) or too narrow (it cannot climb back from a start farther than the noise).
Here each beam adapts the size and the shape of its own noise from the scores it sees, as
the (1+lambda)-CMA-ES of Igel, Hansen and Roth (Evolutionary Computation 15(1), 2007) does:
the beam keeps its best pose (elitism, as MCLoc), draws ``lam`` candidates around it, and
the noise grows while more than a target share of the candidates improve on it and shrinks
while fewer do (the 1/5th success rule); the successful steps teach the noise its shape
(a sideways step and a turn look alike in the image, so their noise becomes correlated).

Coordinates: a candidate is the beam's best pose moved by a 6-D residual (centre offset in
world coordinates, rotation vector about the world axes; :func:`geometry.pose_residuals`),
divided per component by ``scale`` (metres, radians) so that the search runs in units of the
start uncertainty.
"""
from __future__ import annotations

import numpy as np

from .geometry import apply_pivot_residuals, apply_residuals

__all__ = ["ESBeam"]

_N = 6
# Multiples of the last improving step tried as pattern moves.
_PATTERN = np.array([1.0, 2.0, 4.0])


class ESBeam:
    """(1+lambda) evolution strategy over poses with success-rule step size and covariance.

    pose: (4, 4) world_from_cam start. scale: (6,) units of the search coordinates (m, m, m,
    rad, rad, rad). corr: (6, 6) initial covariance in those units. sigma: step size (1: the
    start uncertainty). lam: candidates per step. sigma_max: cap of the step size.
    damping: divides the log step-size change (smaller: faster adaptation).
    pivot_depth_m: when set, a centre step turns the camera to keep looking at the point this
    far ahead (:func:`geometry.apply_pivot_residuals`), so that the search's axes follow how
    the image changes; None: plain residuals.
    """

    def __init__(self, pose: np.ndarray, scale: np.ndarray, corr: np.ndarray, sigma: float, lam: int,
                 rng: np.random.Generator, sigma_max: float = 3.0, damping: float = 1.0,
                 pivot_depth_m: float | None = None) -> None:
        self.best_pose = np.asarray(pose, dtype=float).copy()
        self.best_score = np.inf
        self.scale = np.asarray(scale, dtype=float).copy()
        self.C = 0.5 * (np.asarray(corr, dtype=float) + np.asarray(corr, dtype=float).T)
        self.sigma, self.sigma_max, self.damping, self.rng = float(sigma), float(sigma_max), float(damping), rng
        self.pivot_depth_m = pivot_depth_m
        self.c_c = 2.0 / (_N + 2)
        self.c_cov = 2.0 / (_N ** 2 + 6)
        self.p_thresh = 0.44
        self.set_population(lam)
        self.reset_paths()
        self._y: np.ndarray | None = None

    def set_population(self, lam: int) -> None:
        """Candidates per step, and the success-rule constants that follow from it."""
        if lam < 2:
            raise ValueError(f"a beam needs at least 2 candidates per step, got {lam}")
        self.lam = int(lam)
        self.p_target = 1.0 / (5.0 + np.sqrt(self.lam) / 2.0)
        self.c_p = self.p_target * self.lam / (2.0 + self.p_target * self.lam)
        self.d = self.damping * (1.0 + _N / (2.0 * self.lam))

    def reset_paths(self) -> None:
        """Forget the success history, the evolution path and the last improving step (a new
        stage: a new landscape)."""
        self.p_succ = self.p_target
        self.p_c = np.zeros(_N)
        self._last: np.ndarray | None = None  # last improving step, search coordinates x sigma

    def ask(self) -> np.ndarray:
        """(lam, 4, 4) candidate poses around the best pose: random steps ~ N(0, sigma^2 C) and,
        after an improvement, pattern moves that repeat the last improving step 1, 2 and 4
        times (Hooke and Jeeves): they follow a long valley at once where random steps of the
        valley's width would need many steps."""
        d2, B = np.linalg.eigh(self.C)
        D = np.sqrt(np.maximum(d2, 1e-20))
        z = self.rng.standard_normal((self.lam, _N))
        self._y = (z * D) @ B.T  # rows ~ N(0, C)
        if self._last is not None and self.lam >= 8:
            k = len(_PATTERN)
            self._y[-k:] = _PATTERN[:, None] * self._last[None] / self.sigma
        r = self.sigma * self._y * self.scale
        if self.pivot_depth_m:
            return apply_pivot_residuals(self.best_pose, r, self.pivot_depth_m)
        return apply_residuals(self.best_pose, r)

    def tell(self, poses: np.ndarray, scores: np.ndarray) -> int:
        """Update from the scores (lower is better) of the last ``ask``; returns how many
        candidates improved on the best pose."""
        if self._y is None or len(scores) != self.lam:
            raise RuntimeError("tell() needs the scores of the candidates of the last ask()")
        scores = np.asarray(scores, dtype=float)
        better = scores < self.best_score
        n_succ = int(better.sum())
        self.p_succ = (1 - self.c_p) * self.p_succ + self.c_p * n_succ / self.lam
        if n_succ:
            k = int(np.argmin(scores))
            self.best_pose = np.asarray(poses[k], dtype=float).copy()
            self.best_score = float(scores[k])
            y = self._y[k]
            self._last = self.sigma * y
            cc, ccov = self.c_c, self.c_cov
            if self.p_succ < self.p_thresh:
                self.p_c = (1 - cc) * self.p_c + np.sqrt(cc * (2 - cc)) * y
                self.C = (1 - ccov) * self.C + ccov * np.outer(self.p_c, self.p_c)
            else:
                self.p_c = (1 - cc) * self.p_c
                self.C = (1 - ccov) * self.C + ccov * (np.outer(self.p_c, self.p_c) + cc * (2 - cc) * self.C)
            # The other successful steps are evidence of the landscape's shape too (rank-mu).
            ys = self._y[better]
            if len(ys) > 1:
                c_mu = min(0.5, ccov * len(ys))
                self.C = (1 - c_mu) * self.C + c_mu * (ys.T @ ys) / len(ys)
            self.C = 0.5 * (self.C + self.C.T)
        else:
            self._last = None
        step = (self.p_succ - self.p_target) / (self.d * (1 - self.p_target))
        self.sigma = min(self.sigma * float(np.exp(step)), self.sigma_max)
        self._y = None
        return n_succ

    def sampling_cov(self) -> np.ndarray:
        """(6, 6) covariance of the next candidates in residual units (m^2, rad^2)."""
        S = self.sigma * self.scale
        return self.C * np.outer(S, S)

    def shape_to_image(self, info: np.ndarray) -> None:
        """Give the noise the shape that moves the image equally in every direction: C
        proportional to the inverse of the image-motion information ``info`` (6, 6; px^2 per
        residual^2, ``uncertainty.image_motion_information``) in search units, normalised to a
        mean variance of 1 (the size stays the caller's: ``sigma``). A step forward on a deep
        view moves the image little and a turn moves it much; noise of the start uncertainty's
        shape, shrunk by the success rule until the turns succeed, is then far too small
        forward, and the beam stops on a slope. Directions the view does not constrain keep
        at most a hundred times the stiffest direction's variance (:meth:`cap_noise` bounds
        them in absolute terms)."""
        Ms = np.asarray(info, dtype=float) * np.outer(self.scale, self.scale)
        ev, V = np.linalg.eigh(0.5 * (Ms + Ms.T))
        top = float(ev.max())
        if not top > 0:
            return
        var = top / np.maximum(ev, 1e-2 * top)
        C = (V * var) @ V.T
        self.C = 0.5 * (C + C.T) / float(np.mean(var))

    def cap_noise(self, std_max: float) -> None:
        """Clip the noise's principal std at ``std_max`` search units (the start uncertainty x
        sigma_max), keeping sigma and the directions."""
        ev, V = np.linalg.eigh(self.sigma ** 2 * self.C)
        ev = np.minimum(np.maximum(ev, 0.0), std_max ** 2)
        C = (V * ev) @ V.T / self.sigma ** 2
        self.C = 0.5 * (C + C.T)

    def widen(self, factor: float) -> None:
        """Multiply the step size by ``factor`` (a restart that keeps the learnt shape)."""
        self.sigma = min(self.sigma * float(factor), self.sigma_max)

    def spread_px(self, focal_px: float, depth_m: float) -> float:
        """How far the next candidates move the image, in pixels: focal x (largest rotation
        std + largest centre std / scene depth)."""
        S = self.sampling_cov()
        rot = float(np.sqrt(max(np.linalg.eigvalsh(S[3:, 3:]).max(), 0.0)))
        pos = float(np.sqrt(max(np.linalg.eigvalsh(S[:3, :3]).max(), 0.0)))
        return float(focal_px) * (rot + pos / max(float(depth_m), 1e-3))

    def move_to(self, pose: np.ndarray, score: float) -> None:
        """Re-centre the beam on ``pose`` with that score (a new level re-scores the best)."""
        self.best_pose = np.asarray(pose, dtype=float).copy()
        self.best_score = float(score)
