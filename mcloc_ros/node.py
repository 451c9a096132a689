"""``mcloc_node``: the ROS 2 adapter over :class:`mcloc_ros.tracker.Tracker`.

Topics (relative, so that namespaces and remaps apply):
    in   image (sensor_msgs/Image) or image/compressed (CompressedImage), sensor-data QoS,
         camera_info (latest kept), prior_pose and initialpose (PoseWithCovarianceStamped,
         in ``global_frame_id``), odom (nav_msgs/Odometry)
    out  ~/pose (PoseWithCovarianceStamped, reliable + transient local, depth 1, image stamp),
         ~/particles (PoseArray, best effort), /diagnostics, ~/debug_image (optional)
    srv  ~/relocalize (std_srvs/Trigger): the next frame runs the standalone preset; answers
         when that frame is done.

Threads: subscriptions, the service and the diagnostics timer run on a multi-threaded
executor; the renderer, the features and every refinement run in one worker thread that
takes the newest frame from a one-slot buffer (frames replaced before being taken count as
dropped). Published poses are of the base frame (``world_from_cam base_from_cam^-1``), i.e.
of the camera optical frame with the default identity extrinsic; priors and initialpose are
read in that same frame.
"""
from __future__ import annotations

import collections
import dataclasses
import math
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["MclocNode", "PARAMETERS", "parameter_specs", "params_yaml", "parse_extrinsic", "main"]

NODE_NAME = "mcloc_node"


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """One ROS parameter: default value (its type is the parameter's), description, range."""

    name: str
    default: Any
    description: str
    range: tuple[float, float] | None = None
    read_only: bool = True
    choices: tuple[str, ...] = ()


def _tracker_default(name: str) -> Any:
    from .tracker import TrackerConf

    return getattr(TrackerConf(), name)


