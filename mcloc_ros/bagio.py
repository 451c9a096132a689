"""rosbag2 sequences (mcap / sqlite3) written and read with ``rosbags``; never imports rclpy.

Topics and frames (REP-103 / REP-105), the contract every bag tool shares:

* ``/camera/image_raw``: ``sensor_msgs/msg/Image``, rgb8, step 3 W, frame camera_optical_frame
  (or ``/camera/image_raw/compressed``: ``sensor_msgs/msg/CompressedImage``, png / jpeg);
* ``/camera/camera_info``: ``sensor_msgs/msg/CameraInfo``, one per image, same stamp and frame,
  plumb_bob with zero ``d``, identity ``r``, ``k`` and ``p`` from the pinhole;
* ``/odom``: ``nav_msgs/msg/Odometry``, frame odom, child camera_optical_frame;
* ``/prior_pose``: ``geometry_msgs/msg/PoseWithCovarianceStamped``, frame map;
* ``/ground_truth``: ``geometry_msgs/msg/PoseStamped``, frame map.

* Odometry: ``child_frame_id`` is ``camera_optical_frame``, i.e. the odometry pose is
  ``odom_from_cam`` of the camera itself, so a node's default identity base-to-camera
  extrinsic applies. Twist is in the child frame (nav_msgs convention), computed here by
  finite differences of consecutive odometry poses.
* ``/prior_pose`` and ``/ground_truth`` are ``map_from_cam`` of the camera optical frame.
  Covariances are 6x6 row-major (x, y, z, rot_x, rot_y, rot_z about the fixed parent axes),
  m^2 and rad^2; an all-zero covariance in a bag means "unknown" and reads back as ``None``.
* Stamps are header stamps in ns; every message is written with bag time = header stamp and
  all topics are interleaved in time order. Reading uses the header stamps.
* Every connection is recorded with an offered QoS of reliable, volatile, keep-last 100, so
  that ``ros2 bag play`` (which replays the recorded QoS) publishes reliably; subscribers
  with reliable or best-effort (sensor-data) QoS both match such a publisher.
* Compressed images follow image_transport: ``format = "rgb8; png compressed bgr8"`` (or
  jpeg), data are the PNG / JPEG file bytes.

API::

    write_sequence(path, seq, storage="mcap", image_format="raw", overwrite=False) -> Path
    write_poses(path, {topic: poses}, msgtype=POSE_COV_T, storage="mcap", overwrite=False) -> Path
    read_sequence(path, image_topic=None, ...) -> Sequence
    read_poses(path, topic) -> list[PoseStamp]       # PoseStamped / PoseWithCovarianceStamped / Odometry
    bag_topics(path) -> dict[topic, TopicSummary]
    iter_raw(path, topics=None) -> Iterator[RawMessage]   # (topic, msgtype, bag time ns, CDR bytes)
"""
from __future__ import annotations

import io
import shutil
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np

from .geometry import Camera, invert_pose, matrix_to_rotvec, pose_from_pq, pose_to_pq

__all__ = [
    "IMAGE_TOPIC",
    "COMPRESSED_IMAGE_TOPIC",
    "CAMERA_INFO_TOPIC",
    "ODOM_TOPIC",
    "PRIOR_TOPIC",
    "GT_TOPIC",
    "MAP_FRAME",
    "ODOM_FRAME",
    "CAMERA_FRAME",
    "BagError",
    "BagFrame",
    "PoseStamp",
    "Sequence",
    "TopicSummary",
    "RawMessage",
    "get_typestore",
    "write_sequence",
    "write_poses",
    "read_sequence",
    "read_poses",
    "bag_topics",
    "iter_raw",
    "decode_image",
    "encode_compressed",
]

IMAGE_TOPIC = "/camera/image_raw"
COMPRESSED_IMAGE_TOPIC = "/camera/image_raw/compressed"
CAMERA_INFO_TOPIC = "/camera/camera_info"
ODOM_TOPIC = "/odom"
PRIOR_TOPIC = "/prior_pose"
GT_TOPIC = "/ground_truth"

