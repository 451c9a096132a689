"""The real ``mcloc_node`` (a managed node) over real DDS (FastDDS, loopback only).

Three node processes (``python -m mcloc_ros.ros.node``), each driven as a robot stack would:

* ``running``: a street mesh, ``autostart``; a small bag (160x120 frames, drifting odometry of
  ``base_link``, one noisy prior) is played into it with ``mcloc play``; then inputs are
  published from here: standing still (motion gate), a 2 m jump with ``~/relocalize`` called
  concurrently, bad inputs, a stamp jump back (bag loop), an rviz-style 2-D initialpose.
* ``test_lifecycle_...``: ``autostart: false``; configure / activate / deactivate / cleanup /
  shutdown through ``~/change_state`` as a lifecycle manager does, RSS read from /proc, the
  saved pose of the first node, compressed images, a network with NaN weights and a render
  that fails, each reported on /diagnostics while the node stays up.
* ``test_bad_parameters_...``: the parameters that used to crash the node.

Tracking frames run the default tracking preset (align: Gauss-Newton from odometry), its fine
stage at the images' 120 px; the standalone preset is small (two beams, 8 candidates a step,
120 px) so that a standalone frame takes up to 15 s on a shared 2-core CPU; the bag is played
slowly (``RATE``) so that frames are not dropped while a refinement runs.
"""
import importlib.util
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

DOMAIN_ID = int(os.environ.get("MCLOC_TEST_DOMAIN_ID", "83"))   # another id: test runs side by side do not meet
NODE = "/mcloc_node"
FPS = 5.0
N_FRAMES = 10
RATE = 0.02            # play speed: one frame every 1 / (FPS * RATE) = 10 s of wall time
STEP_M = 0.2           # camera motion per frame (1 m/s at 5 Hz)
DRIFT_M = 0.03         # odometry drift per frame (m, along the street) ...
DRIFT_DEG = 0.3        # ... and in heading (deg)
TOLERANCE_S = 0.5      # transform_tolerance of the street node
ROOT = Path(__file__).resolve().parents[1]

