"""ROS 2 messages <-> arrays: images, camera models, poses with covariance, odometry, stamps.

Convention:
    * Poses are (4, 4) ``parent_from_child`` matrices (``map_from_cam``, ``odom_from_base``);
      ``geometry_msgs/Quaternion`` is (x, y, z, w), checked finite and of unit norm.
    * Pose covariances are (6, 6), row-major (x, y, z, rot_x, rot_y, rot_z), m^2 and rad^2,
      rotations about the fixed parent axes (REP-103, as in AMCL / robot_localization).
    * Images come out as (H, W, 3) uint8 RGB; CameraInfo gives an OpenCV pinhole
      :class:`~mcloc_ros.geometry.Camera` plus an optional undistortion map.
    * Stamps are integer nanoseconds.

Every converter that reads a message validates it and raises ``ValueError`` naming the bad
value, so that the node can log it, count it in diagnostics and keep running.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

import numpy as np

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import Pose, PoseArray, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from .geometry import Camera, pose_from_pq, pose_to_pq

__all__ = [
    "QUAT_NORM_TOL",
    "IMAGE_ENCODINGS",
    "DISTORTION_MODELS",
    "CameraModel",
    "ns_to_stamp",
    "stamp_to_ns",
    "image_to_rgb",
    "compressed_to_rgb",
    "rgb_to_image",
    "camera_model_from_info",
    "pose_msg_to_matrix",
    "matrix_to_pose_msg",
    "pose_with_cov_from_msg",
    "pose_with_cov_to_msg",
    "odometry_to_matrix",
    "poses_to_pose_array",
    "diagnostic_status",
]

QUAT_NORM_TOL = 1e-3
# encoding -> (channels, channel order to get RGB)
IMAGE_ENCODINGS: dict[str, tuple[int, tuple[int, ...]]] = {
    "rgb8": (3, (0, 1, 2)),
    "bgr8": (3, (2, 1, 0)),
    "rgba8": (4, (0, 1, 2)),
    "bgra8": (4, (2, 1, 0)),
    "mono8": (1, (0, 0, 0)),
}
DISTORTION_MODELS = ("plumb_bob", "rational_polynomial", "equidistant")


# --------------------------------------------------------------------------- stamps
def stamp_to_ns(stamp: Time) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    """Integer nanoseconds (>= 0) -> builtin_interfaces/Time."""
    ns = int(ns)
    if ns < 0:
        raise ValueError(f"negative stamp {ns} ns cannot be a builtin_interfaces/Time")
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


# --------------------------------------------------------------------------- images
def image_to_rgb(msg: Image) -> np.ndarray:
    """sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8; any row padding) -> (H, W, 3) uint8 RGB."""
    enc = msg.encoding.lower()
    if enc not in IMAGE_ENCODINGS:
        raise ValueError(f"unsupported image encoding {msg.encoding!r}: expected one of {', '.join(IMAGE_ENCODINGS)}")
    ch, order = IMAGE_ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        raise ValueError(f"empty image {w}x{h}")
    if step < w * ch:
        raise ValueError(f"image step {step} is smaller than width * channels = {w * ch} for {msg.encoding}")
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if data.size < step * (h - 1) + w * ch:
        raise ValueError(f"image data has {data.size} bytes, {w}x{h} {msg.encoding} with step {step} needs {step * h}")
    rows = np.lib.stride_tricks.as_strided(data, shape=(h, w, ch), strides=(step, ch, 1))
    return np.ascontiguousarray(rows[..., list(order)])


def compressed_to_rgb(msg: CompressedImage) -> np.ndarray:
    """sensor_msgs/CompressedImage (JPEG, PNG, ...) -> (H, W, 3) uint8 RGB (decoded with PIL)."""
    import io

    from PIL import Image as PILImage, UnidentifiedImageError

    try:
        with PILImage.open(io.BytesIO(bytes(msg.data))) as im:
            return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()
    except (UnidentifiedImageError, OSError) as err:
        raise ValueError(f"cannot decode compressed image (format {msg.format!r}, {len(msg.data)} bytes): {err}") from err


def rgb_to_image(rgb: np.ndarray, stamp_ns: int, frame_id: str) -> Image:
    """(H, W, 3) uint8 RGB -> sensor_msgs/Image (rgb8)."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) RGB image, got shape {rgb.shape}")
    msg = Image()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.height, msg.width = int(rgb.shape[0]), int(rgb.shape[1])
    msg.encoding = "rgb8"
    msg.is_bigendian = 0
    msg.step = 3 * msg.width
    msg.data = rgb.tobytes()
    return msg


