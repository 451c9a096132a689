"""``mcloc_node``: the managed (lifecycle) ROS 2 node over :class:`mcloc_ros.tracker.Tracker`.

Lifecycle (rclpy.lifecycle, driven through ``~/change_state`` by a lifecycle manager, or by
itself with ``autostart``): configure validates every parameter (a bad one fails the
transition with a message naming it) and loads mesh, renderer and network in the worker
thread; frames are processed only while active; cleanup frees them; shutdown exits.

Topics (relative, so that namespaces and remaps apply):
    in   image (sensor_msgs/Image) or image/compressed (CompressedImage), sensor-data QoS;
         camera_info (sensor-data QoS, latest kept); prior_pose (PoseWithCovarianceStamped,
         best effort: matches reliable and best-effort publishers); initialpose (reliable,
         as AMCL / rviz); odom (nav_msgs/Odometry, best effort)
    out  ~/pose (PoseWithCovarianceStamped of base_frame_id in global_frame_id, reliable +
         transient local, depth 1, image stamp); ~/map_to_odom (TransformStamped, reliable,
         stamp = image stamp + transform_tolerance; also on TF when tf2_ros imports);
         ~/particles (PoseArray) and ~/debug_image (Image), reliable depth 1;
         ~/relocalize_status (diagnostic_msgs/DiagnosticStatus per request, reliable +
         transient local); /diagnostics (in every lifecycle state)
    srv  ~/relocalize (std_srvs/Trigger): answers at once with a request id; the next frame
         runs the standalone preset; the outcome goes to ~/relocalize_status and /diagnostics.

Threads: subscriptions, services, parameters and timers run on a multi-threaded executor;
the renderer, the features and every refinement run in one worker thread that takes the
newest frame from a one-slot buffer (frames replaced before being taken count as dropped).
"""
from __future__ import annotations

import collections
import ctypes
import dataclasses
import faulthandler
import gc
import math
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Odometry
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.clock import JumpThreshold
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.lifecycle import LifecycleNodeMixin, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rcl_interfaces.msg import SetParametersResult
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_srvs.srv import Trigger

from ..features import FeatureError
from ..geometry import invert_pose, make_pose, map_from_odom, pose_from_pq, pose_to_pq, rotation_about, unit_up
from ..presets import ConfError
from ..refiner import Localizer
from ..render import MeshLoadError, RendererError, load_mesh
from ..tracker import (DEFAULT_TRACKING_PRESET, FrameOutcome, InputError, Tracker, TrackerState, build_refiner_confs,
                       validate_covariance, validate_pose)
from ..uncertainty import base_to_cam, cam_to_base, floor_covariance, is_planar
from . import conversions as cv
from . import parameters as prm
from .frames import Tf

__all__ = ["MclocNode", "main", "NODE_NAME"]

NODE_NAME = prm.NODE_NAME
TF_PERIOD_S = 0.1          # map->odom is re-sent at this period with the newest image stamp
SAVED_POSE_MIN_STD = (0.2, 3.0)   # m, deg: floor on the saved pose's covariance when it is used at start
SENSOR_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                        durability=DurabilityPolicy.VOLATILE)


class _Rate:
    """Message rate over a sliding window of wall-clock arrival times."""

    def __init__(self, window_s: float = 5.0) -> None:
        self.window_s = window_s
        self._t: collections.deque = collections.deque(maxlen=1000)
        self.count = 0

    def tick(self) -> None:
        self._t.append(time.monotonic())
        self.count += 1

    def hz(self) -> float:
        now = time.monotonic()
        while self._t and now - self._t[0] > self.window_s:
            self._t.popleft()
        if len(self._t) < 2:
            return 0.0
        return (len(self._t) - 1) / max(1e-9, self._t[-1] - self._t[0])


def rss_mb(pid: int | str = "self") -> float:
    """A process's resident set size (VmRSS from /proc, KiB / 1024, as every RSS figure of the
    project); NaN where there is none."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return math.nan


def _malloc_trim() -> None:
    """Give freed heap memory back to the OS (glibc): after cleanup and after each refinement."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


# glibc's mmap threshold is dynamic: it rises to the size of the largest mmapped block freed
# (up to 32 MiB), and from then on the per-step buffers (render atlases, feature maps: 0.1 to
# tens of MiB) come from the heap arenas, which fragment and do not shrink. Measured on the
# street node (six configure / frame / cleanup cycles, issue 9): RSS after cleanup wandered
# 439-516 MB with the dynamic threshold and stayed at 438-443 MB with 16 MiB fixed; after a frame
# 623-716 MB against 551-595 MB; a standalone refinement took about 5 % longer (median of six
# runs, 21.4 s against 20.4 s). 1 MiB fixed held memory flatter still but cost 28 %.
MMAP_THRESHOLD_BYTES = 16 * 1024 * 1024


def _fix_mmap_threshold(nbytes: int = MMAP_THRESHOLD_BYTES) -> bool:
    """Fix glibc's mmap threshold at ``nbytes`` (blocks at least that large are mmapped and go
    back to the OS when freed), unless the user set MALLOC_MMAP_THRESHOLD_; True if set."""
    if "MALLOC_MMAP_THRESHOLD_" in os.environ:
        return False
    try:
        return bool(ctypes.CDLL("libc.so.6").mallopt(-3, int(nbytes)))  # -3: M_MMAP_THRESHOLD
    except (OSError, AttributeError):
        return False


def _ros_home() -> Path:
    return Path(os.environ.get("ROS_HOME") or Path.home() / ".ros")