MAP_FRAME = "map"
ODOM_FRAME = "odom"
CAMERA_FRAME = "camera_optical_frame"

IMAGE_T = "sensor_msgs/msg/Image"
COMPRESSED_T = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO_T = "sensor_msgs/msg/CameraInfo"
ODOM_T = "nav_msgs/msg/Odometry"
POSE_COV_T = "geometry_msgs/msg/PoseWithCovarianceStamped"
POSE_T = "geometry_msgs/msg/PoseStamped"

QOS_DEPTH = 100
_STORAGES = ("mcap", "sqlite3")
_IMAGE_FORMATS = ("raw", "jpeg", "png")


class BagError(ValueError):
    """A bag, topic or value that cannot be written or read; the message names it."""


@dataclass
class BagFrame:
    """One camera frame: stamp (ns), (H, W, 3) uint8 RGB, intrinsics, optional map_from_cam
    (4, 4) ground truth (OpenCV optical axes, metres)."""

    stamp_ns: int
    rgb: np.ndarray
    camera: Camera
    gt_world_from_cam: np.ndarray | None = None
    frame_id: str = CAMERA_FRAME


@dataclass
class PoseStamp:
    """A stamped pose ``world_from_cam`` (4, 4) of the camera optical frame in ``frame_id``
    (map for priors / ground truth, odom for odometry), optional (6, 6) covariance
    (x, y, z, rot_x, rot_y, rot_z, fixed parent axes, m^2 / rad^2)."""

    stamp_ns: int
    world_from_cam: np.ndarray
    covariance: np.ndarray | None = None
    frame_id: str = MAP_FRAME
    child_frame_id: str = CAMERA_FRAME