# Tracking: the default preset (align) with its fine stage at the images' 120 px. Relocalizing: two beams, 8 candidates
# a step and every stage at 120 px; the step budgets stay the presets' own (a stage ends early once its search has
# settled, and only a settled search converges).
FAST = {
    "tracking.stages.2.short_side_px": 120,
    "standalone.beams": 2, "standalone.stages.0.candidates_per_beam": 8, "standalone.stages.1.candidates_per_beam": 8,
    "standalone.stages.2.candidates_per_beam": 8, "standalone.stages.2.short_side_px": 120,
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


def _rz(deg: float) -> np.ndarray:
    from mcloc_ros.geometry import rotvec_to_matrix

    return rotvec_to_matrix(np.array([0.0, 0.0, math.radians(deg)]))


@pytest.fixture(scope="module")
def world(tmp_path_factory, street_walk):
    """Street mesh, the camera extrinsic, camera and base poses, images (the street walk from
    seed 1), the bag."""
    from mcloc_ros.bagio import BagFrame, PoseStamp, Sequence, write_sequence
    from mcloc_ros.geometry import invert_pose, make_pose, pose_errors, rotvec_to_matrix
    from mcloc_ros.render import Renderer
    from mcloc_ros.uncertainty import cam_to_base

    d = tmp_path_factory.mktemp("node")
    walk = street_walk(1, N_FRAMES, STEP_M)
    scene, mesh, cam, start, poses, rgb = walk.scene, walk.mesh, walk.camera, walk.start, walk.poses, walk.rgb
    # base_link stands level on the ground (z = 0) under the camera, x along its view: the
    # extrinsic base_from_cam holds the camera's height and its (small) pitch.
    fwd = start[:3, 2].copy()
    fwd[2] = 0.0
    fwd /= np.linalg.norm(fwd)
    base0 = make_pose(np.stack([fwd, np.cross([0.0, 0.0, 1.0], fwd), [0.0, 0.0, 1.0]], axis=1),
                      [start[0, 3], start[1, 3], 0.0])
    E = invert_pose(base0) @ start
    jump = _walk(start, 4, STEP_M, offset=-2.0)          # 2 m behind the first frame
    far = _walk(start, 8, STEP_M, offset=4.0)            # 4 m ahead: the 2-D initialpose
    with Renderer(scene) as r:
        rgb_jump = r.render(invert_pose(jump), cam).rgb
        rgb_far = r.render(invert_pose(far), cam).rgb
        gl_renderer = str(r.info().get("gl_renderer", ""))
    iE = invert_pose(E)
    t0 = 100_000_000_000
    stamps = [t0 + int(i * 1e9 / FPS) for i in range(N_FRAMES)]
    # Odometry of base_link at 4x the frame rate: the true motion of each quarter step with an
    # error in the camera's own frame (forward along optical z, yaw about optical y), so that it
    # drifts like wheel odometry.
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
        odom.append(PoseStamp(t0 + int(a * 1e9 / FPS), o @ iE, frame_id="odom", child_frame_id="base_link"))
    # One more odometry message 0.1 s after the last image keeps the player (and its DDS writer)
    # alive for a while after that image, so that the image is delivered before it exits.
    odom.append(PoseStamp(odom[-1].stamp_ns + 100_000_000, odom[-1].world_from_cam.copy(), frame_id="odom",
                          child_frame_id="base_link"))  # standing still
    # A noisy retrieval-like prior of base_link on the first frame: 0.3 m and 3 deg off.
    prior_cam = make_pose(_rz(3.0) @ poses[0][:3, :3], poses[0][:3, 3] + [0.2, -0.22, 0.0])
    prior_T, prior_cov = cam_to_base(prior_cam, np.diag([0.3 ** 2, 0.3 ** 2, 0.05 ** 2] + [math.radians(5.0) ** 2] * 3), E)
    seq = Sequence(
        frames=[BagFrame(s, rgb[i], cam, poses[i]) for i, s in enumerate(stamps)],
        odom=odom,
        priors=[PoseStamp(stamps[0], prior_T, prior_cov, child_frame_id="base_link")],
    )
    bag = write_sequence(d / "bag", seq)
    odom_only = [float(pose_errors(odom[4 * i].world_from_cam @ E, poses[i])[0]) for i in range(N_FRAMES)]
    return {"dir": d, "mesh": mesh, "cam": cam, "E": E, "poses": poses, "rgb": rgb, "jump": jump,
            "gl_renderer": gl_renderer,
            "rgb_jump": rgb_jump, "far": far, "rgb_far": rgb_far, "stamps": stamps, "bag": bag, "odom": odom,
            "odom_only_err": odom_only, "seq": seq, "scene": scene}


class NodeProcess:
    """``python -m mcloc_ros.ros.node`` in a subprocess with parameters from YAML files."""

    def __init__(self, tmp: Path, params: dict, env: dict, name: str, namespace: str = "",
                 args: tuple[str, ...] = ()) -> None:
        import yaml

        self.log_path = tmp / f"{name}.log"
        extra = tmp / f"{name}.yaml"
        extra.write_text(yaml.safe_dump({"/**/mcloc_node": {"ros__parameters": params}}))
        cmd = [sys.executable, "-m", "mcloc_ros.ros.node", "--ros-args", "--params-file",
               str(ROOT / "config" / "mcloc.yaml"), "--params-file", str(extra),
               "-r", f"image:={namespace}/camera/image_raw", "-r", f"camera_info:={namespace}/camera/camera_info",
               "-r", f"image/compressed:={namespace}/camera/image_raw/compressed", *args]
        if namespace:
            cmd += ["-r", f"__ns:={namespace}"]
        self.log = open(self.log_path, "w")
        self.proc = subprocess.Popen(cmd, env=env, stdout=self.log, stderr=subprocess.STDOUT, cwd=str(ROOT))

    def alive(self) -> bool:
        return self.proc.poll() is None

    def text(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return self.log_path.read_text()

    def tail(self, n: int = 40) -> str:
        return "\n".join(self.text().splitlines()[-n:])

    def rss_mb(self) -> float:
        from mcloc_ros.ros.memory import rss_mb  # the node's own reader: one definition of RSS

        v = rss_mb(self.proc.pid)
        if not math.isfinite(v):
            raise AssertionError("no VmRSS")
        return v

    def stop(self, timeout: float = 60.0, sig: int = signal.SIGINT) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
                self.log.close()
                name = signal.Signals(sig).name
                raise AssertionError(f"node did not exit within {timeout} s of {name}:\n{self.tail()}")
        self.log.close()
        return self.proc.returncode


class Probe:
    """A test-side node on its own context and executor thread: records the node's output
    (with rviz's default reliable QoS), publishes inputs, calls services."""

    def __init__(self, record_path: Path | None = None, namespace: str = "") -> None:
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
        from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped, TransformStamped
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import CameraInfo, CompressedImage, Image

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
        self.tf: list = []
        self.status: list = []
        self.raw: list = []  # (topic, msgtype, recv ns, cdr bytes) for the mcap recording
        latched = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)  # rviz's default
        n = self.node
        n.create_subscription(PoseWithCovarianceStamped, f"{self.fqn}/pose", self._cb(self.poses), latched)
        n.create_subscription(PoseArray, f"{self.fqn}/particles", self._cb(self.particles), reliable)
        n.create_subscription(DiagnosticArray, "/diagnostics", self._cb(self.diags), 50)
        n.create_subscription(Image, f"{self.fqn}/debug_image", self._cb(self.debug), reliable)
        n.create_subscription(TransformStamped, f"{self.fqn}/map_to_odom", self._cb(self.tf), reliable)
        n.create_subscription(DiagnosticStatus, f"{self.fqn}/relocalize_status", self._cb(self.status), latched)
        if record_path is not None:
            for topic, cls, qos in ((f"{NODE}/pose", PoseWithCovarianceStamped, latched),
                                    (f"{NODE}/particles", PoseArray, reliable),
                                    (f"{NODE}/map_to_odom", TransformStamped, reliable),
                                    ("/diagnostics", DiagnosticArray, 50)):
                typename = cls.__module__.split(".")[0] + "/msg/" + cls.__name__
                n.create_subscription(cls, topic, self._raw_cb(topic, typename), qos, raw=True)
        sensor = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_image = n.create_publisher(Image, f"{NS}/camera/image_raw", sensor)
        self.pub_cimage = n.create_publisher(CompressedImage, f"{NS}/camera/image_raw/compressed", sensor)
        self.pub_info = n.create_publisher(CameraInfo, f"{NS}/camera/camera_info", sensor)
        # A retrieval node publishing best effort: the node's prior_pose subscription must match it.
        self.pub_prior = n.create_publisher(PoseWithCovarianceStamped, f"{NS}/prior_pose",
                                            QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.pub_init = n.create_publisher(PoseWithCovarianceStamped, f"{NS}/initialpose", 10)  # rviz: reliable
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
            time.sleep(0.01)
        assert fut.done(), f"service {name} did not answer within {timeout} s"
        return fut.result()

    def change_state(self, transition: str, timeout: float = 120.0) -> bool:
        """Drive a lifecycle transition by label (configure, activate, ...) as a lifecycle manager does."""
        from lifecycle_msgs.srv import ChangeState

        req = ChangeState.Request()
        req.transition.label = transition
        return self.call(ChangeState, f"{self.fqn}/change_state", req, timeout).success

    def get_state(self) -> str:
        from lifecycle_msgs.srv import GetState

        return self.call(GetState, f"{self.fqn}/get_state", GetState.Request(), 10.0).current_state.label

    def set_param(self, name: str, value) -> object:
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        req = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
        return self.call(SetParameters, f"{self.fqn}/set_parameters", req, 10.0).results[0]

    def get_params(self, names: list[str]) -> dict:
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        values = self.call(GetParameters, f"{self.fqn}/get_parameters", GetParameters.Request(names=names), 10.0).values
        return {n: (v.type, parameter_value_to_python(v)) for n, v in zip(names, values)}

    def status_of(self, rid: int) -> list:
        with self.lock:
            return [s for s in self.status if {kv.key: kv.value for kv in s.values}.get("request_id") == str(rid)]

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
    from mcloc_ros.ros.conversions import rgb_to_image

    msg = rgb_to_image(rgb, stamp_ns, frame)
    msg.encoding = encoding
    return msg


def _png_msg(rgb, stamp_ns, frame="camera_optical_frame"):
    import io

    from PIL import Image as PILImage
    from sensor_msgs.msg import CompressedImage

    from mcloc_ros.ros.conversions import ns_to_stamp

    buf = io.BytesIO()
    PILImage.fromarray(rgb).save(buf, format="PNG", compress_level=1)
    m = CompressedImage(format="rgb8; png compressed bgr8", data=buf.getvalue())
    m.header.stamp = ns_to_stamp(stamp_ns)
    m.header.frame_id = frame
    return m


def _info_msg(cam, stamp_ns):
    from sensor_msgs.msg import CameraInfo

    from mcloc_ros.ros.conversions import ns_to_stamp

    m = CameraInfo(width=cam.width, height=cam.height, distortion_model="plumb_bob")
    m.header.stamp = ns_to_stamp(stamp_ns)
    m.header.frame_id = "camera_optical_frame"
    m.k = cam.K.reshape(-1).astype(float)
    m.d = [0.0] * 5
    return m


def _pose_msg(T, cov, stamp_ns, frame="map"):
    from mcloc_ros.ros.conversions import pose_with_cov_to_msg

    return pose_with_cov_to_msg(T, cov, stamp_ns, frame)


def _odom_msg(T, stamp_ns, child="base_link"):
    from nav_msgs.msg import Odometry

    from mcloc_ros.ros.conversions import matrix_to_pose_msg, ns_to_stamp

    m = Odometry()
    m.header.stamp = ns_to_stamp(stamp_ns)
    m.header.frame_id, m.child_frame_id = "odom", child
    m.pose.pose = matrix_to_pose_msg(T)
    return m


def _pose_of(msg):
    from mcloc_ros.ros.conversions import pose_msg_to_matrix, stamp_to_ns

    return stamp_to_ns(msg.header.stamp), pose_msg_to_matrix(msg.pose.pose), np.asarray(msg.pose.covariance).reshape(6, 6)


def _tf_of(msg):
    from mcloc_ros.ros.conversions import stamp_to_ns, transform_msg_to_matrix

    return stamp_to_ns(msg.header.stamp), transform_msg_to_matrix(msg.transform), msg.header.frame_id, msg.child_frame_id


def _wait_pose(probe, stamp, node, timeout=60.0):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        with probe.lock:
            mine = [_pose_of(m) for m in probe.poses if _pose_of(m)[0] == stamp]
        if mine:
            return mine[-1]
        time.sleep(0.1)
    raise AssertionError(f"no pose for stamp {stamp}: {probe.last_diag()}\n{node.tail()}")


def _base(world, T_cam):
    from mcloc_ros.geometry import invert_pose

    return T_cam @ invert_pose(world["E"])


def _extrinsic_param(E) -> list:
    from mcloc_ros.geometry import pose_to_pq

    p, q = pose_to_pq(E)
    return [float(v) for v in (*p, *q)]


# ----------------------------------------------------------------------------- the street node
@pytest.fixture(scope="module")
def running(world, ros_env):
    """The node on the street mesh with fast settings and the real extrinsic, and the probe."""
    params = {"mesh_path": str(world["mesh"]), "publish_debug_image": True, "autostart": True,
              "base_from_cam": _extrinsic_param(world["E"]), "transform_tolerance": TOLERANCE_S,
              "update_min_d": 0.1, "saved_pose_path": str(world["dir"] / "saved" / "pose.yaml"),
              "save_pose_rate": 5.0, **FAST}
    node = NodeProcess(world["dir"], params, ros_env, "street")
    probe = Probe(record_path=world["dir"] / "recorded")
    try:
        probe.wait_diag(lambda d: d.get("localizer") == "ready" and d.get("lifecycle state") == "active", 120.0,
                        "the localizer to be ready", node)
        yield node, probe
    finally:
        probe.close()
        rc = node.stop()
        assert rc == 0, f"node exit code {rc}:\n{node.tail()}"
        assert "Traceback" not in node.text(), node.text()


def test_bag_replay_poses_and_map_to_odom(world, running):
    from mcloc_ros.geometry import invert_pose, pose_errors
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
        tfs = [_tf_of(m) for m in probe.tf]
    stamps = world["stamps"]
    by_stamp = {s: i for i, s in enumerate(stamps)}
    # The first frame ran the standalone preset: on llvmpipe (software GL) the worker then renews
    # its renderer, so that the driver gives back that relocalization's draw memory.
    renewals = _count(probe.last_diag(), "renderer renewals")
    software_gl = "llvmpipe" in world["gl_renderer"].lower()
    assert renewals >= 1 if software_gl else renewals == 0, (renewals, world["gl_renderer"])
    # Every frame of this bag has a prior (the first one from /prior_pose, the others from odometry).
    assert len(got) >= math.ceil(0.9 * N_FRAMES), f"{len(got)} poses for {N_FRAMES} frames: {probe.last_diag()}\n{node.tail()}"
    assert all(s in by_stamp for s, _, _ in got), "published stamps must be image stamps"
    assert len({s for s, _, _ in got}) == len(got)
    assert set(frames) == {"map"}
    for _, T, cov in got:
        assert np.all(np.isfinite(T)) and np.all(np.isfinite(cov))
        assert np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > 0
    # ~/pose is of base_link (z up, x forward), not of the camera optical frame.
    gt_base = {s: _base(world, world["poses"][i]) for s, i in by_stamp.items()}
    errs = [pose_errors(T, gt_base[s]) for s, T, _ in got]
    t_err = np.array([e[0] for e in errs])
    r_err = np.array([e[1] for e in errs])
    for _, T, _ in got:
        assert T[:3, 2] @ [0.0, 0.0, 1.0] > 0.99 and abs(T[2, 3]) < 0.2  # level, on the ground
    # Bound: renders of this very mesh are the images, so the error comes from the search
    # alone; the tiny schedules end with a noise std of a few cm / 0.2 deg, and the converged
    # test of the tracking preset allows 0.1 m / 1 deg of motion of the best pose. The
    # odometry prior alone drifts to 0.27 m / 2.7 deg by the last frame.
    assert float(np.median(t_err)) < 0.15, (t_err, r_err)
    assert float(np.median(r_err)) < 1.5, (t_err, r_err)
    assert float(np.median(t_err[-3:])) < world["odom_only_err"][-1], "no better than odometry alone"
    # map->odom (AMCL): world_from_odom = world_from_base(t) odom_from_base(t)^-1, stamped t + tolerance.
    odom = {o.stamp_ns: o.world_from_cam for o in world["odom"]}
    tol_ns = int(TOLERANCE_S * 1e9)
    tf_by_stamp = {s: (M, f, c) for s, M, f, c in tfs}
    checked = 0
    for (s, T, _), (te, re) in zip(got, errs):
        assert s + tol_ns in tf_by_stamp, (s, sorted(tf_by_stamp))
        M, f, c = tf_by_stamp[s + tol_ns]
        assert (f, c) == ("map", "odom")
        M_gt = gt_base[s] @ invert_pose(odom[s])
        mt, mr = pose_errors(M, M_gt)
        # The same rotation error; the translation error grows by the lever of odom's origin.
        lever = float(np.linalg.norm(odom[s][:3, 3]))
        assert abs(mr - re) < 0.05 and mt <= te + math.radians(re) * lever + 1e-3, (mt, mr, te, re, lever)
        assert np.allclose(M @ odom[s], T, atol=1e-6)
        checked += 1
    assert checked == len(got)
    assert all(s - tol_ns >= stamps[0] for s in tf_by_stamp)  # never stamped before the data
    with probe.lock:
        assert probe.particles, "no ~/particles on a reliable (rviz) subscription"
        assert len(probe.particles[-1].poses) >= 1
        dbg = probe.debug[-1] if probe.debug else None
    # The debug image (reliable, depth 1): the render at the estimate blended with the camera image.
    assert dbg is not None and (dbg.width, dbg.height, dbg.encoding) == (160, 120, "rgb8")
    from mcloc_ros.ros.conversions import image_to_rgb, stamp_to_ns

    blend = image_to_rgb(dbg).astype(float)
    cam_img = world["rgb"][by_stamp[stamp_to_ns(dbg.header.stamp)]].astype(float)
    assert np.abs(blend - cam_img).mean() < 20.0  # render at a good estimate ~ the image
    d = probe.last_diag()
    assert d["state"] == "tracking" and float(d["position std (m)"]) > 0, d
    assert d["camera extrinsic"] == "parameter" and d["pose frame"] == "base_link in map"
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
                          f"{NODE}/map_to_odom": "geometry_msgs/msg/TransformStamped",
                          "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray"}
        pose_conn = [c for c in r.connections if c.topic == f"{NODE}/pose"]
        n = 0
        for conn, _, data in r.messages(connections=pose_conn):
            msg = ts.deserialize_cdr(data, conn.msgtype)
            assert msg.header.frame_id == "map"
            n += 1
        assert n >= math.ceil(0.9 * N_FRAMES)


def test_saved_pose_is_the_last_pose(world, running):
    import yaml

    node, probe = running
    path = world["dir"] / "saved" / "pose.yaml"
    doc = yaml.safe_load(path.read_text())
    with probe.lock:
        s, T, cov = _pose_of(probe.poses[-1])
    assert doc["frame_id"] == "map" and doc["child_frame_id"] == "base_link"
    assert doc["stamp_ns"] == s and np.allclose(doc["position"], T[:3, 3], atol=1e-6)
    assert np.allclose(np.asarray(doc["covariance"]).reshape(6, 6), cov)
    assert not list(path.parent.glob("*.tmp")), "a temporary file was left behind"


def test_motion_gate_standing_still(world, running):
    """Robot standing still: no refinement (AMCL's update_min_d), the propagated pose is published."""
    node, probe = running
    cam, stamps, odom_last = world["cam"], world["stamps"], world["odom"][-1].world_from_cam
    d0 = probe.last_diag()
    with probe.lock:
        _, T_last, cov_last = _pose_of(probe.poses[-1])
    new = [stamps[-1] + 300_000_000, stamps[-1] + 500_000_000]
    for s in new:
        probe.pub_odom.publish(_odom_msg(odom_last, s))
        time.sleep(0.1)
        probe.pub_info.publish(_info_msg(cam, s))
        probe.pub_image.publish(_image_msg(world["rgb"][-1], s))
        s_, T, cov = _wait_pose(probe, s, node)
        assert np.allclose(T, T_last, atol=1e-6) and np.allclose(cov, cov_last)
    d = probe.wait_diag(lambda d: _count(d, "frames propagated") >= _count(d0, "frames propagated") + 2, 10.0,
                        "propagated frames", node)
    assert _count(d, "frames processed") == _count(d0, "frames processed"), "refined while standing still"
    assert d["state"] == "tracking"


def test_relocalize_answers_at_once(world, running):
    """~/relocalize never blocks: concurrent calls answer within a second with request ids, and
    each outcome arrives on ~/relocalize_status; parameters answer meanwhile."""
    from rcl_interfaces.srv import GetParameters
    from std_srvs.srv import Trigger

    from mcloc_ros.geometry import invert_pose, make_pose, pose_errors
    from mcloc_ros.uncertainty import cam_to_base

    node, probe = running
    cam, jump, rgb = world["cam"], world["jump"], world["rgb_jump"]
    s0 = world["stamps"][-1] + 1_000_000_000
    stamps = [s0 + int(i * 1e9 / FPS) for i in range(len(jump))]
    # The camera jumped 2 m; odometry did not see it (it continues from its last value), the
    # prior (best effort, from a retrieval node) does: 0.15 m off the new pose.
    odom_last = world["odom"][-1].world_from_cam
    prior_c = make_pose(jump[0][:3, :3], jump[0][:3, 3] + [0.1, 0.11, 0.0])
    prior, cov = cam_to_base(prior_c, np.diag([0.2 ** 2, 0.2 ** 2, 0.03 ** 2] + [math.radians(3.0) ** 2] * 3), world["E"])
    answers, times = [], []

    def call():
        t = time.monotonic()
        r = probe.call(Trigger, f"{NODE}/relocalize", Trigger.Request(), 10.0)
        times.append(time.monotonic() - t)
        answers.append(r)

    threads = [threading.Thread(target=call) for _ in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=20.0)
    assert len(answers) == 4 and all(a.success for a in answers), [a.message for a in answers]
    assert max(times) < 1.0, times
    rids = sorted(int(a.message.split()[1]) for a in answers)
    assert len(set(rids)) == 4, [a.message for a in answers]
    for rid in rids:
        t_end = time.monotonic() + 5.0
        while not probe.status_of(rid) and time.monotonic() < t_end:
            time.sleep(0.05)
        assert probe.status_of(rid), f"no 'queued' status for request {rid}"
    probe.pub_odom.publish(_odom_msg(odom_last, stamps[0]))
    probe.pub_prior.publish(_pose_msg(prior, cov, stamps[0]))
    time.sleep(0.3)
    probe.pub_info.publish(_info_msg(cam, stamps[0]))
    probe.pub_image.publish(_image_msg(rgb[0], stamps[0]))
    # While the relocalization runs, parameters and services answer.
    probe.wait_diag(lambda d: d["state"] == "relocalizing", 30.0, "the relocalization to start", node)
    t = time.monotonic()
    r = probe.call(GetParameters, f"{NODE}/get_parameters", GetParameters.Request(names=["global_frame_id"]), 10.0)
    assert r.values[0].string_value == "map" and time.monotonic() - t < 1.0
    # The next two frames arrive during the relocalization (odometry moves with the camera again):
    # they wait in the worker's queue, and both are tracked after it, oldest first (the node keeps
    # pace with this camera: its frames so far came seconds apart).
    for i in (1, 2):
        probe.pub_odom.publish(_odom_msg(odom_last @ invert_pose(_base(world, jump[0])) @ _base(world, jump[i]), stamps[i]))
        time.sleep(0.1)
        probe.pub_info.publish(_info_msg(cam, stamps[i]))
        probe.pub_image.publish(_image_msg(rgb[i], stamps[i]))
    d = probe.wait_diag(lambda d: _count(d, "frames queued") == 2, 10.0, "both frames in the queue", node)
    assert d["state"] == "relocalizing", d
    dropped = _count(d, "frames dropped")
    _, T, _ = _wait_pose(probe, stamps[0], node, timeout=120.0)
    te, re = pose_errors(T, _base(world, jump[0]))
    assert te < 0.25 and re < 2.5, (te, re)
    for rid in rids:  # every request gets the outcome of that frame
        t_end = time.monotonic() + 5.0
        while len(probe.status_of(rid)) < 2 and time.monotonic() < t_end:
            time.sleep(0.05)
        st = probe.status_of(rid)[-1]
        kv = {k.key: k.value for k in st.values}
        assert kv["status"] == "published" and "prior_pose" in st.message, (st.message, kv)
        assert int(kv["stamp"].split(".")[0]) == stamps[0] // 1_000_000_000 and "position" in kv
    # And tracking goes on from there, through both queued frames in order.
    for i in (1, 2):
        _, T, _ = _wait_pose(probe, stamps[i], node)
        te, re = pose_errors(T, _base(world, jump[i]))
        assert te < 0.25 and re < 2.5, (i, te, re)
    with probe.lock:
        order = [_pose_of(m)[0] for m in probe.poses if _pose_of(m)[0] in stamps]
    assert order == stamps[:3], order
    d = probe.last_diag()
    assert _count(d, "frames dropped") == dropped and d["keeping pace with the images"].startswith("yes"), d


def test_bad_inputs_leave_the_node_publishing(world, running):
    from mcloc_ros.geometry import invert_pose

    node, probe = running
    cam, jump, rgb = world["cam"], world["jump"], world["rgb_jump"]
    base = world["stamps"][-1] + 3_000_000_000
    last_done = world["stamps"][-1] + 1_000_000_000 + int(2e9 / FPS)  # the last frame of the previous test
    probe.pub_info.publish(_info_msg(cam, base))
    time.sleep(0.3)
    d0 = probe.last_diag()

    def bump(key, before):
        return lambda d: _count(d, key) > _count(before, key)

    # 1. unknown encoding (depth)
    probe.pub_image.publish(_image_msg(rgb[3], base, encoding="16UC1"))
    d = probe.wait_diag(bump("skipped: image encoding", d0), 20.0, "the encoding skip", node)
    assert "16UC1" in d["last reason"]
    # 2. image size does not match camera_info
    small = np.ascontiguousarray(rgb[3][::2, ::2])
    probe.pub_image.publish(_image_msg(small, base + 1))
    d = probe.wait_diag(bump("skipped: image size mismatch", d0), 20.0, "the size-mismatch skip", node)
    assert "80x60" in d["last reason"]
    # 3. NaN quaternion prior, 4. prior in the wrong frame
    nan_prior = _pose_msg(jump[3], np.eye(6) * 0.01, base + 2)
    nan_prior.pose.pose.orientation.x = float("nan")
    probe.pub_prior.publish(nan_prior)
    d = probe.wait_diag(lambda d: _count(d, "rejected: prior_pose") >= _count(d0, "rejected: prior_pose") + 1, 20.0,
                        "the NaN prior rejection", node)
    assert "nan" in d["last reason"]
    probe.pub_prior.publish(_pose_msg(jump[3], np.eye(6) * 0.01, base + 3, frame="odom"))
    d = probe.wait_diag(lambda d: _count(d, "rejected: prior_pose") >= _count(d0, "rejected: prior_pose") + 2, 20.0,
                        "the wrong-frame prior rejection", node)
    assert "wrong frame" in d["last reason"] and "'odom'" in d["last reason"]
    # 5. a stamp a little older than the last processed frame: out of order, skipped (no reset)
    probe.pub_image.publish(_image_msg(rgb[3], last_done - 100_000_000))
    d = probe.wait_diag(bump("skipped: stamp went backwards", d0), 20.0, "the backwards-stamp skip", node)
    assert _count(d, "time jumps") == _count(d0, "time jumps")
    # 6. odometry in another frame than odom_frame_id
    bad_odom = _odom_msg(np.eye(4), base)
    bad_odom.header.frame_id = "odom_wheels"
    probe.pub_odom.publish(bad_odom)
    d = probe.wait_diag(bump("rejected: odom", d0), 20.0, "the odometry frame rejection", node)
    assert "odom_wheels" in d["last reason"]
    assert node.alive()
    # A good frame after all that is localized and published.
    s_good = base + 400_000_000
    odom_last = world["odom"][-1].world_from_cam
    probe.pub_odom.publish(_odom_msg(odom_last @ invert_pose(_base(world, jump[0])) @ _base(world, jump[3]), s_good))
    time.sleep(0.1)
    probe.pub_image.publish(_image_msg(rgb[3], s_good))
    _wait_pose(probe, s_good, node)
    d = probe.wait_diag(lambda d: _count(d, "frames published") > _count(d0, "frames published"), 10.0, "diagnostics", node)
    assert d["_level"] in (b"\x00", b"\x01")
    # the node's live memory after that refinement (heap trimmed), as the soak reads it
    assert 100.0 < float(d["RSS after the last refinement (MB)"]) < 1e5


def test_clock_jump_back_resets(world, running):
    """A bag loop / simulation reset: stamps jump back by 60 s. The node resets instead of
    skipping every later frame as 'stamp went backwards'."""
    node, probe = running
    cam = world["cam"]
    # The newest odometry so far (also when this test runs alone) ...
    probe.pub_odom.publish(_odom_msg(np.eye(4), world["stamps"][-1] + 10_000_000_000))
    time.sleep(0.3)
    d0 = probe.last_diag()
    # ... and then the bag starts again, 60 s earlier.
    s = world["stamps"][0] - 50_000_000_000 + 100_000_000
    probe.pub_odom.publish(_odom_msg(np.eye(4), s))
    time.sleep(0.2)
    probe.pub_info.publish(_info_msg(cam, s))
    probe.pub_image.publish(_image_msg(world["rgb"][0], s))
    d = probe.wait_diag(lambda d: _count(d, "skipped: no prior") > _count(d0, "skipped: no prior"), 20.0,
                        "the frame after the jump", node)
    assert _count(d, "time jumps") == _count(d0, "time jumps") + 1 and "time jumped back" in node.text()
    assert _count(d, "skipped: stamp went backwards") == _count(d0, "skipped: stamp went backwards")
    assert d["state"] == "waiting for input"


def test_2d_initialpose_relocalizes_to_the_6dof_pose(world, running):
    """rviz's "2D Pose Estimate": x, y, yaw (z, roll, pitch variance zero), stamped when the
    user clicked. The node moves it by odometry to the frame, takes height, roll and pitch from
    the extrinsic (the track was reset), searches the yaw and refines to the right 6-DoF pose."""
    from mcloc_ros.geometry import invert_pose, make_pose, pose_errors

    node, probe = running
    cam, far, rgb = world["cam"], world["far"], world["rgb_far"]
    base_gt = [_base(world, T) for T in far]
    M_true = make_pose(_rz(30.0), [1.0, -2.0, 0.0])       # map_from_odom of this run
    t_click = world["stamps"][0] - 50_000_000_000 + 500_000_000
    t_frame = t_click + 400_000_000                        # two frames (0.4 m) later
    for k, s in enumerate((t_click, t_click + 200_000_000, t_frame)):  # far[1], far[2], far[3]
        probe.pub_odom.publish(_odom_msg(invert_pose(M_true) @ base_gt[1 + k], s))
    # The click: 0.3 m off and 12 deg off in heading, at z = 0 and level, rviz's covariance.
    clicked = make_pose(_rz(12.0) @ base_gt[1][:3, :3], base_gt[1][:3, 3] + [0.25, -0.17, 0.0])
    clicked[:3, :3] = _rz(math.degrees(math.atan2(clicked[1, 0], clicked[0, 0])))  # only the yaw survives rviz
    clicked[2, 3] = 0.0
    cov = np.zeros((6, 6))
    cov[0, 0] = cov[1, 1] = 0.25
    cov[5, 5] = 0.06853891945200942
    time.sleep(0.3)
    probe.pub_init.publish(_pose_msg(clicked, cov, t_click))
    time.sleep(0.5)
    probe.pub_info.publish(_info_msg(cam, t_frame))
    probe.pub_image.publish(_image_msg(rgb[3], t_frame))
    _, T, Cov = _wait_pose(probe, t_frame, node, timeout=120.0)
    te, re = pose_errors(T, base_gt[3])
    tc, rc = pose_errors(T @ world["E"], far[3])            # the camera's 6-DoF pose
    assert te < 0.25 and re < 2.5 and tc < 0.25 and rc < 2.5, (te, re, tc, rc)
    assert abs(T[2, 3]) < 0.1
    t_end = time.monotonic() + 10.0  # the request's outcome follows the pose
    while time.monotonic() < t_end:
        with probe.lock:
            st = [m for m in probe.status if "initialpose (2-D)" in m.message]
            done = [m for m in probe.status if "yaw search" in m.message]
        if st and done:
            break
        time.sleep(0.1)
    assert st and done, [m.message for m in probe.status][-3:]
    assert "moved by odometry over 0.400 s" in done[-1].message and "extrinsic" in done[-1].message
    with probe.lock:
        M = [_tf_of(m) for m in probe.tf if _tf_of(m)[0] == t_frame + int(TOLERANCE_S * 1e9)]
    assert M and pose_errors(M[-1][1], M_true)[1] < 2.5


@pytest.mark.skipif(importlib.util.find_spec("tf2_ros") is None,
                    reason="tf2_ros is not among the wheels here: the camera extrinsic comes from base_from_cam and "
                           "map->odom is checked on ~/map_to_odom")
def test_extrinsic_and_map_to_odom_through_tf(world, ros_env, tmp_path):
    import tf2_ros
    from rclpy.time import Time

    from mcloc_ros.ros.conversions import transform_to_msg

    node = NodeProcess(tmp_path, {"mesh_path": str(world["mesh"]), "autostart": True,
                                  "base_from_cam": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], **FAST}, ros_env, "tf")
    probe = Probe()
    try:
        static = tf2_ros.StaticTransformBroadcaster(probe.node)
        static.sendTransform(transform_to_msg(world["E"], 0, "base_link", "camera_optical_frame"))
        buf = tf2_ros.Buffer()
        tf2_ros.TransformListener(buf, probe.node)
        probe.wait_diag(lambda d: d.get("lifecycle state") == "active", 120.0, "activation", node)
        s = world["stamps"][0]
        probe.pub_odom.publish(_odom_msg(world["odom"][0].world_from_cam, s))
        p0 = world["seq"].priors[0]
        probe.pub_prior.publish(_pose_msg(p0.world_from_cam, p0.covariance, p0.stamp_ns))
        probe.pub_info.publish(_info_msg(world["cam"], s))
        probe.pub_image.publish(_image_msg(world["rgb"][0], s))
        d = probe.wait_diag(lambda d: d.get("camera extrinsic") == "tf", 60.0, "the TF extrinsic", node)
        assert d["camera extrinsic"] == "tf"
        _wait_pose(probe, s, node, timeout=120.0)
        assert buf.can_transform("map", "odom", Time())
    finally:
        probe.close()
        node.stop()