class MclocNode(LifecycleNodeMixin, Node):
    """Camera localization against a mesh as a managed node; see the module docstring."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        Node.__init__(self, node_name, **kwargs)
        # The lifecycle services get a reentrant group of their own, so that a long configure
        # (loading the network) never blocks parameters, get_state or the other callbacks.
        LifecycleNodeMixin.__init__(self, callback_group=ReentrantCallbackGroup())
        self._lock = threading.RLock()
        self._cond = threading.Condition()
        self._slot: tuple[Any, float] | None = None
        self._slot_seen: float | None = None
        self._reload: str | None = None
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._loaded = threading.Event()
        self._load_error = ""
        self.finalized = threading.Event()
        self.tracker: Tracker | None = None
        self._active = False
        self._configured = False
        self._config_errors: list[str] = []
        self._map_path = ""
        self._map_error = ""
        self._camera: cv.CameraModel | None = None
        self._camera_error = ""
        self._base_from_cam = np.eye(4)
        self._extrinsic_source = "parameter"
        self._tf: Tf | None = None
        self._entities: list[Any] = []          # subscriptions, publishers, timers of the configured state
        self._pubs: dict[str, Any] = {}
        self._rates = {k: _Rate() for k in ("image", "camera_info", "prior_pose", "odom")}
        self._dropped = 0
        self._ignored_inactive = 0
        self._settled_ns: int | None = None     # newest image stamp that will give no new estimate
        self._map_to_odom: tuple[np.ndarray, int] | None = None   # (world_from_odom, stamp it is for)
        self._tf_sent: collections.deque = collections.deque(maxlen=256)   # stamps sent (no repeats)
        self._tf_resent_ns: int | None = None
        self._last_latency_s = math.nan
        self._rss_after_refinement_mb = math.nan
        self._worker_errors = 0
        self._last_error = ""
        self._last_outcome: FrameOutcome | None = None
        self._renderer_rebuilds = 0
        self._last_pose: tuple[int, np.ndarray, np.ndarray] | None = None   # stamp, world_from_base, cov
        self._last_save = -math.inf
        self._saved_pose_note = ""
        self._relocalize: dict[int, str] = {}   # request id -> last status ("queued", "published", ...)
        self._warned: set[str] = set()
        self._start_pose_applied = False

        self._specs: dict[str, prm.ParamSpec] = {}
        self._p: dict[str, Any] = {}
        self._role_presets = (DEFAULT_TRACKING_PRESET, "standalone")
        self._declare_all()
        self.add_pre_set_parameters_callback(self._coerce_parameters)
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._coerce_declared()
        self._p, errors = prm.validate(self._raw_values(), self._specs.values())
        self._config_errors = list(errors)
        for e in errors:
            self.get_logger().error(f"{e}; configure will fail until it is fixed")

        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._status_pub = self.create_publisher(
            DiagnosticStatus, "~/relocalize_status",
            QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.create_service(Trigger, "~/relocalize", self._on_relocalize, callback_group=MutuallyExclusiveCallbackGroup())
        period = self._p.get("diagnostics_period_s", 1.0)
        self.create_timer(period, self._publish_diagnostics, callback_group=MutuallyExclusiveCallbackGroup())
        self._jump_handle = self.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None, min_backward=Duration(seconds=-1.0), on_clock_change=False),
            post_callback=self._on_clock_jump)
        self.autostart = bool(self._p.get("autostart", False))

    # ================================================================== parameters
    def _declare_all(self) -> None:
        for s in prm.base_specs():
            self.declare_parameter(s.name, s.default, prm.descriptor(s))
            self._specs[s.name] = s
        self._declare_roles(self.get_parameter("tracking_preset").value, self.get_parameter("standalone_preset").value)

    def _declare_roles(self, tp: Any, sp: Any) -> None:
        """Declare the refiner keys of the presets ``tp`` / ``sp`` (the defaults' for a bad name)."""
        from ..presets import PRESETS

        # A bad name is reported by validate(); meanwhile the keys of the default preset exist.
        names = [name if isinstance(name, str) and name in PRESETS else default
                 for default, name in ((DEFAULT_TRACKING_PRESET, tp), ("standalone", sp))]
        want = {s.name: s for s in prm.role_specs(names[0], names[1])}
        for name in [n for n in self._specs if prm.is_role_key(n) and n not in want]:
            del self._specs[name]
            self.undeclare_parameter(name)
        for name, s in want.items():
            if name in self._specs and self._specs[name].default == s.default:
                continue
            if name in self._specs:
                del self._specs[name]
                self.undeclare_parameter(name)
            self.declare_parameter(name, s.default, prm.descriptor(s))
            self._specs[name] = s
        self._role_presets = (names[0], names[1])

    def _raw_values(self) -> dict[str, Any]:
        return {n: self.get_parameter(n).value for n in list(self._specs) if self.has_parameter(n)}

    def _coerce_declared(self) -> None:
        """Integers given where floats are declared (``-p prior_tolerance_s:=1``, a YAML list of
        integers) become floats, so that the parameter reads back with its declared type."""
        fix = []
        for name, s in self._specs.items():
            v = self.get_parameter(name).value
            if s.kind == "float" and isinstance(v, int) and not isinstance(v, bool):
                fix.append(Parameter(name, Parameter.Type.DOUBLE, float(v)))
            elif s.kind == "float_list" and isinstance(v, (list, tuple)) and v and \
                    all(isinstance(x, int) and not isinstance(x, bool) for x in v):
                fix.append(Parameter(name, Parameter.Type.DOUBLE_ARRAY, [float(x) for x in v]))
        if fix:
            self.set_parameters(fix)

    def _coerce_parameters(self, params: list[Parameter]) -> list[Parameter]:
        out = []
        for q in params:
            s = self._specs.get(q.name)
            v = q.value
            if s is not None and s.kind == "float" and isinstance(v, int) and not isinstance(v, bool):
                q = Parameter(q.name, Parameter.Type.DOUBLE, float(v))
            elif s is not None and s.kind == "float_list" and isinstance(v, (list, tuple)) and v and \
                    all(isinstance(x, int) and not isinstance(x, bool) for x in v):
                q = Parameter(q.name, Parameter.Type.DOUBLE_ARRAY, [float(x) for x in v])
            out.append(q)
        return out

    def _check_parameters(self, params: list[Parameter]) -> SetParametersResult:
        changed = {q.name: q.value for q in params if q.name in self._specs}
        if not changed:
            return SetParametersResult(successful=True)
        if self._configured:
            late = [n for n in changed if self._specs[n].when != "runtime"]
            if late:
                return SetParametersResult(successful=False, reason=(
                    f"parameter '{late[0]}' is read in the configure transition: set it while the node is unconfigured "
                    f"(deactivate and clean up first)"))
        for name, value in changed.items():
            try:
                prm.coerce(self._specs[name], value)
            except prm.ParamError as err:
                return SetParametersResult(successful=False, reason=str(err))
        if "base_from_cam" in changed:
            try:
                prm.parse_extrinsic(prm.coerce(self._specs["base_from_cam"], changed["base_from_cam"]))
            except prm.ParamError as err:
                return SetParametersResult(successful=False, reason=str(err))
        roles = {n: v for n, v in changed.items() if prm.is_role_key(n)}
        if roles:
            values = {n: self.get_parameter(n).value for n in list(self._specs)
                      if prm.is_role_key(n) and self.has_parameter(n)}
            values.update(roles)
            try:
                build_refiner_confs(*self._role_presets, values)
            except (ConfError, ValueError) as err:
                return SetParametersResult(successful=False, reason=str(err))
        if "mesh_path" in changed and self._configured:
            why = self._mesh_problem(str(changed["mesh_path"]))
            if why:
                return SetParametersResult(successful=False, reason=why)
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params: list[Parameter]) -> None:
        """After a successful set: update the effective values and what depends on them."""
        changed = {q.name: q.value for q in params if q.name in self._specs}
        if not changed:
            return
        with self._lock:
            for name, value in changed.items():
                try:
                    self._p[name] = prm.coerce(self._specs[name], value)
                except prm.ParamError:
                    pass  # only reachable while unconfigured; configure reports it
            tr = self.tracker
            if not self._configured or tr is None:
                if self._config_errors:  # while unconfigured: what configure would say now
                    self._config_errors = prm.validate(self._raw_values(), self._specs.values())[1]
                return
            if any(prm.is_role_key(n) for n in changed):
                values = {n: self._p[n] for n in self._specs if prm.is_role_key(n)}
                tr.refiner_confs = build_refiner_confs(*self._role_presets, values)
            tr.set_conf(prm.tracker_conf(self._p, self._base_from_cam))
        if "mesh_path" in changed and self._configured:
            with self._cond:
                self._reload = str(self._p["mesh_path"])
                self._cond.notify_all()

    @staticmethod
    def _mesh_problem(path: str) -> str:
        if not path:
            return "mesh unreadable: parameter mesh_path is empty"
        pth = Path(path).expanduser()
        if not pth.is_file() or not os.access(pth, os.R_OK):
            return f"mesh unreadable: '{pth}' is not a readable file"
        return ""

    # ================================================================== lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            return self._configure()
        except Exception as err:  # noqa: BLE001 - a transition never raises into rclpy
            self._fail_configure([f"configure failed: {type(err).__name__}: {err}"])
            return TransitionCallbackReturn.FAILURE

    def _configure(self) -> TransitionCallbackReturn:
        raw = self._raw_values()
        if (raw.get("tracking_preset"), raw.get("standalone_preset")) != self._role_presets:
            self._declare_roles(raw.get("tracking_preset"), raw.get("standalone_preset"))
            raw = self._raw_values()
        p, errors = prm.validate(raw, self._specs.values())
        if not errors:
            why = self._mesh_problem(p["mesh_path"])
            if why:
                errors.append(why)
        if errors:
            self._p.update(p)
            self._fail_configure(errors)
            return TransitionCallbackReturn.FAILURE
        self._p = p
        self._config_errors = []
        self._base_from_cam = prm.parse_extrinsic(p["base_from_cam"])
        self._extrinsic_source = "parameter"
        roles = {n: v for n, v in p.items() if prm.is_role_key(n)}
        confs = build_refiner_confs(p["tracking_preset"], p["standalone_preset"], roles)
        self.tracker = Tracker(None, prm.tracker_conf(p, self._base_from_cam), confs)
        self.tracker.on_reset = lambda why: self.get_logger().warning(f"tracker reset: {why}")
        self._camera, self._camera_error = None, ""
        self._map_to_odom = self._tf_resent_ns = self._settled_ns = None
        self._tf_sent.clear()
        self._last_pose = self._last_outcome = None
        self._start_pose_applied = False
        self._warn_extrinsic()
        self._make_entities()
        # Mesh, renderer and network are made in the worker thread (EGL contexts are bound to
        # the thread that made them); configure waits for them.
        # A stop event of its own per worker: a worker that outlived its teardown's join (a
        # refinement past join_timeout_s) still sees its stop set, never cleared by the next
        # configure.
        self._stop = threading.Event()
        self._loaded.clear()
        self._load_error = ""
        self._worker = threading.Thread(target=self._work, args=(self._stop,), name="mcloc-worker", daemon=True)
        self._worker.start()
        self._loaded.wait()
        if self._load_error:
            self._teardown()
            self._fail_configure([self._load_error])
            return TransitionCallbackReturn.FAILURE
        self._configured = True
        self.get_logger().info(f"configured: mesh '{self._map_path}', {p['backbone']} on {p['device']}, "
                               f"pose of '{p['base_frame_id']}' in '{p['global_frame_id']}'")
        return TransitionCallbackReturn.SUCCESS

    def _fail_configure(self, errors: list[str]) -> None:
        self._config_errors = list(errors)
        for e in errors:
            self.get_logger().error(e)
        self.get_logger().error("configure failed; the node stays unconfigured (fix the parameters, then configure)")

    def _warn_extrinsic(self) -> None:
        p = self._p
        B = self._base_from_cam
        if np.allclose(B, np.eye(4)) and p["base_frame_id"]:
            self.get_logger().warning(
                f"base_from_cam is the identity: the pose published as '{p['base_frame_id']}' is the camera optical "
                f"frame (z forward), which rviz and robot_localization read as a base frame. Set base_from_cam or "
                f"publish TF {p['base_frame_id']} -> <camera frame>")
        elif list(p["base_from_cam"]) == prm.DEFAULT_BASE_FROM_CAM and not self._tf_ok():
            self.get_logger().warning(
                f"base_from_cam is the default (camera at the origin of '{p['base_frame_id']}', looking along +x): the "
                f"published pose is z up and x forward, but at the camera's position; set base_from_cam (or TF) to the "
                f"camera's mounting")

    def _tf_ok(self) -> bool:
        return self._tf is not None and self._tf.available

    def _make_entities(self) -> None:
        p = self._p
        inputs = MutuallyExclusiveCallbackGroup()
        reliable = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
        best_effort = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
        odom_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
        latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        depth1 = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE)
        sub = self.create_subscription
        if p["image_transport"] == "compressed":
            self._entities.append(sub(CompressedImage, "image/compressed", self._on_image, SENSOR_QOS, callback_group=inputs))
        else:
            self._entities.append(sub(Image, "image", self._on_image, SENSOR_QOS, callback_group=inputs))
        self._entities += [
            sub(CameraInfo, "camera_info", self._on_camera_info, SENSOR_QOS, callback_group=inputs),
            sub(PoseWithCovarianceStamped, "prior_pose", self._on_prior, best_effort, callback_group=inputs),
            sub(PoseWithCovarianceStamped, "initialpose", self._on_initialpose, reliable, callback_group=inputs),
            sub(Odometry, "odom", self._on_odom, odom_qos, callback_group=inputs),
        ]
        lp = self.create_lifecycle_publisher
        self._pubs = {
            "pose": lp(PoseWithCovarianceStamped, "~/pose", latched),
            "map_to_odom": lp(TransformStamped, "~/map_to_odom", reliable),
            "particles": lp(PoseArray, "~/particles", depth1),
            "debug_image": lp(Image, "~/debug_image", depth1),
        }
        self._entities.append(self.create_timer(TF_PERIOD_S, self._resend_map_to_odom,
                                                callback_group=MutuallyExclusiveCallbackGroup()))
        self._tf = Tf(self)

    def cancel_work(self) -> None:
        """Ask the worker to stop, at once: a refinement in progress is cancelled at its next
        step (through the refiner's cancel event). Returns without waiting."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()

    def _teardown(self, join_timeout_s: float = 300.0) -> None:
        """Stop the worker (a refinement in progress is cancelled at its next step, through the
        refiner's cancel event), destroy what configure made, free memory (idempotent)."""
        self._active = False
        self._configured = False
        self.cancel_work()
        w = self._worker
        if w is not None and w.is_alive() and w is not threading.current_thread():
            w.join(timeout=join_timeout_s)
            if w.is_alive():
                msg = f"the worker is still in a refinement after {join_timeout_s:g} s; not waiting"
                if self.context.ok():
                    self.get_logger().warning(msg)
                else:  # after Ctrl-C the log's rosout publisher is gone
                    print(f"[mcloc_node] {msg}", file=sys.stderr)
        self._worker = None
        for e in self._entities:
            try:
                if hasattr(e, "cancel"):
                    e.cancel()
                    self.destroy_timer(e)
                else:
                    self.destroy_subscription(e)
            except Exception:  # noqa: BLE001 - already gone
                pass
        self._entities = []
        for pub in self._pubs.values():
            try:
                self.destroy_lifecycle_publisher(pub)
            except Exception:  # noqa: BLE001
                pass
        self._pubs = {}
        if self._tf is not None:
            self._tf.close()
            self._tf = None
        with self._cond:
            self._slot = None
        self.tracker = None
        self._camera = None
        self._last_outcome = None  # holds the last result (particles) and exception
        gc.collect()
        _malloc_trim()

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._apply_start_pose()
        except Exception as err:  # noqa: BLE001
            self.get_logger().error(f"initial pose not applied: {type(err).__name__}: {err}")
        ret = super().on_activate(state)  # enables the lifecycle publishers
        self._active = True
        with self._cond:
            self._cond.notify_all()
        self.get_logger().info("active: processing frames")
        return ret

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._active = False
        self._save_pose(force=True)
        self.get_logger().info("inactive: frames are ignored, nothing is published")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._teardown()
        self.get_logger().info("cleaned up: mesh, renderer and network freed")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self._configured:
            self._save_pose(force=True)
        self._teardown()
        self.finalized.set()
        self.get_logger().info("finalized")
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def lifecycle_state(self) -> str:
        return self._state_machine.current_state[1]

    def start(self) -> None:
        """autostart: configure, then activate (as a lifecycle manager would)."""
        if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
            self.trigger_activate()

    def destroy_node(self) -> None:
        try:
            if self._configured:
                self._save_pose(force=True)
            self._teardown(join_timeout_s=5.0)  # the process exits: a stuck worker is not waited for
        except Exception as err:  # noqa: BLE001 - destruction never raises
            print(f"mcloc_node: while stopping: {type(err).__name__}: {err}", file=sys.stderr)
        super().destroy_node()

    # ================================================================== initial / saved pose
    def saved_pose_path(self) -> Path:
        path = self._p.get("saved_pose_path") or ""
        if path:
            return Path(path).expanduser()
        name = self.get_fully_qualified_name().strip("/").replace("/", "_")
        return _ros_home() / "mcloc_ros" / f"{name}_pose.yaml"

    def _apply_start_pose(self) -> None:
        """At the first activation after configure: set_initial_pose, else the saved pose."""
        tr = self.tracker
        if tr is None or self._start_pose_applied:
            return
        self._start_pose_applied = True
        p = self._p
        if p["set_initial_pose"]:
            u = unit_up(p["up_axis"])
            T = make_pose(rotation_about(u, p["initial_pose.yaw"]),
                          [p["initial_pose.x"], p["initial_pose.y"], p["initial_pose.z"]])
            cov = np.zeros((6, 6))
            cov[0, 0] = cov[1, 1] = 0.5 ** 2      # nav2_amcl's initial covariance
            cov[5, 5] = (math.pi / 12) ** 2
            tr.initial_pose_on_reset = (T, cov, True)
            rid = tr.set_initial_pose(0, T, cov, "initial_pose parameters", planar=True)
            self._status(rid, "queued", "initial_pose parameters")
            self.get_logger().info(f"relocalizing around initial_pose ({p['initial_pose.x']:g}, {p['initial_pose.y']:g}, "
                                   f"{p['initial_pose.z']:g}, yaw {p['initial_pose.yaw']:g}) on the next frame")
        elif p["initialize_at_saved_pose"]:
            path = self.saved_pose_path()
            try:
                T, cov = self._read_saved_pose(path)
            except (OSError, ValueError, KeyError, TypeError, yaml.YAMLError) as err:
                self._saved_pose_note = f"saved pose not used: {err}"
                self.get_logger().warning(self._saved_pose_note)
                return
            # The robot may have been moved while the node was off: search at least 0.2 m / 3 deg.
            cov = floor_covariance(cov, SAVED_POSE_MIN_STD[0], math.radians(SAVED_POSE_MIN_STD[1]))
            rid = tr.set_initial_pose(0, T, cov, "saved pose", planar=False)
            self._saved_pose_note = f"relocalizing around the saved pose of '{path}'"
            self._status(rid, "queued", "saved pose")
            self.get_logger().info(self._saved_pose_note + " on the next frame")

    def _read_saved_pose(self, path: Path) -> tuple[np.ndarray, np.ndarray]:
        doc = yaml.safe_load(path.read_text())
        if not isinstance(doc, dict):
            raise ValueError(f"'{path}' is not a saved pose (a YAML mapping)")
        if doc.get("frame_id") != self._p["global_frame_id"]:
            raise ValueError(f"'{path}' is in frame {doc.get('frame_id')!r}, not global_frame_id "
                             f"{self._p['global_frame_id']!r}")
        pos = np.asarray(doc["position"], dtype=float)
        q = np.asarray(doc["orientation_xyzw"], dtype=float)
        if pos.shape != (3,) or q.shape != (4,) or abs(np.linalg.norm(q) - 1) > 1e-3:
            raise ValueError(f"'{path}': bad position {pos.tolist()} or quaternion {q.tolist()}")
        cov = np.asarray(doc["covariance"], dtype=float).reshape(6, 6)
        T = validate_pose(pose_from_pq(pos, q / np.linalg.norm(q)), f"saved pose '{path}'")
        validate_covariance(cov, f"saved pose covariance '{path}'")
        return T, cov

    def _save_pose(self, force: bool = False) -> None:
        """Write the last good base pose (atomic: temp file + rename), at most save_pose_rate Hz."""
        rate = float(self._p.get("save_pose_rate", 0.0))
        last = self._last_pose
        if last is None or rate <= 0.0:
            return
        now = time.monotonic()
        if not force and now - self._last_save < 1.0 / rate:
            return
        self._last_save = now
        stamp, T, cov = last
        pos, q = pose_to_pq(T)
        doc = {"frame_id": self._p["global_frame_id"], "child_frame_id": self._p["base_frame_id"],
               "stamp_ns": int(stamp), "position": [float(v) for v in pos],
               "orientation_xyzw": [float(v) for v in q], "covariance": [float(v) for v in cov.ravel()],
               "mesh_path": self._map_path, "node": self.get_fully_qualified_name()}
        path = self.saved_pose_path()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
            with os.fdopen(fd, "w") as f:
                f.write(f"# last pose of {self.get_fully_qualified_name()} (mcloc_ros), base frame in global frame\n")
                yaml.safe_dump(doc, f, sort_keys=False)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except OSError as err:
            self._warn_once("save", f"cannot save the pose to '{path}': {err}")

    # ================================================================== inputs
    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.get_logger().warning(text)

    def _reject(self, kind: str, err: Exception | str) -> None:
        msg = str(err)
        tr = self.tracker
        if tr is not None:
            tr.note_rejected(kind, msg)
        self.get_logger().warning(f"{kind} rejected: {msg}", throttle_duration_sec=2.0)

    def _on_image(self, msg: Any) -> None:
        self._rates["image"].tick()
        if not self._active:
            self._ignored_inactive += 1
            return
        with self._cond:
            now = time.monotonic()
            if self._slot is not None:
                self._dropped += 1
                self._settle(self._slot[0])
            else:
                self._slot_seen = now
            self._slot = (msg, now)
            self._cond.notify_all()

    def _settle(self, msg: Any) -> None:
        """An image that will give no (new) estimate: map->odom may be re-sent for its stamp."""
        try:
            s = cv.stamp_to_ns(msg.header.stamp)
        except (AttributeError, ValueError):
            return
        self._settled_ns = s if self._settled_ns is None else max(s, self._settled_ns)

    def _on_camera_info(self, msg: CameraInfo) -> None:
        self._rates["camera_info"].tick()
        try:
            model = cv.camera_model_from_info(msg, rectified=bool(self._p.get("rectified_input", False)))
        except ValueError as err:
            if str(err) != self._camera_error:
                self.get_logger().error(f"camera_info rejected: {err}")
                tr = self.tracker
                if tr is not None:
                    tr.note_rejected("camera_info", str(err))
            self._camera_error = str(err)
            self._camera = None
            return
        self._camera_error = ""
        old = self._camera
        if old is None or old.camera != model.camera or not np.array_equal(old.d, model.d) \
                or old.distortion_model != model.distortion_model:
            self._camera = model

    def _pose_input(self, msg: PoseWithCovarianceStamped, kind: str):
        stamp, frame, T, cov = cv.pose_with_cov_from_msg(msg, kind)
        gf = self._p["global_frame_id"]
        if frame.lstrip("/") != gf:
            raise ValueError(f"{kind} in the wrong frame: {frame!r}, expected global_frame_id {gf!r}")
        return stamp, T, cov

    def _on_prior(self, msg: PoseWithCovarianceStamped) -> None:
        self._rates["prior_pose"].tick()
        tr = self.tracker
        if tr is None:
            return
        try:
            stamp, T, cov = self._pose_input(msg, "prior_pose")
            if self._p["prior_pose_frame"] == "base":
                T, cov = base_to_cam(T, cov, self._base_from_cam)
            tr.add_prior(stamp, T, cov)
        except InputError as err:
            self.get_logger().warning(f"prior_pose rejected: {err}", throttle_duration_sec=2.0)
        except ValueError as err:
            self._reject("prior_pose", err)

    def _on_initialpose(self, msg: PoseWithCovarianceStamped) -> None:
        tr = self.tracker
        if tr is None:
            return
        try:
            stamp, T, cov = self._pose_input(msg, "initialpose")
            planar = is_planar(cov, tr.conf.planar_var_max, tr.conf.up_axis)
            rid = tr.set_initial_pose(stamp, T, cov, "initialpose", planar=planar)
            self._status(rid, "queued", "initialpose" + (" (2-D)" if planar else ""))
            self.get_logger().info(f"initialpose received ({'2-D' if planar else '6-DoF'}): relocalizing around it "
                                   f"on the next frame (request {rid})")
        except InputError as err:
            self.get_logger().warning(f"initialpose rejected: {err}")
        except ValueError as err:
            self._reject("initialpose", err)

    def _on_odom(self, msg: Odometry) -> None:
        self._rates["odom"].tick()
        tr = self.tracker
        if tr is None:
            return
        try:
            stamp, frame, child, T = cv.odometry_to_matrix(msg)
            of = self._p["odom_frame_id"]
            if frame.lstrip("/") != of:
                raise ValueError(f"odometry in frame {frame!r}, expected odom_frame_id {of!r}")
            T = self._odom_of_base(T, child.lstrip("/"))
            if T is not None:
                tr.add_odom(stamp, T)
        except InputError as err:
            self.get_logger().warning(f"odometry rejected: {err}", throttle_duration_sec=5.0)
        except ValueError as err:
            self._reject("odom", err)

    def _camera_frame(self) -> str:
        cam = self._camera
        return self._p.get("camera_frame_id") or (cam.frame_id if cam is not None else "")

    def _odom_of_base(self, odom_from_child: np.ndarray, child: str) -> np.ndarray | None:
        """odom_from_base from an odometry pose of its child frame: the base itself, the camera
        (through the extrinsic), another frame through TF, else taken as the base (warned)."""
        base = self._p["base_frame_id"]
        if not child or child == base:
            return odom_from_child
        if not self._camera_frame():
            return None  # which frame the camera is is known with the first camera_info; until then, wait
        if child == self._camera_frame():
            return odom_from_child @ invert_pose(self._base_from_cam)
        if self._tf_ok():
            base_from_child, why = self._tf.lookup(base, child)
            if base_from_child is not None:
                return odom_from_child @ invert_pose(base_from_child)
        self._warn_once(f"odom child {child}", f"odometry child frame {child!r} is neither base_frame_id {base!r} nor "
                                               f"the camera frame; taken as the base")
        return odom_from_child

    # ================================================================== services
    def _status(self, rid: int, status: str, text: str, o: FrameOutcome | None = None) -> None:
        """Publish one request's state on ~/relocalize_status."""
        self._relocalize[rid] = status
        while len(self._relocalize) > 100:
            self._relocalize.pop(next(iter(self._relocalize)))
        values: list[tuple[str, Any]] = [("request_id", rid), ("status", status)]
        level = DiagnosticStatus.OK
        if o is not None:
            values += [("stamp", f"{o.stamp_ns * 1e-9:.9f}"), ("reason", o.reason), ("seconds", o.seconds)]
            if o.has_pose:
                wfb, _ = cam_to_base(o.world_from_cam, None, self._base_from_cam)
                pos, q = pose_to_pq(wfb)
                values += [("position", " ".join(f"{v:.4f}" for v in pos)),
                           ("orientation_xyzw", " ".join(f"{v:.5f}" for v in q))]
            if o.result is not None:
                values.append(("score", float(o.result.score)))
            if not o.published:
                level = DiagnosticStatus.WARN
        st = cv.diagnostic_status(f"{self.get_fully_qualified_name()}: relocalize", level,
                                  f"request {rid} {status}: {text}", values=values)
        self._status_pub.publish(st)

    def _on_relocalize(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        tr = self.tracker
        state = self.lifecycle_state()
        if not self._active or tr is None:
            why = "; ".join(self._config_errors) if self._config_errors else ""
            response.success = False
            response.message = f"not active (lifecycle state {state})" + (f": {why}" if why else "")
            return response
        rid = tr.request_relocalization(None, None, "relocalize")
        self._status(rid, "queued", "the next frame runs the standalone preset")
        response.success = True
        response.message = (f"request {rid} queued: the next frame runs the standalone preset; its outcome goes to "
                            f"{self.get_fully_qualified_name()}/relocalize_status and /diagnostics")
        return response

    def _on_clock_jump(self, jump: Any) -> None:
        tol = float(self._p.get("time_jump_tolerance_s", 1.0))
        tr = self.tracker
        if tr is not None and self._p.get("reset_on_time_jump", True) and jump.delta.nanoseconds < -tol * 1e9:
            tr.reset(f"ROS time jumped back by {-jump.delta.nanoseconds * 1e-9:.3f} s", time_jump=True)

    # ================================================================== worker
    def _work(self, stop: threading.Event) -> None:
        """The worker: builds the localizer, then handles frames and map reloads until
        ``stop`` (its own event, set by teardown) is set. It keeps to the tracker configure
        made for it: a later configure makes a new one for the next worker."""
        loc = None
        tr = self.tracker
        try:
            loc = self._build_localizer(self._p["mesh_path"], stop)
            if tr is not None:
                tr.localizer = loc
        except _LoadError as err:
            self._load_error = str(err)
        except Exception as err:  # noqa: BLE001 - configure must hear about anything
            self._load_error = f"localizer unavailable: {type(err).__name__}: {err}"
        finally:
            self._loaded.set()
        if loc is None:
            return
        try:
            while not stop.is_set():
                with self._cond:
                    while not stop.is_set() and self._reload is None and not (self._slot and self._active):
                        self._cond.wait(0.5)
                    if stop.is_set():
                        break
                    reload, self._reload = self._reload, None
                if reload is not None:
                    loc = self._reload_map(loc, reload, stop)
                    continue
                self._take_and_handle(stop)
                if tr is not None and tr.localizer is not None:
                    loc = tr.localizer  # a renderer rebuilt after a failed render replaces the old one
        finally:
            cur = None
            if tr is not None:
                cur, tr.localizer = tr.localizer, None
            if cur is not None and cur is not loc:
                _close_quietly(cur, self.get_logger())
            _close_quietly(loc, self.get_logger())

    def _take_and_handle(self, stop: threading.Event) -> bool:
        """Wait input_settle_s after the slot filled, then take the newest frame and handle it."""
        settle = float(self._p.get("input_settle_s", 0.0))
        with self._cond:
            seen = self._slot_seen or time.monotonic()
            while not stop.is_set() and time.monotonic() < seen + settle:
                self._cond.wait(seen + settle - time.monotonic())
            if stop.is_set() or self._slot is None or not self._active:
                return False
            msg, arrived = self._slot
            self._slot = None
            self._slot_seen = None
        try:
            self._handle(msg, arrived, stop)
        except Exception as err:  # noqa: BLE001 - reported; the node keeps running
            self._worker_errors += 1
            self._last_error = f"{type(err).__name__}: {err}"
            self.get_logger().error(f"frame failed: {self._last_error}")
        finally:
            self._settle(msg)
        return True

    def _build_localizer(self, mesh_path: str, stop: threading.Event):
        p = self._p
        try:
            scene = load_mesh(Path(mesh_path).expanduser())
            loc = Localizer(scene, backbone=p["backbone"], device=p["device"], checkpoint=p["checkpoint"] or None)
            loc.refiner.cancel = stop  # renderer + extractor, made in this thread; stopping ends a refinement
        except MeshLoadError as err:
            raise _LoadError(f"mesh unreadable: {err}") from err
        except (RendererError, FeatureError, ValueError, OSError, RuntimeError) as err:
            raise _LoadError(f"localizer unavailable: {type(err).__name__}: {err}") from err
        self._map_path, self._map_error = mesh_path, ""
        self.get_logger().info(f"localizer ready: mesh '{mesh_path}', {p['backbone']} on {p['device']}")
        return loc

    def _reload_map(self, loc: Any, path: str, stop: threading.Event):
        try:
            new = self._build_localizer(path, stop)
        except _LoadError as err:
            self._map_error = f"mesh_path '{path}' not loaded ({err}); still using '{self._map_path}'"
            self.get_logger().error(self._map_error)
            return loc
        _close_quietly(loc, self.get_logger())
        tr = self.tracker
        if tr is not None:
            tr.localizer = new
            tr.reset(f"new map '{path}'")
        return new

    def _extrinsic(self, image_frame: str) -> np.ndarray:
        """base_from_cam from TF (base_frame_id -> the camera frame) when it has it, else the parameter."""
        if self._tf_ok() and self._extrinsic_source != "tf":
            frame = self._p.get("camera_frame_id") or image_frame
            B, why = self._tf.lookup(self._p["base_frame_id"], frame)
            if B is not None:
                self._base_from_cam, self._extrinsic_source = B, "tf"
                tr = self.tracker
                if tr is not None:
                    tr.set_conf(dataclasses.replace(tr.conf, base_from_cam=tuple(B.ravel())))
                self.get_logger().info(f"camera extrinsic from TF {self._p['base_frame_id']} -> {frame}")
            else:
                self._warn_once("tf extrinsic", f"{why}; using the base_from_cam parameter until TF has it")
        return self._base_from_cam

    def _frame_from_msg(self, msg: Any):
        rgb = cv.image_to_rgb(msg) if isinstance(msg, Image) else cv.compressed_to_rgb(msg)
        cam = self._camera
        if cam is None:
            raise ValueError("no camera_info yet" + (f" (last one rejected: {self._camera_error})" if self._camera_error else ""))
        h, w = rgb.shape[:2]
        if (w, h) != (cam.camera.width, cam.camera.height):
            raise ValueError(f"image size mismatch: image is {w}x{h}, camera_info says "
                             f"{cam.camera.width}x{cam.camera.height}")
        return cv.stamp_to_ns(msg.header.stamp), cam.undistort(rgb), cam

    def _handle(self, msg: Any, arrived: float, stop: threading.Event) -> None:
        tr = self.tracker
        if tr is None:
            return
        try:
            stamp, rgb, cam = self._frame_from_msg(msg)
        except ValueError as err:
            reason = str(err)
            if reason.startswith(("unsupported image encoding", "cv_bridge")):
                reason = "image encoding: " + reason
            tr.note_skipped(reason)
            self.get_logger().warning(f"frame skipped: {reason}", throttle_duration_sec=2.0)
            return
        self._extrinsic(msg.header.frame_id)
        o = tr.process_frame(stamp, rgb, cam.camera)
        if o.preset is not None:
            # A refinement frees tens of MB of per-step buffers into the heap arenas; give them
            # back so that RSS between refinements is the node's live memory, not the high-water
            # mark of its worst step (street, issue 9: 601-642 -> 529-545 MB, 5-10 ms a call).
            # That RSS, on /diagnostics, is the figure a leak would raise whatever the workload.
            _malloc_trim()
            self._rss_after_refinement_mb = rss_mb()
        if stop.is_set() or not self.context.ok():
            return  # stopped (cleanup, shutdown, Ctrl-C) while this frame was refined: nothing to publish
        self._last_outcome = o
        if o.error is not None:
            self._last_error = f"{type(o.error).__name__}: {o.error}"
            self._maybe_rebuild(o.error, stop)
        if o.has_pose:
            if o.published:
                self.get_logger().info(f"frame {stamp * 1e-9:.3f}: {o.preset} from {o.prior_source}, score "
                                       f"{o.result.score:.4f}, {o.seconds:.2f} s")
            self._publish(o, msg, rgb, cam)
            self._last_latency_s = time.monotonic() - arrived
        elif o.status == "failed":
            self.get_logger().warning(f"frame {stamp * 1e-9:.3f} not published: {o.reason}")
        else:
            self.get_logger().info(f"frame {stamp * 1e-9:.3f} skipped: {o.reason}", throttle_duration_sec=2.0)
        for rid in o.request_ids:
            self._status(rid, o.status, o.reason or f"{o.preset} from {o.prior_source}", o)

    def _maybe_rebuild(self, err: BaseException, stop: threading.Event) -> None:
        """A render that failed leaves pyrender's context unusable: make a new renderer."""
        tr = self.tracker
        if not isinstance(err, RendererError) or tr is None or tr.localizer is None:
            return
        old = tr.localizer
        try:
            new = self._build_localizer(self._map_path, stop)
        except _LoadError as e:
            self._map_error = f"renderer rebuild failed: {e}"
            self.get_logger().error(self._map_error)
            return
        tr.localizer = new
        self._renderer_rebuilds += 1
        _close_quietly(old, self.get_logger())
        self.get_logger().warning(f"renderer rebuilt after: {type(err).__name__}: {err}")

    def _publish(self, o: FrameOutcome, msg: Any, rgb: np.ndarray, cam: Any) -> None:
        B = self._base_from_cam
        wfb, cov = cam_to_base(o.world_from_cam, o.covariance, B)
        cov = 0.5 * (cov + cov.T)
        try:  # the tracker validated the camera pose; check what is published, after the extrinsic
            validate_pose(wfb, "published pose")
            validate_covariance(cov, "published covariance")
        except InputError as err:
            self.get_logger().error(f"frame {o.stamp_ns * 1e-9:.3f}: refusing to publish: {err}")
            self.tracker.note_rejected("output", "non-finite pose or non-SPD covariance")
            return
        gf = self._p["global_frame_id"]
        self._pubs["pose"].publish(cv.pose_with_cov_to_msg(wfb, cov, o.stamp_ns, gf))
        self._last_pose = (o.stamp_ns, wfb, cov)
        odom = self.tracker.odom_at(o.stamp_ns) if self.tracker is not None else None
        if odom is not None:
            self._map_to_odom = (map_from_odom(wfb, odom), o.stamp_ns)
            self._send_map_to_odom(o.stamp_ns)
        if self._p["publish_particles"] and o.result is not None and getattr(o.result, "particles", None) is not None:
            parts = np.asarray(o.result.particles, dtype=float).reshape(-1, 4, 4) @ invert_pose(B)
            self._pubs["particles"].publish(cv.poses_to_pose_array(parts, o.stamp_ns, gf))
        tr = self.tracker
        if self._p["publish_debug_image"] and tr is not None and tr.localizer is not None:
            render = tr.localizer.refiner.renderer.render(invert_pose(o.world_from_cam)[None], cam.camera)
            blend = (0.5 * rgb.astype(np.float32) + 0.5 * render.rgb[0].astype(np.float32)).astype(np.uint8)
            frame = self._p["camera_frame_id"] or msg.header.frame_id
            self._pubs["debug_image"].publish(cv.rgb_to_image(blend, o.stamp_ns, frame))
        self._save_pose()

    def _send_map_to_odom(self, image_stamp_ns: int) -> None:
        """map->odom stamped image stamp + transform_tolerance (AMCL), on ~/map_to_odom and TF;
        never twice for one stamp (tf2 drops repeated stamps)."""
        m = self._map_to_odom
        if m is None or not self._active or image_stamp_ns in self._tf_sent:
            return
        self._tf_sent.append(image_stamp_ns)
        stamp = image_stamp_ns + int(round(float(self._p["transform_tolerance"]) * 1e9))
        msg = cv.transform_to_msg(m[0], stamp, self._p["global_frame_id"], self._p["odom_frame_id"])
        pub = self._pubs.get("map_to_odom")
        if pub is not None:
            pub.publish(msg)
        if self._p["tf_broadcast"] and self._tf is not None:
            self._tf.send(msg)

    def _resend_map_to_odom(self) -> None:
        """Timer: re-send the last map->odom for the newest settled image (one that was dropped or
        handled, so its own estimate can no longer come): keeps TF alive between refinements."""
        n = self._settled_ns
        if n is not None and (self._tf_resent_ns is None or n > self._tf_resent_ns):
            self._tf_resent_ns = n
            self._send_map_to_odom(n)

    # ================================================================== diagnostics
    def diagnostics_status(self) -> DiagnosticStatus:
        """The node's DiagnosticStatus now (also what /diagnostics carries)."""
        tr = self.tracker
        lc = self.lifecycle_state()
        st = tr.stats if tr is not None else None
        o = self._last_outcome
        if self._config_errors:
            level, message = DiagnosticStatus.ERROR, "; ".join(self._config_errors)
        elif self._configured and self._worker is not None and not self._worker.is_alive() and not self._stop.is_set():
            level, message = DiagnosticStatus.ERROR, f"worker stopped: {self._last_error}"
        elif o is not None and (o.error is not None or o.status == "failed") and self._active:
            level = DiagnosticStatus.ERROR if o.error is not None else DiagnosticStatus.WARN
            message = f"{o.state.value}: {o.reason}"
        elif self._map_error:
            level, message = DiagnosticStatus.ERROR, self._map_error
        elif not self._active:
            level, message = DiagnosticStatus.OK, f"{lc}: not processing frames"
        elif tr is not None and tr.state == TrackerState.LOST:
            level, message = DiagnosticStatus.WARN, f"lost: {st.last_reason}"
        elif self._camera_error:
            level, message = DiagnosticStatus.WARN, f"camera_info rejected: {self._camera_error}"
        else:
            level, message = DiagnosticStatus.OK, tr.state.value if tr is not None else lc
        p = self._p
        values: list[tuple[str, Any]] = [
            ("lifecycle state", lc),
            ("state", tr.state.value if tr is not None else "unconfigured"),
            ("localizer", "ready" if tr is not None and tr.localizer is not None else
             (self._load_error or ("; ".join(self._config_errors)) or "not loaded")),
            ("mesh_path", self._map_path or p.get("mesh_path", "")),
            ("pose frame", f"{p.get('base_frame_id', '')} in {p.get('global_frame_id', '')}"),
            ("camera extrinsic", self._extrinsic_source),
            ("image rate (Hz)", self._rates["image"].hz()),
            ("camera_info rate (Hz)", self._rates["camera_info"].hz()),
            ("prior_pose rate (Hz)", self._rates["prior_pose"].hz()),
            ("odom rate (Hz)", self._rates["odom"].hz()),
            ("frames received", self._rates["image"].count),
            ("frames ignored while inactive", self._ignored_inactive),
            ("frames dropped", self._dropped),
            ("latency (s)", self._last_latency_s),  # image arrival -> pose published, wall clock
            ("RSS after the last refinement (MB)", self._rss_after_refinement_mb),  # heap trimmed: live memory
            ("worker errors", self._worker_errors),
            ("last error", self._last_error),
            ("renderer rebuilds", self._renderer_rebuilds),
            ("map_to_odom", "yes" if self._map_to_odom is not None else "no (no pose with odometry yet)"),
            ("relocalize requests pending", len(tr.pending_requests) if tr is not None else 0),
        ]
        if self._saved_pose_note:
            values.append(("saved pose", self._saved_pose_note))
        if st is not None:
            values += [
                ("frames processed", st.processed),
                ("frames published", st.published),
                ("frames propagated", st.propagated),
                ("frames failed", st.failed),
                ("frames skipped", sum(st.skipped.values())),
                ("time jumps", st.time_jumps),
                ("resets", st.resets),
                ("priors agreeing with the track", st.priors_agreeing),
                ("priors disagreeing with the track", st.priors_disagreeing),
                ("tracking failures retried around the prior", st.tracking_retries),
                ("refinement time (s)", st.last_seconds),
                ("last score", st.last_score),
                ("position std (m)", st.position_std_m),
                ("heading std (deg)", st.heading_std_deg),
                ("last reason", st.last_reason),
            ]
            values += [(f"skipped: {k}", v) for k, v in sorted(st.skipped.items())]
            values += [(f"failed: {k}", v) for k, v in sorted(st.failed_reasons.items())]
            values += [(f"rejected: {k}", v) for k, v in sorted(st.rejected_inputs.items())]
        return cv.diagnostic_status(f"{self.get_fully_qualified_name()}: localization", level, message,
                                    hardware_id=self._map_path or str(p.get("mesh_path", "")), values=values)

    def _publish_diagnostics(self) -> None:
        try:
            arr = DiagnosticArray()
            arr.header.stamp = self.get_clock().now().to_msg()
            arr.status.append(self.diagnostics_status())
            self._diag_pub.publish(arr)
        except Exception as err:  # noqa: BLE001 - diagnostics never take the node down
            self.get_logger().error(f"diagnostics failed: {type(err).__name__}: {err}", throttle_duration_sec=10.0)


def _close_quietly(loc: Any, logger: Any) -> None:
    """Close a localizer whose GL context may be broken (a failed render): never raises."""
    try:
        loc.close()
    except Exception as err:  # noqa: BLE001 - the old context is gone either way
        logger.warning(f"closing the old renderer: {type(err).__name__}: {err}")


class _LoadError(RuntimeError):
    """Mesh, renderer or network could not be made (message for the log and diagnostics)."""


def main(args: list[str] | None = None) -> int:
    """Console entry point ``mcloc_node`` (ROS arguments as usual: --ros-args -p ...)."""
    argv = sys.argv if args is None else args
    # A crash in native code (rcl, GL, torch) prints every thread's Python stack to stderr, so
    # that the log says where it happened.
    faulthandler.enable()
    _fix_mmap_threshold()
    try:
        # SIGINT and SIGTERM are handled below, not by rclpy: its handler shuts the context down at
        # once, from a thread of its own, under a running refinement, the executor's threads and
        # the node's DDS entities. A Ctrl-C in a refinement then ended in SIGSEGV in a thread with
        # no Python frame (rc -11; the worker was in the feature network, the main thread in
        # executor.shutdown), twice in the node tests. Here a signal only asks for the stop, which
        # runs in order: the refinement is cancelled, the executor stops, the node destroys its
        # entities, and the context is shut down last.
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as err:  # noqa: BLE001 - rcl's argument / YAML parser: a message, not a traceback
        print(f"mcloc_node: cannot parse the ROS arguments: {err}\n(note: a YAML list must not mix integers and "
              f"floats; write 0.0, not 0)", file=sys.stderr)
        return 2
    stop_requested = threading.Event()

    def _on_signal(signum: int, frame: Any) -> None:
        if stop_requested.is_set():  # a second Ctrl-C: leave at once
            os._exit(128 + signum)
        stop_requested.set()

    previous = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    node = None
    executor = None
    try:
        node = MclocNode()
        executor = MultiThreadedExecutor(num_threads=6)
        executor.add_node(node)
        if node.autostart:
            def _autostart() -> None:
                timer.cancel()
                node.start()
            timer = node.create_timer(0.0, _autostart, callback_group=MutuallyExclusiveCallbackGroup())
        spin = threading.Thread(target=_spin, args=(executor,), name="mcloc-executor", daemon=True)
        spin.start()
        while spin.is_alive() and not node.finalized.is_set() and not stop_requested.wait(0.2):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        if node is not None:
            node.cancel_work()  # the refinement stops at its next step while the executor shuts down
        if executor is not None:
            executor.shutdown(timeout_sec=5.0)
        worker = node._worker if node is not None else None
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        if worker is not None and worker.is_alive():
            # The worker is stuck in native code (a refinement is cancelled between its steps),
            # and native threads (torch, GL) still running at interpreter exit abort the
            # process: leave at once (the pose was saved).
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(0)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def _spin(executor: MultiThreadedExecutor) -> None:
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        # A context shut down under the executor, caught between its shutdown check and building
        # its wait set, raises RCLError ("the given context is not valid"; seen once at the end of
        # a 10-minute soak, when rclpy's signal handler still shut it down). That is the shutdown,
        # not a fault.
        if executor.context.ok():
            raise


if __name__ == "__main__":
    sys.exit(main())