@dataclass
class Sequence:
    """A bag in memory. ``ground_truth`` is written to /ground_truth; when it is empty the
    frames' ``gt_world_from_cam`` are written instead. Reading fills both."""

    frames: list[BagFrame] = field(default_factory=list)
    odom: list[PoseStamp] = field(default_factory=list)
    priors: list[PoseStamp] = field(default_factory=list)
    ground_truth: list[PoseStamp] = field(default_factory=list)

    def gt_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth as ((N,) stamps in seconds, (N, 4, 4) map_from_cam)."""
        return _pose_arrays(self.ground_truth)


def _pose_arrays(poses: list[PoseStamp]) -> tuple[np.ndarray, np.ndarray]:
    stamps = np.array([p.stamp_ns for p in poses], dtype=np.int64) * 1e-9
    T = np.array([p.world_from_cam for p in poses], dtype=float).reshape(-1, 4, 4)
    return stamps, T


class TopicSummary(NamedTuple):
    """A topic of a bag: message type, count and the QoS profiles its recorder was offered
    (rosbags ``Qos`` tuples; empty when the bag records none)."""

    msgtype: str
    count: int
    offered_qos: tuple[Any, ...] = ()


class RawMessage(NamedTuple):
    topic: str
    msgtype: str
    timestamp_ns: int  # bag (receive) time
    data: bytes  # CDR


@lru_cache(maxsize=1)
def get_typestore() -> Any:
    """The rosbags typestore of ROS 2 Kilted (message classes and CDR (de)serialisation)."""
    from rosbags.typesys import Stores
    from rosbags.typesys import get_typestore as _get

    return _get(Stores.ROS2_KILTED)


# ----------------------------------------------------------------------------- building messages

def _header(ts: Any, stamp_ns: int, frame_id: str) -> Any:
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=frame_id)


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _pose_msg(ts: Any, T: np.ndarray) -> Any:
    p, q = pose_to_pq(np.asarray(T, dtype=float))
    G = ts.types
    return G["geometry_msgs/msg/Pose"](
        position=G["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=G["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
    )


def _pose_from_msg(pose: Any) -> np.ndarray:
    p = np.array([pose.position.x, pose.position.y, pose.position.z], dtype=float)
    q = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w], dtype=float)
    if not np.all(np.isfinite(p)) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
        raise ValueError(f"invalid pose position={p.tolist()} orientation={q.tolist()}")
    return pose_from_pq(p, q)


def _cov36(cov: np.ndarray | None, what: str) -> np.ndarray:
    if cov is None:
        return np.zeros(36)
    c = np.asarray(cov, dtype=float)
    if c.shape not in ((6, 6), (36,)) or not np.all(np.isfinite(c)):
        raise BagError(f"{what}: covariance must be a finite (6, 6) array, got shape {c.shape}")
    return c.reshape(36).copy()


def _cov_from36(c: Any) -> np.ndarray | None:
    c = np.asarray(c, dtype=float).reshape(6, 6)
    return None if not np.any(c) else c


def _check_pose(T: Any, what: str) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise BagError(f"{what}: pose must be a finite (4, 4) array, got shape {T.shape}")
    return T


def encode_compressed(rgb: np.ndarray, fmt: str) -> bytes:
    """(H, W, 3) uint8 RGB -> the bytes of a CompressedImage: "png" (level 1) or JPEG (quality 92)."""
    from PIL import Image

    buf = io.BytesIO()
    im = Image.fromarray(rgb, mode="RGB")
    if fmt == "png":
        im.save(buf, format="PNG", compress_level=1)
    else:
        im.save(buf, format="JPEG", quality=92)
    return buf.getvalue()


def _body_twists(odom: list[PoseStamp]) -> np.ndarray:
    """(N, 6) twist (vx, vy, vz, wx, wy, wz) of each odometry sample in its child frame, by
    finite differences to the next sample (the last one repeats the previous)."""
    n = len(odom)
    tw = np.zeros((n, 6))
    for i in range(n - 1):
        a, b = odom[i], odom[i + 1]
        dt = (b.stamp_ns - a.stamp_ns) * 1e-9
        if dt <= 0:
            continue
        rel = invert_pose(a.world_from_cam) @ b.world_from_cam  # cam_i_from_cam_{i+1}
        tw[i, :3] = rel[:3, 3] / dt
        tw[i, 3:] = matrix_to_rotvec(rel[:3, :3]) / dt
    if n >= 2:
        tw[-1] = tw[-2]
    return tw


# ----------------------------------------------------------------------------- writing

def _qos() -> list[Any]:
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)

    zero = QosTime(sec=0, nsec=0)  # rmw: 0 = default (no deadline / lifespan / lease)
    return [Qos(history=QosHistory.KEEP_LAST, depth=QOS_DEPTH, reliability=QosReliability.RELIABLE,
                durability=QosDurability.VOLATILE, deadline=zero, lifespan=zero,
                liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=zero,
                avoid_ros_namespace_conventions=False)]


def _prepare_target(path: Path, overwrite: bool) -> None:
    if not path.exists():
        return
    if not overwrite:
        raise BagError(f"bag '{path}' exists already; pass overwrite=True (--overwrite) to replace it")
    if path.is_dir() and ((path / "metadata.yaml").exists() or not any(path.iterdir())):
        shutil.rmtree(path)
    else:
        raise BagError(f"refusing to overwrite '{path}': it is not a rosbag2 folder (no metadata.yaml)")


def _checked_ground_truth(seq: Sequence) -> list[PoseStamp]:
    """BagError for a frame whose image is not (H, W, 3) uint8 of its camera's size or a stamp
    that is not a non-negative integer (ns); returns the ground truth to write (the frames'
    ``gt_world_from_cam`` where ``seq.ground_truth`` is empty)."""
    for i, fr in enumerate(seq.frames):
        rgb = np.asarray(fr.rgb)
        c = fr.camera
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise BagError(f"frame {i}: rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        if (rgb.shape[1], rgb.shape[0]) != (c.width, c.height):
            raise BagError(f"frame {i}: image is {rgb.shape[1]}x{rgb.shape[0]} but its camera says {c.width}x{c.height}")
    gt = seq.ground_truth or [PoseStamp(f.stamp_ns, f.gt_world_from_cam) for f in seq.frames
                              if f.gt_world_from_cam is not None]
    all_stamps = [f.stamp_ns for f in seq.frames] + [p.stamp_ns for p in (*seq.odom, *seq.priors, *gt)]
    bad = [s for s in all_stamps if int(s) != s or s < 0]
    if bad:
        raise BagError(f"stamps must be non-negative integers in ns, got {bad[0]!r}")
    return gt


def _message_factories(ts: Any, seq: Sequence, gt: list[PoseStamp], image_format: str,
                       twist_cov: np.ndarray) -> tuple[Callable[[int], Any], ...]:
    """Index -> message functions for the images, camera infos, odometry, priors and ground
    truth of ``seq`` (``ts``: the rosbags typestore); poses and covariances are checked when a
    message is made (BagError)."""
    T = ts.types

    # (stamp, topic order, index) -> message factory; built lazily so that only one image is
    # serialised at a time.
    def image_msg(i: int) -> Any:
        fr = seq.frames[i]
        rgb = np.ascontiguousarray(fr.rgb)
        h, w = rgb.shape[:2]
        header = _header(ts, fr.stamp_ns, fr.frame_id)
        if image_format == "raw":
            return T[IMAGE_T](header=header, height=h, width=w, encoding="rgb8", is_bigendian=0, step=3 * w,
                              data=rgb.reshape(-1))
        data = np.frombuffer(encode_compressed(rgb, image_format), dtype=np.uint8)
        return T[COMPRESSED_T](header=header, format=f"rgb8; {image_format} compressed bgr8", data=data)

    def info_msg(i: int) -> Any:
        fr = seq.frames[i]
        c = fr.camera
        k = np.array([c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0])
        p = np.array([c.fx, 0.0, c.cx, 0.0, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0])
        roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return T[CAMERA_INFO_T](header=_header(ts, fr.stamp_ns, fr.frame_id), height=c.height, width=c.width,
                                distortion_model="plumb_bob", d=np.zeros(5), k=k, r=np.eye(3).reshape(9), p=p,
                                binning_x=0, binning_y=0, roi=roi)

    twists = _body_twists(seq.odom)

    def odom_msg(i: int) -> Any:
        o = seq.odom[i]
        pose = _pose_msg(ts, _check_pose(o.world_from_cam, f"odom {i}"))
        V3 = T["geometry_msgs/msg/Vector3"]
        tw = twists[i]
        twist = T["geometry_msgs/msg/Twist"](linear=V3(x=tw[0], y=tw[1], z=tw[2]), angular=V3(x=tw[3], y=tw[4], z=tw[5]))
        return T[ODOM_T](
            header=_header(ts, o.stamp_ns, o.frame_id), child_frame_id=o.child_frame_id,
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=_cov36(o.covariance, f"odom {i}")),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=twist_cov.copy()),
        )

    def prior_msg(i: int) -> Any:
        o = seq.priors[i]
        pose = _pose_msg(ts, _check_pose(o.world_from_cam, f"prior {i}"))
        return T[POSE_COV_T](header=_header(ts, o.stamp_ns, o.frame_id),
                             pose=T["geometry_msgs/msg/PoseWithCovariance"](
                                 pose=pose, covariance=_cov36(o.covariance, f"prior {i}")))

    def gt_msg(i: int) -> Any:
        o = gt[i]
        return T[POSE_T](header=_header(ts, o.stamp_ns, o.frame_id),
                         pose=_pose_msg(ts, _check_pose(o.world_from_cam, f"ground truth {i}")))

    return image_msg, info_msg, odom_msg, prior_msg, gt_msg


def write_sequence(
    path: str | Path,
    seq: Sequence,
    storage: Literal["mcap", "sqlite3"] = "mcap",
    image_format: Literal["raw", "jpeg", "png"] = "raw",
    overwrite: bool = False,
    odom_twist_covariance: np.ndarray | None = None,
) -> Path:
    """Write ``seq`` as a rosbag2 (version 9) folder at ``path``; returns the path.

    Images go to /camera/image_raw (``image_format="raw"``, rgb8) or, compressed, to
    /camera/image_raw/compressed; a CameraInfo per frame; /odom, /prior_pose and
    /ground_truth from the pose lists. ``odom_twist_covariance`` (6, 6) goes into every
    Odometry twist (zeros, "unknown", by default). Raises BagError naming the bad value.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.errors import WriterError

    path = Path(path)
    if storage not in _STORAGES:
        raise BagError(f"unknown storage {storage!r}: expected one of {', '.join(_STORAGES)}")
    if image_format not in _IMAGE_FORMATS:
        raise BagError(f"unknown image_format {image_format!r}: expected one of {', '.join(_IMAGE_FORMATS)}")
    twist_cov = _cov36(odom_twist_covariance, "odom_twist_covariance")
    gt = _checked_ground_truth(seq)

    ts = get_typestore()
    img_topic, img_type = (IMAGE_TOPIC, IMAGE_T) if image_format == "raw" else (COMPRESSED_IMAGE_TOPIC, COMPRESSED_T)
    image_msg, info_msg, odom_msg, prior_msg, gt_msg = _message_factories(ts, seq, gt, image_format, twist_cov)

    # Validate poses and covariances before anything is created on disk.
    for i in range(len(seq.odom)):
        odom_msg(i)
    for i in range(len(seq.priors)):
        prior_msg(i)
    for i in range(len(gt)):
        gt_msg(i)

    streams: list[tuple[str, str, list[int], Any]] = []
    if seq.frames:
        streams.append((img_topic, img_type, [f.stamp_ns for f in seq.frames], image_msg))
        streams.append((CAMERA_INFO_TOPIC, CAMERA_INFO_T, [f.stamp_ns for f in seq.frames], info_msg))
    if seq.odom:
        streams.append((ODOM_TOPIC, ODOM_T, [o.stamp_ns for o in seq.odom], odom_msg))
    if seq.priors:
        streams.append((PRIOR_TOPIC, POSE_COV_T, [o.stamp_ns for o in seq.priors], prior_msg))
    if gt:
        streams.append((GT_TOPIC, POSE_T, [o.stamp_ns for o in gt], gt_msg))
    order = sorted((int(s), k, i) for k, (_, _, stamps, _) in enumerate(streams) for i, s in enumerate(stamps))

    _prepare_target(path, overwrite)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    try:
        with Writer(path, version=9, storage_plugin=plugin) as writer:
            qos = _qos()
            conns = [writer.add_connection(topic, msgtype, typestore=ts, offered_qos_profiles=qos)
                     for topic, msgtype, _, _ in streams]
            for stamp, k, i in order:
                _, msgtype, _, make = streams[k]
                writer.write(conns[k], stamp, ts.serialize_cdr(make(i), msgtype))
    except WriterError as err:
        raise BagError(f"cannot write bag '{path}': {err}") from err
    return path