def _base_specs() -> list[ParamSpec]:
    t = _tracker_default
    return [
        ParamSpec("mesh_path", "", "mesh of the environment (glb, gltf, obj, ply) in the global frame, metres"),
        ParamSpec("up_axis", t("up_axis"), "vertical axis of the mesh / global frame", choices=("x", "y", "z", "-x", "-y", "-z")),
        ParamSpec("backbone", "efficientnet-lite0", "feature backbone: efficientnet-lite0 (bundled weights) or resnet18 (needs checkpoint)",
                  choices=("efficientnet-lite0", "resnet18")),
        ParamSpec("checkpoint", "", "weights file for the backbone; empty: the bundled weights"),
        ParamSpec("device", "cpu", "torch device: cpu, cuda or cuda:N"),
        ParamSpec("global_frame_id", "map", "frame of the mesh, the priors, initialpose and the published pose"),
        ParamSpec("camera_frame_id", "", "camera optical frame id for the debug image; empty: the image header's"),
        ParamSpec("base_frame_id", "", "frame whose pose is published (informational, diagnostics); empty: the camera's"),
        ParamSpec("base_from_cam", [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
                  "camera extrinsic base_from_cam: [x, y, z, qx, qy, qz, qw] or [x, y, z, roll, pitch, yaw] (m, rad)"),
        ParamSpec("image_transport", "raw", "raw: subscribe to image; compressed: to image/compressed", choices=("raw", "compressed")),
        ParamSpec("prior_tolerance_s", t("prior_tolerance_s"), "a prior_pose within this many seconds of an image stamp is its prior", (0.0, 3600.0)),
        ParamSpec("tracking_uses_priors", t("tracking_uses_priors"), "while tracking, every prior_pose runs the standalone preset around it (else only one that disagrees with the track)"),
        ParamSpec("prior_gate_chi2", t("prior_gate_chi2"), "while tracking, a prior_pose disagrees when the track lies beyond this squared Mahalanobis distance (6 dof)", (0.0, 1e9)),
        ParamSpec("auto_relocalize", t("auto_relocalize"), "when lost, relocalize by itself from the odometry-propagated last pose"),
        ParamSpec("odom_tolerance_s", t("odom_tolerance_s"), "odometry may end this many seconds before an image stamp (held constant)", (0.0, 60.0)),
        ParamSpec("seed", t("seed"), "base seed; each frame's seed derives from it and the image stamp", (0, 2 ** 31 - 1)),
        ParamSpec("cov_floor_trans_m", t("cov_floor_trans_m"), "floor on the published position std (m)", (0.0, 100.0)),
        ParamSpec("cov_floor_rot_deg", t("cov_floor_rot_deg"), "floor on the published rotation std (deg)", (0.0, 180.0)),
        ParamSpec("gate_window", t("gate_window"), "number of recent scores the tracking gate compares with", (1, 1000)),
        ParamSpec("gate_min_history", t("gate_min_history"), "the gate applies once this many scores are known", (1, 1000)),
        ParamSpec("gate_k", t("gate_k"), "reject a tracking score above median + k * max(1.4826 MAD, gate_rel_floor * median)", (0.0, 1000.0)),
        ParamSpec("gate_rel_floor", t("gate_rel_floor"), "relative floor on the gate's spread", (0.0, 10.0)),
        ParamSpec("lost_trans_std_m", t("lost_trans_std_m"), "prior position std when relocalizing from the propagated last pose (m)", (0.001, 1000.0)),
        ParamSpec("lost_rot_deg", t("lost_rot_deg"), "prior rotation std when relocalizing from the propagated last pose (deg)", (0.01, 180.0)),
        ParamSpec("tracking_preset", t("tracking_preset"), "refiner preset for frames with an odometry prior", choices=("standalone", "tracking", "refine")),
        ParamSpec("standalone_preset", t("standalone_preset"), "refiner preset for priors, initialpose and relocalization", choices=("standalone", "tracking", "refine")),
        ParamSpec("publish_particles", True, "publish ~/particles (the final candidates)"),
        ParamSpec("publish_debug_image", False, "publish ~/debug_image: the render at the estimate blended with the image"),
        ParamSpec("diagnostics_period_s", 1.0, "period of /diagnostics (s)", (0.05, 3600.0)),
        ParamSpec("relocalize_timeout_s", 300.0, "longest wait of a ~/relocalize call for its frame (s)", (0.1, 86400.0)),
        ParamSpec("input_settle_s", 0.05, "wait this long after an image arrives so that its prior / odometry arrive too (s)", (0.0, 10.0)),
    ]


def parameter_specs(tracking_preset: str = "tracking", standalone_preset: str = "standalone") -> list[ParamSpec]:
    """Every parameter of the node: the base ones plus one per refiner flat key and role
    (``tracking.stages.0.steps``, ``standalone.beams``, ...), defaults from the presets."""
    from .presets import get_preset

    specs = _base_specs()
    for role, name in (("tracking", tracking_preset), ("standalone", standalone_preset)):
        for key, value in get_preset(name).to_flat().items():
            specs.append(ParamSpec(f"{role}.{key}", value, f"refiner setting {key} of the {role} preset ({name})",
                                   read_only=False))
    return specs


PARAMETERS = tuple(s.name for s in _base_specs())


def params_yaml(node_name: str = NODE_NAME) -> str:
    """config/mcloc.yaml content: every parameter with its default and description."""
    import json

    lines = [f"# Parameters of {node_name} with their defaults (generated by mcloc_ros.node.params_yaml).",
             "# '/**/' matches the node in any namespace (e.g. the launch file's namespace argument).",
             f"/**/{node_name}:", "  ros__parameters:",
             "    use_sim_time: false  # use /clock (e.g. from 'mcloc play --clock')",
             "    start_type_description_service: true  # rclpy's type description service",
             "    # Refiner settings per role (flat keys of presets.RefinerConf). Set them in a params file",
             "    # or with 'ros2 param set': rcl's '-p' parser rejects the numeric segment in 'stages.0'."]
    for s in parameter_specs():
        v = json.dumps(s.default) if not isinstance(s.default, bool) else ("true" if s.default else "false")
        if isinstance(s.default, float):
            v = repr(float(s.default))
            if "e" in v and "." not in v.split("e")[0]:  # YAML 1.1 floats need a dot: 1.0e-06
                m, e = v.split("e")
                v = f"{m}.0e{e}"
        lines.append(f"    {s.name}: {v}  # {s.description}")
    return "\n".join(lines) + "\n"


def parse_extrinsic(values: list[float]) -> np.ndarray:
    """[x, y, z, qx, qy, qz, qw] or [x, y, z, roll, pitch, yaw] -> (4, 4) base_from_cam."""
    from .geometry import make_pose, pose_from_pq

    v = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"base_from_cam {v.tolist()} is not finite")
    if v.size == 7:
        n = float(np.linalg.norm(v[3:]))
        if abs(n - 1.0) > 1e-3:
            raise ValueError(f"base_from_cam quaternion {v[3:].tolist()} has norm {n:.6f}, not 1")
        return pose_from_pq(v[:3], v[3:] / n)
    if v.size == 6:
        r, p, y = v[3:]
        cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
        Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
        Ry = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
        Rx = np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])
        return make_pose(Rz @ Ry @ Rx, v[:3])  # REP-103 fixed-axis roll, pitch, yaw
    raise ValueError(f"base_from_cam needs 7 values (x y z qx qy qz qw) or 6 (x y z roll pitch yaw), got {v.size}")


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