# ----------------------------------------------------------------------------- lifecycle, faults
def _nan_checkpoint(path: Path) -> Path:
    """The bundled EfficientNet-Lite0 weights with NaN in the stem: a network that returns NaN."""
    import torch

    from mcloc_ros.features import efficientnet_lite0_checkpoint_path

    state = torch.load(efficientnet_lite0_checkpoint_path(), map_location="cpu", weights_only=True)
    state["_conv_stem.weight"] = torch.full_like(state["_conv_stem.weight"], float("nan"))
    torch.save(state, path)
    return path


@pytest.fixture(scope="module")
def saved_pose(world, running):
    """The street node's saved pose file (one frame is localized first when no test did it)."""
    path = world["dir"] / "saved" / "pose.yaml"
    if not path.exists():
        node, probe = running
        s, p0 = world["stamps"][0], world["seq"].priors[0]
        probe.pub_odom.publish(_odom_msg(world["odom"][0].world_from_cam, s))
        probe.pub_prior.publish(_pose_msg(p0.world_from_cam, p0.covariance, s))
        time.sleep(0.3)
        probe.pub_info.publish(_info_msg(world["cam"], s))
        probe.pub_image.publish(_image_msg(world["rgb"][0], s))
        _wait_pose(probe, s, node, timeout=120.0)
        t_end = time.monotonic() + 10.0
        while not path.exists() and time.monotonic() < t_end:
            time.sleep(0.1)
    assert path.exists()
    return path


