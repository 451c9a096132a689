"""ROS message <-> array conversions, pinned with independently computed values."""
import io
import math

import numpy as np
import pytest

pytest.importorskip("rclpy")

from builtin_interfaces.msg import Time  # noqa: E402
from diagnostic_msgs.msg import DiagnosticStatus  # noqa: E402
from geometry_msgs.msg import Pose, PoseWithCovarianceStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage, Image  # noqa: E402

from mcloc_ros.ros import conversions as cv  # noqa: E402


def _pattern(h=6, w=5):
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)


def _image_msg(arr: np.ndarray, encoding: str, pad: int = 0) -> Image:
    h, w = arr.shape[:2]
    ch = 1 if arr.ndim == 2 else arr.shape[2]
    rows = arr.reshape(h, w * ch)
    padded = np.zeros((h, w * ch + pad), dtype=np.uint8)
    padded[:, : w * ch] = rows
    padded[:, w * ch:] = 77  # garbage in the padding must be ignored
    return Image(height=h, width=w, encoding=encoding, step=w * ch + pad, data=padded.tobytes())


# ----------------------------------------------------------------------------- stamps
def test_stamps_round_trip():
    t = cv.ns_to_stamp(1_500_000_001)
    assert (t.sec, t.nanosec) == (1, 500_000_001)
    assert cv.stamp_to_ns(Time(sec=12, nanosec=7)) == 12_000_000_007
    with pytest.raises(ValueError, match="-5"):
        cv.ns_to_stamp(-5)


# ----------------------------------------------------------------------------- images
@pytest.mark.parametrize("pad", [0, 3])
def test_image_encodings(pad):
    rgb = _pattern()
    assert np.array_equal(cv.image_to_rgb(_image_msg(rgb, "rgb8", pad)), rgb)
    assert np.array_equal(cv.image_to_rgb(_image_msg(rgb[..., ::-1].copy(), "bgr8", pad)), rgb)
    alpha = np.full(rgb.shape[:2] + (1,), 9, dtype=np.uint8)
    assert np.array_equal(cv.image_to_rgb(_image_msg(np.concatenate([rgb, alpha], -1), "rgba8", pad)), rgb)
    assert np.array_equal(cv.image_to_rgb(_image_msg(np.concatenate([rgb[..., ::-1], alpha], -1), "bgra8", pad)), rgb)
    mono = rgb[..., 0].copy()
    out = cv.image_to_rgb(_image_msg(mono, "mono8", pad))
    assert out.shape == rgb.shape and all(np.array_equal(out[..., c], mono) for c in range(3))


def _info_p(w, h, P):
    m = CameraInfo(width=w, height=h, distortion_model="plumb_bob")
    m.k = np.array([500.0, 0, 10, 0, 500, 10, 0, 0, 1])
    m.d = [-0.3, 0.1, 0.0, 0.0, 0.0]
    m.p = np.asarray(P, dtype=float)
    return m


