"""Pose math and conventions: the one module that owns axis and quaternion conventions.

Convention:
    * Poses are 4x4 homogeneous matrices named by their frames: ``world_from_cam`` maps
      camera coordinates to world coordinates, ``cam_from_world`` is its inverse.
    * Camera axes are OpenCV / ROS optical (x right, y down, z forward) everywhere except
      inside the renderer, which converts with :func:`opengl_from_opencv_pose` (OpenGL:
      x right, y up, z backwards).
    * Quaternions are (x, y, z, w), as in ``geometry_msgs/Quaternion`` and scipy.
    * Every function takes arrays with a leading batch dimension (``(..., 4, 4)``,
      ``(..., 3)``, ``(..., 4)``) and keeps the float dtype.
    * Rotation noise is composed on the world-to-camera rotation: ``R_cw' = R_delta R_cw``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Camera",
    "OPENCV_FROM_OPENGL",
    "quat_to_matrix",
    "matrix_to_quat",
    "rotvec_to_matrix",
    "matrix_to_rotvec",
    "make_pose",
    "invert_pose",
    "pose_from_pq",
    "pose_to_pq",
    "opengl_from_opencv_pose",
    "up_vector",
    "camera_centers",
    "perturb_poses",
    "offset_poses",
    "pose_errors",
    "pose_residuals",
    "apply_residuals",
    "apply_pivot_residuals",
    "look_at",
    "validate_pose",
    "validate_covariance",
    "slerp",
    "interpolate_pose",
    "camera_motion",
    "map_from_odom",
    "skew",
    "unit_up",
    "rotation_about",
    "rotation_angle",
    "signed_angle",
    "complete_planar_pose",
]

# Right-multiplying a world_from_cam (OpenCV axes) by this gives world_from_cam (OpenGL axes):
# p_cv = diag(1, -1, -1) p_gl. The matrix is its own inverse.
OPENCV_FROM_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])

_UP_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics in pixels (OpenCV: pixel centres at integer coordinates)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(v) for v in vals) or self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"invalid intrinsics fx={self.fx} fy={self.fy} cx={self.cx} cy={self.cy}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"invalid image size {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) calibration matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> "Camera":
        K = np.asarray(K, dtype=float)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    def scaled(self, width: int, height: int) -> "Camera":
        """The same camera for an image resized to ``width x height`` (pixel-centre aware)."""
        sx, sy = width / self.width, height / self.height
        return Camera(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
            int(width), int(height),
        )

    def with_short_side(self, short_side: int) -> "Camera":
        """Scaled so that the shorter image side has ``short_side`` pixels (aspect kept)."""
        s = short_side / min(self.width, self.height)
        return self.scaled(max(1, round(self.width * s)), max(1, round(self.height * s)))


def _normalize(v: np.ndarray, axis: int = -1) -> np.ndarray:
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def quat_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (x, y, z, w), normalised here -> (..., 3, 3) rotation matrices."""
    q = _normalize(np.asarray(q_xyzw, dtype=float))
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions (x, y, z, w) with w >= 0."""
    R = np.asarray(R, dtype=float)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    # Four candidate solutions; take the numerically largest (Shepperd's method).
    cand = np.stack([
        np.stack([1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0],
                  R[..., 2, 1] - R[..., 1, 2]], -1),
        np.stack([R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1],
                  R[..., 0, 2] - R[..., 2, 0]], -1),
        np.stack([R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22,
                  R[..., 1, 0] - R[..., 0, 1]], -1),
        np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1],
                  1 + m00 + m11 + m22], -1),
    ], -2)  # (..., 4 candidates, 4)
    diag = np.stack([1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + m00 + m11 + m22], -1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q = _normalize(q)
    return np.where(q[..., 3:4] < 0, -q, q)


def rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle vectors (radians) -> (..., 3, 3) rotations (Rodrigues)."""
    v = np.asarray(v, dtype=float)
    theta = np.linalg.norm(v, axis=-1)[..., None, None]
    small = theta < 1e-8
    k = v / np.where(small[..., 0], 1.0, theta[..., 0])
    Kx = np.zeros(v.shape[:-1] + (3, 3))
    Kx[..., 0, 1], Kx[..., 0, 2] = -k[..., 2], k[..., 1]
    Kx[..., 1, 0], Kx[..., 1, 2] = k[..., 2], -k[..., 0]
    Kx[..., 2, 0], Kx[..., 2, 1] = -k[..., 1], k[..., 0]
    eye = np.broadcast_to(np.eye(3), Kx.shape)
    R = eye + np.sin(theta) * Kx + (1 - np.cos(theta)) * (Kx @ Kx)
    # First-order expansion for tiny angles, where k is ill-defined.
    Vx = np.zeros_like(Kx)
    Vx[..., 0, 1], Vx[..., 0, 2] = -v[..., 2], v[..., 1]
    Vx[..., 1, 0], Vx[..., 1, 2] = v[..., 2], -v[..., 0]
    Vx[..., 2, 0], Vx[..., 2, 1] = -v[..., 1], v[..., 0]
    return np.where(small, eye + Vx, R)


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 3) axis-angle vectors (radians, angle in [0, pi])."""
    q = matrix_to_quat(R)
    s = np.linalg.norm(q[..., :3], axis=-1)
    angle = 2 * np.arctan2(s, q[..., 3])
    scale = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)
    return q[..., :3] * scale[..., None]


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation and (..., 3) translation -> (..., 4, 4) homogeneous pose."""
    R, t = np.asarray(R, dtype=float), np.asarray(t, dtype=float)
    T = np.zeros(np.broadcast_shapes(R.shape[:-2], t.shape[:-1]) + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) rigid transforms -> their inverses."""
    T = np.asarray(T, dtype=float)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_pose(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def pose_from_pq(position: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """(..., 3) position and (..., 4) quaternion (x, y, z, w) -> (..., 4, 4) pose."""
    return make_pose(quat_to_matrix(quat_xyzw), position)


def pose_to_pq(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 4, 4) pose -> ((..., 3) position, (..., 4) quaternion (x, y, z, w), w >= 0)."""
    T = np.asarray(T, dtype=float)
    return T[..., :3, 3].copy(), matrix_to_quat(T[..., :3, :3])


