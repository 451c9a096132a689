"""What a refinement returns or raises: ``RefineResult``, ``RefineError``, ``RefineCancelled``.

Kept apart from the optimizers so that the scorer, the optimizers and the verdict all raise and
return the same types without importing one another (``refiner`` re-exports them).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["RefineError", "RefineCancelled", "RefineResult"]


class RefineError(ValueError):
    """Bad input to a refinement (image, intrinsics, initial pose or prior covariance)."""


class RefineCancelled(RuntimeError):
    """The refinement was stopped through ``Refiner.cancel`` (its owner is stopping): no result."""


@dataclass
class RefineResult:
    """Outcome of one refinement. Poses are world_from_cam (4, 4), OpenCV axes, metres.

    covariance: (6, 6) row-major over (x, y, z, rot_x, rot_y, rot_z) about the world axes,
    m^2 and rad^2, symmetric positive definite. score: eq. 2 at the last stage's level
    (lower is better); initial_score: the initial pose's score at that same level.
    converged: the search settled, the landscape around the winner curves up in every
    direction, and no other beam found a comparable minimum elsewhere; ``reason`` says which
    test failed. quality: in [0, 1], the share of beams whose result agrees with the winner's.
    steps: steps run (early stops included). timings: seconds per part of the pipeline.
    diagnostics: per-stage steps and spreads, the landscape fit, the beams' results.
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
    quality: float = 0.0
    diagnostics: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        from .queries import pose_to_json

        return {
            "refined": pose_to_json(self.world_from_cam),
            "covariance": [float(v) for v in self.covariance.reshape(-1)],
            "score": float(self.score),
            "initial_score": float(self.initial_score),
            "converged": bool(self.converged),
            "reason": self.reason,
            "quality": float(self.quality),
            "steps": int(self.steps),
            "candidates": int(self.n_candidates),
            "seconds": float(self.timings["total"]),
            "timings": {k: float(v) for k, v in self.timings.items()},
            "diagnostics": self.diagnostics,
        }