def test_16_bit_encodings_and_endianness():
    v = np.array([[0, 257, 32896], [65535, 1000, 40000]], dtype=np.uint16)  # (2, 3) mono16
    want = np.round(v * 255.0 / 65535.0).astype(np.uint8)  # cv_bridge's 16 -> 8 bit scaling
    assert want.tolist() == [[0, 1, 128], [255, 4, 156]]
    for big in (False, True):
        raw = v.astype(">u2" if big else "<u2").tobytes()
        msg = Image(height=2, width=3, encoding="mono16", step=6, is_bigendian=big, data=raw)
        out = cv.image_to_rgb(msg, use_cv_bridge=False)
        assert out.dtype == np.uint8 and all(np.array_equal(out[..., c], want) for c in range(3))
    rgb16 = np.stack([v, v // 2, 65535 - v], axis=-1)
    bgr = np.ascontiguousarray(rgb16[..., ::-1]).astype(">u2").tobytes()
    msg = Image(height=2, width=3, encoding="bgr16", step=18, is_bigendian=True, data=bgr)
    assert np.array_equal(cv.image_to_rgb(msg, use_cv_bridge=False), np.round(rgb16 * 255.0 / 65535.0).astype(np.uint8))


def _mosaic(rgb, pattern):
    # Sample each pixel's channel by the 2x2 pattern: pattern[0:2] is row 0, pattern[2:4] row 1.
    h, w, _ = rgb.shape
    ch = {"r": 0, "g": 1, "b": 2}
    out = np.zeros((h, w), dtype=rgb.dtype)
    for y in range(h):
        for x in range(w):
            out[y, x] = rgb[y, x, ch[pattern[2 * (y % 2) + (x % 2)]]]
    return out


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_bayer_patterns(pattern):
    h, w = 10, 12
    colour = np.array([210, 120, 40], dtype=np.uint8)
    flat = np.broadcast_to(colour, (h, w, 3)).copy()
    raw = _mosaic(flat, pattern)
    msg = Image(height=h, width=w, encoding=f"bayer_{pattern}8", step=w, data=raw.tobytes())
    out = cv.image_to_rgb(msg, use_cv_bridge=False)
    assert np.abs(out[2:-2, 2:-2].astype(int) - colour).max() <= 1  # a wrong pattern swaps red and blue
    raw16 = _mosaic(flat.astype(np.uint16) * 257, pattern)  # 8-bit value v is 257 v in 16 bit
    msg16 = Image(height=h, width=w, encoding=f"bayer_{pattern}16", step=2 * w, data=raw16.astype("<u2").tobytes())
    assert np.abs(cv.image_to_rgb(msg16, use_cv_bridge=False)[2:-2, 2:-2].astype(int) - colour).max() <= 1


def _bt601(y, u, v):
    # ITU-R BT.601, video range: the YUV -> RGB of V4L2 / OpenCV, written out here.
    c, d, e = y - 16.0, u - 128.0, v - 128.0
    rgb = np.stack([1.164 * c + 1.596 * e, 1.164 * c - 0.392 * d - 0.813 * e, 1.164 * c + 2.017 * d], axis=-1)
    return np.clip(np.round(rgb), 0, 255)


def test_yuv_encodings():
    Y = np.array([[30, 90, 150, 220], [60, 120, 180, 235]], dtype=np.uint8)   # (2, 4)
    U = np.array([[100, 170], [128, 60]], dtype=np.uint8)                      # per pixel pair
    V = np.array([[200, 90], [128, 140]], dtype=np.uint8)
    want = _bt601(Y.astype(float), np.repeat(U, 2, axis=1).astype(float), np.repeat(V, 2, axis=1).astype(float))
    uyvy = np.stack([U, Y[:, 0::2], V, Y[:, 1::2]], axis=-1).reshape(2, 8)    # U0 Y0 V0 Y1
    yuyv = np.stack([Y[:, 0::2], U, Y[:, 1::2], V], axis=-1).reshape(2, 8)    # Y0 U0 Y1 V0
    for enc, rows in (("yuv422", uyvy), ("uyvy", uyvy), ("yuv422_yuy2", yuyv), ("yuyv", yuyv)):
        padded = np.concatenate([rows, np.full((2, 4), 7, np.uint8)], axis=1)
        msg = Image(height=2, width=4, encoding=enc, step=12, data=padded.tobytes())
        out = cv.image_to_rgb(msg, use_cv_bridge=False).astype(int)
        assert np.abs(out - want).max() <= 2, (enc, out.tolist(), want.tolist())
    # 4:2:0 semi-planar: one (U, V) per 2x2 block; NV21 interleaves V first, NV12 U first.
    Yb = np.array([[30, 90, 150, 220], [60, 120, 180, 235]], dtype=np.uint8)
    u, v = np.array([100, 170], np.uint8), np.array([200, 90], np.uint8)
    want = _bt601(Yb.astype(float), np.repeat(u, 2)[None].astype(float), np.repeat(v, 2)[None].astype(float))
    for enc, uv in (("nv21", np.stack([v, u], -1)), ("nv12", np.stack([u, v], -1))):
        data = np.concatenate([Yb.ravel(), uv.ravel()])
        msg = Image(height=2, width=4, encoding=enc, step=4, data=data.tobytes())
        out = cv.image_to_rgb(msg, use_cv_bridge=False).astype(int)
        assert np.abs(out - want).max() <= 2, (enc, out.tolist(), want.tolist())
    with pytest.raises(ValueError, match="odd"):
        cv.image_to_rgb(Image(height=2, width=3, encoding="yuv422", step=6, data=bytes(12)), use_cv_bridge=False)


@pytest.mark.skipif(not cv.HAVE_CV_BRIDGE, reason="cv_bridge (ROS 2) is not among the wheels here; the own "
                    "conversion is used and tested instead")
def test_cv_bridge_path_matches_the_own_conversion():
    rgb = _pattern(6, 8)
    for enc, arr in (("rgb8", rgb), ("bgr8", rgb[..., ::-1].copy()), ("mono8", rgb[..., 0].copy())):
        msg = _image_msg(arr, enc, pad=0)
        assert np.array_equal(cv.image_to_rgb(msg, use_cv_bridge=True), cv.image_to_rgb(msg, use_cv_bridge=False))


def test_no_cv_bridge_is_a_clear_error():
    if cv.HAVE_CV_BRIDGE:
        pytest.skip("cv_bridge imports here")
    with pytest.raises(ValueError, match="cv_bridge"):
        cv.image_to_rgb(_image_msg(_pattern(), "rgb8"), use_cv_bridge=True)


def test_rectified_input_uses_p_and_no_distortion():
    m = _info_p(20, 16, [400.0, 0, 9.5, 0, 0, 410.0, 7.5, 0, 0, 0, 1, 0])
    raw = cv.camera_model_from_info(m)
    assert raw.distorted and raw.camera.fx == 500.0
    rect = cv.camera_model_from_info(m, rectified=True)
    c = rect.camera
    assert (c.fx, c.fy, c.cx, c.cy, c.width, c.height) == (400.0, 410.0, 9.5, 7.5, 20, 16) and not rect.distorted
    img = _pattern(16, 20)
    assert rect.undistort(img) is img
    with pytest.raises(ValueError, match="P="):
        cv.camera_model_from_info(_info_p(20, 16, [0.0] * 12), rectified=True)


def test_image_errors_name_the_value():
    rgb = _pattern()
    with pytest.raises(ValueError, match="16UC1"):
        cv.image_to_rgb(_image_msg(rgb, "16UC1"))
    short = _image_msg(rgb, "rgb8")
    short.data = short.data[:-10]
    with pytest.raises(ValueError, match="bytes"):
        cv.image_to_rgb(short)
    bad_step = _image_msg(rgb, "rgb8")
    bad_step.step = 4
    with pytest.raises(ValueError, match="step 4"):
        cv.image_to_rgb(bad_step)


def test_compressed_png_and_bad_data():
    from PIL import Image as PILImage

    rgb = _pattern(8, 9)
    buf = io.BytesIO()
    PILImage.fromarray(rgb).save(buf, format="PNG")
    msg = CompressedImage(format="rgb8; png compressed bgr8", data=buf.getvalue())
    assert np.array_equal(cv.compressed_to_rgb(msg), rgb)
    with pytest.raises(ValueError, match="cannot decode"):
        cv.compressed_to_rgb(CompressedImage(format="jpeg", data=b"not an image"))


def test_rgb_to_image_round_trip():
    rgb = _pattern()
    msg = cv.rgb_to_image(rgb, 3_000_000_000, "cam")
    assert msg.header.frame_id == "cam" and msg.header.stamp.sec == 3
    assert np.array_equal(cv.image_to_rgb(msg), rgb)


# ----------------------------------------------------------------------------- camera models
def _info(w=64, h=48, fx=50.0, fy=52.0, cx=31.5, cy=23.5, model="plumb_bob", d=()):
    m = CameraInfo(width=w, height=h, distortion_model=model)
    m.k = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=float)
    m.d = [float(v) for v in d]
    return m


def test_camera_info_pinhole():
    model = cv.camera_model_from_info(_info())
    c = model.camera
    assert (c.fx, c.fy, c.cx, c.cy, c.width, c.height) == (50.0, 52.0, 31.5, 23.5, 64, 48)
    assert not model.distorted
    img = _pattern(48, 64)
    assert model.undistort(img) is img


def _plumb_bob(x, y, k1, k2, p1, p2, k3):
    # Brown-Conrady, written out from the OpenCV documentation's formula.
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def _equidistant(x, y, k1, k2, k3, k4):
    r = math.hypot(x, y)
    th = math.atan(r)
    thd = th * (1 + k1 * th ** 2 + k2 * th ** 4 + k3 * th ** 6 + k4 * th ** 8)
    return x * thd / r, y * thd / r


@pytest.mark.parametrize("model,d,distort", [
    ("plumb_bob", (-0.25, 0.08, 0.002, -0.001, 0.0), _plumb_bob),
    ("rational_polynomial", (-0.25, 0.08, 0.002, -0.001, 0.0, 0.0, 0.0, 0.0), lambda x, y, *k: _plumb_bob(x, y, *k[:5])),
    ("equidistant", (0.05, -0.01, 0.0, 0.0), _equidistant),
])
def test_undistortion_moves_a_dot_to_its_ideal_pixel(model, d, distort):
    w, h, f, cx, cy = 160, 120, 100.0, 79.5, 59.5
    cam = cv.camera_model_from_info(_info(w, h, f, f, cx, cy, model, d))
    assert cam.distorted
    # An ideal (pinhole) point; where the lens puts it, by the model's formula.
    u, v = 130.0, 25.0
    x, y = (u - cx) / f, (v - cy) / f
    xd, yd = distort(x, y, *d)
    ud, vd = f * xd + cx, f * yd + cy
    img = np.zeros((h, w, 3), dtype=np.uint8)
    yy, xx = np.mgrid[0:h, 0:w]
    img[(xx - ud) ** 2 + (yy - vd) ** 2 <= 2.0 ** 2] = 255
    und = cam.undistort(img).astype(float)[..., 0]
    assert und.sum() > 0
    cu, cvv = (und * xx).sum() / und.sum(), (und * yy).sum() / und.sum()
    assert abs(cu - u) < 0.7 and abs(cvv - v) < 0.7, (cu, cvv, ud, vd)
    assert math.hypot(ud - u, vd - v) > 5  # the distortion did move it


def test_camera_info_rejects_unsupported():
    with pytest.raises(ValueError, match="kannala"):
        cv.camera_model_from_info(_info(model="kannala", d=(0.1, 0, 0, 0)))
    with pytest.raises(ValueError, match="expects 5"):
        cv.camera_model_from_info(_info(model="plumb_bob", d=(0.1, 0.0)))
    with pytest.raises(ValueError, match="K="):
        cv.camera_model_from_info(_info(fx=0.0))
    m = _info()
    m.binning_x = 2
    with pytest.raises(ValueError, match="binning"):
        cv.camera_model_from_info(m)


# ----------------------------------------------------------------------------- poses
def _pose(p, q):
    m = Pose()
    m.position.x, m.position.y, m.position.z = p
    m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w = q
    return m


def test_pose_quaternion_convention():
    s = math.sqrt(0.5)
    T = cv.pose_msg_to_matrix(_pose((1.0, 2.0, 3.0), (0.0, 0.0, s, s)))  # 90 deg about z
    expected = np.array([[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]], dtype=float)
    assert np.allclose(T, expected, atol=1e-12)
    back = cv.matrix_to_pose_msg(T)
    assert np.allclose([back.orientation.x, back.orientation.y, back.orientation.z, back.orientation.w], [0, 0, s, s])
    assert (back.position.x, back.position.y, back.position.z) == (1.0, 2.0, 3.0)


def test_pose_validation_names_the_value():
    with pytest.raises(ValueError, match="nan"):
        cv.pose_msg_to_matrix(_pose((0.0, 0.0, 0.0), (float("nan"), 0.0, 0.0, 1.0)))
    with pytest.raises(ValueError, match="norm 2.0"):
        cv.pose_msg_to_matrix(_pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 2.0)))
    with pytest.raises(ValueError, match="inf"):
        cv.pose_msg_to_matrix(_pose((float("inf"), 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)))
    # within the tolerance is accepted (and normalised)
    T = cv.pose_msg_to_matrix(_pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0005)))
    assert np.allclose(T, np.eye(4))


