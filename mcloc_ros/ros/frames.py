"""TF for the node: the camera extrinsic from the TF tree and the map->odom broadcast.

Both go through tf2_ros when it imports (a full ROS 2 install). tf2_ros, tf2_py and tf2_msgs
are not among the wheels here, so ``HAVE_TF2`` is False in this venv and :class:`Tf`
then does nothing: the node falls back to its ``base_from_cam`` parameter, and map->odom is
still published as a ``geometry_msgs/TransformStamped`` on ``~/map_to_odom``.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from rclpy.node import Node
from rclpy.time import Time

from .conversions import transform_msg_to_matrix

try:
    import tf2_ros
    from tf2_ros import TransformException
except ImportError:  # not among the wheels here
    tf2_ros = None
    TransformException = Exception
HAVE_TF2 = tf2_ros is not None

__all__ = ["HAVE_TF2", "Tf"]


class Tf:
    """tf2_ros buffer, listener and broadcaster of ``node`` (nothing without tf2_ros)."""

    def __init__(self, node: Node) -> None:
        self.available = HAVE_TF2
        self._buffer = self._listener = self._broadcaster = None
        if self.available:
            self._buffer = tf2_ros.Buffer()
            self._listener = tf2_ros.TransformListener(self._buffer, node, spin_thread=False)
            self._broadcaster = tf2_ros.TransformBroadcaster(node)

    def lookup(self, target_frame: str, source_frame: str) -> tuple[np.ndarray | None, str]:
        """The latest ``target_from_source`` (4, 4) and "", or None and why not."""
        if self._buffer is None:
            return None, "tf2_ros does not import"
        try:
            msg = self._buffer.lookup_transform(target_frame, source_frame, Time())
        except TransformException as err:
            return None, f"no TF {target_frame} -> {source_frame}: {err}"
        try:
            return transform_msg_to_matrix(msg.transform, f"TF {target_frame} -> {source_frame}"), ""
        except ValueError as err:
            return None, str(err)

    def send(self, msg: Any) -> bool:
        """Broadcast a TransformStamped; False without tf2_ros."""
        if self._broadcaster is None:
            return False
        self._broadcaster.sendTransform(msg)
        return True

    def close(self) -> None:
        self._listener = self._broadcaster = self._buffer = None
