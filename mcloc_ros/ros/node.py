"""``mcloc_node``: the managed (lifecycle) ROS 2 node over :class:`mcloc_ros.tracker.Tracker`.

Lifecycle (rclpy.lifecycle, driven through ``~/change_state`` by a lifecycle manager, or by
itself with ``autostart``): configure validates every parameter (a bad one fails the
transition with a message naming it) and loads mesh, renderer and network in the worker
thread; frames are processed only while active; cleanup frees them; shutdown exits.

Topics (relative, so that namespaces and remaps apply):
    in   image (sensor_msgs/Image) or image/compressed (CompressedImage), best effort, keep last 1 (the
         node's own frame queue is in the worker, see below);
         camera_info (best effort, keep last 5, the latest used); prior_pose (PoseWithCovarianceStamped,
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

Threads: subscriptions, services, parameters and timers run on one single-threaded executor
(rclpy's multi-threaded one delayed callbacks enough to lose 52-78 % of 10 Hz 640x480 images
and their camera_info at keep-last 1; benchmarks/bench_transport.py --executor); the renderer,
the features and every refinement run in one worker thread that takes frames from a queue of at
most frame_queue_size: oldest first while it keeps pace with the images, else the newest (frames
dropped from the queue are counted; see :mod:`.worker`).

Parts (each a small class or module the node owns): :mod:`.worker` (the worker thread and its
frame queue), :mod:`.pose_store` (the start pose and the saved pose), :mod:`.diagnostics`
(/diagnostics), :mod:`.memory` (glibc heap), :mod:`.parameters`, :mod:`.conversions`,
:mod:`.frames` (TF). The node keeps the lifecycle, the parameters, the subscriptions and
services and what it publishes.
"""
from __future__ import annotations

import collections
import dataclasses
import faulthandler
import gc
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Odometry
from rclpy.clock import JumpThreshold
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNodeMixin, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rcl_interfaces.msg import SetParametersResult
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_srvs.srv import Trigger

from ..geometry import invert_pose, map_from_odom, pose_to_pq
from ..presets import ConfError
from ..tracker import (DEFAULT_TRACKING_PRESET, FrameOutcome, InputError, Tracker, build_refiner_confs,
                       validate_covariance, validate_pose)
from ..uncertainty import base_to_cam, cam_to_base, is_planar
from . import conversions as cv
from . import parameters as prm
from .diagnostics import INPUTS, NodeView, Rate, diagnostics_status, publish_diagnostics
from .frames import Tf
from .memory import fix_mmap_threshold, malloc_trim
from .pose_store import PoseStore
from .worker import Worker

__all__ = ["MclocNode", "main", "NODE_NAME"]

NODE_NAME = prm.NODE_NAME
TF_PERIOD_S = 0.1          # map->odom is re-sent at this period with the newest image stamp
# Images: best effort (matches a camera driver's best-effort sensor-data publisher and a reliable one alike; a
# reliable subscription would not match the former), keep last 1 (the callback moves each image to the worker's
# own queue at once, see worker.py).
SENSOR_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                        durability=DurabilityPolicy.VOLATILE)
# camera_info: a few kept, so that one arriving right behind its image is not overwritten before it is
# taken (at depth 1, 6 of 150 were lost at 30 Hz beside 1280x720 images; none at depth 5).
CAMERA_INFO_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5, reliability=ReliabilityPolicy.BEST_EFFORT,
                             durability=DurabilityPolicy.VOLATILE)