def opengl_from_opencv_pose(world_from_cam_cv: np.ndarray) -> np.ndarray:
    """world_from_cam with OpenCV camera axes -> world_from_cam with OpenGL camera axes."""
    return np.asarray(world_from_cam_cv, dtype=float) @ OPENCV_FROM_OPENGL


def up_vector(axis: str) -> np.ndarray:
    """'x', 'y', 'z', '-x', '-y' or '-z' -> (3,) unit vector of the scene's vertical."""
    sign, name = (-1.0, axis[1:]) if axis.startswith("-") else (1.0, axis.lstrip("+"))
    if name not in _UP_AXES:
        raise ValueError(f"invalid up axis {axis!r}: expected one of x, y, z, -x, -y, -z")
    v = np.zeros(3)
    v[_UP_AXES[name]] = sign
    return v


def camera_centers(world_from_cam: np.ndarray) -> np.ndarray:
    """(..., 4, 4) world_from_cam -> (..., 3) camera centres in world coordinates."""
    return np.asarray(world_from_cam, dtype=float)[..., :3, 3].copy()


def _horizontal_basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.eye(3)[np.argmin(np.abs(up))]
    e1 = _normalize(np.cross(up, a))
    return e1, np.cross(up, e1)


def _random_axes(rng: np.random.Generator, n: int) -> np.ndarray:
    return _normalize(rng.standard_normal((n, 3)))


def perturb_poses(
    world_from_cam: np.ndarray,
    rng: np.random.Generator,
    trans_std_m: float,
    vert_std_m: float,
    rot_max_deg: float,
    up: np.ndarray | str = "z",
) -> np.ndarray:
    """Random perturbations of (N, 4, 4) world_from_cam poses (the particle-filter noise).

    Centre: Gaussian in world coordinates, std ``trans_std_m`` on the two horizontal axes and
    ``vert_std_m`` along ``up``. Rotation: axis uniform on the sphere, angle uniform in
    [0, rot_max_deg], composed on the world-to-camera rotation (R_cw' = R_delta R_cw).
    """
    T = np.asarray(world_from_cam, dtype=float)
    n = T.shape[0]
    up_v = up_vector(up) if isinstance(up, str) else _normalize(np.asarray(up, dtype=float))
    e1, e2 = _horizontal_basis(up_v)
    g = rng.standard_normal((n, 3))
    dc = trans_std_m * (g[:, :1] * e1 + g[:, 1:2] * e2) + vert_std_m * g[:, 2:3] * up_v
    angle = rng.uniform(0.0, np.deg2rad(rot_max_deg), size=(n, 1))
    R_delta = rotvec_to_matrix(_random_axes(rng, n) * angle)
    out = T.copy()
    # world_from_cam rotation is R_cw^T, so R_wc' = R_wc R_delta^T.
    out[:, :3, :3] = T[:, :3, :3] @ np.swapaxes(R_delta, -1, -2)
    out[:, :3, 3] = T[:, :3, 3] + dc
    return out


