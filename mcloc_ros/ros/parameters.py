"""Every parameter of ``mcloc_node``: declaration specs, validation, ``config/mcloc.yaml``.

A parameter is declared with ``dynamic_typing`` so that rclpy never raises on a value of an
unexpected type; this module then checks each value against its spec and either coerces it
(an integer where a float is declared: ``prior_tolerance_s:=1``, ``base_from_cam: [0, 0, 1,
0, 0, 0, 1]``) or rejects it with a :class:`ParamError` that names the parameter and the
value (a wrong type, a value out of range, a string that is not one of the choices).

When a parameter takes effect (``ParamSpec.when``):
    runtime    settable at any time, applied at once (refiner keys, gates, tolerances, ...);
    configure  read in the configure transition; settable only while unconfigured;
    start      read once when the node starts (``autostart``, ``diagnostics_period_s``).

Regenerate the YAML with ``python -m mcloc_ros.ros.parameters > config/mcloc.yaml``.
"""
from __future__ import annotations

import dataclasses
import json
import math
import sys
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

import numpy as np
import rclpy  # noqa: F401  (the ROS side imports rclpy at the top; nothing here needs a context)
from rcl_interfaces.msg import ParameterDescriptor

from ..geometry import make_pose, pose_from_pq
from ..presets import ConfError, get_preset, preset_names
from ..tracker import DEFAULT_TRACKING_PRESET, ROLES, TrackerConf, build_refiner_confs, role_presets

__all__ = ["NODE_NAME", "ParamError", "ParamSpec", "base_specs", "parameter_specs", "coerce", "descriptor",
           "validate", "tracker_conf", "parse_extrinsic", "DEFAULT_BASE_FROM_CAM", "params_yaml", "main"]

NODE_NAME = "mcloc_node"
# REP-103 camera mount at the base origin, looking along the base's +x: optical z = base x,
# optical x = -base y, optical y = -base z. Then a pose "of the base" is z up, x forward even
# before the real extrinsic is set (the identity would make it z forward, x right).
DEFAULT_BASE_FROM_CAM = [0.0, 0.0, 0.0, -0.5, 0.5, -0.5, 0.5]
_UP = ("x", "y", "z", "-x", "-y", "-z")


class ParamError(ValueError):
    """A parameter value that cannot be used; the message names the parameter and the value."""


@dataclass(frozen=True)
class ParamSpec:
    """One ROS parameter: default (its type is the parameter's), description, range, choices,
    and when it takes effect ("runtime", "configure" or "start")."""

    name: str
    default: Any
    description: str
    range: tuple[float, float] | None = None
    choices: tuple[str, ...] = ()
    when: str = "configure"

    @property
    def kind(self) -> str:
        d = self.default
        if isinstance(d, bool):
            return "bool"
        if isinstance(d, int):
            return "int"
        if isinstance(d, float):
            return "float"
        if isinstance(d, str):
            return "str"
        return "float_list"

    def constraints(self) -> str:
        """Human-readable type, range and choices (the descriptor's ``additional_constraints``)."""
        parts = [{"float_list": "list of floats"}.get(self.kind, self.kind)]
        if self.range is not None:
            parts.append(f"in [{self.range[0]:g}, {self.range[1]:g}]")
        if self.choices:
            parts.append("one of: " + ", ".join(self.choices))
        parts.append({"runtime": "settable at run time", "configure": "applied at configure (set it while unconfigured)",
                      "start": "read at start"}[self.when])
        return "; ".join(parts)


def _tracker_default(name: str) -> Any:
    return getattr(TrackerConf(), name)


def base_specs() -> list[ParamSpec]:
    """The node's own parameters (without the per-role refiner keys)."""
    return (_map_specs() + _frame_specs() + _input_specs() + _output_specs() + _initial_pose_specs()
            + _tracker_specs())