def test_pose_with_covariance_layout_and_round_trip():
    T = np.eye(4)
    T[:3, 3] = [4.0, 5.0, 6.0]
    A = np.arange(36, dtype=float).reshape(6, 6)
    cov = A @ A.T + np.eye(6)
    msg = cv.pose_with_cov_to_msg(T, cov, 2_250_000_000, "map")
    assert msg.header.frame_id == "map" and (msg.header.stamp.sec, msg.header.stamp.nanosec) == (2, 250_000_000)
    # row-major: element (row 1, col 4) = x/rot_y... sits at 1 * 6 + 4
    assert msg.pose.covariance[1 * 6 + 4] == cov[1, 4]
    stamp, frame, T2, cov2 = cv.pose_with_cov_from_msg(msg)
    assert stamp == 2_250_000_000 and frame == "map"
    assert np.allclose(T2, T) and np.array_equal(cov2, cov)
    zero = PoseWithCovarianceStamped()
    zero.pose.pose.orientation.w = 1.0
    assert cv.pose_with_cov_from_msg(zero)[3] is None
    asym = cv.pose_with_cov_to_msg(T, np.eye(6), 0, "map")
    asym.pose.covariance[1] = 0.5
    with pytest.raises(ValueError, match="symmetric"):
        cv.pose_with_cov_from_msg(asym)