def write_poses(
    path: str | Path,
    topics: dict[str, list[PoseStamp]],
    msgtype: str = POSE_COV_T,
    storage: Literal["mcap", "sqlite3"] = "mcap",
    overwrite: bool = False,
) -> Path:
    """A bag of pose topics only (e.g. a recorded ``/mcloc/pose``): each topic's PoseStamps as
    ``geometry_msgs/msg/PoseWithCovarianceStamped`` (default) or ``PoseStamped``."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.errors import WriterError

    path = Path(path)
    if storage not in _STORAGES:
        raise BagError(f"unknown storage {storage!r}: expected one of {', '.join(_STORAGES)}")
    if msgtype not in (POSE_COV_T, POSE_T):
        raise BagError(f"write_poses: msgtype must be {POSE_COV_T} or {POSE_T}, got {msgtype!r}")
    ts = get_typestore()
    T = ts.types
    blobs: list[tuple[int, int, bytes]] = []
    for k, (topic, poses) in enumerate(topics.items()):
        for i, o in enumerate(poses):
            what = f"{topic} pose {i}"
            if int(o.stamp_ns) != o.stamp_ns or o.stamp_ns < 0:
                raise BagError(f"{what}: stamp must be a non-negative integer in ns, got {o.stamp_ns!r}")
            pose = _pose_msg(ts, _check_pose(o.world_from_cam, what))
            header = _header(ts, o.stamp_ns, o.frame_id)
            if msgtype == POSE_COV_T:
                msg = T[POSE_COV_T](header=header, pose=T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=pose, covariance=_cov36(o.covariance, what)))
            else:
                msg = T[POSE_T](header=header, pose=pose)
            blobs.append((int(o.stamp_ns), k, ts.serialize_cdr(msg, msgtype)))
    blobs.sort(key=lambda b: (b[0], b[1]))
    _prepare_target(path, overwrite)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    try:
        with Writer(path, version=9, storage_plugin=plugin) as writer:
            conns = [writer.add_connection(t, msgtype, typestore=ts, offered_qos_profiles=_qos()) for t in topics]
            for stamp, k, data in blobs:
                writer.write(conns[k], stamp, data)
    except WriterError as err:
        raise BagError(f"cannot write bag '{path}': {err}") from err
    return path


# ----------------------------------------------------------------------------- reading

def _corrupt_errors() -> tuple[type[BaseException], ...]:
    """What rosbags, sqlite3 and the decompressors raise on a truncated or corrupt bag."""
    import sqlite3
    import struct

    from rosbags.rosbag2.errors import ReaderError

    return (ReaderError, sqlite3.DatabaseError, struct.error, OverflowError, EOFError, IndexError, KeyError,
            ValueError, TypeError, OSError, MemoryError, UnicodeDecodeError)


def _open_reader(path: Path) -> Any:
    from rosbags.rosbag2 import Reader

    if not path.exists():
        raise BagError(f"cannot open bag '{path}': no such file or folder")
    try:
        reader = Reader(path)
        reader.open()
    except _corrupt_errors() as err:
        raise BagError(f"cannot open bag '{path}' (missing, truncated or corrupt?): {type(err).__name__}: "
                       f"{err}") from err
    return reader


def _deserialize(ts: Any, data: bytes, msgtype: str, where: str) -> Any:
    """CDR bytes -> message; BagError naming the place of a message that does not decode."""
    try:
        return ts.deserialize_cdr(data, msgtype)
    except _corrupt_errors() as err:
        raise BagError(f"{where}: a {msgtype} message ({len(data)} bytes) does not decode, the bag is corrupt: "
                       f"{type(err).__name__}: {err}") from err


def bag_topics(path: str | Path) -> dict[str, TopicSummary]:
    """{topic: (msgtype, message count, offered QoS)} of a bag."""
    reader = _open_reader(Path(path))
    try:
        out: dict[str, TopicSummary] = {}
        for c in reader.connections:
            qos = tuple(getattr(c.ext, "offered_qos_profiles", ()) or ())
            prev = out.get(c.topic)
            if prev is None:
                out[c.topic] = TopicSummary(c.msgtype, c.msgcount, qos)
            elif prev.msgtype != c.msgtype:
                raise BagError(f"bag '{path}': topic {c.topic!r} has two types, {prev.msgtype} and {c.msgtype}")
            else:  # several connections (recorders / publishers) on one topic
                out[c.topic] = TopicSummary(c.msgtype, prev.count + c.msgcount, prev.offered_qos + qos)
        return out
    finally:
        reader.close()


def iter_raw(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
    """Messages of ``topics`` (all when None) in bag-time order, as CDR bytes."""
    path = Path(path)
    reader = _open_reader(path)
    try:
        conns = reader.connections
        if topics is not None:
            wanted = set(topics)
            missing = wanted - {c.topic for c in conns}
            if missing:
                raise BagError(f"bag '{path}' has no topic {sorted(missing)[0]!r}; it has "
                               f"{', '.join(sorted(c.topic for c in conns))}")
            conns = [c for c in conns if c.topic in wanted]
        it = reader.messages(connections=conns)
        n = 0
        errors = _corrupt_errors()
        while True:
            try:
                conn, t, data = next(it)
            except StopIteration:
                break
            except errors as err:  # the reader's own failure, not the consumer's
                raise BagError(f"bag '{path}' is truncated or corrupt: reading failed after {n} messages: "
                               f"{type(err).__name__}: {err}") from err
            n += 1
            yield RawMessage(conn.topic, conn.msgtype, int(t), bytes(data))
    finally:
        try:
            reader.close()
        except _corrupt_errors():
            pass


def decode_image(msg: Any, msgtype: str, where: str = "image") -> np.ndarray:
    """A deserialised sensor_msgs Image (rgb8, bgr8, mono8, rgba8, bgra8) or CompressedImage
    -> (H, W, 3) uint8 RGB. Raises BagError naming an unsupported encoding."""
    if msgtype == COMPRESSED_T:
        from PIL import Image

        try:
            with Image.open(io.BytesIO(bytes(msg.data))) as im:
                return np.asarray(im.convert("RGB")).copy()
        except (OSError, ValueError) as err:
            raise BagError(f"{where}: cannot decode compressed image (format {msg.format!r}): {err}") from err
    if msgtype != IMAGE_T:
        raise BagError(f"{where}: expected {IMAGE_T} or {COMPRESSED_T}, got {msgtype}")
    enc = str(msg.encoding).lower()
    channels = {"rgb8": 3, "bgr8": 3, "mono8": 1, "rgba8": 4, "bgra8": 4}
    if enc not in channels:
        raise BagError(f"{where}: unsupported image encoding {msg.encoding!r}; supported: {', '.join(channels)}")
    h, w, ch = int(msg.height), int(msg.width), channels[enc]
    data = np.asarray(msg.data, dtype=np.uint8)
    step = int(msg.step)
    if step < w * ch or data.size < step * h:
        raise BagError(f"{where}: {w}x{h} {enc} image with step {step} has only {data.size} bytes")
    img = data[: step * h].reshape(h, step)[:, : w * ch].reshape(h, w, ch)
    if enc == "mono8":
        return np.repeat(img, 3, axis=2)
    if enc.startswith("bgr"):
        img = img[..., 2::-1]
    return np.ascontiguousarray(img[..., :3])


def _camera_from_info(msg: Any) -> Camera:
    k = np.asarray(msg.k, dtype=float).reshape(3, 3)
    return Camera.from_K(k, int(msg.width), int(msg.height))


def _poses_from(ts: Any, items: list[tuple[str, str, bytes]], where: str) -> list[PoseStamp]:
    out = []
    for topic, msgtype, data in items:
        msg = _deserialize(ts, data, msgtype, f"{where}: topic {topic!r}")
        try:
            if msgtype == POSE_T:
                out.append(PoseStamp(_stamp_ns(msg.header), _pose_from_msg(msg.pose), None, msg.header.frame_id))
            elif msgtype == POSE_COV_T:
                out.append(PoseStamp(_stamp_ns(msg.header), _pose_from_msg(msg.pose.pose),
                                     _cov_from36(msg.pose.covariance), msg.header.frame_id))
            elif msgtype == ODOM_T:
                out.append(PoseStamp(_stamp_ns(msg.header), _pose_from_msg(msg.pose.pose),
                                     _cov_from36(msg.pose.covariance), msg.header.frame_id, msg.child_frame_id))
            else:
                raise BagError(f"{where}: topic {topic!r} has type {msgtype}; expected {POSE_T}, {POSE_COV_T} or {ODOM_T}")
        except ValueError as err:
            if isinstance(err, BagError):
                raise
            raise BagError(f"{where}: topic {topic!r}: {err}") from err
    return out


def read_poses(path: str | Path, topic: str) -> list[PoseStamp]:
    """Poses of a PoseStamped, PoseWithCovarianceStamped or Odometry topic, by header stamp."""
    path = Path(path)
    ts = get_typestore()
    items = [(m.topic, m.msgtype, m.data) for m in iter_raw(path, [topic])]
    poses = _poses_from(ts, items, f"bag '{path}'")
    return sorted(poses, key=lambda p: p.stamp_ns)


def read_sequence(
    path: str | Path,
    image_topic: str | None = None,
    camera_info_topic: str = CAMERA_INFO_TOPIC,
    odom_topic: str = ODOM_TOPIC,
    prior_topic: str = PRIOR_TOPIC,
    gt_topic: str = GT_TOPIC,
    with_images: bool = True,
) -> Sequence:
    """Read a bag into a Sequence (stamps from headers, sorted by stamp).

    ``image_topic`` None picks /camera/image_raw, else /camera/image_raw/compressed. Each
    image takes the CameraInfo of the same stamp (else the nearest one); topics missing from
    the bag give empty lists. ``with_images=False`` skips decoding (``rgb`` is then an empty
    (0, 0, 3) array). Raises BagError naming the bag, topic or encoding.
    """
    path = Path(path)
    topics = bag_topics(path)
    if image_topic is None:
        image_topic = next((t for t in (IMAGE_TOPIC, COMPRESSED_IMAGE_TOPIC) if t in topics), None)
    elif image_topic not in topics:
        raise BagError(f"bag '{path}' has no image topic {image_topic!r}; it has {', '.join(sorted(topics))}")
    if image_topic is not None and topics[image_topic].msgtype not in (IMAGE_T, COMPRESSED_T):
        raise BagError(f"bag '{path}': topic {image_topic!r} has type {topics[image_topic].msgtype}, not an image")
    wanted = [t for t in (image_topic, camera_info_topic, odom_topic, prior_topic, gt_topic) if t in topics]
    ts = get_typestore()
    by_topic: dict[str, list[tuple[str, str, bytes]]] = {t: [] for t in wanted}
    for m in iter_raw(path, wanted):
        by_topic[m.topic].append((m.topic, m.msgtype, m.data))

    infos: list[tuple[int, Camera]] = []
    for _, msgtype, data in by_topic.get(camera_info_topic, []):
        if msgtype != CAMERA_INFO_T:
            raise BagError(f"bag '{path}': topic {camera_info_topic!r} has type {msgtype}, expected {CAMERA_INFO_T}")
        msg = _deserialize(ts, data, msgtype, f"bag '{path}' topic {camera_info_topic!r}")
        try:
            infos.append((_stamp_ns(msg.header), _camera_from_info(msg)))
        except ValueError as err:
            raise BagError(f"bag '{path}': invalid CameraInfo at {_stamp_ns(msg.header)} ns: {err}") from err
    info_stamps = np.array([s for s, _ in infos], dtype=np.int64)

    where = f"bag '{path}'"
    seq = Sequence(
        odom=sorted(_poses_from(ts, by_topic.get(odom_topic, []), where), key=lambda p: p.stamp_ns),
        priors=sorted(_poses_from(ts, by_topic.get(prior_topic, []), where), key=lambda p: p.stamp_ns),
        ground_truth=sorted(_poses_from(ts, by_topic.get(gt_topic, []), where), key=lambda p: p.stamp_ns),
    )
    gt_by_stamp = {p.stamp_ns: p.world_from_cam for p in seq.ground_truth}
    for _, msgtype, data in by_topic.get(image_topic, []) if image_topic else []:
        msg = _deserialize(ts, data, msgtype, f"bag '{path}' topic {image_topic!r}")
        stamp = _stamp_ns(msg.header)
        if not infos:
            raise BagError(f"bag '{path}' has images on {image_topic!r} but no CameraInfo on {camera_info_topic!r}")
        cam = infos[int(np.argmin(np.abs(info_stamps - stamp)))][1]
        if with_images:
            rgb = decode_image(msg, msgtype, f"bag '{path}' topic {image_topic!r} at {stamp} ns")
            if (rgb.shape[1], rgb.shape[0]) != (cam.width, cam.height):
                raise BagError(f"bag '{path}': image at {stamp} ns is {rgb.shape[1]}x{rgb.shape[0]} but its "
                               f"CameraInfo says {cam.width}x{cam.height}")
        else:
            rgb = np.zeros((0, 0, 3), dtype=np.uint8)
        seq.frames.append(BagFrame(stamp, rgb, cam, gt_by_stamp.get(stamp), msg.header.frame_id))
    seq.frames.sort(key=lambda f: f.stamp_ns)
    return seq