def _map_specs() -> list[ParamSpec]:
    """Map and network: mesh, up axis, backbone, device."""
    t = _tracker_default
    S = ParamSpec
    return [
        # --- map, network
        S("mesh_path", "", "mesh of the environment (glb, gltf, obj, ply) in the global frame, metres; setting it "
          "while configured reloads the map in the worker (the old one stays in use if the new one fails)",
          when="runtime"),
        S("up_axis", t("up_axis"), "vertical axis of the mesh / global frame", choices=_UP),
        S("backbone", "efficientnet-lite0", "feature backbone: efficientnet-lite0 (bundled weights) or resnet18 "
          "(needs checkpoint)", choices=("efficientnet-lite0", "resnet18")),
        S("checkpoint", "", "weights file for the backbone; empty: the bundled weights"),
        S("device", "cpu", "torch device: cpu, cuda or cuda:N"),
    ]


def _frame_specs() -> list[ParamSpec]:
    """Frames (REP-105, names as in nav2_amcl) and the camera extrinsic."""
    S = ParamSpec
    return [
        # --- frames (REP-105, names as in nav2_amcl)
        S("global_frame_id", "map", "frame of the mesh, the priors, initialpose and the published pose"),
        S("odom_frame_id", "odom", "odometry frame: map->odom is published between global_frame_id and this"),
        S("base_frame_id", "base_link", "robot base frame: the published pose is of this frame; the camera "
          "extrinsic is base_frame_id -> the image's frame from TF (when tf2_ros imports) or base_from_cam"),
        S("camera_frame_id", "", "camera optical frame for the TF lookup and the debug image; empty: the image header's"),
        S("base_from_cam", DEFAULT_BASE_FROM_CAM,
          "camera extrinsic base_from_cam when TF has none: [x, y, z, qx, qy, qz, qw] or [x, y, z, roll, pitch, yaw] "
          "(m, rad); default: camera at the base origin looking along +x (REP-103 optical axes)"),
        S("prior_pose_frame", "base", "which frame's pose prior_pose carries (the message has no child frame): "
          "base (base_frame_id, like initialpose) or camera (the image's optical frame, e.g. a retrieval node's "
          "camera pose, or bags from 'mcloc make-bag')", choices=("base", "camera")),
    ]


def _input_specs() -> list[ParamSpec]:
    """Image inputs."""
    S = ParamSpec
    return [
        # --- inputs
        S("image_transport", "raw", "raw: subscribe to image; compressed: to image/compressed", choices=("raw", "compressed")),
        S("rectified_input", False, "the image is already rectified (image_rect): use camera_info P, no distortion"),
        S("input_settle_s", 0.05, "wait this long after an image arrives, then take the newest one, so that its "
          "prior / odometry arrive too (s)", (0.0, 10.0), when="runtime"),
        S("frame_queue_size", 30, "frames kept while the worker is busy, taken oldest first while it keeps pace "
          "with the images (mean time per frame under the mean image period: a slow camera, a relocalization's "
          "backlog at a slowed replay), else only the newest; memory up to this many images (1: only the newest)",
          (1, 1000), when="runtime"),
    ]


def _output_specs() -> list[ParamSpec]:
    """Lifecycle and outputs."""
    S = ParamSpec
    return [
        # --- lifecycle, outputs
        S("autostart", False, "configure and activate by itself at start (for 'ros2 run'; leave false under a "
          "lifecycle manager)", when="start"),
        S("tf_broadcast", True, "broadcast map->odom on TF (when tf2_ros imports); ~/map_to_odom is always published",
          when="runtime"),
        S("transform_tolerance", 1.0, "map->odom is stamped image stamp + this (s), as in AMCL", (0.0, 3600.0),
          when="runtime"),
        S("publish_particles", True, "publish ~/particles (the final candidates)", when="runtime"),
        S("publish_debug_image", False, "publish ~/debug_image: the render at the estimate blended with the image",
          when="runtime"),
        S("diagnostics_period_s", 1.0, "period of /diagnostics (s)", (0.05, 3600.0), when="start"),
    ]