def test_odometry_and_pose_array():
    s = math.sqrt(0.5)
    od = Odometry()
    od.header.frame_id, od.child_frame_id = "odom", "base"
    od.header.stamp = Time(sec=1, nanosec=2)
    od.pose.pose = _pose((1.0, 0.0, 0.0), (s, 0.0, 0.0, s))  # 90 deg about x
    stamp, frame, child, T = cv.odometry_to_matrix(od)
    assert (stamp, frame, child) == (1_000_000_002, "odom", "base")
    assert np.allclose(T[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
    poses = np.stack([T, np.eye(4)])
    arr = cv.poses_to_pose_array(poses, 5, "map")
    assert len(arr.poses) == 2 and arr.header.frame_id == "map"
    assert np.allclose(cv.pose_msg_to_matrix(arr.poses[0]), T)


def test_transform_round_trip():
    s = math.sqrt(0.5)
    T = cv.pose_msg_to_matrix(_pose((1.0, -2.0, 0.5), (0.0, 0.0, s, s)))
    msg = cv.transform_to_msg(T, 7_000_000_123, "map", "odom")
    assert (msg.header.frame_id, msg.child_frame_id) == ("map", "odom")
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (7, 123)
    assert (msg.transform.translation.x, msg.transform.translation.y) == (1.0, -2.0)
    assert np.allclose([msg.transform.rotation.z, msg.transform.rotation.w], [s, s])
    assert np.allclose(cv.transform_msg_to_matrix(msg.transform), T)
    msg.transform.rotation.w = 3.0
    with pytest.raises(ValueError, match="norm"):
        cv.transform_msg_to_matrix(msg.transform)


def test_diagnostic_status():
    st = cv.diagnostic_status("n", DiagnosticStatus.WARN, "lost", "hw", {"score": 0.123456789, "ok": True, "n": 3})
    assert st.level == DiagnosticStatus.WARN and st.message == "lost" and st.hardware_id == "hw"
    assert {kv.key: kv.value for kv in st.values} == {"score": "0.123457", "ok": "true", "n": "3"}
    assert cv.diagnostic_status("n", 2, "x").level == DiagnosticStatus.ERROR
