"""ROS 2 messages <-> arrays: images, camera models, poses with covariance, odometry,
transforms, stamps. The only module besides the node that knows message types.

Convention:
    * Poses are (4, 4) ``parent_from_child`` matrices (``map_from_cam``, ``odom_from_base``);
      ``geometry_msgs/Quaternion`` is (x, y, z, w), checked finite and of unit norm.
    * Pose covariances are (6, 6), row-major (x, y, z, rot_x, rot_y, rot_z), m^2 and rad^2,
      rotations about the fixed parent axes (REP-103, as in AMCL / robot_localization).
    * Images come out as (H, W, 3) uint8 RGB (16-bit data scaled by 255 / 65535, as
      cv_bridge does); CameraInfo gives an OpenCV pinhole
      :class:`~mcloc_ros.geometry.Camera` plus an optional undistortion map.
    * Stamps are integer nanoseconds.

Images go through cv_bridge when it imports (a full ROS install), else through the own
conversion below (``IMAGE_ENCODINGS``: rgb / bgr / rgba / bgra / mono in 8 and 16 bit, the
four Bayer patterns in 8 and 16 bit, yuv422 (= uyvy), yuv422_yuy2 (= yuyv), nv21, nv12;
``is_bigendian`` honoured).

Every converter that reads a message validates it and raises ``ValueError`` naming the bad
value, so that the node can log it, count it in diagnostics and keep running.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

import numpy as np

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import Pose, PoseArray, PoseWithCovarianceStamped, Transform, TransformStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from ..geometry import Camera, pose_from_pq, pose_to_pq

try:  # a full ROS 2 install; not among the wheels here
    from cv_bridge import CvBridge, CvBridgeError
except ImportError:
    CvBridge = None
    CvBridgeError = Exception
HAVE_CV_BRIDGE = CvBridge is not None

__all__ = [
    "QUAT_NORM_TOL",
    "IMAGE_ENCODINGS",
    "HAVE_CV_BRIDGE",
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
    "transform_to_msg",
    "transform_msg_to_matrix",
    "diagnostic_status",
]

QUAT_NORM_TOL = 1e-3
# encoding -> (channels, bytes per channel, channel order to get RGB); ROS sensor_msgs names.
_PLAIN: dict[str, tuple[int, int, tuple[int, ...]]] = {
    "rgb8": (3, 1, (0, 1, 2)), "bgr8": (3, 1, (2, 1, 0)), "rgba8": (4, 1, (0, 1, 2)), "bgra8": (4, 1, (2, 1, 0)),
    "mono8": (1, 1, (0, 0, 0)),
    "rgb16": (3, 2, (0, 1, 2)), "bgr16": (3, 2, (2, 1, 0)), "rgba16": (4, 2, (0, 1, 2)), "bgra16": (4, 2, (2, 1, 0)),
    "mono16": (1, 2, (0, 0, 0)),
}
# Bayer pattern (first two rows, left to right) -> OpenCV code (OpenCV names the pattern by
# the second row's second and third pixels: ROS rggb is OpenCV's BayerBG).
_BAYER = {"rggb": "BayerBG", "bggr": "BayerRG", "gbrg": "BayerGR", "grbg": "BayerGB"}
# packed 4:2:2 -> OpenCV suffix; ROS "yuv422" is UYVY (U0 Y0 V0 Y1), "yuv422_yuy2" is YUYV.
_YUV422 = {"yuv422": "UYVY", "uyvy": "UYVY", "yuv422_yuy2": "YUYV", "yuyv": "YUYV"}
_YUV420SP = {"nv21": "NV21", "nv12": "NV12"}
IMAGE_ENCODINGS: tuple[str, ...] = (tuple(_PLAIN) + tuple(f"bayer_{p}{b}" for p in _BAYER for b in (8, 16))
                                    + tuple(_YUV422) + tuple(_YUV420SP))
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
def image_to_rgb(msg: Image, use_cv_bridge: bool | None = None) -> np.ndarray:
    """sensor_msgs/Image (any of ``IMAGE_ENCODINGS``, any row padding) -> (H, W, 3) uint8 RGB.

    ``use_cv_bridge``: None = when cv_bridge imports; its errors become ValueError too.
    """
    if use_cv_bridge or (use_cv_bridge is None and HAVE_CV_BRIDGE):
        if not HAVE_CV_BRIDGE:
            raise ValueError("use_cv_bridge=True but cv_bridge does not import")
        try:
            return np.ascontiguousarray(_bridge().imgmsg_to_cv2(msg, desired_encoding="rgb8"), dtype=np.uint8)
        except (CvBridgeError, TypeError, ValueError) as err:
            raise ValueError(f"cv_bridge cannot convert image encoding {msg.encoding!r} to rgb8: {err}") from err
    return _own_image_to_rgb(msg)


_BRIDGE = None


def _bridge():
    global _BRIDGE
    if _BRIDGE is None:
        _BRIDGE = CvBridge()
    return _BRIDGE


def _rows(msg: Image, row_bytes: int, n_rows: int) -> np.ndarray:
    """The (n_rows, row_bytes) uint8 view of an image's data without the row padding."""
    step = int(msg.step)
    if step < row_bytes:
        raise ValueError(f"image step {step} is smaller than the {row_bytes} bytes a row of {msg.width} px "
                         f"{msg.encoding} needs")
    try:
        data = np.frombuffer(msg.data, dtype=np.uint8)
    except TypeError:  # a list
        data = np.asarray(msg.data, dtype=np.uint8)
    need = step * (n_rows - 1) + row_bytes
    if data.size < need:
        raise ValueError(f"image data has {data.size} bytes, {msg.width}x{msg.height} {msg.encoding} with step "
                         f"{step} needs {step * n_rows}")
    return np.lib.stride_tricks.as_strided(data, shape=(n_rows, row_bytes), strides=(step, 1))