def _initial_pose_specs() -> list[ParamSpec]:
    """Initial pose (nav2_amcl names) and the saved pose."""
    S = ParamSpec
    return [
        # --- initial pose (nav2_amcl names), saved pose
        S("set_initial_pose", False, "relocalize around initial_pose.{x, y, z, yaw} at activation (and after a reset)",
          when="runtime"),
        S("initial_pose.x", 0.0, "initial base x in global_frame_id (m)", (-1e7, 1e7), when="runtime"),
        S("initial_pose.y", 0.0, "initial base y in global_frame_id (m)", (-1e7, 1e7), when="runtime"),
        S("initial_pose.z", 0.0, "initial base z in global_frame_id (m)", (-1e7, 1e7), when="runtime"),
        S("initial_pose.yaw", 0.0, "initial base yaw about up_axis (rad)", (-1e3, 1e3), when="runtime"),
        S("save_pose_rate", 0.5, "save the last good pose at most this often (Hz, atomic write); 0: never",
          (0.0, 1000.0), when="runtime"),
        S("saved_pose_path", "", "file of the saved pose; empty: $ROS_HOME/mcloc_ros/<node name>_pose.yaml "
          "($ROS_HOME defaults to ~/.ros)", when="runtime"),
        S("initialize_at_saved_pose", False, "relocalize around the saved pose at activation (when set_initial_pose "
          "is false)", when="runtime"),
    ]


