"""Localization metrics: median errors, recall at thresholds, covariance calibration, the
reported sigma of a covariance, convergence-flag statistics, TUM files.

Poses are world_from_cam (N, 4, 4); covariances (N, 6, 6) row-major over (x, y, z, rot_x,
rot_y, rot_z) about the fixed world axes, m^2 and rad^2 (the ROS pose covariance); errors in
metres and degrees. :func:`summarize_set` gives every figure ``mcloc bench`` reports for a
set of refinements, from the results' ``to_json()`` entries.
"""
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
    "CHI2_3DOF_95",
    "FINE_THRESHOLDS",
    "FAILURE_THRESHOLD",
    "mahalanobis_sq_position",
    "calibration",
    "reported_sigma",
    "flag_stats",
    "farther_than_start",
    "summarize_set",
]

# Recall thresholds (metres, degrees) used by the paper (Aachen / Cambridge protocols).
THRESHOLDS: tuple[tuple[float, float], ...] = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))
# Finer thresholds for indoor scenes (issue 7): (5 cm, 5 deg) and (10 cm, 5 deg).
FINE_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.05, 5.0), (0.10, 5.0))
# A result is a failure when its error exceeds either of these (metres, degrees).
FAILURE_THRESHOLD: tuple[float, float] = (0.10, 5.0)
# 95 % quantiles of the chi-square distribution with 6 and 3 degrees of freedom.
CHI2_6DOF_95 = 12.591587243743977
CHI2_3DOF_95 = 7.814727903251178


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