def _make_node_class():
    """Build the Node subclass on first use, so that importing this module needs no rclpy."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image
    from std_srvs.srv import Trigger

    from . import conversions as cv
    from .geometry import invert_pose, pose_to_pq
    from .presets import ConfError
    from .tracker import (InputError, Tracker, TrackerConf, TrackerState, base_to_cam, build_refiner_confs,
                          cam_to_base, validate_covariance, validate_pose)

    class MclocNode(Node):
        """Camera localization against a mesh; see the module docstring for the interface."""

        def __init__(self, **kwargs: Any) -> None:
            super().__init__(NODE_NAME, **kwargs)
            self._specs = self._declare_all()
            p = {s.name: self.get_parameter(s.name).value for s in self._specs}
            self._p = p
            self._errors: list[str] = []          # configuration errors (diagnostics ERROR)
            try:
                base_from_cam = parse_extrinsic(list(p["base_from_cam"]))
            except ValueError as err:
                self._errors.append(f"base_from_cam: {err}")
                base_from_cam = np.eye(4)
            self._base_from_cam = base_from_cam
            tconf = TrackerConf(
                prior_tolerance_s=p["prior_tolerance_s"], tracking_uses_priors=p["tracking_uses_priors"],
                prior_gate_chi2=p["prior_gate_chi2"],
                auto_relocalize=p["auto_relocalize"], odom_tolerance_s=p["odom_tolerance_s"], seed=p["seed"],
                up_axis=p["up_axis"], cov_floor_trans_m=p["cov_floor_trans_m"], cov_floor_rot_deg=p["cov_floor_rot_deg"],
                gate_window=p["gate_window"], gate_min_history=p["gate_min_history"], gate_k=p["gate_k"],
                gate_rel_floor=p["gate_rel_floor"], lost_trans_std_m=p["lost_trans_std_m"],
                lost_rot_deg=p["lost_rot_deg"], tracking_preset=p["tracking_preset"],
                standalone_preset=p["standalone_preset"], base_from_cam=tuple(base_from_cam.ravel()))
            try:
                confs = build_refiner_confs(p["tracking_preset"], p["standalone_preset"], self._override_values())
            except ConfError as err:
                self._errors.append(f"refiner parameters: {err}")
                confs = build_refiner_confs(p["tracking_preset"], p["standalone_preset"])
            self.tracker = Tracker(None, tconf, confs)
            self._mesh_error = self._check_mesh(p["mesh_path"])
            if self._mesh_error:
                self.tracker.disable(self._mesh_error)
                self.get_logger().error(f"{self._mesh_error}; the node keeps running and will not localize")
            for e in self._errors:
                self.get_logger().error(e)
            self.add_on_set_parameters_callback(self._on_set_parameters)

            self._camera: cv.CameraModel | None = None
            self._camera_error = ""
            self._rates = {k: _Rate() for k in ("image", "camera_info", "prior_pose", "odom")}
            self._dropped = 0
            self._slot: tuple[Any, float] | None = None
            self._cond = threading.Condition()
            self._stop = threading.Event()
            self._pending: dict[int, list] = {}   # relocalize request id -> [Event, outcome]
            self._pending_lock = threading.Lock()
            self._last_latency_s = math.nan
            self._last_publish_stamp_ns: int | None = None
            self._ready = threading.Event()

            gf = self._p["global_frame_id"]
            self._global_frame = gf
            sensor = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                                durability=DurabilityPolicy.VOLATILE)
            reliable = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
            odom_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
            latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
            inputs = MutuallyExclusiveCallbackGroup()
            if p["image_transport"] == "compressed":
                self.create_subscription(CompressedImage, "image/compressed", self._on_image, sensor, callback_group=inputs)
            else:
                self.create_subscription(Image, "image", self._on_image, sensor, callback_group=inputs)
            self.create_subscription(CameraInfo, "camera_info", self._on_camera_info, sensor, callback_group=inputs)
            self.create_subscription(PoseWithCovarianceStamped, "prior_pose", self._on_prior, reliable, callback_group=inputs)
            self.create_subscription(PoseWithCovarianceStamped, "initialpose", self._on_initialpose, reliable,
                                     callback_group=inputs)
            self.create_subscription(Odometry, "odom", self._on_odom, odom_qos, callback_group=inputs)
            self._pose_pub = self.create_publisher(PoseWithCovarianceStamped, "~/pose", latched)
            self._particles_pub = self.create_publisher(PoseArray, "~/particles", sensor)
            self._debug_pub = (self.create_publisher(Image, "~/debug_image", sensor)
                               if p["publish_debug_image"] else None)
            self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", reliable)
            self.create_service(Trigger, "~/relocalize", self._on_relocalize, callback_group=ReentrantCallbackGroup())
            self.create_timer(p["diagnostics_period_s"], self._publish_diagnostics,
                              callback_group=MutuallyExclusiveCallbackGroup())
            self._worker = threading.Thread(target=self._work, name="mcloc-worker", daemon=True)
            self._worker.start()

        # -------------------------------------------------------------- parameters
        def _declare_all(self) -> list[ParamSpec]:
            def desc(s: ParamSpec) -> ParameterDescriptor:
                d = ParameterDescriptor(description=s.description, read_only=s.read_only)
                if s.choices:
                    d.additional_constraints = "one of: " + ", ".join(s.choices)
                if s.range is not None and isinstance(s.default, float):
                    d.floating_point_range = [FloatingPointRange(from_value=float(s.range[0]), to_value=float(s.range[1]), step=0.0)]
                elif s.range is not None and isinstance(s.default, int) and not isinstance(s.default, bool):
                    d.integer_range = [IntegerRange(from_value=int(s.range[0]), to_value=int(s.range[1]), step=1)]
                return d

            base = _base_specs()
            for s in base:
                self.declare_parameter(s.name, s.default, desc(s))
            tp = self.get_parameter("tracking_preset").value
            sp = self.get_parameter("standalone_preset").value
            try:
                specs = parameter_specs(tp, sp)
            except ConfError as err:
                self.get_logger().error(f"preset parameters: {err}; using tracking / standalone")
                specs = parameter_specs()
            for s in specs[len(base):]:
                self.declare_parameter(s.name, s.default, desc(s))
            return specs

        def _override_values(self, changed: dict[str, Any] | None = None) -> dict[str, Any]:
            out = {}
            for s in self._specs:
                if s.name.split(".", 1)[0] in ("tracking", "standalone") and "." in s.name:
                    out[s.name] = (changed or {}).get(s.name, self.get_parameter(s.name).value)
            return out

        def _on_set_parameters(self, params: list) -> SetParametersResult:
            changed = {q.name: q.value for q in params if q.name.split(".", 1)[0] in ("tracking", "standalone")}
            if not changed:
                return SetParametersResult(successful=True)
            try:
                confs = build_refiner_confs(self._p["tracking_preset"], self._p["standalone_preset"],
                                            self._override_values(changed))
            except (ConfError, ValueError) as err:
                return SetParametersResult(successful=False, reason=str(err))
            self.tracker.refiner_confs = confs
            return SetParametersResult(successful=True)

        def _check_mesh(self, path: str) -> str:
            if not path:
                return "mesh unreadable: parameter mesh_path is empty"
            pth = Path(path).expanduser()
            if not pth.is_file() or not os.access(pth, os.R_OK):
                return f"mesh unreadable: '{pth}' is not a readable file"
            return ""

        # -------------------------------------------------------------- inputs
        def _reject(self, kind: str, err: Exception | str) -> None:
            msg = str(err)
            self.tracker.note_rejected(kind, msg)
            self.get_logger().warning(f"{kind} rejected: {msg}")

        def _on_image(self, msg: Any) -> None:
            self._rates["image"].tick()
            with self._cond:
                if self._slot is not None:
                    self._dropped += 1
                self._slot = (msg, time.monotonic())
                self._cond.notify()

        def _on_camera_info(self, msg: CameraInfo) -> None:
            self._rates["camera_info"].tick()
            try:
                model = cv.camera_model_from_info(msg)
            except ValueError as err:
                if str(err) != self._camera_error:
                    self.get_logger().error(f"camera_info rejected: {err}")
                    self.tracker.note_rejected("camera_info", str(err))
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
            if frame != self._global_frame:
                raise ValueError(f"{kind} in the wrong frame: {frame!r}, expected global_frame_id {self._global_frame!r}")
            T, cov = base_to_cam(T, cov, self._base_from_cam)
            return stamp, T, cov

        def _on_prior(self, msg: PoseWithCovarianceStamped) -> None:
            self._rates["prior_pose"].tick()
            try:
                stamp, T, cov = self._pose_input(msg, "prior_pose")
                self.tracker.add_prior(stamp, T, cov)
            except InputError as err:
                self.get_logger().warning(f"prior_pose rejected: {err}")
            except ValueError as err:
                self._reject("prior_pose", err)

        def _on_initialpose(self, msg: PoseWithCovarianceStamped) -> None:
            try:
                _, T, cov = self._pose_input(msg, "initialpose")
                self.tracker.request_relocalization(T, cov, "initialpose")
                self.get_logger().info("initialpose received: relocalizing around it on the next frame")
            except InputError as err:
                self.get_logger().warning(f"initialpose rejected: {err}")
            except ValueError as err:
                self._reject("initialpose", err)

        def _on_odom(self, msg: Odometry) -> None:
            self._rates["odom"].tick()
            try:
                stamp, _, _, T = cv.odometry_to_matrix(msg)
                self.tracker.add_odom(stamp, T)
            except InputError as err:
                self.get_logger().warning(f"odometry rejected: {err}", throttle_duration_sec=5.0)
            except ValueError as err:
                self.tracker.note_rejected("odom", str(err))
                self.get_logger().warning(f"odometry rejected: {err}", throttle_duration_sec=5.0)

        # -------------------------------------------------------------- service
        def _on_relocalize(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
            if self._mesh_error:
                response.success, response.message = False, f"cannot localize: {self._mesh_error}"
                return response
            done = threading.Event()
            rid = self.tracker.request_relocalization(None, None, "relocalize")
            entry = [done, None]
            with self._pending_lock:
                self._pending[rid] = entry
            timeout = float(self._p["relocalize_timeout_s"])
            if not done.wait(timeout):
                with self._pending_lock:
                    self._pending.pop(rid, None)
                response.success = False
                response.message = f"timed out after {timeout:g} s: no frame was processed"
                return response
            o = entry[1]
            if o.published:
                wfb, _ = cam_to_base(o.world_from_cam, o.covariance, self._base_from_cam)
                pos, q = pose_to_pq(wfb)
                response.success = True
                response.message = (f"relocalized at stamp {o.stamp_ns * 1e-9:.3f}: position "
                                    f"[{pos[0]:.3f}, {pos[1]:.3f}, {pos[2]:.3f}] m, quaternion xyzw "
                                    f"[{q[0]:.4f}, {q[1]:.4f}, {q[2]:.4f}, {q[3]:.4f}], score {o.result.score:.4f}, "
                                    f"{o.seconds:.2f} s")
            else:
                response.success = False
                response.message = f"relocalization {o.status}: {o.reason}"
            return response

        # -------------------------------------------------------------- worker
        def _work(self) -> None:
            loc = None
            try:
                if not self._mesh_error:
                    loc = self._build_localizer()
                self._ready.set()
                while not self._stop.is_set():
                    with self._cond:
                        while self._slot is None and not self._stop.is_set():
                            self._cond.wait(0.2)
                        if self._stop.is_set():
                            break
                        msg, arrived = self._slot
                        self._slot = None
                    wait = arrived + float(self._p["input_settle_s"]) - time.monotonic()
                    if wait > 0 and self._stop.wait(wait):
                        break
                    try:
                        self._handle(msg, arrived)
                    except Exception as err:  # noqa: BLE001 - the node must keep running
                        self.get_logger().error(f"frame failed: {type(err).__name__}: {err}")
            finally:
                self._ready.set()
                if loc is not None:
                    loc.close()

        def _build_localizer(self):
            from .refiner import Localizer
            from .render import MeshLoadError, RendererError, load_mesh

            p = self._p
            try:
                scene = load_mesh(Path(p["mesh_path"]).expanduser())
                loc = Localizer(scene, backbone=p["backbone"], device=p["device"], checkpoint=p["checkpoint"] or None)
                _ = loc.refiner  # renderer + extractor, created in this thread (EGL contexts are thread-bound)
            except (MeshLoadError, RendererError, ValueError, OSError, RuntimeError) as err:
                reason = ("mesh unreadable: " if isinstance(err, MeshLoadError) else "localizer unavailable: ") + str(err)
                self._mesh_error = reason
                self.tracker.disable(reason)
                self.get_logger().error(f"{reason}; the node keeps running and will not localize")
                return None
            self.tracker.localizer = loc
            self.get_logger().info(f"localizer ready: mesh '{p['mesh_path']}', {p['backbone']} on {p['device']}")
            return loc

        def _frame_from_msg(self, msg: Any):
            if isinstance(msg, Image):
                rgb = cv.image_to_rgb(msg)
            else:
                rgb = cv.compressed_to_rgb(msg)
            cam = self._camera
            if cam is None:
                raise ValueError("no camera_info yet" + (f" (last one rejected: {self._camera_error})" if self._camera_error else ""))
            h, w = rgb.shape[:2]
            if (w, h) != (cam.camera.width, cam.camera.height):
                raise ValueError(f"image size mismatch: image is {w}x{h}, camera_info says "
                                 f"{cam.camera.width}x{cam.camera.height}")
            return cv.stamp_to_ns(msg.header.stamp), cam.undistort(rgb), cam

        def _handle(self, msg: Any, arrived: float) -> None:
            try:
                stamp, rgb, cam = self._frame_from_msg(msg)
            except ValueError as err:
                reason = str(err)
                if reason.startswith("unsupported image encoding"):
                    reason = "image encoding: " + reason
                self.tracker.note_skipped(reason)
                self.get_logger().warning(f"frame skipped: {reason}", throttle_duration_sec=2.0)
                return
            o = self.tracker.process_frame(stamp, rgb, cam.camera)
            if o.published:
                self.get_logger().info(f"frame {stamp * 1e-9:.3f}: {o.preset} from {o.prior_source}, score "
                                       f"{o.result.score:.4f}, {o.seconds:.2f} s")
                self._publish(o, msg, rgb, cam)
                self._last_latency_s = time.monotonic() - arrived
            elif o.status == "failed":
                self.get_logger().warning(f"frame {stamp * 1e-9:.3f} not published: {o.reason}")
            else:
                self.get_logger().info(f"frame {stamp * 1e-9:.3f} skipped: {o.reason}", throttle_duration_sec=2.0)
            if o.request_ids:
                with self._pending_lock:
                    for rid in o.request_ids:
                        entry = self._pending.pop(rid, None)
                        if entry is not None:
                            entry[1] = o
                            entry[0].set()

        def _publish(self, o: Any, msg: Any, rgb: np.ndarray, cam: Any) -> None:
            wfb, cov = cam_to_base(o.world_from_cam, o.covariance, self._base_from_cam)
            cov = 0.5 * (cov + cov.T)
            try:  # the tracker validated the camera pose; check what is published, after the extrinsic
                validate_pose(wfb, "published pose")
                validate_covariance(cov, "published covariance")
            except InputError as err:
                self.get_logger().error(f"frame {o.stamp_ns * 1e-9:.3f}: refusing to publish: {err}")
                self.tracker.note_rejected("output", "non-finite pose or non-SPD covariance")
                return
            self._pose_pub.publish(cv.pose_with_cov_to_msg(wfb, cov, o.stamp_ns, self._global_frame))
            self._last_publish_stamp_ns = o.stamp_ns
            if self._p["publish_particles"] and o.result is not None and getattr(o.result, "particles", None) is not None:
                parts = np.asarray(o.result.particles, dtype=float).reshape(-1, 4, 4) @ invert_pose(self._base_from_cam)
                self._particles_pub.publish(cv.poses_to_pose_array(parts, o.stamp_ns, self._global_frame))
            if self._debug_pub is not None and self.tracker.localizer is not None:
                render = self.tracker.localizer.refiner.renderer.render(invert_pose(o.world_from_cam)[None], cam.camera)
                blend = (0.5 * rgb.astype(np.float32) + 0.5 * render.rgb[0].astype(np.float32)).astype(np.uint8)
                frame = self._p["camera_frame_id"] or msg.header.frame_id
                self._debug_pub.publish(cv.rgb_to_image(blend, o.stamp_ns, frame))

        # -------------------------------------------------------------- diagnostics
        def diagnostics_status(self) -> DiagnosticStatus:
            """The node's DiagnosticStatus now (also what /diagnostics carries)."""
            st = self.tracker.stats
            state = self.tracker.state
            if self._mesh_error or self._errors:
                level, message = DiagnosticStatus.ERROR, "; ".join([self._mesh_error] * bool(self._mesh_error) + self._errors)
            elif state == TrackerState.LOST:
                level, message = DiagnosticStatus.WARN, f"lost: {st.last_reason}"
            elif self._camera_error:
                level, message = DiagnosticStatus.WARN, f"camera_info rejected: {self._camera_error}"
            else:
                level, message = DiagnosticStatus.OK, state.value
            values: list[tuple[str, Any]] = [
                ("state", state.value),
                ("localizer", "ready" if self.tracker.localizer is not None
                 else (self._mesh_error or "loading")),
                ("mesh_path", self._p["mesh_path"]),
                ("pose frame", self._p["base_frame_id"] or "camera optical frame"),
                ("image rate (Hz)", self._rates["image"].hz()),
                ("camera_info rate (Hz)", self._rates["camera_info"].hz()),
                ("prior_pose rate (Hz)", self._rates["prior_pose"].hz()),
                ("odom rate (Hz)", self._rates["odom"].hz()),
                ("frames received", self._rates["image"].count),
                ("frames processed", st.processed),
                ("frames published", st.published),
                ("frames failed", st.failed),
                ("frames dropped", self._dropped),
                ("frames skipped", sum(st.skipped.values())),
                ("priors agreeing with the track", st.priors_agreeing),
                ("priors disagreeing with the track", st.priors_disagreeing),
                ("refinement time (s)", st.last_seconds),
                ("latency (s)", self._last_latency_s),  # image arrival -> pose published, wall clock
                ("last score", st.last_score),
                ("position std (m)", st.position_std_m),
                ("heading std (deg)", st.heading_std_deg),
                ("last reason", st.last_reason),
            ]
            values += [(f"skipped: {k}", v) for k, v in sorted(st.skipped.items())]
            values += [(f"failed: {k}", v) for k, v in sorted(st.failed_reasons.items())]
            values += [(f"rejected: {k}", v) for k, v in sorted(st.rejected_inputs.items())]
            return cv.diagnostic_status(f"{self.get_fully_qualified_name()}: localization", level, message,
                                        hardware_id=self._p["mesh_path"], values=values)

        def _publish_diagnostics(self) -> None:
            arr = DiagnosticArray()
            arr.header.stamp = self.get_clock().now().to_msg()
            arr.status.append(self.diagnostics_status())
            self._diag_pub.publish(arr)

        # -------------------------------------------------------------- shutdown
        def destroy_node(self) -> None:
            self._stop.set()
            with self._cond:
                self._cond.notify_all()
            with self._pending_lock:
                for entry in self._pending.values():
                    entry[0].set()
            if self._worker.is_alive():
                self._worker.join(timeout=60.0)
            super().destroy_node()

    return MclocNode


_NODE_CLASS = None


def __getattr__(name: str):
    global _NODE_CLASS
    if name == "MclocNode":
        if _NODE_CLASS is None:
            _NODE_CLASS = _make_node_class()
        return _NODE_CLASS
    raise AttributeError(name)


def main(args: list[str] | None = None) -> int:
    """Console entry point ``mcloc_node`` (ROS arguments as usual: --ros-args -p ...)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor

    rclpy.init(args=sys.argv if args is None else args)
    node = None
    try:
        node = __getattr__("MclocNode")()
        executor = MultiThreadedExecutor(num_threads=4)
        executor.add_node(node)
        try:
            executor.spin()
        finally:
            executor.shutdown()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