def offset_poses(
    world_from_cam: np.ndarray,
    rng: np.random.Generator,
    trans_m: float,
    rot_deg: float,
    up: np.ndarray | str = "z",
    vert_ratio: float = 0.1,
    gaussian_vertical: bool = False,
) -> np.ndarray:
    """(N, 4, 4) poses moved by exactly ``trans_m`` metres and rotated by exactly ``rot_deg``.

    The centre moves along a random direction drawn from a Gaussian whose vertical std is
    ``vert_ratio`` of the horizontal one (mostly horizontal, as for a ground robot); the
    rotation axis is uniform on the sphere. Used to make initial guesses of known error.

    Scaling that direction to the exact length gives the vertical part heavy tails (where the
    horizontal draw is short): 9 % of the offsets lie beyond 3 times the vertical std of a
    Gaussian offset with these ratios, per axis std ``trans_m / sqrt(2)`` horizontally.
    ``gaussian_vertical``: the vertical part is that Gaussian instead (std ``vert_ratio *
    trans_m / sqrt(2)``, at most ``trans_m``) and the horizontal part, along the same
    horizontal direction, is the rest of the exact length, so that the offsets agree with
    ``make_queries.prior_covariance`` (the same random draws either way).
    """
    T = np.asarray(world_from_cam, dtype=float)
    n = T.shape[0]
    up_v = up_vector(up) if isinstance(up, str) else _normalize(np.asarray(up, dtype=float))
    e1, e2 = _horizontal_basis(up_v)
    g = rng.standard_normal((n, 3))
    if gaussian_vertical:
        v = np.clip(vert_ratio * trans_m / np.sqrt(2.0) * g[:, 2:3], -trans_m, trans_m)
        h = np.sqrt(np.maximum(trans_m ** 2 - v ** 2, 0.0)) / max(trans_m, 1e-300)
        d = h * _normalize(g[:, :1] * e1 + g[:, 1:2] * e2) + v / max(trans_m, 1e-300) * up_v
    else:
        d = _normalize(g[:, :1] * e1 + g[:, 1:2] * e2 + vert_ratio * g[:, 2:3] * up_v)
    R_delta = rotvec_to_matrix(_random_axes(rng, n) * np.deg2rad(rot_deg))
    out = T.copy()
    out[:, :3, :3] = T[:, :3, :3] @ np.swapaxes(R_delta, -1, -2)
    out[:, :3, 3] = T[:, :3, 3] + trans_m * d
    return out