def test_lifecycle_faults_and_saved_pose(world, running, saved_pose, ros_env, tmp_path):
    """Driven through ~/change_state like a lifecycle manager: nothing is published while
    inactive, a NaN network and a failing render are reported on /diagnostics with the node
    staying up, cleanup frees the memory, the saved pose of the street node is used at start,
    shutdown exits."""
    from mcloc_ros.geometry import invert_pose, make_pose, pose_errors, pose_from_pq
    from std_srvs.srv import Trigger

    import yaml

    street, street_probe = running
    saved = tmp_path / "saved.yaml"
    shutil.copy(saved_pose, saved)
    doc = yaml.safe_load(saved.read_text())
    T_saved = pose_from_pq(np.asarray(doc["position"]), np.asarray(doc["orientation_xyzw"]))
    # The robot was pushed 0.1 m and turned 2 deg while the node was off; that is where the camera is.
    truth = make_pose(_rz(2.0) @ T_saved[:3, :3], T_saved[:3, 3] + [0.07, -0.07, 0.0])
    from mcloc_ros.render import Renderer

    cam = world["cam"]
    with Renderer(world["scene"]) as r:
        img = r.render(invert_pose(truth @ world["E"])[None], cam).rgb[0]
    ns = "/lc"
    params = {"mesh_path": str(world["mesh"]), "autostart": False, "image_transport": "compressed",
              "checkpoint": str(_nan_checkpoint(tmp_path / "nan.pth")), "initialize_at_saved_pose": True,
              "saved_pose_path": str(saved), "save_pose_rate": 0.0, "base_from_cam": _extrinsic_param(world["E"]),
              "update_min_d": 0.0, "update_min_a": 0.0, **FAST}
    node = NodeProcess(tmp_path, params, ros_env, "lifecycle", namespace=ns)
    probe = Probe(namespace=ns)
    try:
        probe.wait_diag(lambda d: d.get("lifecycle state") == "unconfigured", 60.0, "the unconfigured node", node)
        assert probe.get_state() == "unconfigured"
        r = probe.call(Trigger, f"{probe.fqn}/relocalize", Trigger.Request(), 5.0)
        assert not r.success and "unconfigured" in r.message
        rss0 = node.rss_mb()
        assert probe.change_state("configure")
        assert probe.get_state() == "inactive"
        rss1 = node.rss_mb()
        # Configure-time parameters cannot change while configured.
        res = probe.set_param("checkpoint", "")
        assert not res.successful and "configure" in res.reason
        # Inactive: frames are ignored, nothing is published.
        s = [world["stamps"][0] + k * 200_000_000 for k in range(8)]
        probe.pub_info.publish(_info_msg(cam, s[0]))
        time.sleep(0.3)
        for k in range(2):
            probe.pub_cimage.publish(_png_msg(img, s[k]))
            time.sleep(0.3)
        probe.wait_diag(lambda d: _count(d, "frames ignored while inactive") >= 2, 20.0, "ignored frames", node)
        # Active, with the NaN network: the saved pose is tried on the next frame and fails, reported.
        assert probe.change_state("activate")
        assert probe.get_state() == "active"
        probe.pub_cimage.publish(_png_msg(img, s[2]))
        d = probe.wait_diag(lambda d: _count(d, "frames failed") >= 1, 120.0, "the NaN failure", node)
        assert d["_level"] in (b"\x01", b"\x02") and ("nan" in d["_message"].lower() or "finite" in d["_message"]), d
        assert "saved pose" in d.get("saved pose", "") and node.alive()
        with probe.lock:
            assert not probe.poses and not probe.tf and not probe.particles
        assert probe.change_state("deactivate")
        assert probe.change_state("cleanup")
        assert probe.get_state() == "unconfigured"
        # The bundled weights again (settable while unconfigured), configure and activate: the
        # saved pose is used at this start and the node relocalizes around it.
        assert probe.set_param("checkpoint", "").successful
        assert probe.change_state("configure") and probe.change_state("activate")
        probe.pub_info.publish(_info_msg(cam, s[3]))
        time.sleep(0.3)
        probe.pub_cimage.publish(_png_msg(img, s[3]))
        _, T, _ = _wait_pose(probe, s[3], node, timeout=120.0)
        te, re = pose_errors(T, truth)
        assert te < 0.25 and re < 2.5, (te, re)
        # A render that fails (a 9000x30 image needs a 36000 px wide render at 120 px short side,
        # beyond any GL framebuffer): reported, the renderer is rebuilt, the node goes on.
        from mcloc_ros.geometry import Camera

        wide = Camera(100.0, 100.0, 4499.5, 14.5, 9000, 30)
        d0 = probe.last_diag()
        probe.pub_info.publish(_info_msg(wide, s[4]))
        time.sleep(0.3)
        probe.pub_prior.publish(_pose_msg(truth, np.diag([0.01] * 3 + [1e-3] * 3), s[4]))
        time.sleep(0.2)
        probe.pub_cimage.publish(_png_msg(np.zeros((30, 9000, 3), np.uint8), s[4]))
        d = probe.wait_diag(lambda d: _count(d, "renderer rebuilds") >= 1, 120.0, "the render failure", node)
        assert "RendererError" in d["last error"] and _count(d, "frames failed") > _count(d0, "frames failed"), d
        assert d["lifecycle state"] == "active" and d["_level"] == b"\x02"
        probe.pub_info.publish(_info_msg(cam, s[5]))
        time.sleep(0.3)
        probe.pub_prior.publish(_pose_msg(truth, np.diag([0.01] * 3 + [1e-3] * 3), s[5]))
        time.sleep(0.2)
        probe.pub_cimage.publish(_png_msg(img, s[5]))
        _, T, _ = _wait_pose(probe, s[5], node, timeout=120.0)
        assert pose_errors(T, truth)[0] < 0.25
        assert probe.change_state("deactivate") and probe.change_state("cleanup")
        time.sleep(1.0)
        rss2 = node.rss_mb()
        # One more cycle doing the same work as a robot restart would: memory goes up with
        # configure and back down with cleanup. (The first cycle also mapped Mesa's EGL /
        # llvmpipe code and torch's kernels, which no process unloads: hence a warm cycle.)
        assert probe.change_state("configure")
        rss3 = node.rss_mb()
        assert probe.change_state("activate")
        probe.pub_info.publish(_info_msg(cam, s[6]))
        time.sleep(0.3)
        probe.pub_cimage.publish(_png_msg(img, s[6]))
        _wait_pose(probe, s[6], node, timeout=120.0)
        rss4 = node.rss_mb()
        assert probe.change_state("deactivate") and probe.change_state("cleanup")
        time.sleep(1.0)
        rss5 = node.rss_mb()
        print(f"\nRSS (MB): unconfigured {rss0:.0f}, configured {rss1:.0f}; after two cycles, cleaned up "
              f"{rss2:.0f}, configured {rss3:.0f}, after a frame {rss4:.0f}, cleaned up {rss5:.0f}")
        # Cleanup gives back most of what configure and a frame took, and a cycle keeps nothing:
        # with the node's fixed mmap threshold six cycles on this mesh ended within 438-443 MB
        # after cleanup (with glibc's dynamic threshold they wandered over 439-516 MB).
        assert rss3 - rss2 > 30, (rss2, rss3)
        assert rss5 < rss4 - 0.6 * (rss4 - rss2), (rss2, rss3, rss4, rss5)
        assert rss5 < rss2 + 15.0, (rss2, rss3, rss4, rss5)
        # Shutdown (from unconfigured): the node finalizes and its process exits.
        assert probe.change_state("shutdown")
        node.proc.wait(30.0)
        assert node.proc.returncode == 0, node.tail()
        assert "Traceback" not in node.text(), node.text()
    finally:
        probe.close()
        node.stop()