def mahalanobis_sq_position(world_from_cam_est: np.ndarray, world_from_cam_gt: np.ndarray,
                            covariance: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distance of the true camera centre from the estimated one under
    the position block (3, 3) of each 6x6 covariance: (N,)."""
    res = pose_residuals(world_from_cam_gt, world_from_cam_est)[..., :3].reshape(-1, 3)
    cov = np.asarray(covariance, dtype=float).reshape(-1, 6, 6)[:, :3, :3]
    sol = np.linalg.solve(cov, res[..., None])[..., 0]
    return np.einsum("ni,ni->n", res, sol)


def calibration(world_from_cam_est, world_from_cam_gt, covariance) -> dict:
    """Shares of poses whose error lies inside the 95 % ellipsoid of their covariance: full
    pose (chi-square, 6 dof) and position only (3 dof). 0.95 when calibrated, lower when
    over-confident. NaN shares for an empty set."""
    est = np.asarray(world_from_cam_est, dtype=float).reshape(-1, 4, 4)
    if est.shape[0] == 0:
        return {"n": 0, "inside_95_6dof": float("nan"), "inside_95_3dof": float("nan"),
                "median_mahalanobis_sq_6dof": float("nan")}
    d6 = mahalanobis_sq(est, world_from_cam_gt, covariance)
    d3 = mahalanobis_sq_position(est, world_from_cam_gt, covariance)
    return {"n": int(d6.size), "inside_95_6dof": float(np.mean(d6 <= CHI2_6DOF_95)),
            "inside_95_3dof": float(np.mean(d3 <= CHI2_3DOF_95)),
            "median_mahalanobis_sq_6dof": float(np.median(d6)),
            "mahalanobis_sq_6dof": d6.tolist(), "mahalanobis_sq_3dof": d3.tolist()}


def reported_sigma(world_from_cam_est, world_from_cam_gt, covariance) -> dict:
    """What each covariance says about its own error, position and rotation: the standard
    deviation along the error's direction (sqrt(e^T S e) / |e| for the error vector e and the
    3x3 block S; m and deg) and the largest one (sqrt of the block's largest eigenvalue).
    Rotation errors are the world-axis rotation vectors of R_gt R_est^T (their norm is the
    angle of :func:`pose_errors`). Returns lists of length N: ``trans_err_m``,
    ``trans_sigma_along_m``, ``trans_sigma_max_m``, ``rot_err_deg``, ``rot_sigma_along_deg``,
    ``rot_sigma_max_deg``."""
    res = pose_residuals(world_from_cam_gt, world_from_cam_est).reshape(-1, 6)
    cov = np.asarray(covariance, dtype=float).reshape(-1, 6, 6)
    out: dict = {}
    for key, sl, scale in (("trans", slice(0, 3), 1.0), ("rot", slice(3, 6), 180.0 / np.pi)):
        e = res[:, sl]
        S = cov[:, sl, sl]
        n = np.linalg.norm(e, axis=1)
        u = e / np.where(n > 0, n, 1.0)[:, None]
        # A zero error has no direction: use the block's mean variance.
        along2 = np.where(n > 0, np.einsum("ni,nij,nj->n", u, S, u), np.trace(S, axis1=1, axis2=2) / 3)
        unit = "m" if key == "trans" else "deg"
        out[f"{key}_err_{unit}"] = (n * scale).tolist()
        out[f"{key}_sigma_along_{unit}"] = (np.sqrt(np.maximum(along2, 0)) * scale).tolist()
        out[f"{key}_sigma_max_{unit}"] = (np.sqrt(np.maximum(np.linalg.eigvalsh(S)[:, -1], 0)) * scale).tolist()
    return out


def flag_stats(trans_m, rot_deg, converged, failure=FAILURE_THRESHOLD) -> dict:
    """How well ``converged`` separates landings from failures (error above ``failure`` in
    translation or rotation): counts of results, not-converged flags, failures, failures among
    the flagged, and published (converged) failures."""
    t, r = np.asarray(trans_m, dtype=float), np.asarray(rot_deg, dtype=float)
    conv = np.asarray(converged, dtype=bool)
    fail = (t > failure[0]) | (r > failure[1])
    return {"n": int(t.size), "n_not_converged": int(np.sum(~conv)), "n_failures": int(np.sum(fail)),
            "failures_flagged": int(np.sum(fail & ~conv)), "failures_published": int(np.sum(fail & conv)),
            "good_flagged": int(np.sum(~fail & ~conv)), "failure_def": [float(failure[0]), float(failure[1])]}


def farther_than_start(trans0_m, rot0_deg, trans_m, rot_deg, converged) -> dict:
    """Converged results that ended farther from the truth than they started: in translation,
    in rotation, and in either."""
    t0, r0 = np.asarray(trans0_m, dtype=float), np.asarray(rot0_deg, dtype=float)
    t, r = np.asarray(trans_m, dtype=float), np.asarray(rot_deg, dtype=float)
    conv = np.asarray(converged, dtype=bool)
    ft, fr = conv & (t > t0), conv & (r > r0)
    return {"n_converged": int(conv.sum()), "farther_trans": int(ft.sum()), "farther_rot": int(fr.sum()),
            "farther_either": int((ft | fr).sum())}


def summarize_set(initial: np.ndarray, results: list[dict], gt: np.ndarray) -> dict:
    """Every figure of one set of refinements: ``initial`` (N, 4, 4) starts, ``results`` the
    N ``RefineResult.to_json()`` dicts (``refined``, ``covariance``, ``converged``,
    ``seconds``; other keys are ignored), ``gt`` (N, 4, 4) truths.

    Medians before / after, recall at :data:`FINE_THRESHOLDS` and :data:`THRESHOLDS`,
    calibration of the published (converged) results (6 and 3 dof) and of all, flag
    statistics, converged results farther than their start, seconds per query, and per result
    the errors and reported sigmas (:func:`reported_sigma`) for plots."""
    from .queries import pose_from_json

    initial = np.asarray(initial, dtype=float).reshape(-1, 4, 4)
    gt = np.asarray(gt, dtype=float).reshape(-1, 4, 4)
    if not (len(results) == len(initial) == len(gt)):
        raise ValueError(f"need as many results as starts and truths, got {len(results)}, {len(initial)}, {len(gt)}")
    est = np.stack([pose_from_json(r["refined"], "refined") for r in results]) if results else np.zeros((0, 4, 4))
    cov = np.stack([np.asarray(r["covariance"], dtype=float).reshape(6, 6) for r in results]) if results \
        else np.zeros((0, 6, 6))
    conv = np.array([bool(r["converged"]) for r in results], dtype=bool)
    secs = np.array([float(r.get("seconds", np.nan)) for r in results])
    t0, r0 = pose_errors(initial, gt)
    t, r = pose_errors(est, gt)
    thr = FINE_THRESHOLDS + THRESHOLDS
    nan = float("nan")
    out = {
        "n": int(t.size),
        "before": {"median_trans_m": float(np.median(t0)) if t0.size else nan,
                   "median_rot_deg": float(np.median(r0)) if r0.size else nan},
        "median_trans_m": float(np.median(t)) if t.size else nan,
        "median_rot_deg": float(np.median(r)) if r.size else nan,
        "thresholds": [list(x) for x in thr],
        "recall": {f"{tm:g}m_{rd:g}deg": v for (tm, rd), v in zip(thr, recall(t, r, thr))},
        "calibration_published": {k: v for k, v in calibration(est[conv], gt[conv], cov[conv]).items()
                                  if not k.startswith("mahalanobis")},
        "calibration_all": {k: v for k, v in calibration(est, gt, cov).items() if not k.startswith("mahalanobis")},
        "flags": flag_stats(t, r, conv),
        "farther": farther_than_start(t0, r0, t, r, conv),
        "seconds_per_query": {"median": float(np.median(secs)) if secs.size else nan,
                              "mean": float(np.mean(secs)) if secs.size else nan},
        "per_result": {"trans0_m": t0.tolist(), "rot0_deg": r0.tolist(), "converged": conv.tolist(),
                       "seconds": secs.tolist(), **reported_sigma(est, gt, cov),
                       "mahalanobis_sq_6dof": calibration(est, gt, cov).get("mahalanobis_sq_6dof", [])},
    }
    return out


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