# --------------------------------------------------------------------------- camera models
@dataclass
class CameraModel:
    """A camera from CameraInfo: pinhole ``camera`` (the intrinsics K) plus the distortion.

    ``undistort(rgb)`` maps an (H, W, 3) image to the undistorted image seen through
    ``camera`` (same K, same size); it returns the image unchanged when ``d`` is all zero.
    """

    camera: Camera
    distortion_model: str
    d: np.ndarray
    frame_id: str = ""
    _maps: Any = field(default=None, repr=False)

    @property
    def distorted(self) -> bool:
        return bool(np.any(self.d != 0.0))

    def undistort(self, rgb: np.ndarray) -> np.ndarray:
        if not self.distorted:
            return rgb
        h, w = rgb.shape[:2]
        if (w, h) != (self.camera.width, self.camera.height):
            raise ValueError(f"image is {w}x{h} but camera_info says {self.camera.width}x{self.camera.height}")
        import cv2

        if self._maps is None:
            K, size = self.camera.K, (self.camera.width, self.camera.height)
            if self.distortion_model == "equidistant":
                self._maps = cv2.fisheye.initUndistortRectifyMap(K, self.d[:4], np.eye(3), K, size, cv2.CV_32FC1)
            else:
                self._maps = cv2.initUndistortRectifyMap(K, self.d, np.eye(3), K, size, cv2.CV_32FC1)
        return cv2.remap(rgb, self._maps[0], self._maps[1], interpolation=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT)


def camera_model_from_info(msg: CameraInfo) -> CameraModel:
    """sensor_msgs/CameraInfo -> :class:`CameraModel` (K, size, distortion).

    Supported distortion models: plumb_bob (k1, k2, p1, p2, k3), rational_polynomial
    (k1, k2, p1, p2, k3..k6) and equidistant (fisheye k1..k4); an empty model with all-zero
    ``d`` is a pinhole. Binning and ROI are not supported.
    """
    K = np.asarray(msg.k, dtype=float).reshape(3, 3)
    try:
        cam = Camera.from_K(K, int(msg.width), int(msg.height))
    except ValueError as err:
        raise ValueError(f"invalid camera_info K={K.ravel().tolist()} size {msg.width}x{msg.height}: {err}") from err
    d = np.asarray(msg.d, dtype=float)
    if not np.all(np.isfinite(d)):
        raise ValueError(f"camera_info distortion d={d.tolist()} is not finite")
    model = msg.distortion_model.strip()
    if int(msg.binning_x) > 1 or int(msg.binning_y) > 1:
        raise ValueError(f"camera_info binning {msg.binning_x}x{msg.binning_y} is not supported")
    roi = msg.roi
    if roi.width or roi.height:
        if (roi.x_offset, roi.y_offset, roi.width, roi.height) != (0, 0, msg.width, msg.height):
            raise ValueError(f"camera_info roi {roi.x_offset},{roi.y_offset} {roi.width}x{roi.height} is not supported")
    if np.any(d != 0.0):
        if model not in DISTORTION_MODELS:
            raise ValueError(f"unsupported distortion model {model!r}: expected one of {', '.join(DISTORTION_MODELS)}")
        need = {"plumb_bob": (5,), "rational_polynomial": (8,), "equidistant": (4,)}[model]
        if model == "plumb_bob" and d.size in (4, 8, 12, 14):  # OpenCV accepts these lengths too
            need = (d.size,)
        if d.size not in need:
            raise ValueError(f"distortion model {model!r} expects {need[0]} coefficients, got d={d.tolist()}")
    elif model and model not in DISTORTION_MODELS and model != "none":
        raise ValueError(f"unsupported distortion model {model!r}: expected one of {', '.join(DISTORTION_MODELS)}")
    return CameraModel(camera=cam, distortion_model=model or "plumb_bob", d=d, frame_id=msg.header.frame_id)


# --------------------------------------------------------------------------- poses
def _check_quat(x: float, y: float, z: float, w: float, what: str) -> np.ndarray:
    q = np.array([x, y, z, w], dtype=float)
    if not np.all(np.isfinite(q)):
        raise ValueError(f"{what}: quaternion (x, y, z, w) = {q.tolist()} is not finite")
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > QUAT_NORM_TOL:
        raise ValueError(f"{what}: quaternion (x, y, z, w) = {q.tolist()} has norm {n:.6f}, not 1")
    return q / n