class MclocNode(LifecycleNodeMixin, Node):
    """Camera localization against a mesh as a managed node; see the module docstring."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        Node.__init__(self, node_name, **kwargs)
        # One executor thread runs every callback, so a configure (loading the mesh and the network in
        # the worker) holds get_state, parameters and /diagnostics until it returns, as in an rclcpp node.
        LifecycleNodeMixin.__init__(self)
        self._lock = threading.RLock()
        self.worker = Worker(self)              # the worker thread, its frame queue and counters
        self.pose_store = PoseStore(self.get_fully_qualified_name, self.get_logger())
        self.finalized = threading.Event()
        self.tracker: Tracker | None = None
        self._active = False
        self._configured = False
        self._config_errors: list[str] = []
        self._camera: cv.CameraModel | None = None
        self._camera_error = ""
        self._base_from_cam = np.eye(4)
        self._extrinsic_source = "parameter"
        self._tf: Tf | None = None
        self._entities: list[Any] = []          # subscriptions, publishers, timers of the configured state
        self._pubs: dict[str, Any] = {}
        self._rates = {k: Rate() for k in INPUTS}
        self._ignored_inactive = 0
        self._settled_ns: int | None = None     # newest image stamp that will give no new estimate
        self._map_to_odom: tuple[np.ndarray, int] | None = None   # (world_from_odom, stamp it is for)
        self._tf_sent: collections.deque = collections.deque(maxlen=256)   # stamps sent (no repeats)
        self._tf_resent_ns: int | None = None
        self._relocalize: dict[int, str] = {}   # request id -> last status ("queued", "published", ...)
        self._warned: set[str] = set()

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
        self.create_service(Trigger, "~/relocalize", self._on_relocalize)
        period = self._p.get("diagnostics_period_s", 1.0)
        self.create_timer(period, self._publish_diagnostics)
        self._jump_handle = self.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None, min_backward=Duration(seconds=-1.0), on_clock_change=False),
            post_callback=self._on_clock_jump)
        self.autostart = bool(self._p.get("autostart", False))

    @property
    def params(self) -> dict[str, Any]:
        """The effective parameter values (validated at configure, run-time ones as set)."""
        return self._p

    @property
    def active(self) -> bool:
        """In the active lifecycle state: frames are processed."""
        return self._active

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
            self.worker.request_reload(str(self._p["mesh_path"]))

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
        self.pose_store.forget()
        self.worker.last_outcome = None
        self._warn_extrinsic()
        self._make_entities()
        # Mesh, renderer and network are made in the worker thread (EGL contexts are bound to
        # the thread that made them); configure waits for them.
        load_error = self.worker.start()
        if load_error:
            self._teardown()
            self._fail_configure([load_error])
            return TransitionCallbackReturn.FAILURE
        self._configured = True
        self.get_logger().info(f"configured: mesh '{self.worker.map_path}', {p['backbone']} on {p['device']}, "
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
        reliable = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
        best_effort = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
        odom_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
        latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        depth1 = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE)
        sub = self.create_subscription
        if p["image_transport"] == "compressed":
            self._entities.append(sub(CompressedImage, "image/compressed", self._on_image, SENSOR_QOS))
        else:
            self._entities.append(sub(Image, "image", self._on_image, SENSOR_QOS))
        self._entities += [
            sub(CameraInfo, "camera_info", self._on_camera_info, CAMERA_INFO_QOS),
            sub(PoseWithCovarianceStamped, "prior_pose", self._on_prior, best_effort),
            sub(PoseWithCovarianceStamped, "initialpose", self._on_initialpose, reliable),
            sub(Odometry, "odom", self._on_odom, odom_qos),
        ]
        lp = self.create_lifecycle_publisher
        self._pubs = {
            "pose": lp(PoseWithCovarianceStamped, "~/pose", latched),
            "map_to_odom": lp(TransformStamped, "~/map_to_odom", reliable),
            "particles": lp(PoseArray, "~/particles", depth1),
            "debug_image": lp(Image, "~/debug_image", depth1),
        }
        self._entities.append(self.create_timer(TF_PERIOD_S, self._resend_map_to_odom))
        self._tf = Tf(self)

    def cancel_work(self) -> None:
        """Ask the worker to stop, at once: a refinement in progress is cancelled at its next
        step (through the refiner's cancel event). Returns without waiting."""
        self.worker.cancel()

    def _teardown(self, join_timeout_s: float = 300.0) -> None:
        """Stop the worker (a refinement in progress is cancelled at its next step, through the
        refiner's cancel event), destroy what configure made, free memory (idempotent)."""
        self._active = False
        self._configured = False
        self.cancel_work()
        if self.worker.join(join_timeout_s):
            msg = f"the worker is still in a refinement after {join_timeout_s:g} s; not waiting"
            if self.context.ok():
                self.get_logger().warning(msg)
            else:  # after Ctrl-C the log's rosout publisher is gone
                print(f"[mcloc_node] {msg}", file=sys.stderr)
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
        self.worker.clear_queue()
        self.tracker = None
        self._camera = None
        self.worker.last_outcome = None  # holds the last result (particles) and exception
        gc.collect()
        malloc_trim()

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.pose_store.apply_start_pose(self.tracker, self._p, self.report_request)
        except Exception as err:  # noqa: BLE001
            self.get_logger().error(f"initial pose not applied: {type(err).__name__}: {err}")
        ret = super().on_activate(state)  # enables the lifecycle publishers
        self._active = True
        self.worker.wake()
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

    def _save_pose(self, force: bool = False) -> None:
        """The last good base pose to the saved pose's file (at most save_pose_rate Hz unless ``force``)."""
        self.pose_store.save(self._p, self.worker.map_path, force)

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
        self.worker.offer(msg)

    def settle(self, msg: Any) -> None:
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
            self.report_request(rid, "queued", "initialpose" + (" (2-D)" if planar else ""))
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
    def report_request(self, rid: int, status: str, text: str, o: FrameOutcome | None = None) -> None:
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
        self.report_request(rid, "queued", "the next frame runs the standalone preset")
        response.success = True
        response.message = (f"request {rid} queued: the next frame runs the standalone preset; its outcome goes to "
                            f"{self.get_fully_qualified_name()}/relocalize_status and /diagnostics")
        return response

    def _on_clock_jump(self, jump: Any) -> None:
        tol = float(self._p.get("time_jump_tolerance_s", 1.0))
        tr = self.tracker
        if tr is not None and self._p.get("reset_on_time_jump", True) and jump.delta.nanoseconds < -tol * 1e9:
            tr.reset(f"ROS time jumped back by {-jump.delta.nanoseconds * 1e-9:.3f} s", time_jump=True)

    # ================================================================== frames (called by the worker)
    def update_extrinsic(self, image_frame: str) -> np.ndarray:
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

    def frame_from_msg(self, msg: Any) -> tuple[int, np.ndarray, cv.CameraModel]:
        """(stamp ns, undistorted (H, W, 3) uint8 RGB, camera model) of an Image or CompressedImage;
        ValueError without camera_info or when the sizes differ."""
        rgb = cv.image_to_rgb(msg) if isinstance(msg, Image) else cv.compressed_to_rgb(msg)
        cam = self._camera
        if cam is None:
            raise ValueError("no camera_info yet" + (f" (last one rejected: {self._camera_error})" if self._camera_error else ""))
        h, w = rgb.shape[:2]
        if (w, h) != (cam.camera.width, cam.camera.height):
            raise ValueError(f"image size mismatch: image is {w}x{h}, camera_info says "
                             f"{cam.camera.width}x{cam.camera.height}")
        return cv.stamp_to_ns(msg.header.stamp), cam.undistort(rgb), cam

    def publish_outcome(self, o: FrameOutcome, msg: Any, rgb: np.ndarray, cam: cv.CameraModel) -> None:
        """Publish a frame's pose (base frame), map->odom, particles and debug image; save the pose."""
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
        self.pose_store.last_pose = (o.stamp_ns, wfb, cov)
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
        view = NodeView(self.get_fully_qualified_name(), self.lifecycle_state(), tuple(self._config_errors),
                        self._configured, self._active, self._camera_error, self._p, self._extrinsic_source,
                        self._rates, self._ignored_inactive, self._map_to_odom is not None, self.pose_store.note)
        return diagnostics_status(view, self.tracker, self.worker)

    def _publish_diagnostics(self) -> None:
        publish_diagnostics(self._diag_pub, self.get_clock(), self.diagnostics_status, self.get_logger())


def main(args: list[str] | None = None) -> int:
    """Console entry point ``mcloc_node`` (ROS arguments as usual: --ros-args -p ...)."""
    argv = sys.argv if args is None else args
    # A crash in native code (rcl, GL, torch) prints every thread's Python stack to stderr, so
    # that the log says where it happened.
    faulthandler.enable()
    fix_mmap_threshold()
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
        executor = SingleThreadedExecutor()  # see the module docstring
        executor.add_node(node)
        if node.autostart:
            def _autostart() -> None:
                timer.cancel()
                node.start()
            timer = node.create_timer(0.0, _autostart)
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
        worker = node.worker.thread if node is not None else None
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


def _spin(executor: SingleThreadedExecutor) -> None:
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