def _to8(a: np.ndarray) -> np.ndarray:
    """uint16 -> uint8 scaled by 255 / 65535 and rounded (cv_bridge's 16 -> 8 bit conversion)."""
    return np.round(a.astype(np.float32) * np.float32(255.0 / 65535.0)).astype(np.uint8)


def _own_image_to_rgb(msg: Image) -> np.ndarray:
    import cv2

    enc = msg.encoding.lower().strip()
    h, w = int(msg.height), int(msg.width)
    if h <= 0 or w <= 0:
        raise ValueError(f"empty image {w}x{h}")
    big = bool(msg.is_bigendian)
    u16 = np.dtype(">u2" if big else "<u2")
    if enc in _PLAIN:
        ch, nb, order = _PLAIN[enc]
        rows = np.ascontiguousarray(_rows(msg, w * ch * nb, h))
        px = rows.view(u16).reshape(h, w, ch).astype(np.uint16) if nb == 2 else rows.reshape(h, w, ch)
        rgb = px[..., list(order)]
        return np.ascontiguousarray(_to8(rgb) if nb == 2 else rgb)
    if enc.startswith("bayer_") and enc[6:10] in _BAYER and enc[10:] in ("8", "16"):
        nb = 2 if enc.endswith("16") else 1
        rows = np.ascontiguousarray(_rows(msg, w * nb, h))
        raw = rows.view(u16).reshape(h, w).astype(np.uint16) if nb == 2 else rows.reshape(h, w)
        rgb = cv2.cvtColor(raw, getattr(cv2, f"COLOR_{_BAYER[enc[6:10]]}2RGB"))
        return np.ascontiguousarray(_to8(rgb) if nb == 2 else rgb)
    if enc in _YUV422:
        if w % 2:
            raise ValueError(f"{enc} image width {w} is odd; 4:2:2 needs pairs of pixels")
        rows = np.ascontiguousarray(_rows(msg, 2 * w, h)).reshape(h, w, 2)
        return cv2.cvtColor(rows, getattr(cv2, f"COLOR_YUV2RGB_{_YUV422[enc]}"))
    if enc in _YUV420SP:
        if w % 2 or h % 2:
            raise ValueError(f"{enc} image size {w}x{h} is odd; 4:2:0 needs even sizes")
        planes = np.ascontiguousarray(_rows(msg, w, h + h // 2))
        return cv2.cvtColor(planes, getattr(cv2, f"COLOR_YUV2RGB_{_YUV420SP[enc]}"))
    raise ValueError(f"unsupported image encoding {msg.encoding!r}: expected one of {', '.join(IMAGE_ENCODINGS)}")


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


def camera_model_from_info(msg: CameraInfo, rectified: bool = False) -> CameraModel:
    """sensor_msgs/CameraInfo -> :class:`CameraModel` (K, size, distortion).

    Supported distortion models: plumb_bob (k1, k2, p1, p2, k3), rational_polynomial
    (k1, k2, p1, p2, k3..k6) and equidistant (fisheye k1..k4); an empty model with all-zero
    ``d`` is a pinhole. Binning and ROI are not supported. ``rectified``: the image is
    already rectified (``image_rect`` of image_proc): the intrinsics are P's left 3x3 and
    there is no distortion.
    """
    if rectified:
        P = np.asarray(msg.p, dtype=float).reshape(3, 4)
        try:
            cam = Camera.from_K(P[:, :3], int(msg.width), int(msg.height))
        except ValueError as err:
            raise ValueError(f"invalid camera_info P={P.ravel().tolist()} (rectified_input) size "
                             f"{msg.width}x{msg.height}: {err}") from err
        if int(msg.binning_x) > 1 or int(msg.binning_y) > 1:
            raise ValueError(f"camera_info binning {msg.binning_x}x{msg.binning_y} is not supported")
        return CameraModel(camera=cam, distortion_model="none", d=np.zeros(0), frame_id=msg.header.frame_id)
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


def transform_to_msg(T: np.ndarray, stamp_ns: int, frame_id: str, child_frame_id: str) -> TransformStamped:
    """(4, 4) ``frame_from_child`` -> geometry_msgs/TransformStamped (as tf2 broadcasts it)."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"expected a finite (4, 4) transform, got shape {T.shape}")
    p, q = pose_to_pq(T)
    msg = TransformStamped()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id, msg.child_frame_id = frame_id, child_frame_id
    msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = (float(v) for v in p)
    r = msg.transform.rotation
    r.x, r.y, r.z, r.w = (float(v) for v in q)
    return msg


def transform_msg_to_matrix(tf: Transform, what: str = "transform") -> np.ndarray:
    """geometry_msgs/Transform -> (4, 4); ValueError on NaN or a non-unit quaternion."""
    t = np.array([tf.translation.x, tf.translation.y, tf.translation.z], dtype=float)
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{what}: translation {t.tolist()} is not finite")
    r = tf.rotation
    return pose_from_pq(t, _check_quat(r.x, r.y, r.z, r.w, what))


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