def pose_msg_to_matrix(pose: Pose, what: str = "pose") -> np.ndarray:
    """geometry_msgs/Pose -> (4, 4) ``parent_from_child``; raises ValueError on NaN or a non-unit quaternion."""
    p = np.array([pose.position.x, pose.position.y, pose.position.z], dtype=float)
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{what}: position {p.tolist()} is not finite")
    o = pose.orientation
    q = _check_quat(o.x, o.y, o.z, o.w, what)
    return pose_from_pq(p, q)


def matrix_to_pose_msg(T: np.ndarray) -> Pose:
    """(4, 4) ``parent_from_child`` -> geometry_msgs/Pose (quaternion x, y, z, w with w >= 0)."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"expected a finite (4, 4) pose, got shape {T.shape}")
    p, q = pose_to_pq(T)
    msg = Pose()
    msg.position.x, msg.position.y, msg.position.z = (float(v) for v in p)
    msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = (float(v) for v in q)
    return msg


def pose_with_cov_from_msg(msg: PoseWithCovarianceStamped, what: str = "pose") -> tuple[int, str, np.ndarray, np.ndarray | None]:
    """PoseWithCovarianceStamped -> (stamp ns, frame_id, (4, 4) pose, (6, 6) covariance or None).

    An all-zero covariance means "unknown" and gives None; a non-finite or non-symmetric one
    raises ValueError.
    """
    T = pose_msg_to_matrix(msg.pose.pose, what)
    cov = np.asarray(msg.pose.covariance, dtype=float).reshape(6, 6)
    if not np.all(np.isfinite(cov)):
        raise ValueError(f"{what}: covariance is not finite: {cov.ravel().tolist()}")
    if not np.any(cov):
        cov_out = None
    else:
        if not np.allclose(cov, cov.T, rtol=1e-6, atol=1e-9):
            raise ValueError(f"{what}: covariance is not symmetric: {cov.ravel().tolist()}")
        cov_out = cov
    return stamp_to_ns(msg.header.stamp), msg.header.frame_id, T, cov_out


def pose_with_cov_to_msg(T: np.ndarray, cov: np.ndarray, stamp_ns: int, frame_id: str) -> PoseWithCovarianceStamped:
    """(4, 4) pose and (6, 6) covariance -> PoseWithCovarianceStamped (row-major 36 floats)."""
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (6, 6) or not np.all(np.isfinite(cov)):
        raise ValueError(f"expected a finite (6, 6) covariance, got shape {cov.shape}")
    msg = PoseWithCovarianceStamped()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.pose.pose = matrix_to_pose_msg(T)
    msg.pose.covariance = cov.reshape(36).astype(float)
    return msg


def odometry_to_matrix(msg: Odometry) -> tuple[int, str, str, np.ndarray]:
    """nav_msgs/Odometry -> (stamp ns, frame_id, child_frame_id, (4, 4) ``odom_from_base``)."""
    T = pose_msg_to_matrix(msg.pose.pose, "odometry")
    return stamp_to_ns(msg.header.stamp), msg.header.frame_id, msg.child_frame_id, T


def poses_to_pose_array(T: np.ndarray, stamp_ns: int, frame_id: str) -> PoseArray:
    """(N, 4, 4) poses -> geometry_msgs/PoseArray."""
    T = np.asarray(T, dtype=float).reshape(-1, 4, 4)
    msg = PoseArray()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    p, q = pose_to_pq(T)
    for pi, qi in zip(p, q):
        m = Pose()
        m.position.x, m.position.y, m.position.z = (float(v) for v in pi)
        m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w = (float(v) for v in qi)
        msg.poses.append(m)
    return msg


# --------------------------------------------------------------------------- diagnostics
def diagnostic_status(name: str, level: int | bytes, message: str, hardware_id: str = "",
                      values: Mapping[str, Any] | Iterable[tuple[str, Any]] = ()) -> DiagnosticStatus:
    """A DiagnosticStatus with ``values`` as KeyValue strings (floats with 6 significant digits).

    ``level``: DiagnosticStatus.OK / WARN / ERROR / STALE (int or bytes).
    """
    st = DiagnosticStatus()
    st.level = level if isinstance(level, bytes) else bytes([int(level)])
    st.name, st.message, st.hardware_id = name, message, hardware_id
    items = values.items() if isinstance(values, Mapping) else values
    for k, v in items:
        if isinstance(v, float):
            s = f"{v:.6g}"
        elif isinstance(v, bool):
            s = "true" if v else "false"
        else:
            s = str(v)
        st.values.append(KeyValue(key=str(k), value=s))
    return st