def pose_errors(world_from_cam_est: np.ndarray, world_from_cam_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation error (m, distance of camera centres) and rotation error (deg, angle of
    R_est^T R_gt) for (..., 4, 4) poses."""
    A = np.asarray(world_from_cam_est, dtype=float)
    B = np.asarray(world_from_cam_gt, dtype=float)
    dt = np.linalg.norm(A[..., :3, 3] - B[..., :3, 3], axis=-1)
    Rrel = np.swapaxes(A[..., :3, :3], -1, -2) @ B[..., :3, :3]
    cos = np.clip((np.trace(Rrel, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    return dt, np.rad2deg(np.arccos(cos))


def pose_residuals(world_from_cam: np.ndarray, world_from_cam_ref: np.ndarray) -> np.ndarray:
    """(..., 6) residuals of poses about a reference: (centre - centre_ref, rotvec) where
    ``rotvec`` is about the fixed world axes: R_wc = exp(rotvec) R_wc_ref. This is the
    parameterisation of the ROS pose covariance (x, y, z, rot_x, rot_y, rot_z)."""
    T = np.asarray(world_from_cam, dtype=float)
    Tr = np.asarray(world_from_cam_ref, dtype=float)
    dR = T[..., :3, :3] @ np.swapaxes(Tr[..., :3, :3], -1, -2)
    return np.concatenate([T[..., :3, 3] - Tr[..., :3, 3], matrix_to_rotvec(dR)], axis=-1)


def apply_residuals(world_from_cam_ref: np.ndarray, residuals: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pose_residuals`: (4, 4) or (..., 4, 4) reference and (..., 6)
    residuals (centre offset in world coordinates, rotvec about the world axes) -> (..., 4, 4)
    poses with R_wc = exp(rotvec) R_wc_ref and centre = centre_ref + offset."""
    Tr = np.asarray(world_from_cam_ref, dtype=float)
    r = np.asarray(residuals, dtype=float)
    shape = np.broadcast_shapes(Tr.shape[:-2], r.shape[:-1])
    out = np.broadcast_to(Tr, shape + (4, 4)).copy()
    out[..., :3, :3] = rotvec_to_matrix(r[..., 3:]) @ out[..., :3, :3]
    out[..., :3, 3] += r[..., :3]
    return out


def apply_pivot_residuals(world_from_cam_ref: np.ndarray, residuals: np.ndarray, pivot_depth_m: float) -> np.ndarray:
    """Like :func:`apply_residuals`, but a centre offset also turns the camera so that it
    keeps looking at the point ``pivot_depth_m`` ahead on its optical axis (the pivot); the
    rotation part of the residual is applied after that. (4, 4) reference, (..., 6) residuals
    -> (..., 4, 4). A sideways step then keeps the scene in view instead of sliding it out,
    which is how a camera's pose is coupled in its images."""
    Tr = np.asarray(world_from_cam_ref, dtype=float)
    r = np.asarray(residuals, dtype=float)
    c = Tr[..., :3, 3]
    pivot = c + float(pivot_depth_m) * Tr[..., :3, 2]
    v0 = pivot - c
    v1 = v0 - r[..., :3]
    n0 = v0 / np.linalg.norm(v0, axis=-1, keepdims=True)
    n1 = v1 / np.maximum(np.linalg.norm(v1, axis=-1, keepdims=True), 1e-12)
    axis = np.cross(n0, n1)
    sin = np.linalg.norm(axis, axis=-1, keepdims=True)
    cos = np.sum(n0 * n1, axis=-1, keepdims=True)
    turn = axis / np.maximum(sin, 1e-300) * np.arctan2(sin, cos)
    turned = apply_residuals(Tr, np.concatenate([r[..., :3], turn], axis=-1))
    return apply_residuals(turned, np.concatenate([np.zeros_like(r[..., :3]), r[..., 3:]], axis=-1))


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray | str = "z") -> np.ndarray:
    """(..., 3) eye and target points -> (..., 4, 4) world_from_cam, OpenCV axes, no roll."""
    eye, target = np.asarray(eye, dtype=float), np.asarray(target, dtype=float)
    up_v = up_vector(up) if isinstance(up, str) else _normalize(np.asarray(up, dtype=float))
    z = _normalize(target - eye)
    x = _normalize(np.cross(z, np.broadcast_to(up_v, z.shape)))
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=-1)  # columns are camera axes in world coordinates
    return make_pose(R, eye)


def validate_pose(T: np.ndarray, what: str = "pose", tol: float = 1e-3,
                  error: type[Exception] = ValueError) -> np.ndarray:
    """Check a (4, 4) rigid transform: finite, rotation orthonormal to ``tol`` with det +1,
    last row 0 0 0 1. Returns it as float; raises ``error`` naming ``what`` and the value."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise error(f"{what}: expected shape (4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise error(f"{what}: not finite: {T.ravel().tolist()}")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > tol or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise error(f"{what}: not a rigid transform (orthonormality error {err:.2e}): {T.ravel().tolist()}")
    return T


def validate_covariance(cov: np.ndarray, what: str = "covariance", rtol: float = 1e-6,
                        error: type[Exception] = ValueError) -> np.ndarray:
    """Check a (6, 6) covariance: finite, symmetric to ``rtol``, positive definite (all
    eigenvalues > 0). Returns it as float; raises ``error`` naming ``what`` and the value."""
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (6, 6):
        raise error(f"{what}: expected shape (6, 6), got {cov.shape}")
    if not np.all(np.isfinite(cov)):
        raise error(f"{what}: not finite: {cov.ravel().tolist()}")
    if not np.allclose(cov, cov.T, rtol=rtol, atol=1e-12):
        raise error(f"{what}: not symmetric (max asymmetry {float(np.abs(cov - cov.T).max()):.3g})")
    ev = np.linalg.eigvalsh(cov)
    if ev.min() <= 0.0:
        raise error(f"{what}: not positive definite (smallest eigenvalue {ev.min():.3g}), "
                    f"diagonal {np.diag(cov).tolist()}")
    return cov


def slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions (x, y, z, w), shortest path, a in [0, 1]."""
    q0, q1 = np.asarray(q0, dtype=float), np.asarray(q1, dtype=float)
    d = float(np.dot(q0, q1))
    if d < 0.0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + a * (q1 - q0)
        return q / np.linalg.norm(q)
    th = math.acos(min(1.0, d))
    return (math.sin((1 - a) * th) * q0 + math.sin(a * th) * q1) / math.sin(th)


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, a: float) -> np.ndarray:
    """(4, 4) poses -> pose at fraction ``a``: linear position, slerp rotation."""
    q = slerp(matrix_to_quat(T0[:3, :3]), matrix_to_quat(T1[:3, :3]), a)
    return make_pose(quat_to_matrix(q), (1 - a) * T0[:3, 3] + a * T1[:3, 3])


