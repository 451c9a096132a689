"""The node's start pose: the ``initial_pose.*`` parameters, or the last good pose saved to YAML.

The saved pose is the base frame in the global frame (position, quaternion x y z w, (6, 6)
covariance in m^2 / rad^2), written atomically (temp file + rename) at most ``save_pose_rate``
Hz and at deactivation / shutdown; by default under ``$ROS_HOME/mcloc_ros/``.
"""
from __future__ import annotations

import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import yaml

from ..geometry import make_pose, pose_from_pq, pose_to_pq, rotation_about, unit_up
from ..tracker import Tracker, validate_covariance, validate_pose
from ..uncertainty import floor_covariance

__all__ = ["SAVED_POSE_MIN_STD", "PoseStore", "ros_home"]

SAVED_POSE_MIN_STD = (0.2, 3.0)   # m, deg: floor on the saved pose's covariance when it is used at start


def ros_home() -> Path:
    return Path(os.environ.get("ROS_HOME") or Path.home() / ".ros")


class PoseStore:
    """The last good base pose of the node named ``node_name()``, its file and the start pose.

    ``last_pose``: (stamp ns, world_from_base (4, 4), covariance (6, 6)) or None; ``note``: what
    happened to the saved pose at start (for diagnostics)."""

    def __init__(self, node_name: Callable[[], str], logger: Any) -> None:
        self._node_name = node_name
        self._logger = logger
        self.last_pose: tuple[int, np.ndarray, np.ndarray] | None = None
        self.note = ""
        self.start_pose_applied = False
        self._last_save = -math.inf
        self._warned = False

    def forget(self) -> None:
        """A new configure: no last pose, the start pose is applied again at activation."""
        self.last_pose = None
        self.start_pose_applied = False

    def path(self, params: Mapping[str, Any]) -> Path:
        """The saved pose's file: ``saved_pose_path``, else one per node under $ROS_HOME."""
        path = params.get("saved_pose_path") or ""
        if path:
            return Path(path).expanduser()
        name = self._node_name().strip("/").replace("/", "_")
        return ros_home() / "mcloc_ros" / f"{name}_pose.yaml"

    def apply_start_pose(self, tracker: Tracker | None, params: Mapping[str, Any],
                         report: Callable[[int, str, str], None]) -> None:
        """At the first activation after configure: set_initial_pose, else the saved pose;
        ``report(request id, "queued", text)`` announces the relocalization request."""
        tr = tracker
        if tr is None or self.start_pose_applied:
            return
        self.start_pose_applied = True
        p = params
        if p["set_initial_pose"]:
            u = unit_up(p["up_axis"])
            T = make_pose(rotation_about(u, p["initial_pose.yaw"]),
                          [p["initial_pose.x"], p["initial_pose.y"], p["initial_pose.z"]])
            cov = np.zeros((6, 6))
            cov[0, 0] = cov[1, 1] = 0.5 ** 2      # nav2_amcl's initial covariance
            cov[5, 5] = (math.pi / 12) ** 2
            tr.initial_pose_on_reset = (T, cov, True)
            rid = tr.set_initial_pose(0, T, cov, "initial_pose parameters", planar=True)
            report(rid, "queued", "initial_pose parameters")
            self._logger.info(f"relocalizing around initial_pose ({p['initial_pose.x']:g}, {p['initial_pose.y']:g}, "
                              f"{p['initial_pose.z']:g}, yaw {p['initial_pose.yaw']:g}) on the next frame")
        elif p["initialize_at_saved_pose"]:
            path = self.path(p)
            try:
                T, cov = self.read(path, p["global_frame_id"])
            except (OSError, ValueError, KeyError, TypeError, yaml.YAMLError) as err:
                self.note = f"saved pose not used: {err}"
                self._logger.warning(self.note)
                return
            # The robot may have been moved while the node was off: search at least 0.2 m / 3 deg.
            cov = floor_covariance(cov, SAVED_POSE_MIN_STD[0], math.radians(SAVED_POSE_MIN_STD[1]))
            rid = tr.set_initial_pose(0, T, cov, "saved pose", planar=False)
            self.note = f"relocalizing around the saved pose of '{path}'"
            report(rid, "queued", "saved pose")
            self._logger.info(self.note + " on the next frame")

    @staticmethod
    def read(path: Path, global_frame_id: str) -> tuple[np.ndarray, np.ndarray]:
        """(world_from_base (4, 4), covariance (6, 6)) of a saved pose in ``global_frame_id``;
        raises OSError, ValueError (InputError), KeyError, TypeError or yaml.YAMLError."""
        doc = yaml.safe_load(path.read_text())
        if not isinstance(doc, dict):
            raise ValueError(f"'{path}' is not a saved pose (a YAML mapping)")
        if doc.get("frame_id") != global_frame_id:
            raise ValueError(f"'{path}' is in frame {doc.get('frame_id')!r}, not global_frame_id "
                             f"{global_frame_id!r}")
        pos = np.asarray(doc["position"], dtype=float)
        q = np.asarray(doc["orientation_xyzw"], dtype=float)
        if pos.shape != (3,) or q.shape != (4,) or abs(np.linalg.norm(q) - 1) > 1e-3:
            raise ValueError(f"'{path}': bad position {pos.tolist()} or quaternion {q.tolist()}")
        cov = np.asarray(doc["covariance"], dtype=float).reshape(6, 6)
        T = validate_pose(pose_from_pq(pos, q / np.linalg.norm(q)), f"saved pose '{path}'")
        validate_covariance(cov, f"saved pose covariance '{path}'")
        return T, cov

    def save(self, params: Mapping[str, Any], mesh_path: str, force: bool = False) -> None:
        """Write the last good base pose (atomic: temp file + rename), at most save_pose_rate Hz."""
        rate = float(params.get("save_pose_rate", 0.0))
        last = self.last_pose
        if last is None or rate <= 0.0:
            return
        now = time.monotonic()
        if not force and now - self._last_save < 1.0 / rate:
            return
        self._last_save = now
        stamp, T, cov = last
        pos, q = pose_to_pq(T)
        doc = {"frame_id": params["global_frame_id"], "child_frame_id": params["base_frame_id"],
               "stamp_ns": int(stamp), "position": [float(v) for v in pos],
               "orientation_xyzw": [float(v) for v in q], "covariance": [float(v) for v in cov.ravel()],
               "mesh_path": mesh_path, "node": self._node_name()}
        path = self.path(params)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
            with os.fdopen(fd, "w") as f:
                f.write(f"# last pose of {self._node_name()} (mcloc_ros), base frame in global frame\n")
                yaml.safe_dump(doc, f, sort_keys=False)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except OSError as err:
            if not self._warned:  # once
                self._warned = True
                self._logger.warning(f"cannot save the pose to '{path}': {err}")