def _tracker_specs() -> list[ParamSpec]:
    """Tracker, gate, relocalization and the two roles' presets."""
    t = _tracker_default
    presets = tuple(preset_names())
    S = ParamSpec
    return [
        # --- tracker
        S("prior_tolerance_s", t("prior_tolerance_s"), "a prior_pose within this many seconds of an image stamp is "
          "its prior", (0.0, 3600.0), when="runtime"),
        S("tracking_uses_priors", t("tracking_uses_priors"), "while tracking, every prior_pose runs the standalone "
          "preset around it (else only one that disagrees with the track)", when="runtime"),
        S("prior_gate_chi2", t("prior_gate_chi2"), "while tracking, a prior_pose disagrees when the track lies beyond "
          "this squared Mahalanobis distance (6 dof)", (0.0, 1e9), when="runtime"),
        S("auto_relocalize", t("auto_relocalize"), "when lost, relocalize by itself from the odometry-propagated "
          "last pose", when="runtime"),
        S("retry_with_prior", t("retry_with_prior"), "a tracking refinement that fails on a frame with its own "
          "prior_pose: run the standalone preset around that prior for the same frame", when="runtime"),
        S("odom_tolerance_s", t("odom_tolerance_s"), "odometry may end this many seconds before an image stamp "
          "(held constant)", (0.0, 60.0), when="runtime"),
        S("constant_velocity", t("constant_velocity"), "without odometry, move the track on at the velocity of "
          "the last two good poses (else it stays where it was)", when="runtime"),
        S("velocity_max_gap_s", t("velocity_max_gap_s"), "... only when the two poses and the frame are at most "
          "this many seconds apart", (0.0, 60.0), when="runtime"),
        S("odom_noise_ratio", t("odom_noise_ratio"), "a tracking frame's start uncertainty grows by this share of "
          "the odometry's motion (std, m per m and rad per rad; AMCL's alphas), on top of the tracking preset's "
          "width and the last pose's covariance", (0.0, 10.0), when="runtime"),
        S("velocity_noise_ratio", t("velocity_noise_ratio"), "... and by this share of a constant-velocity "
          "prediction's motion", (0.0, 10.0), when="runtime"),
        S("update_min_d", 0.25, "while tracking, refine only after the base moved this far by odometry since the "
          "last refinement (m, nav2_amcl's name and default); in between the propagated pose is published; 0: always",
          (0.0, 1000.0), when="runtime"),
        S("update_min_a", 0.2, "... or turned this much (rad, nav2_amcl's name and default)", (0.0, 10.0),
          when="runtime"),
        S("planar_var_max", t("planar_var_max"), "an initialpose whose z, roll and pitch variances are all <= this "
          "is 2-D (rviz's 2D Pose Estimate): height, roll, pitch from the track or the extrinsic (m^2, rad^2)",
          (0.0, 1.0), when="runtime"),
        S("yaw_search_step_deg", t("yaw_search_step_deg"), "2-D initial poses: yaws are scored every this many "
          "degrees before the refinement (0: no search)", (0.0, 180.0), when="runtime"),
        S("yaw_search_sigmas", t("yaw_search_sigmas"), "... over +- this many yaw std of the initial pose",
          (0.0, 100.0), when="runtime"),
        S("planar_yaw_std_deg", t("planar_yaw_std_deg"), "yaw std of a 2-D initial pose without one (deg)",
          (0.1, 180.0), when="runtime"),
        S("reset_on_time_jump", t("reset_on_time_jump"), "a stamp that jumps back (bag loop, simulation reset) "
          "resets the tracker instead of skipping every later frame", when="runtime"),
        S("time_jump_tolerance_s", t("time_jump_tolerance_s"), "a stamp this much older than the newest of its "
          "topic is a jump back (s); smaller steps back are skipped as out of order", (0.0, 1e6), when="runtime"),
        S("seed", t("seed"), "base seed; each frame's seed derives from it and the image stamp", (0, 2 ** 31 - 1),
          when="runtime"),
        S("cov_floor_trans_m", t("cov_floor_trans_m"), "floor on the published position std (m)", (0.0, 100.0),
          when="runtime"),
        S("cov_floor_rot_deg", t("cov_floor_rot_deg"), "floor on the published rotation std (deg)", (0.0, 180.0),
          when="runtime"),
        S("gate_window", t("gate_window"), "number of recent scores the tracking gate compares with", (1, 1000),
          when="runtime"),
        S("gate_min_history", t("gate_min_history"), "the gate applies once this many scores are known", (1, 1000),
          when="runtime"),
        S("gate_k", t("gate_k"), "reject a tracking score above median + k * max(1.4826 MAD, gate_rel_floor * "
          "median, gate_abs_floor)", (0.0, 1000.0), when="runtime"),
        S("gate_rel_floor", t("gate_rel_floor"), "relative floor on the gate's spread", (0.0, 10.0), when="runtime"),
        S("gate_abs_floor", t("gate_abs_floor"), "absolute floor on the gate's spread (score units: the score's "
          "own noise where the camera sees the map itself)", (0.0, 1e6), when="runtime"),
        S("max_failed_frames", t("max_failed_frames"), "while tracking, a frame that fails (not converged, gated) "
          "is not published and the track carries on by odometry; lost after more than this many in a row "
          "(0: at the first)", (0, 1000000), when="runtime"),
        S("lost_after_s", t("lost_after_s"), "... or when a failed frame is more than this many seconds after the "
          "last published pose", (0.0, 1e6), when="runtime"),
        S("lost_trans_std_m", t("lost_trans_std_m"), "prior position std when relocalizing from the propagated last "
          "pose (m)", (0.001, 1000.0), when="runtime"),
        S("lost_rot_deg", t("lost_rot_deg"), "prior rotation std when relocalizing from the propagated last pose "
          "(deg)", (0.01, 180.0), when="runtime"),
        S("tracking_preset", t("tracking_preset"), "refiner preset for tracking frames (its keys are the "
          "tracking.* parameters); with align (Gauss-Newton, odometry-sized starts) a frame predicted without "
          "odometry runs the tracking preset's beams (their keys are the tracking_beams.* parameters)",
          choices=presets),
        S("standalone_preset", t("standalone_preset"), "refiner preset for priors, initialpose and relocalization "
          "(its keys are the standalone.* parameters)", choices=presets),
    ]