def camera_motion(odom_from_base_0: np.ndarray, odom_from_base_1: np.ndarray, base_from_cam: np.ndarray) -> np.ndarray:
    """cam0_from_cam1 = (odom_from_base_0 base_from_cam)^-1 odom_from_base_1 base_from_cam."""
    c0 = odom_from_base_0 @ base_from_cam
    c1 = odom_from_base_1 @ base_from_cam
    return invert_pose(c0) @ c1


def map_from_odom(world_from_base: np.ndarray, odom_from_base: np.ndarray) -> np.ndarray:
    """AMCL's map->odom: world_from_odom = world_from_base(t) odom_from_base(t)^-1, both (4, 4) at
    the same stamp t."""
    return np.asarray(world_from_base, dtype=float) @ invert_pose(odom_from_base)


def skew(v: np.ndarray) -> np.ndarray:
    """(3,) vector -> (3, 3) cross-product matrix: skew(v) @ w = v x w."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def unit_up(up: str | np.ndarray) -> np.ndarray:
    """An up axis name (see :func:`up_vector`) or a (3,) vector -> (3,) unit vector."""
    u = up_vector(up) if isinstance(up, str) else np.asarray(up, dtype=float)
    return u / np.linalg.norm(u)


def rotation_about(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """(3, 3) rotation by ``angle_rad`` about the unit ``axis`` (right hand)."""
    return rotvec_to_matrix(np.asarray(axis, dtype=float) * float(angle_rad))


def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad, in [0, pi]) of a (3, 3) rotation, from its trace."""
    return float(math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))))


def signed_angle(a: np.ndarray, b: np.ndarray, u: np.ndarray) -> float:
    """Angle (rad) about ``u`` from the horizontal part of ``a`` to that of ``b``."""
    P = np.eye(3) - np.outer(u, u)
    a, b = P @ a, P @ b
    return math.atan2(float(u @ np.cross(a, b)), float(a @ b))


def complete_planar_pose(world_from_base: np.ndarray, reference: np.ndarray | None,
                         up: str | np.ndarray = "z", error: type[Exception] = ValueError) -> np.ndarray:
    """A 2-D base pose (position and heading of its x axis; height, roll, pitch unknown) made
    6-DoF: height along ``up`` and tilt from ``reference`` (e.g. the tracked base pose), or
    a level base at the given height without one. (4, 4) in, (4, 4) out; raises ``error``
    when the pose's x axis is vertical."""
    T = np.asarray(world_from_base, dtype=float)
    u = unit_up(up)
    x = T[:3, 0] - (T[:3, 0] @ u) * u
    if np.linalg.norm(x) < 1e-6:
        raise error(f"2-D pose: its x axis {T[:3, 0].tolist()} is vertical, it has no heading")
    if reference is None:
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(u, x), u], axis=1)
        return make_pose(R, T[:3, 3])
    ref = np.asarray(reference, dtype=float)
    yaw = signed_angle(ref[:3, 0], T[:3, 0], u)
    R = rotation_about(u, yaw) @ ref[:3, :3]
    p = T[:3, 3] + (float(ref[:3, 3] @ u) - float(T[:3, 3] @ u)) * u
    return make_pose(R, p)
