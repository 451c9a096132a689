"""Bag-replay tests of the real ``mcloc_node`` over real DDS (FastDDS, loopback only).

The node runs in a subprocess (``python -m mcloc_ros.node``) on a synthetic street: a small
bag (160x120 frames, drifting odometry, one noisy prior) written with bagio is played into it
with ``mcloc play``; a subscriber in this process records its output (also into an mcap bag
with rosbags). Then inputs are published directly from here: a 2 m jump with
``~/relocalize``, and bad inputs, each of which must leave the node alive and publishing.

Refiner settings are tiny (a few steps, one beam, 120 px) so that a tracking frame takes 1-5 s
on a shared 2-core CPU (the first, standalone, frame up to 15 s); the bag is played slowly
(``RATE``) so that frames are not dropped while a refinement runs.
"""
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

DOMAIN_ID = 83
NODE = "/mcloc_node"
FPS = 5.0
N_FRAMES = 10
RATE = 0.02            # play speed: one frame every 1 / (FPS * RATE) = 10 s of wall time
STEP_M = 0.2           # camera motion per frame (1 m/s at 5 Hz)
DRIFT_M = 0.03         # odometry drift per frame (m, along the street) ...
DRIFT_DEG = 0.3        # ... and in heading (deg)

FAST = {
    "tracking.stages.0.steps": 2, "tracking.stages.1.steps": 3, "tracking.beams": 1,
    "tracking.stages.0.kept_per_beam": 1, "tracking.stages.0.new_per_kept": 6,
    "tracking.stages.1.new_per_kept": 6, "tracking.stages.1.short_side_px": 120,
    "standalone.stages.0.steps": 5, "standalone.stages.1.steps": 3, "standalone.stages.2.steps": 3,
    "standalone.beams": 1, "standalone.stages.0.restart_every": 0,
    "standalone.stages.0.new_per_kept": 6, "standalone.stages.1.new_per_kept": 6,
    "standalone.stages.2.new_per_kept": 6, "standalone.stages.2.short_side_px": 120,
    # With 5 to 11 steps in all, judge convergence on the last 2 steps (the presets use 5 of 16+).
    "tracking.converge_window_steps": 2, "standalone.converge_window_steps": 2,
}


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def ros_env():
    keys = ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "PYOPENGL_PLATFORM")
    old = {k: os.environ.get(k) for k in keys}
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(DOMAIN_ID), PYOPENGL_PLATFORM="egl")
    yield dict(os.environ)
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def _walk(start: np.ndarray, n: int, step: float, offset: float = 0.0) -> np.ndarray:
    from mcloc_ros.geometry import make_pose

    fwd = start[:3, 2].copy()
    fwd[2] = 0.0
    fwd /= np.linalg.norm(fwd)
    return np.stack([make_pose(start[:3, :3], start[:3, 3] + (offset + step * i) * fwd) for i in range(n)])


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Street mesh, camera, poses and images of the bag and of a 2 m jump, the bag itself."""
    from mcloc_ros import scenes
    from mcloc_ros.bagio import BagFrame, PoseStamp, Sequence, write_sequence
    from mcloc_ros.geometry import Camera, invert_pose, make_pose, rotvec_to_matrix
    from mcloc_ros.render import Renderer

    d = tmp_path_factory.mktemp("node")
    scene = scenes.build_scene("street", seed=0)
    mesh = d / "street.glb"
    scene.export(mesh)
    start = scenes.sample_camera_poses("street", 1, np.random.default_rng(1))[0]
    poses = _walk(start, N_FRAMES, STEP_M)
    jump = _walk(start, 4, STEP_M, offset=-2.0)          # 2 m behind the first frame
    cam = Camera(100.0, 100.0, 79.5, 59.5, 160, 120)
    with Renderer(scene) as r:
        rgb = r.render(invert_pose(poses), cam).rgb
        rgb_jump = r.render(invert_pose(jump), cam).rgb
    t0 = 10_000_000_000
    stamps = [t0 + int(i * 1e9 / FPS) for i in range(N_FRAMES)]
    # Odometry of the camera (identity extrinsic) at 4x the frame rate: the true motion of each
    # quarter step with an error in the camera's own frame (forward along optical z, yaw about
    # optical y), so that it drifts like wheel odometry.
    err = make_pose(rotvec_to_matrix(np.array([0.0, math.radians(DRIFT_DEG) / 4, 0.0])), [0.0, 0.0, DRIFT_M / 4])
    odom, o = [], poses[0].copy()
    for k in range(4 * (N_FRAMES - 1) + 1):
        a = k / 4.0
        i0 = min(int(a), N_FRAMES - 2)
        f = a - i0
        Tk = make_pose(poses[0][:3, :3], (1 - f) * poses[i0][:3, 3] + f * poses[i0 + 1][:3, 3])
        if k > 0:
            o = o @ invert_pose(prev) @ Tk @ err
        prev = Tk
        odom.append(PoseStamp(t0 + int(a * 1e9 / FPS), o.copy(), frame_id="odom"))
    # One more odometry message 0.1 s after the last image keeps the player (and its DDS writer)
    # alive for a while after that image, so that the image is delivered before it exits.
    odom.append(PoseStamp(odom[-1].stamp_ns + 100_000_000, o.copy(), frame_id="odom"))  # standing still
    # A noisy retrieval-like prior on the first frame: 0.3 m and 3 deg off, with its covariance.
    prior_T = make_pose(rotvec_to_matrix(np.array([0.0, 0.0, math.radians(3.0)])) @ poses[0][:3, :3],
                        poses[0][:3, 3] + [0.2, -0.22, 0.0])
    prior_cov = np.diag([0.3 ** 2, 0.3 ** 2, 0.05 ** 2] + [math.radians(5.0) ** 2] * 3)
    seq = Sequence(
        frames=[BagFrame(s, rgb[i], cam, poses[i]) for i, s in enumerate(stamps)],
        odom=odom,
        priors=[PoseStamp(stamps[0], prior_T, prior_cov)],
    )
    bag = write_sequence(d / "bag", seq)
    # Dead-reckoning error of the odometry alone (aligned at the first frame), the baseline.
    from mcloc_ros.geometry import pose_errors

    odom_only = [float(pose_errors(odom[4 * i].world_from_cam, poses[i])[0]) for i in range(N_FRAMES)]
    return {"dir": d, "mesh": mesh, "cam": cam, "poses": poses, "rgb": rgb, "jump": jump, "rgb_jump": rgb_jump,
            "stamps": stamps, "bag": bag, "odom": odom, "odom_only_err": odom_only, "seq": seq}


class NodeProcess:
    """``python -m mcloc_ros.node`` in a subprocess with parameters from YAML files."""

    def __init__(self, tmp: Path, params: dict, env: dict, name: str, namespace: str = "") -> None:
        import yaml

        self.log_path = tmp / f"{name}.log"
        extra = tmp / f"{name}.yaml"
        extra.write_text(yaml.safe_dump({"/**/mcloc_node": {"ros__parameters": params}}))
        cfg = Path(__file__).resolve().parents[1] / "config" / "mcloc.yaml"
        cmd = [sys.executable, "-m", "mcloc_ros.node", "--ros-args", "--params-file", str(cfg),
               "--params-file", str(extra), "-r", f"image:={namespace}/camera/image_raw",
               "-r", f"camera_info:={namespace}/camera/camera_info"]
        if namespace:
            cmd += ["-r", f"__ns:={namespace}"]
        self.log = open(self.log_path, "w")
        self.proc = subprocess.Popen(cmd, env=env, stdout=self.log, stderr=subprocess.STDOUT,
                                     cwd=str(Path(__file__).resolve().parents[1]))

    def alive(self) -> bool:
        return self.proc.poll() is None

    def tail(self, n: int = 40) -> str:
        self.log.flush()
        return "\n".join(self.log_path.read_text().splitlines()[-n:])

    def stop(self, timeout: float = 60.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
                self.log.close()
                raise AssertionError(f"node did not exit within {timeout} s of SIGINT:\n{self.tail()}")
        self.log.close()
        return self.proc.returncode


class Probe:
    """A test-side node on its own context and executor thread: records the node's output,
    publishes inputs, calls services."""

    def __init__(self, record_path: Path | None = None, namespace: str = "") -> None:
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import CameraInfo, Image

        self.fqn = f"{namespace}{NODE}"
        NS = namespace
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=DOMAIN_ID)
        self.node = rclpy.create_node(f"mcloc_test_probe_{os.getpid()}_{id(self) % 10000}", context=self.ctx)
        self.lock = threading.Lock()
        self.poses: list = []
        self.particles: list = []
        self.diags: list = []
        self.debug: list = []
        self.raw: list = []  # (topic, msgtype, recv ns, cdr bytes) for the mcap recording
        latched = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        n = self.node
        n.create_subscription(PoseWithCovarianceStamped, f"{self.fqn}/pose", self._cb(self.poses), latched)
        n.create_subscription(PoseArray, f"{self.fqn}/particles", self._cb(self.particles), QoSProfile(
            depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        n.create_subscription(DiagnosticArray, "/diagnostics", self._cb(self.diags), 50)
        n.create_subscription(Image, f"{self.fqn}/debug_image", self._cb(self.debug), QoSProfile(
            depth=5, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.record = record_path is not None
        if self.record:
            for topic, cls, qos in ((f"{NODE}/pose", PoseWithCovarianceStamped, latched),
                                    (f"{NODE}/particles", PoseArray, QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)),
                                    ("/diagnostics", DiagnosticArray, 50)):
                typename = cls.__module__.split(".")[0] + "/msg/" + cls.__name__
                n.create_subscription(cls, topic, self._raw_cb(topic, typename), qos, raw=True)
        sensor = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_image = n.create_publisher(Image, f"{NS}/camera/image_raw", sensor)
        self.pub_info = n.create_publisher(CameraInfo, f"{NS}/camera/camera_info", sensor)
        self.pub_prior = n.create_publisher(PoseWithCovarianceStamped, f"{NS}/prior_pose", 10)
        self.pub_odom = n.create_publisher(Odometry, f"{NS}/odom", 50)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(n)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _cb(self, store):
        def cb(msg):
            with self.lock:
                store.append(msg)
        return cb

    def _raw_cb(self, topic, typename):
        def cb(data):
            with self.lock:
                self.raw.append((topic, typename, time.time_ns(), bytes(data)))
        return cb

    def last_diag(self) -> dict:
        with self.lock:
            for arr in reversed(self.diags):
                for st in arr.status:
                    if st.name.startswith(self.fqn + ":"):
                        d = {kv.key: kv.value for kv in st.values}
                        d["_level"] = st.level
                        d["_message"] = st.message
                        return d
        return {}

    def wait_diag(self, pred, timeout: float, what: str, node: "NodeProcess | None" = None) -> dict:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            d = self.last_diag()
            if d and pred(d):
                return d
            if node is not None and not node.alive():
                break
            time.sleep(0.2)
        tail = node.tail() if node is not None else ""
        raise AssertionError(f"timed out waiting for {what}; last diagnostics {self.last_diag()}\n{tail}")

    def call(self, srv_type, name: str, request, timeout: float):
        cli = self.node.create_client(srv_type, name)
        assert cli.wait_for_service(timeout_sec=20.0), f"service {name} not available"
        fut = cli.call_async(request)
        t_end = time.monotonic() + timeout
        while not fut.done() and time.monotonic() < t_end:
            time.sleep(0.05)
        assert fut.done(), f"service {name} did not answer within {timeout} s"
        return fut.result()

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=5.0)
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)
        self.thread.join(timeout=10.0)


def _count(d: dict, key: str) -> int:
    try:
        return int(d.get(key, "0"))
    except ValueError:
        return 0


def _image_msg(rgb, stamp_ns, encoding="rgb8", frame="camera_optical_frame"):
    from mcloc_ros.conversions import rgb_to_image

    msg = rgb_to_image(rgb, stamp_ns, frame)
    msg.encoding = encoding
    return msg


def _info_msg(cam, stamp_ns):
    from sensor_msgs.msg import CameraInfo

    from mcloc_ros.conversions import ns_to_stamp

    m = CameraInfo(width=cam.width, height=cam.height, distortion_model="plumb_bob")
    m.header.stamp = ns_to_stamp(stamp_ns)
    m.header.frame_id = "camera_optical_frame"
    m.k = cam.K.reshape(-1).astype(float)
    m.d = [0.0] * 5
    return m


def _prior_msg(T, cov, stamp_ns, frame="map"):
    from mcloc_ros.conversions import pose_with_cov_to_msg

    return pose_with_cov_to_msg(T, cov, stamp_ns, frame)


def _odom_msg(T, stamp_ns):
    from nav_msgs.msg import Odometry

    from mcloc_ros.conversions import matrix_to_pose_msg, ns_to_stamp

    m = Odometry()
    m.header.stamp = ns_to_stamp(stamp_ns)
    m.header.frame_id, m.child_frame_id = "odom", "camera_optical_frame"
    m.pose.pose = matrix_to_pose_msg(T)
    return m


def _pose_of(msg):
    from mcloc_ros.conversions import pose_msg_to_matrix, stamp_to_ns

    return stamp_to_ns(msg.header.stamp), pose_msg_to_matrix(msg.pose.pose), np.asarray(msg.pose.covariance).reshape(6, 6)


# ----------------------------------------------------------------------------- tests
@pytest.fixture(scope="module")
def running(world, ros_env):
    """The node on the street mesh with fast settings, and the probe recording it."""
    node = NodeProcess(world["dir"], {"mesh_path": str(world["mesh"]), "publish_debug_image": True, **FAST}, ros_env,
                       "street")
    probe = Probe(record_path=world["dir"] / "recorded")
    try:
        probe.wait_diag(lambda d: d.get("localizer") == "ready", 120.0, "the localizer to be ready", node)
        yield node, probe
    finally:
        probe.close()
        rc = node.stop()
        assert rc == 0, f"node exit code {rc}:\n{node.tail()}"


def test_bag_replay_poses(world, running):
    from mcloc_ros.geometry import pose_errors
    from mcloc_ros.tools import play

    node, probe = running
    stats = play.main(world["bag"], rate=RATE, domain_id=DOMAIN_ID, wait_for_subscribers_s=10.0)
    assert stats.counts["/camera/image_raw"] == N_FRAMES
    last = world["stamps"][-1]
    t_end = time.monotonic() + 60.0
    while time.monotonic() < t_end:
        d = probe.last_diag()
        with probe.lock:
            done = any(_pose_of(m)[0] == last for m in probe.poses)
        if done or _count(d, "frames processed") + _count(d, "frames skipped") + _count(d, "frames dropped") >= N_FRAMES:
            break
        time.sleep(0.3)
    time.sleep(1.5)
    assert node.alive(), node.tail()
    with probe.lock:
        got = [_pose_of(m) for m in probe.poses]
        frames = [m.header.frame_id for m in probe.poses]
    stamps = world["stamps"]
    by_stamp = {s: i for i, s in enumerate(stamps)}
    # Every frame of this bag has a prior (the first one from /prior_pose, the others from odometry).
    assert len(got) >= math.ceil(0.9 * N_FRAMES), f"{len(got)} poses for {N_FRAMES} frames: {probe.last_diag()}\n{node.tail()}"
    assert all(s in by_stamp for s, _, _ in got), "published stamps must be image stamps"
    assert len({s for s, _, _ in got}) == len(got)
    assert set(frames) == {"map"}
    for _, T, cov in got:
        assert np.all(np.isfinite(T)) and np.all(np.isfinite(cov))
        assert np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > 0
    errs = [pose_errors(T, world["poses"][by_stamp[s]]) for s, T, _ in got]
    t_err = np.array([e[0] for e in errs])
    r_err = np.array([e[1] for e in errs])
    # Bound: renders of this very mesh are the images, so the error comes from the search
    # alone; the tiny schedules end with a noise std of a few cm / 0.2 deg, and the converged
    # test of the tracking preset allows 0.1 m / 1 deg of motion of the best pose. The
    # odometry prior alone drifts to 0.27 m / 2.7 deg by the last frame.
    assert float(np.median(t_err)) < 0.15, (t_err, r_err)
    assert float(np.median(r_err)) < 1.5, (t_err, r_err)
    assert float(np.median(t_err[-3:])) < world["odom_only_err"][-1], "no better than odometry alone"
    with probe.lock:
        assert probe.particles, "no ~/particles"
        assert len(probe.particles[-1].poses) >= 1
        dbg = probe.debug[-1] if probe.debug else None
    # The debug image: the render at the estimate blended with the camera image.
    assert dbg is not None and (dbg.width, dbg.height, dbg.encoding) == (160, 120, "rgb8")
    from mcloc_ros.conversions import image_to_rgb, stamp_to_ns

    blend = image_to_rgb(dbg).astype(float)
    cam_img = world["rgb"][by_stamp[stamp_to_ns(dbg.header.stamp)]].astype(float)
    assert np.abs(blend - cam_img).mean() < 20.0  # render at a good estimate ~ the image
    d = probe.last_diag()
    assert d["state"] == "tracking" and float(d["position std (m)"]) > 0, d
    print(f"\nnode poses: {len(got)}/{N_FRAMES}, median {np.median(t_err):.3f} m / {np.median(r_err):.2f} deg, "
          f"dropped {d.get('frames dropped')}, last refinement {d.get('refinement time (s)')} s")


def test_recorded_mcap_lists_topics(world, running):
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer

    from mcloc_ros.bagio import get_typestore

    _, probe = running
    with probe.lock:
        raw = list(probe.raw)
    assert raw, "nothing recorded"
    ts = get_typestore()
    path = world["dir"] / "recorded"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for topic, typename, stamp, data in raw:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typename, typestore=ts)
            w.write(conns[topic], stamp, data)
    assert list(path.glob("*.mcap"))
    with Reader(path) as r:
        topics = {c.topic: c.msgtype for c in r.connections}
        assert topics == {f"{NODE}/pose": "geometry_msgs/msg/PoseWithCovarianceStamped",
                          f"{NODE}/particles": "geometry_msgs/msg/PoseArray",
                          "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray"}
        pose_conn = [c for c in r.connections if c.topic == f"{NODE}/pose"]
        n = 0
        for conn, _, data in r.messages(connections=pose_conn):
            msg = ts.deserialize_cdr(data, conn.msgtype)
            assert msg.header.frame_id == "map"
            n += 1
        assert n >= math.ceil(0.9 * N_FRAMES)


def test_relocalize_after_a_2m_jump(world, running):
    from rcl_interfaces.srv import GetParameters
    from std_srvs.srv import Trigger

    from mcloc_ros.geometry import invert_pose, make_pose, pose_errors

    node, probe = running
    cam, jump, rgb = world["cam"], world["jump"], world["rgb_jump"]
    s0 = world["stamps"][-1] + 1_000_000_000
    stamps = [s0 + int(i * 1e9 / FPS) for i in range(len(jump))]
    # The camera jumped 2 m; odometry did not see it (it continues from its last value), the
    # prior does: 0.15 m off the new pose.
    odom_last = world["odom"][-1].world_from_cam
    prior = make_pose(jump[0][:3, :3], jump[0][:3, 3] + [0.1, 0.11, 0.0])
    cov = np.diag([0.2 ** 2, 0.2 ** 2, 0.03 ** 2] + [math.radians(3.0) ** 2] * 3)
    result = {}

    def call():
        result["resp"] = probe.call(Trigger, f"{NODE}/relocalize", Trigger.Request(), 240.0)

    th = threading.Thread(target=call)
    th.start()
    time.sleep(1.0)
    probe.pub_odom.publish(_odom_msg(odom_last, stamps[0]))
    probe.pub_prior.publish(_prior_msg(prior, cov, stamps[0]))
    time.sleep(0.3)
    probe.pub_info.publish(_info_msg(cam, stamps[0]))
    probe.pub_image.publish(_image_msg(rgb[0], stamps[0]))
    # While the relocalization runs, parameters and services answer.
    probe.wait_diag(lambda d: d["state"] == "relocalizing", 30.0, "the relocalization to start", node)
    t = time.monotonic()
    r = probe.call(GetParameters, f"{NODE}/get_parameters", GetParameters.Request(names=["global_frame_id"]), 10.0)
    latency = time.monotonic() - t
    assert r.values[0].string_value == "map" and latency < 2.0, latency
    th.join(timeout=250.0)
    resp = result["resp"]
    assert resp.success, resp.message
    assert "position" in resp.message and "score" in resp.message
    # The pose published for that frame is at the new place.
    t_end = time.monotonic() + 10.0
    while time.monotonic() < t_end:
        with probe.lock:
            mine = [_pose_of(m) for m in probe.poses if _pose_of(m)[0] == stamps[0]]
        if mine:
            break
        time.sleep(0.2)
    assert mine, node.tail()
    te, re = pose_errors(mine[0][1], jump[0])
    assert te < 0.25 and re < 2.5, (te, re)
    # And tracking goes on from there (odometry now moves with the camera again).
    for i in (1, 2):
        probe.pub_odom.publish(_odom_msg(odom_last @ invert_pose(jump[0]) @ jump[i], stamps[i]))
        time.sleep(0.1)
        probe.pub_info.publish(_info_msg(cam, stamps[i]))
        probe.pub_image.publish(_image_msg(rgb[i], stamps[i]))
        _wait_pose(probe, stamps[i], node)
    with probe.lock:
        last = [_pose_of(m) for m in probe.poses if _pose_of(m)[0] == stamps[2]][0]
    te, re = pose_errors(last[1], jump[2])
    assert te < 0.25 and re < 2.5, (te, re)


def _wait_pose(probe, stamp, node, timeout=60.0):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        with probe.lock:
            if any(_pose_of(m)[0] == stamp for m in probe.poses):
                return
        time.sleep(0.2)
    raise AssertionError(f"no pose for stamp {stamp}: {probe.last_diag()}\n{node.tail()}")


def test_bad_inputs_leave_the_node_publishing(world, running):
    from mcloc_ros.geometry import invert_pose

    node, probe = running
    cam, jump, rgb = world["cam"], world["jump"], world["rgb_jump"]
    base = world["stamps"][-1] + 3_000_000_000
    probe.pub_info.publish(_info_msg(cam, base))
    time.sleep(0.3)
    d0 = probe.last_diag()

    def bump(key, before):
        return lambda d: _count(d, key) > _count(before, key)

    # 1. unknown encoding
    probe.pub_image.publish(_image_msg(rgb[3], base, encoding="16UC1"))
    d = probe.wait_diag(bump("skipped: image encoding", d0), 20.0, "the encoding skip", node)
    assert "16UC1" in d["last reason"]
    # 2. image size does not match camera_info
    small = np.ascontiguousarray(rgb[3][::2, ::2])
    probe.pub_image.publish(_image_msg(small, base + 1))
    d = probe.wait_diag(bump("skipped: image size mismatch", d0), 20.0, "the size-mismatch skip", node)
    assert "80x60" in d["last reason"]
    # 3. NaN quaternion prior, 4. prior in the wrong frame
    nan_prior = _prior_msg(jump[3], np.eye(6) * 0.01, base + 2)
    nan_prior.pose.pose.orientation.x = float("nan")
    probe.pub_prior.publish(nan_prior)
    d = probe.wait_diag(lambda d: _count(d, "rejected: prior_pose") >= _count(d0, "rejected: prior_pose") + 1, 20.0,
                        "the NaN prior rejection", node)
    assert "nan" in d["last reason"]
    probe.pub_prior.publish(_prior_msg(jump[3], np.eye(6) * 0.01, base + 3, frame="odom"))
    d = probe.wait_diag(lambda d: _count(d, "rejected: prior_pose") >= _count(d0, "rejected: prior_pose") + 2, 20.0,
                        "the wrong-frame prior rejection", node)
    assert "wrong frame" in d["last reason"] and "'odom'" in d["last reason"]
    # 5. a stamp older than the last processed frame
    probe.pub_image.publish(_image_msg(rgb[3], world["stamps"][0]))
    d = probe.wait_diag(bump("skipped: stamp went backwards", d0), 20.0, "the backwards-stamp skip", node)
    assert node.alive()
    # A good frame after all that is localized and published.
    s_good = base + 400_000_000
    odom_last = world["odom"][-1].world_from_cam
    probe.pub_odom.publish(_odom_msg(odom_last @ invert_pose(jump[0]) @ jump[3], s_good))
    time.sleep(0.1)
    probe.pub_image.publish(_image_msg(rgb[3], s_good))
    _wait_pose(probe, s_good, node)
    d = probe.wait_diag(lambda d: _count(d, "frames published") > _count(d0, "frames published"), 10.0, "diagnostics", node)
    assert d["_level"] in (b"\x00", b"\x01")


def test_unreadable_mesh_and_parameters(world, ros_env, tmp_path):
    """A node whose mesh cannot be read starts, reports ERROR, refuses to localize, answers,
    and its parameters are exactly those of config/mcloc.yaml."""
    import yaml
    from rcl_interfaces.srv import GetParameters, ListParameters
    from std_srvs.srv import Trigger

    from rclpy.parameter import parameter_value_to_python

    missing = tmp_path / "no_such_mesh.glb"
    ns = "/nomesh"  # beside the street node of the other tests, on its own topics
    node = NodeProcess(tmp_path, {"mesh_path": str(missing), "image_transport": "compressed"}, ros_env, "nomesh",
                       namespace=ns)
    probe = Probe(namespace=ns)
    NODE = probe.fqn
    try:
        d = probe.wait_diag(lambda d: "mesh unreadable" in d.get("_message", ""), 60.0, "the mesh error", node)
        assert d["_level"] == b"\x02" and str(missing) in d["_message"]
        cfg = yaml.safe_load((Path(__file__).resolve().parents[1] / "config" / "mcloc.yaml").read_text())
        want = cfg["/**/mcloc_node"]["ros__parameters"]
        names = probe.call(ListParameters, f"{NODE}/list_parameters", ListParameters.Request(), 20.0).result.names
        assert set(names) == set(want), (sorted(set(names) - set(want)), sorted(set(want) - set(names)))
        values = probe.call(GetParameters, f"{NODE}/get_parameters", GetParameters.Request(names=list(names)), 20.0).values
        got = dict(zip(names, (parameter_value_to_python(v) for v in values)))
        for k, v in want.items():
            if k in ("mesh_path", "image_transport"):
                continue
            g = list(got[k]) if isinstance(got[k], (list, tuple)) or hasattr(got[k], "tolist") else got[k]
            assert g == v, (k, g, v)
        # Frames are skipped with that reason; the service answers at once with it.
        cam = world["cam"]
        probe.pub_info.publish(_info_msg(cam, world["stamps"][0]))
        time.sleep(0.3)
        # image_transport compressed: a PNG on image/compressed is decoded, checked against
        # camera_info, then skipped for the mesh.
        import io

        from PIL import Image as PILImage
        from sensor_msgs.msg import CompressedImage

        from mcloc_ros.conversions import ns_to_stamp

        pub_c = probe.node.create_publisher(CompressedImage, f"{ns}/image/compressed", 5)
        buf = io.BytesIO()
        PILImage.fromarray(world["rgb"][0]).save(buf, format="PNG")
        cmsg = CompressedImage(format="rgb8; png compressed bgr8", data=buf.getvalue())
        cmsg.header.stamp = ns_to_stamp(world["stamps"][0])
        time.sleep(0.5)
        pub_c.publish(cmsg)
        d = probe.wait_diag(lambda d: _count(d, "skipped: mesh unreadable") >= 1, 20.0, "the mesh skip", node)
        assert _count(d, "frames received") == 1
        resp = probe.call(Trigger, f"{NODE}/relocalize", Trigger.Request(), 10.0)
        assert not resp.success and "mesh unreadable" in resp.message
        # initialpose is checked against global_frame_id.
        from geometry_msgs.msg import PoseWithCovarianceStamped

        pub_init = probe.node.create_publisher(PoseWithCovarianceStamped, f"{ns}/initialpose", 10)
        time.sleep(0.5)
        pub_init.publish(_prior_msg(world["poses"][0], np.eye(6) * 0.01, world["stamps"][0], frame="base_link"))
        d = probe.wait_diag(lambda d: _count(d, "rejected: initialpose") >= 1, 20.0, "the initialpose rejection", node)
        assert "'base_link'" in d["last reason"]
        # Refiner keys can be changed at run time and are validated; the others are read-only.
        from rcl_interfaces.msg import Parameter as ParamMsg, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters

        def set_param(name, **value):
            req = SetParameters.Request(parameters=[ParamMsg(name=name, value=ParameterValue(**value))])
            return probe.call(SetParameters, f"{NODE}/set_parameters", req, 10.0).results[0]

        assert set_param("tracking.stages.0.steps", type=ParameterType.PARAMETER_INTEGER, integer_value=5).successful
        bad = set_param("tracking.stages.0.level", type=ParameterType.PARAMETER_STRING, string_value="bogus")
        assert not bad.successful and "bogus" in bad.reason
        assert not set_param("global_frame_id", type=ParameterType.PARAMETER_STRING, string_value="odom").successful
        assert node.alive()
        with probe.lock:
            assert not probe.poses
    finally:
        probe.close()
        rc = node.stop()
    assert rc == 0, node.tail()


def test_launch_file_compiles():
    path = Path(__file__).resolve().parents[1] / "launch" / "mcloc.launch.py"
    code = compile(path.read_text(), str(path), "exec")
    assert "generate_launch_description" in code.co_names


def test_launch_file():
    launch_ros = pytest.importorskip("launch_ros", reason="launch_ros is not installable from the wheels here")
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "launch" / "mcloc.launch.py"
    spec = importlib.util.spec_from_file_location("mcloc_launch", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ld = mod.generate_launch_description()
    assert ld.entities and launch_ros is not None