def role_specs(tracking_preset: str = DEFAULT_TRACKING_PRESET,
               standalone_preset: str = "standalone") -> list[ParamSpec]:
    """One parameter per refiner flat key and role (``tracking.stages.0.steps``, ...), defaults
    from the presets; ConfError names an unknown preset."""
    out = []
    for role, name in role_presets(tracking_preset, standalone_preset).items():
        what = (f"the {role} preset ({name})" if role != "tracking_beams" else
                f"the {name} preset (frames without odometry while tracking_preset is align)")
        for key, value in get_preset(name).to_flat().items():
            out.append(ParamSpec(f"{role}.{key}", value, f"refiner setting {key} of {what}", when="runtime"))
    return out


def parameter_specs(tracking_preset: str = DEFAULT_TRACKING_PRESET,
                    standalone_preset: str = "standalone") -> list[ParamSpec]:
    """Every parameter of the node: the base ones plus the refiner keys of every role."""
    return base_specs() + role_specs(tracking_preset, standalone_preset)


def is_role_key(name: str) -> bool:
    return name.partition(".")[0] in ROLES and "." in name


def _kind_of(value: Any) -> str:
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "float"
    if isinstance(value, str):
        return "string"
    if isinstance(value, (list, tuple, np.ndarray)) or hasattr(value, "tolist"):
        return "list"
    return type(value).__name__


def coerce(spec: ParamSpec, value: Any) -> Any:
    """``value`` as the spec's type (int -> float, integer lists -> float lists, an integral
    float -> int); ParamError naming the parameter and the value otherwise (wrong type, out
    of range, not one of the choices, not finite)."""
    name, kind = spec.name, spec.kind

    def bad(why: str) -> ParamError:
        return ParamError(f"parameter '{name}': {value!r} ({_kind_of(value)}) {why}")

    if kind == "bool":
        if not isinstance(value, bool):
            raise bad("is not a boolean (true / false)")
        return value
    if kind == "str":
        if not isinstance(value, str):
            raise bad("is not a string")
        if spec.choices and value not in spec.choices:
            raise bad(f"is not one of {', '.join(spec.choices)}")
        return value
    if kind == "float_list":
        if isinstance(value, (str, bytes, bool)) or not hasattr(value, "__iter__"):
            raise bad("is not a list of numbers")
        items = list(value.tolist() if hasattr(value, "tolist") else value)
        if not items or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in items):
            raise bad("is not a list of numbers")
        out = [float(v) for v in items]
        if not all(math.isfinite(v) for v in out):
            raise bad("has a value that is not finite")
        return out
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise bad(f"is not a number ({kind} expected)")
    if kind == "int":
        if isinstance(value, float):
            if not (math.isfinite(value) and value == int(value)):
                raise bad("is not an integer")
            value = int(value)
    else:
        value = float(value)
        if not math.isfinite(value):
            raise bad("is not finite")
    if spec.range is not None and not (spec.range[0] <= value <= spec.range[1]):
        raise bad(f"is outside [{spec.range[0]:g}, {spec.range[1]:g}]")
    return value


def descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """Dynamic typing (types are checked by :func:`coerce`), the constraints as text."""
    return ParameterDescriptor(description=spec.description, additional_constraints=spec.constraints(),
                               dynamic_typing=True)


def parse_extrinsic(values: Iterable[float]) -> np.ndarray:
    """[x, y, z, qx, qy, qz, qw] or [x, y, z, roll, pitch, yaw] (m, rad) -> (4, 4) base_from_cam."""
    v = np.asarray(list(values), dtype=float)
    if not np.all(np.isfinite(v)):
        raise ParamError(f"parameter 'base_from_cam': {v.tolist()} is not finite")
    if v.size == 7:
        n = float(np.linalg.norm(v[3:]))
        if abs(n - 1.0) > 1e-3:
            raise ParamError(f"parameter 'base_from_cam': quaternion {v[3:].tolist()} has norm {n:.6f}, not 1")
        return pose_from_pq(v[:3], v[3:] / n)
    if v.size == 6:
        r, p, y = v[3:]
        cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
        Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
        Ry = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
        Rx = np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])
        return make_pose(Rz @ Ry @ Rx, v[:3])  # REP-103 fixed-axis roll, pitch, yaw
    raise ParamError(f"parameter 'base_from_cam': {v.tolist()} needs 7 values (x y z qx qy qz qw) or 6 "
                     f"(x y z roll pitch yaw), got {v.size}")