# ----------------------------------------------------------------------------- parameters
def test_bad_parameters_are_reported_not_raised(world, ros_env, tmp_path):
    """The values that used to crash the node: tracking_preset:=foo, integers for floats
    (prior_tolerance_s:=1, an integer YAML list for base_from_cam), image_transport:=theora,
    a missing mesh. Each is named in the log and on /diagnostics, configure fails, the node
    stays up; fixed over set_parameters it configures. No traceback at any point."""

    from rcl_interfaces.msg import ParameterType
    from rcl_interfaces.srv import ListParameters
    from std_srvs.srv import Trigger

    missing = tmp_path / "no_such_mesh.glb"
    ns = "/bad"
    node = NodeProcess(tmp_path, {"mesh_path": str(missing), "autostart": True, "base_from_cam": [0, 0, 0, 0, 0, 0, 1]},
                       ros_env, "bad", namespace=ns,
                       args=("-p", "tracking_preset:=foo", "-p", "prior_tolerance_s:=1", "-p", "image_transport:=theora"))
    probe = Probe(namespace=ns)
    NODE_ = probe.fqn
    try:
        d = probe.wait_diag(lambda d: "tracking_preset" in d.get("_message", ""), 60.0, "the parameter errors", node)
        assert d["_level"] == b"\x02" and "'foo'" in d["_message"] and "'theora'" in d["_message"], d
        assert probe.get_state() == "unconfigured" and node.alive()
        got = probe.get_params(["prior_tolerance_s", "base_from_cam"])
        assert got["prior_tolerance_s"] == (ParameterType.PARAMETER_DOUBLE, 1.0)
        assert got["base_from_cam"][0] == ParameterType.PARAMETER_DOUBLE_ARRAY
        assert list(got["base_from_cam"][1]) == [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
        r = probe.call(Trigger, f"{NODE_}/relocalize", Trigger.Request(), 5.0)
        assert not r.success and "theora" in r.message
        # Bad values are rejected with their name; good ones are taken while unconfigured.
        bad = probe.set_param("image_transport", "h264")
        assert not bad.successful and "image_transport" in bad.reason and "h264" in bad.reason
        bad = probe.set_param("transform_tolerance", "soon")
        assert not bad.successful and "transform_tolerance" in bad.reason
        assert probe.set_param("image_transport", "raw").successful
        assert probe.set_param("tracking_preset", "refine").successful
        assert not probe.change_state("configure")           # the mesh is still missing
        d = probe.wait_diag(lambda d: "mesh unreadable" in d.get("_message", ""), 20.0, "the mesh error", node)
        assert str(missing) in d["_message"]
        assert probe.set_param("mesh_path", str(world["mesh"])).successful
        assert probe.change_state("configure") and probe.change_state("activate")
        assert probe.get_state() == "active"
        # The refine preset's keys replaced the tracking preset's.
        from mcloc_ros.presets import get_preset
        from mcloc_ros.tracker import DEFAULT_TRACKING_PRESET

        names = probe.call(ListParameters, f"{NODE_}/list_parameters", ListParameters.Request(), 20.0).result.names
        assert {n for n in names if n.startswith("tracking.")} == {f"tracking.{k}" for k in get_preset("refine").to_flat()}
        # (refine and the default, align, have the same keys: the values tell them apart)
        assert get_preset("refine").beams != get_preset(DEFAULT_TRACKING_PRESET).beams
        assert probe.get_params(["tracking.beams"])["tracking.beams"][1] == get_preset("refine").beams
        # The beams of frames without odometry keep the tracking preset's keys, whatever tracking_preset is.
        assert {n for n in names if n.startswith("tracking_beams.")} == {
            f"tracking_beams.{k}" for k in get_preset("tracking").to_flat()}
        assert probe.set_param("tracking_beams.beams", 1).successful
        bad = probe.set_param("tracking_beams.beams", 0)
        assert not bad.successful and "beams" in bad.reason
        # Run time: refiner keys are validated; configure-time parameters are refused while active.
        assert probe.set_param("tracking.stages.0.steps", 4).successful
        bad = probe.set_param("tracking.stages.0.level", "bogus")
        assert not bad.successful and "bogus" in bad.reason
        bad = probe.set_param("global_frame_id", "odom")
        assert not bad.successful and "configure" in bad.reason
        assert probe.set_param("update_min_d", 1).successful   # an integer for a float, at run time too
        assert probe.get_params(["update_min_d"])["update_min_d"] == (ParameterType.PARAMETER_DOUBLE, 1.0)
        r = probe.call(Trigger, f"{NODE_}/relocalize", Trigger.Request(), 5.0)
        assert r.success and r.message.startswith("request 1 queued"), r.message
        assert node.alive()
    finally:
        probe.close()
        rc = node.stop(sig=signal.SIGTERM)  # as a process manager stops it: the same orderly stop as Ctrl-C
    text = node.text()
    assert rc == 0, text
    assert "Traceback" not in text and "Exception" not in text, text
    assert "parameter 'tracking_preset': 'foo'" in text and "parameter 'image_transport': 'theora'" in text
    # The identity extrinsic with a base frame: warned (the pose would be the optical frame).
    assert "base_from_cam is the identity" in text


def test_defaults_initial_pose_parameters_and_map_reload(world, ros_env, tmp_path):
    """Every declared parameter is in config/mcloc.yaml with its default. With the default
    extrinsic the pose is z up (not the optical frame); set_initial_pose relocalizes at
    activation; mesh_path reloads the map at run time and a bad one is refused or reported."""
    import yaml

    from rcl_interfaces.srv import ListParameters

    from mcloc_ros.geometry import invert_pose, pose_errors
    from mcloc_ros.ros.parameters import DEFAULT_BASE_FROM_CAM, parse_extrinsic

    cam_T = world["poses"][0]
    B = parse_extrinsic(DEFAULT_BASE_FROM_CAM)
    base_T = cam_T @ invert_pose(B)          # the base is at the camera, level, x along the view
    yaw = math.atan2(base_T[1, 0], base_T[0, 0])
    changed = {"mesh_path": str(world["mesh"]), "autostart": True, "set_initial_pose": True,
               "initial_pose.x": float(base_T[0, 3]) + 0.2, "initial_pose.y": float(base_T[1, 3]) - 0.15,
               "initial_pose.z": float(base_T[2, 3]) + 0.05, "initial_pose.yaw": yaw + math.radians(8.0),
               "saved_pose_path": str(tmp_path / "pose.yaml"), **FAST}
    ns = "/cfg"
    node = NodeProcess(tmp_path, changed, ros_env, "cfg", namespace=ns)
    probe = Probe(namespace=ns)
    try:
        probe.wait_diag(lambda d: d.get("lifecycle state") == "active", 120.0, "the active node", node)
        text = (ROOT / "config" / "mcloc.yaml").read_text()
        want = yaml.safe_load(text)["/**/mcloc_node"]["ros__parameters"]
        # The refiner keys are listed commented out (set, they would pin another preset's keys too).
        from mcloc_ros.tracker import ROLES

        roles = tuple(r + "." for r in ROLES)
        role_lines = [ln.strip()[2:] for ln in text.splitlines()
                      if ln.strip().startswith(tuple("# " + r for r in roles))]
        assert role_lines and not any(k.startswith(roles) for k in want)
        want.update(yaml.safe_load("\n".join(role_lines)))
        names = probe.call(ListParameters, f"{probe.fqn}/list_parameters", ListParameters.Request(), 20.0).result.names
        assert set(names) == set(want), (sorted(set(names) - set(want)), sorted(set(want) - set(names)))
        got = probe.get_params(list(names))
        for k, v in want.items():
            if k in changed:
                continue
            g = got[k][1]
            g = list(g) if isinstance(g, (list, tuple)) or hasattr(g, "tolist") else g
            assert g == v, (k, g, v)
        # set_initial_pose: the first frame relocalizes around initial_pose.{x, y, z, yaw}.
        s = world["stamps"][0]
        probe.pub_info.publish(_info_msg(world["cam"], s))
        time.sleep(0.3)
        probe.pub_image.publish(_image_msg(world["rgb"][0], s))
        _, T, _ = _wait_pose(probe, s, node, timeout=120.0)
        te, re = pose_errors(T, base_T)
        assert te < 0.25 and re < 2.5, (te, re)
        assert T[:3, 2] @ [0.0, 0.0, 1.0] > 0.99, "the default extrinsic must give a z-up base pose"
        with probe.lock:
            assert any("initial_pose parameters" in m.message for m in probe.status)
        # mesh_path at run time: a missing file is refused, a new one is loaded, a broken one is
        # reported while the old map stays in use.
        bad = probe.set_param("mesh_path", str(tmp_path / "nope.glb"))
        assert not bad.successful and "nope.glb" in bad.reason
        other = tmp_path / "street_copy.glb"
        shutil.copy(world["mesh"], other)
        d0 = probe.last_diag()
        assert probe.set_param("mesh_path", str(other)).successful
        d = probe.wait_diag(lambda d: d.get("mesh_path") == str(other), 60.0, "the new map", node)
        assert _count(d, "resets") == _count(d0, "resets") + 1 and d["localizer"] == "ready"
        broken = tmp_path / "broken.glb"
        broken.write_bytes(b"glTF not really")
        assert probe.set_param("mesh_path", str(broken)).successful
        d = probe.wait_diag(lambda d: "not loaded" in d.get("_message", ""), 60.0, "the broken map", node)
        assert str(broken) in d["_message"] and d["mesh_path"] == str(other) and d["_level"] == b"\x02"
        assert node.alive()
        # Ctrl-C in the middle of a (standalone) refinement: the refinement is cancelled and the
        # node exits at once and cleanly.
        from std_srvs.srv import Trigger

        assert probe.call(Trigger, f"{probe.fqn}/relocalize", Trigger.Request(), 5.0).success
        s2 = s + 200_000_000  # (the new map reset the track: a prior to run around)
        probe.pub_prior.publish(_pose_msg(base_T, np.diag([0.04] * 3 + [1e-3] * 3), s2))
        time.sleep(0.2)
        probe.pub_image.publish(_image_msg(world["rgb"][1], s2))
        probe.wait_diag(lambda d: d["state"] == "relocalizing" and _count(d, "frames received") >= 2, 30.0,
                        "a refinement to run", node)
        time.sleep(1.0)
        t = time.monotonic()
        rc = node.stop(timeout=30.0)
        took = time.monotonic() - t
        print(f"exit {took:.2f} s after SIGINT")
        assert rc == 0, (rc, node.tail(80))
        assert took < 8.0  # the refinement is cancelled at its next step, not waited for
        text = node.text()
        assert "Traceback" not in text and "terminate called" not in text, text
    finally:
        probe.close()
        rc = node.stop()
        assert rc == 0, (rc, node.tail(80))


def test_launch_file_compiles():
    path = ROOT / "launch" / "mcloc.launch.py"
    code = compile(path.read_text(), str(path), "exec")
    assert "generate_launch_description" in code.co_names
    text = path.read_text()
    for arg in ("autostart", "log_level", "use_respawn", "namespace", "params_file", "use_sim_time"):
        assert f'DeclareLaunchArgument("{arg}"' in text, arg


def test_launch_file():
    launch_ros = pytest.importorskip("launch_ros", reason="launch_ros is not installable from the wheels here")
    import importlib.util

    path = ROOT / "launch" / "mcloc.launch.py"
    spec = importlib.util.spec_from_file_location("mcloc_launch", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ld = mod.generate_launch_description()
    assert ld.entities and launch_ros is not None


def test_the_core_never_imports_rclpy():
    """The ROS side lives in mcloc_ros.ros; everything else works without rclpy."""
    code = ("import sys\n"
            "import mcloc_ros, mcloc_ros.geometry, mcloc_ros.tracker, mcloc_ros.bagio, mcloc_ros.refiner, "
            "mcloc_ros.render, mcloc_ros.presets, mcloc_ros.cli, mcloc_ros.tools.refine_bag\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'sensor_msgs', 'geometry_msgs') "
            "or m.startswith('mcloc_ros.ros'))\n"
            "assert not bad, bad\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(ROOT), timeout=120)
    assert r.returncode == 0, r.stderr
