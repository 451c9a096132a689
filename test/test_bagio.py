"""bagio: real rosbag2 bags written by rosbags into tmp_path and read back."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from mcloc_ros import bagio
from mcloc_ros.geometry import Camera, look_at, pose_errors

CAM = Camera(120.0, 118.0, 79.5, 59.5, 160, 120)


def _sequence(n: int = 6, seed: int = 0) -> bagio.Sequence:
    rng = np.random.default_rng(seed)
    t0 = 1_700_000_000_123_456_789
    frames, odom, gt = [], [], []
    for i in range(n):
        stamp = t0 + i * 200_000_000
        eye = np.array([0.3 * i, 0.05 * i, 1.5])
        T = look_at(eye, eye + np.array([5.0, 1.0 - 0.2 * i, 0.0]))
        frames.append(bagio.BagFrame(stamp, rng.integers(0, 256, (CAM.height, CAM.width, 3), dtype=np.uint8),
                                     CAM, T))
        gt.append(bagio.PoseStamp(stamp, T))
    for i in range(2 * n - 1):  # odometry at twice the image rate
        stamp = t0 + i * 100_000_000
        eye = np.array([0.15 * i, 0.0, 1.5])
        odom.append(bagio.PoseStamp(stamp, look_at(eye, eye + np.array([5.0, 0.0, 0.0])),
                                    np.diag([1e-4 * (i + 1)] * 3 + [1e-5 * (i + 1)] * 3), bagio.ODOM_FRAME))
    A = rng.standard_normal((6, 6))
    prior_cov = A @ A.T * 0.01 + np.eye(6) * 1e-3
    priors = [bagio.PoseStamp(frames[0].stamp_ns, frames[0].gt_world_from_cam, prior_cov),
              bagio.PoseStamp(frames[n // 2].stamp_ns, frames[n // 2].gt_world_from_cam, prior_cov * 2)]
    return bagio.Sequence(frames, odom, priors, gt)


def _assert_poses_equal(a: list[bagio.PoseStamp], b: list[bagio.PoseStamp]) -> None:
    assert [p.stamp_ns for p in a] == [p.stamp_ns for p in b]
    assert [p.frame_id for p in a] == [p.frame_id for p in b]
    for pa, pb in zip(a, b):
        np.testing.assert_allclose(pa.world_from_cam, pb.world_from_cam, atol=1e-12)
        if pb.covariance is None:
            assert pa.covariance is None
        else:
            np.testing.assert_array_equal(pa.covariance, pb.covariance)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_round_trip_raw(tmp_path: Path, storage: str) -> None:
    seq = _sequence()
    path = bagio.write_sequence(tmp_path / "bag", seq, storage=storage)
    assert (path / "metadata.yaml").exists()
    suffix = ".mcap" if storage == "mcap" else ".db3"
    assert any(p.suffix == suffix for p in path.iterdir())

    # rosbags' own reader lists every topic with its type and count.
    with Reader(path) as reader:
        topics = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
        assert reader.message_count == 6 + 6 + 11 + 2 + 6
        # bag time equals header stamp, messages in time order.
        ts = bagio.get_typestore()
        times = []
        for conn, t, data in reader.messages():
            msg = ts.deserialize_cdr(data, conn.msgtype)
            assert t == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            times.append(t)
        assert times == sorted(times)
    assert topics == {
        bagio.IMAGE_TOPIC: ("sensor_msgs/msg/Image", 6),
        bagio.CAMERA_INFO_TOPIC: ("sensor_msgs/msg/CameraInfo", 6),
        bagio.ODOM_TOPIC: ("nav_msgs/msg/Odometry", 11),
        bagio.PRIOR_TOPIC: ("geometry_msgs/msg/PoseWithCovarianceStamped", 2),
        bagio.GT_TOPIC: ("geometry_msgs/msg/PoseStamped", 6),
    }

    back = bagio.read_sequence(path)
    assert len(back.frames) == len(seq.frames)
    for fa, fb in zip(back.frames, seq.frames):
        assert fa.stamp_ns == fb.stamp_ns
        assert fa.frame_id == bagio.CAMERA_FRAME
        np.testing.assert_array_equal(fa.rgb, fb.rgb)  # pixel exact
        assert fa.camera == fb.camera
        np.testing.assert_allclose(fa.gt_world_from_cam, fb.gt_world_from_cam, atol=1e-12)
    _assert_poses_equal(back.odom, seq.odom)
    assert all(o.child_frame_id == bagio.CAMERA_FRAME for o in back.odom)
    _assert_poses_equal(back.priors, seq.priors)
    _assert_poses_equal(back.ground_truth, seq.ground_truth)
    stamps, T = back.gt_arrays()
    assert stamps.shape == (6,) and T.shape == (6, 4, 4)


def test_message_fields_follow_conventions(tmp_path: Path) -> None:
    seq = _sequence(4)
    path = bagio.write_sequence(tmp_path / "bag", seq)
    ts = bagio.get_typestore()
    msgs: dict[str, list] = {}
    for m in bagio.iter_raw(path):
        msgs.setdefault(m.topic, []).append(ts.deserialize_cdr(m.data, m.msgtype))
    img = msgs[bagio.IMAGE_TOPIC][0]
    assert (img.encoding, img.step, img.width, img.height, img.header.frame_id) == (
        "rgb8", 3 * CAM.width, CAM.width, CAM.height, "camera_optical_frame")
    info = msgs[bagio.CAMERA_INFO_TOPIC][0]
    np.testing.assert_array_equal(info.k.reshape(3, 3), CAM.K)
    np.testing.assert_array_equal(info.p.reshape(3, 4)[:, :3], CAM.K)
    np.testing.assert_array_equal(info.r.reshape(3, 3), np.eye(3))
    assert info.distortion_model == "plumb_bob" and not np.any(info.d)
    odo = msgs[bagio.ODOM_TOPIC][1]
    assert (odo.header.frame_id, odo.child_frame_id) == ("odom", "camera_optical_frame")
    # The odometry poses move 0.15 m per 0.1 s along world x = camera z (forward): the twist
    # in the child (camera) frame is 1.5 m/s forward.
    np.testing.assert_allclose([odo.twist.twist.linear.x, odo.twist.twist.linear.y, odo.twist.twist.linear.z],
                               [0.0, 0.0, 1.5], atol=1e-9)
    prior = msgs[bagio.PRIOR_TOPIC][0]
    assert prior.header.frame_id == "map"
    np.testing.assert_array_equal(prior.pose.covariance.reshape(6, 6), seq.priors[0].covariance)
    assert msgs[bagio.GT_TOPIC][0].header.frame_id == "map"


def test_type_hashes_match_installed_ros_messages(tmp_path: Path) -> None:
    """The RIHS01 hashes in metadata.yaml are those of the installed ROS 2 message packages,
    so a real ``ros2 bag play`` and rclpy subscribers accept the types."""
    import yaml

    path = bagio.write_sequence(tmp_path / "bag", _sequence(2), image_format="png")
    meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9
    share = Path(__import__("sensor_msgs").__file__).parents[4] / "share"
    checked = 0
    for entry in meta["topics_with_message_count"]:
        md = entry["topic_metadata"]
        desc = share / f"{md['type']}.json"
        if not desc.exists():
            pytest.skip(f"no type description {desc}")
        hashes = {h["type_name"]: h["hash_string"] for h in json.loads(desc.read_text())["type_hashes"]}
        assert md["type_description_hash"] == hashes[md["type"]]
        assert md["offered_qos_profiles"][0]["reliability"] == "reliable"
        checked += 1
    assert checked == 5


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_compressed_png_exact_and_jpeg_close(tmp_path: Path, storage: str) -> None:
    seq = _sequence(3)
    # A smooth image so that JPEG is close to it.
    yy, xx = np.mgrid[0:CAM.height, 0:CAM.width]
    smooth = np.stack([xx * 255 // CAM.width, yy * 255 // CAM.height, (xx + yy) % 256], -1).astype(np.uint8)
    seq.frames[1].rgb = smooth
    png = bagio.write_sequence(tmp_path / "png", seq, storage=storage, image_format="png")
    assert set(bagio.bag_topics(png)) == {bagio.COMPRESSED_IMAGE_TOPIC, bagio.CAMERA_INFO_TOPIC,
                                          bagio.ODOM_TOPIC, bagio.PRIOR_TOPIC, bagio.GT_TOPIC}
    assert bagio.bag_topics(png)[bagio.COMPRESSED_IMAGE_TOPIC].msgtype == "sensor_msgs/msg/CompressedImage"
    back = bagio.read_sequence(png)
    for fa, fb in zip(back.frames, seq.frames):
        np.testing.assert_array_equal(fa.rgb, fb.rgb)
    ts = bagio.get_typestore()
    first = next(bagio.iter_raw(png, [bagio.COMPRESSED_IMAGE_TOPIC]))
    assert ts.deserialize_cdr(first.data, first.msgtype).format == "rgb8; png compressed bgr8"

    jpg = bagio.write_sequence(tmp_path / "jpg", seq, storage=storage, image_format="jpeg")
    back = bagio.read_sequence(jpg)
    err = np.abs(back.frames[1].rgb.astype(int) - smooth.astype(int))
    assert err.mean() < 3.0
    # Compression makes a smaller bag than raw.
    raw = bagio.write_sequence(tmp_path / "raw", seq, storage=storage)
    size = lambda p: sum(f.stat().st_size for f in p.iterdir())  # noqa: E731
    assert size(jpg) < size(raw)


def _write_raw_image_bag(path: Path, encoding: str, data: np.ndarray, width: int, height: int, step: int) -> None:
    ts = bagio.get_typestore()
    T = ts.types
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=5, nanosec=0), frame_id="cam")
    img = T["sensor_msgs/msg/Image"](header=header, height=height, width=width, encoding=encoding, is_bigendian=0,
                                     step=step, data=data.reshape(-1).astype(np.uint8))
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    info = T["sensor_msgs/msg/CameraInfo"](header=header, height=height, width=width, distortion_model="plumb_bob",
                                           d=np.zeros(5), k=np.array([50.0, 0, 3.5, 0, 50.0, 2.5, 0, 0, 1]),
                                           r=np.eye(3).reshape(9), p=np.zeros(12), binning_x=0, binning_y=0, roi=roi)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        ci = w.add_connection(bagio.IMAGE_TOPIC, "sensor_msgs/msg/Image", typestore=ts)
        cc = w.add_connection(bagio.CAMERA_INFO_TOPIC, "sensor_msgs/msg/CameraInfo", typestore=ts)
        w.write(ci, 5 * 10**9, ts.serialize_cdr(img, "sensor_msgs/msg/Image"))
        w.write(cc, 5 * 10**9, ts.serialize_cdr(info, "sensor_msgs/msg/CameraInfo"))


def test_unknown_encoding_named(tmp_path: Path) -> None:
    _write_raw_image_bag(tmp_path / "bag", "16UC1", np.zeros((6, 8, 2)), 8, 6, 16)
    with pytest.raises(bagio.BagError, match="16UC1"):
        bagio.read_sequence(tmp_path / "bag")


def test_bgr_and_mono_and_padded_rows(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    padded = np.zeros((6, 30), dtype=np.uint8)  # step 30 > 3 * 8
    padded[:, :24] = rgb[..., ::-1].reshape(6, 24)
    _write_raw_image_bag(tmp_path / "bgr", "bgr8", padded, 8, 6, 30)
    back = bagio.read_sequence(tmp_path / "bgr")
    np.testing.assert_array_equal(back.frames[0].rgb, rgb)
    assert back.frames[0].camera == Camera(50.0, 50.0, 3.5, 2.5, 8, 6)
    gray = rgb[..., 0]
    _write_raw_image_bag(tmp_path / "mono", "mono8", gray, 8, 6, 8)
    back = bagio.read_sequence(tmp_path / "mono")
    np.testing.assert_array_equal(back.frames[0].rgb, np.repeat(gray[..., None], 3, axis=2))


def test_errors_name_the_value(tmp_path: Path) -> None:
    seq = _sequence(2)
    path = bagio.write_sequence(tmp_path / "bag", seq)
    with pytest.raises(bagio.BagError, match="exists"):
        bagio.write_sequence(path, seq)
    bagio.write_sequence(path, seq, storage="sqlite3", overwrite=True)
    assert any(p.suffix == ".db3" for p in path.iterdir())
    assert not any(p.suffix == ".mcap" for p in path.iterdir())
    (tmp_path / "notabag").mkdir()
    (tmp_path / "notabag" / "precious.txt").write_text("keep")
    with pytest.raises(bagio.BagError, match="not a rosbag2"):
        bagio.write_sequence(tmp_path / "notabag", seq, overwrite=True)
    assert (tmp_path / "notabag" / "precious.txt").exists()
    with pytest.raises(bagio.BagError, match="'zip'"):
        bagio.write_sequence(tmp_path / "x", seq, storage="zip")  # type: ignore[arg-type]
    with pytest.raises(bagio.BagError, match="'tiff'"):
        bagio.write_sequence(tmp_path / "x", seq, image_format="tiff")  # type: ignore[arg-type]
    bad = _sequence(2)
    bad.frames[0].rgb = bad.frames[0].rgb[:-1]
    with pytest.raises(bagio.BagError, match="frame 0"):
        bagio.write_sequence(tmp_path / "x", bad)
    bad = _sequence(2)
    bad.priors[0].covariance = np.eye(5)
    with pytest.raises(bagio.BagError, match="prior 0"):
        bagio.write_sequence(tmp_path / "x", bad)
    assert not (tmp_path / "x").exists()  # nothing created on a validation error
    with pytest.raises(bagio.BagError, match="missing"):
        bagio.read_sequence(tmp_path / "missing")
    with pytest.raises(bagio.BagError, match="/nope"):
        bagio.read_poses(path, "/nope")
    with pytest.raises(bagio.BagError, match="sensor_msgs/msg/Image"):
        bagio.read_poses(path, bagio.IMAGE_TOPIC)


def test_read_poses_and_ground_truth_only_bag(tmp_path: Path) -> None:
    seq = _sequence(5)
    path = bagio.write_sequence(tmp_path / "gt", bagio.Sequence(ground_truth=seq.ground_truth))
    assert set(bagio.bag_topics(path)) == {bagio.GT_TOPIC}
    poses = bagio.read_poses(path, bagio.GT_TOPIC)
    t, r = pose_errors(np.array([p.world_from_cam for p in poses]), np.array([p.world_from_cam for p in seq.ground_truth]))
    assert t.max() < 1e-12 and r.max() < 1e-5
    odom = bagio.read_poses(bagio.write_sequence(tmp_path / "o", bagio.Sequence(odom=seq.odom)), bagio.ODOM_TOPIC)
    _assert_poses_equal(odom, seq.odom)


def test_ground_truth_from_frames_when_list_empty(tmp_path: Path) -> None:
    seq = _sequence(3)
    seq.ground_truth = []
    back = bagio.read_sequence(bagio.write_sequence(tmp_path / "bag", seq))
    assert [p.stamp_ns for p in back.ground_truth] == [f.stamp_ns for f in seq.frames]
    skipped = bagio.read_sequence(tmp_path / "bag", with_images=False)
    assert len(skipped.frames) == 3 and skipped.frames[0].rgb.size == 0


def test_rclpy_deserialises_the_cdr(tmp_path: Path) -> None:
    """The CDR written by rosbags is what rclpy's own type support reads."""
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Image

    seq = _sequence(2)
    path = bagio.write_sequence(tmp_path / "bag", seq)
    img = next(bagio.iter_raw(path, [bagio.IMAGE_TOPIC]))
    msg = deserialize_message(img.data, Image)
    assert msg.encoding == "rgb8"
    np.testing.assert_array_equal(np.frombuffer(bytes(msg.data), np.uint8).reshape(CAM.height, CAM.width, 3),
                                  seq.frames[0].rgb)
    pr = next(bagio.iter_raw(path, [bagio.PRIOR_TOPIC]))
    msg = deserialize_message(pr.data, PoseWithCovarianceStamped)
    np.testing.assert_array_equal(np.asarray(msg.pose.covariance).reshape(6, 6), seq.priors[0].covariance)