def validate(values: Mapping[str, Any], specs: Iterable[ParamSpec]) -> tuple[dict[str, Any], list[str]]:
    """Coerce every value by its spec: (typed values, error messages). Also checks the
    extrinsic and the refiner keys (through the presets' own validation)."""
    out: dict[str, Any] = {}
    errors: list[str] = []
    for s in specs:
        if s.name not in values:
            continue
        try:
            out[s.name] = coerce(s, values[s.name])
        except ParamError as err:
            errors.append(str(err))
    if "base_from_cam" in out:
        try:
            parse_extrinsic(out["base_from_cam"])
        except ParamError as err:
            errors.append(str(err))
    tp, sp = out.get("tracking_preset", DEFAULT_TRACKING_PRESET), out.get("standalone_preset", "standalone")
    roles = {k: v for k, v in out.items() if is_role_key(k)}
    if roles and not any("_preset'" in e for e in errors):
        try:
            build_refiner_confs(tp, sp, roles)
        except ConfError as err:
            errors.append(f"refiner parameters: {err}")
    return out, errors


def tracker_conf(values: Mapping[str, Any], base_from_cam: np.ndarray) -> TrackerConf:
    """TrackerConf from validated values (its fields are parameters of the same name)."""
    names = {f.name for f in dataclasses.fields(TrackerConf)} - {"base_from_cam"}
    kw = {k: values[k] for k in names if k in values}
    return TrackerConf(**kw, base_from_cam=tuple(np.asarray(base_from_cam, dtype=float).ravel()))


def _yaml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        r = repr(float(v))
        if "e" in r and "." not in r.split("e")[0]:  # YAML 1.1 floats need a dot: 1.0e-06
            m, e = r.split("e")
            r = f"{m}.0e{e}"
        return r
    if isinstance(v, list):
        return "[" + ", ".join(_yaml_value(float(x)) for x in v) + "]"
    return json.dumps(v)


def params_yaml(node_name: str = NODE_NAME) -> str:
    """config/mcloc.yaml content: every parameter with its default and description."""
    lines = [f"# Parameters of {node_name} with their defaults (generated by: python -m mcloc_ros.ros.parameters).",
             "# '/**/' matches the node in any namespace (e.g. the launch file's namespace argument).",
             "# [configure]: read in the configure transition; [start]: read at start; the others can be set at run time.",
             f"/**/{node_name}:", "  ros__parameters:",
             "    use_sim_time: false  # use /clock (e.g. from 'mcloc play --clock')",
             "    start_type_description_service: true  # rclpy's type description service",
             "    # Refiner settings per role (flat keys of presets.RefinerConf). Set them in a params file",
             "    # or with 'ros2 param set': rcl's '-p' parser rejects the numeric segment in 'stages.0'.",
             "    # They are listed commented out, with the defaults of the role's default preset: uncomment",
             "    # one to override it. (Set here, they would also override the keys of another preset named",
             "    # by tracking_preset or standalone_preset: the values are the node's, not the preset's.)"]
    for s in parameter_specs():
        tag = {"configure": " [configure]", "start": " [start]"}.get(s.when, "")
        lead = "# " if is_role_key(s.name) else ""
        lines.append(f"    {lead}{s.name}: {_yaml_value(s.default)}  #{tag} {s.description}")
    return "\n".join(lines) + "\n"


def main() -> int:
    sys.stdout.write(params_yaml())
    return 0


if __name__ == "__main__":
    sys.exit(main())
