"""How sure a refinement is: the pose offsets that the image cannot tell apart.

Render-and-compare on a real mesh is not limited by its search (the beams settle to a
fraction of a pixel) but by how well a render of the map can match a photo at all: a fused
mesh is blurred and off by centimetres, the photo has blur, exposure and things the map lacks.
That limit is an image-space accuracy: the best match lies within ``sigma`` of image motion of
the truth. The pose covariance follows from the scene's geometry at the found pose, as for a
reprojection error: a pose offset r moves the pixels of the rendered surface by J r, and the
offsets that move them by ``sigma`` (rms) form the covariance ``sigma^2 (mean J^T J)^-1``. It is
wide where the view does not constrain the pose (a far, flat scene: a sideways step and a turn
look alike; little surface seen) and narrow where it does. ``sigma`` is calibrated on real
scenes (docs/DECISIONS.md); a floor for the map's own accuracy is added by the refiner.
"""
from __future__ import annotations

import math

import numpy as np

from .geometry import invert_pose, skew, unit_up, up_vector

__all__ = ["image_motion_information", "image_noise_covariance", "pixel_jacobians", "floor_covariance",
           "offset_jacobian", "cam_to_base", "base_to_cam", "position_heading_std", "is_planar",
           "planar_covariance"]


def pixel_jacobians(world_from_cam: np.ndarray, u: np.ndarray, v: np.ndarray, z: np.ndarray,
                    K: np.ndarray) -> np.ndarray:
    """(n, 2, 6) motion of the pixels (u, v) (px, of a surface at depth z m along the optical
    axis) per pose residual (centre offset in world coordinates, rotation vector about the
    world axes, as :func:`geometry.pose_residuals`) of the camera ``world_from_cam`` (4, 4)
    with intrinsics K (3, 3): a residual r moves pixel k by J[k] @ r."""
    u, v, z = (np.asarray(a, dtype=float).reshape(-1) for a in (u, v, z))
    n = len(z)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    x, y = (u - cx) / fx * z, (v - cy) / fy * z  # camera-frame point
    R = np.asarray(world_from_cam, dtype=float)[:3, :3]
    a = np.stack([x, y, z], 1) @ R.T  # X - centre, world frame
    # d p_cam = -R^T dc + R^T [a]x w ;  d(u, v) = P d p_cam
    Rt = R.T
    ax = np.zeros((n, 3, 3))
    ax[:, 0, 1], ax[:, 0, 2], ax[:, 1, 0] = -a[:, 2], a[:, 1], a[:, 2]
    ax[:, 1, 2], ax[:, 2, 0], ax[:, 2, 1] = -a[:, 0], -a[:, 1], a[:, 0]
    dp = np.concatenate([np.broadcast_to(-Rt, (n, 3, 3)), Rt @ ax], axis=2)  # (n, 3, 6)
    P = np.zeros((n, 2, 3))
    P[:, 0, 0], P[:, 0, 2] = fx / z, -fx * x / z ** 2
    P[:, 1, 1], P[:, 1, 2] = fy / z, -fy * y / z ** 2
    return P @ dp


def image_motion_information(world_from_cam: np.ndarray, depth: np.ndarray, mask: np.ndarray, K: np.ndarray,
                             stride: int = 4) -> tuple[np.ndarray, float]:
    """(6, 6) mean over the image's pixels of J^T J, J (2, 6) the motion of a pixel (px) per
    pose residual (:func:`pixel_jacobians`), from the render's depth (H, W) m and mask (H, W) at
    ``world_from_cam`` (4, 4) with intrinsics K (3, 3), every ``stride``-th pixel; pixels
    where the render shows nothing constrain nothing (J = 0). A pose offset r moves the image
    by sqrt(r^T M r) px, root mean square over the image. Returns M and the share of the
    image that shows surface (0: nothing seen, M is zero)."""
    z = np.asarray(depth, dtype=float)[::stride, ::stride]
    m = np.asarray(mask, dtype=bool)[::stride, ::stride] & (z > 0)
    n, total = int(m.sum()), int(m.size)
    if n == 0:
        return np.zeros((6, 6)), 0.0
    v, u = np.nonzero(m)
    J = pixel_jacobians(world_from_cam, u * stride, v * stride, z[m], K)  # (n, 2, 6)
    M = np.einsum("nki,nkj->ij", J, J) / total
    return 0.5 * (M + M.T), n / total


def image_noise_covariance(M: np.ndarray, sigma_px: float, max_cov: np.ndarray) -> np.ndarray:
    """(6, 6) covariance of the pose offsets that move the image by ``sigma_px`` (rms) along
    each principal direction: sigma_px^2 M^-1, each principal variance capped by ``max_cov``
    (where the view does not constrain the pose, e.g. nothing is seen)."""
    ev, V = np.linalg.eigh(0.5 * (M + M.T))
    cap = np.einsum("ij,jk,ki->i", V.T, max_cov, V)
    var = np.where(ev > 1e-12, sigma_px ** 2 / np.maximum(ev, 1e-12), np.inf)
    var = np.minimum(var, cap)
    cov = (V * var) @ V.T
    return 0.5 * (cov + cov.T)


