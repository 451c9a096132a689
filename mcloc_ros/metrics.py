"""Localization metrics: median errors, recall at thresholds, covariance calibration, TUM files."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .geometry import pose_errors, pose_from_pq, pose_residuals, pose_to_pq

__all__ = [
    "THRESHOLDS",
    "recall",
    "summarize_errors",
    "calibration_fraction",
    "mahalanobis_sq",
    "read_tum",
    "write_tum",
    "CHI2_6DOF_95",
]

# Recall thresholds (metres, degrees) used by the paper (Aachen / Cambridge protocols).
THRESHOLDS: tuple[tuple[float, float], ...] = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))
# 95 % quantile of the chi-square distribution with 6 degrees of freedom.
CHI2_6DOF_95 = 12.591587243743977


def recall(trans_m: np.ndarray, rot_deg: np.ndarray, thresholds=THRESHOLDS) -> list[float]:
    """Fraction of queries with both errors within each (metres, degrees) threshold."""
    t, r = np.asarray(trans_m, dtype=float), np.asarray(rot_deg, dtype=float)
    if t.size == 0:
        return [float("nan") for _ in thresholds]
    return [float(np.mean((t <= tm) & (r <= rd))) for tm, rd in thresholds]


def summarize_errors(world_from_cam_est: np.ndarray, world_from_cam_gt: np.ndarray, thresholds=THRESHOLDS) -> dict:
    """Median translation (m) and rotation (deg) errors and recalls for (N, 4, 4) poses."""
    t, r = pose_errors(world_from_cam_est, world_from_cam_gt)
    rec = recall(t, r, thresholds)
    return {
        "n": int(t.size),
        "median_trans_m": float(np.median(t)) if t.size else float("nan"),
        "median_rot_deg": float(np.median(r)) if r.size else float("nan"),
        "recall": {f"{tm:g}m_{rd:g}deg": v for (tm, rd), v in zip(thresholds, rec)},
        "trans_m": t.tolist(),
        "rot_deg": r.tolist(),
    }


def mahalanobis_sq(world_from_cam_est: np.ndarray, world_from_cam_gt: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distance of the true pose from the estimate under its 6x6
    covariance (x, y, z, rot_x, rot_y, rot_z about the fixed world axes): (N,)."""
    res = pose_residuals(world_from_cam_gt, world_from_cam_est)  # (N, 6)
    cov = np.asarray(covariance, dtype=float).reshape(-1, 6, 6)
    sol = np.linalg.solve(cov, res[..., None])[..., 0]
    return np.einsum("ni,ni->n", res, sol)


def calibration_fraction(world_from_cam_est, world_from_cam_gt, covariance) -> float:
    """Fraction of poses whose error lies inside the 95 % ellipsoid of their covariance;
    0.95 for a calibrated covariance, lower when it is over-confident."""
    d2 = mahalanobis_sq(world_from_cam_est, world_from_cam_gt, covariance)
    return float(np.mean(d2 <= CHI2_6DOF_95)) if d2.size else float("nan")


def write_tum(path: str | Path, stamps: np.ndarray, world_from_cam: np.ndarray) -> None:
    """TUM trajectory: 'stamp tx ty tz qx qy qz qw' per line (seconds, metres)."""
    p, q = pose_to_pq(np.asarray(world_from_cam, dtype=float).reshape(-1, 4, 4))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for s, pi, qi in zip(np.asarray(stamps, dtype=float), p, q):
            f.write(f"{s:.9f} " + " ".join(f"{v:.9f}" for v in (*pi, *qi)) + "\n")


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory -> ((N,) stamps in seconds, (N, 4, 4) poses)."""
    path = Path(path)
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        vals = line.split()
        if len(vals) != 8:
            raise ValueError(f"{path}:{i}: expected 8 values 'stamp tx ty tz qx qy qz qw', got {len(vals)}")
        try:
            rows.append([float(v) for v in vals])
        except ValueError as err:
            raise ValueError(f"{path}:{i}: not a number in {line!r}") from err
    a = np.asarray(rows, dtype=float).reshape(-1, 8)
    return a[:, 0], pose_from_pq(a[:, 1:4], a[:, 4:8])
