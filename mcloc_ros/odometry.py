"""Simulated odometry and pose priors of a camera's true trajectory (the synthetic bags).

Odometry (``odom`` frame = ``map`` at the first stamp, so ``odom_from_cam(t0) =
map_from_cam(t0)``; child frame = camera optical frame): the true relative motion between
consecutive stamps, with its translation scaled by ``1 + scale_error`` (one value per
sequence) plus white noise, and its rotation turned by a constant heading drift about the up
axis plus white noise, integrated from the true first pose. Every term is multiplied by
``drift`` (0 = exact odometry). Its pose covariance is a nominal estimate from the same model
that grows with distance and time.

Priors: ``map_from_cam`` of the true pose moved by a residual ``r ~ N(0, C)``, ``C =
diag(s_t^2, s_t^2, s_t^2, s_r^2, s_r^2, s_r^2)`` (isotropic, x y z rot_x rot_y rot_z), centre +
r[:3] and ``R = exp(r[3:]) R_true`` (fixed axes): exactly the parameterisation of the published
covariance, so priors are calibrated by construction.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import invert_pose, make_pose, rotvec_to_matrix, up_vector

__all__ = ["OdomModel", "simulate_odometry", "odom_twist_covariance", "noisy_priors"]


@dataclass(frozen=True)
class OdomModel:
    """Odometry error model (multiplied by ``odom_drift``): relative scale error drawn once per
    bag, uniform in ``scale_error_range`` (0.01 = 1 %) with a random sign; constant heading
    drift (deg/s, random sign; 0.05 deg/s = 3 deg/min); white noise per step on translation (m)
    and rotation (deg)."""

    scale_error_range: tuple[float, float] = (0.01, 0.03)
    heading_drift_deg_s: float = 0.05
    trans_noise_m: float = 0.003
    rot_noise_deg: float = 0.05


def simulate_odometry(
    map_from_cam: np.ndarray, stamps_s: np.ndarray, up: str, rng: np.random.Generator,
    model: OdomModel = OdomModel(), drift: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """Drifting odometry from (N, 4, 4) true poses at (N,) stamps: returns (N, 4, 4)
    odom_from_cam (= map_from_cam at the first stamp), (N, 6, 6) nominal covariances and the
    drawn {"scale_error", "heading_drift_deg_s"}."""
    T = np.asarray(map_from_cam, dtype=float)
    up_v = up_vector(up)
    lo, hi = model.scale_error_range
    scale_err = drift * float(rng.uniform(lo, hi)) * float(rng.choice([-1.0, 1.0]))
    heading = drift * model.heading_drift_deg_s * float(rng.choice([-1.0, 1.0]))
    sig_t, sig_r = drift * model.trans_noise_m, np.deg2rad(drift * model.rot_noise_deg)
    out = np.empty_like(T)
    out[0] = T[0]
    covs = np.zeros((len(T), 6, 6))
    floor = 1e-6
    covs[0] = np.eye(6) * floor
    dist = 0.0
    for k in range(len(T) - 1):
        dt = float(stamps_s[k + 1] - stamps_s[k])
        rel = invert_pose(T[k]) @ T[k + 1]  # cam_k_from_cam_k1
        step = float(np.linalg.norm(rel[:3, 3]))
        dist += step
        t_noisy = rel[:3, 3] * (1.0 + scale_err) + sig_t * rng.standard_normal(3)
        # Heading drift about the up axis, expressed in the odometry's camera frame k.
        up_cam = out[k][:3, :3].T @ up_v
        dR = rotvec_to_matrix(up_cam * np.deg2rad(heading) * dt + sig_r * rng.standard_normal(3))
        out[k + 1] = out[k] @ make_pose(dR @ rel[:3, :3], t_noisy)
        # Nominal 1-sigma growth of the model: scale and heading drift on the distance run,
        # random walk of the white noise.
        elapsed = float(stamps_s[k + 1] - stamps_s[0])
        s_pos = (abs(scale_err) * dist + dist * np.deg2rad(abs(heading)) * elapsed / 2
                 + sig_t * np.sqrt(k + 1))
        s_yaw = np.deg2rad(abs(heading)) * elapsed + sig_r * np.sqrt(k + 1)
        s_tilt = sig_r * np.sqrt(k + 1)
        sd = np.array([s_pos, s_pos, s_pos, s_tilt, s_tilt, s_tilt])
        # Yaw is about the up axis: put its variance on that axis of the fixed frame.
        cov = np.diag(sd ** 2 + floor)
        cov[3:, 3:] += s_yaw ** 2 * np.outer(up_v, up_v)
        covs[k + 1] = cov
    return out, covs, {"scale_error": scale_err, "heading_drift_deg_s": heading}


def odom_twist_covariance(model: OdomModel, drawn: dict[str, float], speed_mps: float, rate_hz: float,
                          drift: float) -> np.ndarray:
    """(6, 6) nominal twist covariance of odometry from ``simulate_odometry`` (its ``drawn``
    scale error and heading drift) at ``speed_mps`` and ``rate_hz``: the same model's errors per
    second, plus 1e-3 per component."""
    return np.diag([(abs(drawn["scale_error"]) * speed_mps + model.trans_noise_m * rate_hz * drift + 1e-3) ** 2] * 3
                   + [(np.deg2rad(abs(drawn["heading_drift_deg_s"]) + model.rot_noise_deg * rate_hz * drift)
                       + 1e-3) ** 2] * 3)


def noisy_priors(map_from_cam: np.ndarray, trans_std_m: float, rot_std_deg: float,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) true poses -> ((N, 4, 4) noisy priors, (6, 6) their covariance), residual
    r ~ N(0, C) applied as centre + r[:3], R = exp(r[3:]) R (fixed world axes)."""
    T = np.asarray(map_from_cam, dtype=float)
    sr = np.deg2rad(rot_std_deg)
    C = np.diag([trans_std_m ** 2] * 3 + [sr ** 2] * 3)
    r = rng.standard_normal((len(T), 6)) * np.sqrt(np.diag(C))
    out = T.copy()
    out[:, :3, 3] += r[:, :3]
    out[:, :3, :3] = rotvec_to_matrix(r[:, 3:]) @ T[:, :3, :3]
    return out, C