# --------------------------------------------------------------------------- pose covariances
# (6, 6) covariances over (x, y, z, rot_x, rot_y, rot_z), m^2 / rad^2, rotations about the fixed
# world axes (the ROS convention, see :func:`mcloc_ros.geometry.pose_residuals`).
def floor_covariance(cov: np.ndarray, trans_std_m: float, rot_std_rad: float) -> np.ndarray:
    """Symmetrise a (6, 6) covariance and raise it so that cov >= diag(floor^2) (Loewner order)."""
    cov = np.asarray(cov, dtype=float)
    cov = 0.5 * (cov + cov.T)
    f = np.array([trans_std_m] * 3 + [rot_std_rad] * 3, dtype=float)
    if np.any(f <= 0):
        w, V = np.linalg.eigh(cov)
        return (V * np.maximum(w, 1e-12)) @ V.T
    S = cov / np.outer(f, f)
    w, V = np.linalg.eigh(S)
    S = (V * np.maximum(w, 1.0)) @ V.T
    out = S * np.outer(f, f)
    return 0.5 * (out + out.T)


def offset_jacobian(world_from_cam: np.ndarray, cam_from_x: np.ndarray) -> np.ndarray:
    """(6, 6) Jacobian of world_from_x = world_from_cam cam_from_x's residual by world_from_cam's."""
    # world_from_x = world_from_cam cam_from_x. Under (dc, w) with R' = exp(w) R and c' = c + dc,
    # the position of x moves by dc + w x (R t) = dc - [R t]x w; its rotation by the same w.
    lever = world_from_cam[:3, :3] @ cam_from_x[:3, 3]
    J = np.eye(6)
    J[:3, 3:] = -skew(lever)
    return J


def cam_to_base(world_from_cam: np.ndarray, cov: np.ndarray | None, base_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Camera pose and covariance -> world_from_base and its covariance (first order)."""
    cam_from_base = invert_pose(base_from_cam)
    T = world_from_cam @ cam_from_base
    if cov is None:
        return T, None
    J = offset_jacobian(world_from_cam, cam_from_base)
    return T, J @ cov @ J.T


def base_to_cam(world_from_base: np.ndarray, cov: np.ndarray | None, base_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """world_from_base and its covariance -> world_from_cam and its covariance (first order)."""
    T = world_from_base @ base_from_cam
    if cov is None:
        return T, None
    J = offset_jacobian(world_from_base, base_from_cam)
    return T, J @ cov @ J.T


def position_heading_std(cov: np.ndarray, up: str = "z") -> tuple[float, float]:
    """(6, 6) covariance -> (position std in m = sqrt(trace of the 3x3 block), heading std in
    deg = std of the rotation about the up axis)."""
    cov = np.asarray(cov, dtype=float)
    u = up_vector(up)
    pos = math.sqrt(max(0.0, float(np.trace(cov[:3, :3]))))
    head = math.sqrt(max(0.0, float(u @ cov[3:, 3:] @ u)))
    return pos, math.degrees(head)


def is_planar(cov: np.ndarray | None, var_max: float, up: str | np.ndarray = "z") -> bool:
    """True for a 2-D pose covariance (6, 6): the variance along ``up`` and the rotation
    variances about the horizontal axes are all <= ``var_max`` (m^2, rad^2), as in rviz's
    "2D Pose Estimate" (zero z, roll and pitch variance)."""
    if cov is None:
        return False
    C = np.asarray(cov, dtype=float)
    u = unit_up(up)
    P = np.eye(3) - np.outer(u, u)
    tilt = np.linalg.eigvalsh(P @ C[3:, 3:] @ P)[-1]  # largest rotation variance about a horizontal axis
    return bool(u @ C[:3, :3] @ u <= var_max and tilt <= var_max)


def planar_covariance(cov: np.ndarray, yaw_var: float, up: str | np.ndarray = "z",
                      height_std_m: float = 0.05, tilt_std_rad: float = math.radians(1.0)) -> np.ndarray:
    """(6, 6) covariance of a completed 2-D pose: the horizontal position block of ``cov``,
    ``yaw_var`` (rad^2) about ``up``, small height and tilt variances."""
    C = np.asarray(cov, dtype=float)
    u = unit_up(up)
    P = np.eye(3) - np.outer(u, u)
    out = np.zeros((6, 6))
    out[:3, :3] = P @ C[:3, :3] @ P + height_std_m ** 2 * np.outer(u, u)
    out[3:, 3:] = tilt_std_rad ** 2 * P + float(yaw_var) * np.outer(u, u)
    return 0.5 * (out + out.T)
