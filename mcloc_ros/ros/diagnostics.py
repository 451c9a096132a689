"""The node's /diagnostics: input rates and one DiagnosticStatus of the node's state.

:func:`diagnostics_status` is a function of what it is given (a :class:`NodeView` read from
the node at one moment, the tracker, the worker), so that every key and value is made in one
place.
"""
from __future__ import annotations

import collections
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

from ..tracker import Tracker, TrackerState
from . import conversions as cv
from .worker import Worker

__all__ = ["INPUTS", "ImageArrival", "NodeView", "Rate", "diagnostics_status", "image_arrival", "publish_diagnostics"]

INPUTS = ("image", "camera_info", "prior_pose", "odom")   # the input topics whose rates are reported
ARRIVAL_WARN_SHARE = 0.5   # images / camera_info over the window below which /diagnostics warns
ARRIVAL_MIN_INFOS = 5      # camera_info messages in the window needed to judge the arrival


class Rate:
    """Message rate over a sliding window of wall-clock arrival times."""

    def __init__(self, window_s: float = 5.0) -> None:
        self.window_s = window_s
        self._t: collections.deque = collections.deque(maxlen=1000)
        self.count = 0

    def tick(self) -> None:
        self._t.append(time.monotonic())
        self.count += 1

    def recent(self) -> int:
        """Messages received in the last ``window_s`` seconds."""
        now = time.monotonic()
        while self._t and now - self._t[0] > self.window_s:
            self._t.popleft()
        return len(self._t)

    def hz(self) -> float:
        self.recent()
        if len(self._t) < 2:
            return 0.0
        return (len(self._t) - 1) / max(1e-9, self._t[-1] - self._t[0])


@dataclass(frozen=True)
class NodeView:
    """What /diagnostics reports of the node besides its tracker and worker."""

    name: str                        # fully qualified node name
    lifecycle_state: str
    config_errors: tuple[str, ...]
    configured: bool
    active: bool
    camera_error: str
    params: Mapping[str, Any]
    extrinsic_source: str            # "parameter" or "tf"
    rates: Mapping[str, Rate]        # by INPUTS
    ignored_inactive: int            # images received while inactive
    has_map_to_odom: bool
    saved_pose_note: str


@dataclass(frozen=True)
class ImageArrival:
    """Images against camera_info over the last window: a camera driver publishes one
    camera_info (a few hundred bytes, which always arrives) with every image, so their ratio is
    the share of the camera's images that reached the node."""

    images: int          # images received in the window
    infos: int           # camera_info messages received in the window
    window_s: float

    @property
    def share(self) -> float | None:
        """images / camera_info, None without enough camera_info to judge."""
        return None if self.infos < ARRIVAL_MIN_INFOS else self.images / self.infos

    @property
    def low(self) -> bool:
        return self.share is not None and self.share < ARRIVAL_WARN_SHARE

    def text(self) -> str:
        if self.share is None:
            return f"not judged: {self.infos} camera_info in the last {self.window_s:g} s"
        return (f"{100 * self.share:.0f} % ({self.images / self.window_s:.1f} images/s, "
                f"{self.infos / self.window_s:.1f} camera_info/s, last {self.window_s:g} s)")

    def warning(self) -> str:
        return (f"images arrive at {self.images / self.window_s:.1f} Hz, camera_info at "
                f"{self.infos / self.window_s:.1f} Hz: images are lost on the way (large raw images need the "
                f"FastDDS profile config/fastdds.xml in FASTDDS_DEFAULT_PROFILES_FILE of both ends, or "
                f"image_transport: compressed), or the image topic / image_transport is not the camera's")


def image_arrival(rates: Mapping[str, Rate]) -> ImageArrival:
    """The share of the camera's images received (see :class:`ImageArrival`)."""
    img, info = rates["image"], rates["camera_info"]
    return ImageArrival(img.recent(), info.recent(), info.window_s)


def _level_message(v: NodeView, tr: Tracker | None, w: Worker) -> tuple[Any, str]:
    """The status's level and message: the first that applies of config errors, a dead
    worker, the last frame's failure, a map error, images arriving at under half the camera_info
    rate, inactive, lost, a bad camera_info."""
    o = w.last_outcome
    if v.config_errors:
        return DiagnosticStatus.ERROR, "; ".join(v.config_errors)
    if v.configured and w.died():
        return DiagnosticStatus.ERROR, f"worker stopped: {w.last_error}"
    if o is not None and (o.error is not None or o.status == "failed") and v.active:
        level = DiagnosticStatus.ERROR if o.error is not None else DiagnosticStatus.WARN
        return level, f"{o.state.value}: {o.reason}"
    if w.map_error:
        return DiagnosticStatus.ERROR, w.map_error
    if (arrival := image_arrival(v.rates)).low:
        return DiagnosticStatus.WARN, arrival.warning()
    if not v.active:
        return DiagnosticStatus.OK, f"{v.lifecycle_state}: not processing frames"
    if tr is not None and tr.state == TrackerState.LOST:
        return DiagnosticStatus.WARN, f"lost: {tr.stats.last_reason}"
    if v.camera_error:
        return DiagnosticStatus.WARN, f"camera_info rejected: {v.camera_error}"
    return DiagnosticStatus.OK, tr.state.value if tr is not None else v.lifecycle_state


def _node_values(v: NodeView, tr: Tracker | None, w: Worker) -> list[tuple[str, Any]]:
    p = v.params
    values: list[tuple[str, Any]] = [
        ("lifecycle state", v.lifecycle_state),
        ("state", tr.state.value if tr is not None else "unconfigured"),
        ("localizer", "ready" if tr is not None and tr.localizer is not None else
         (w.load_error or ("; ".join(v.config_errors)) or "not loaded")),
        ("mesh_path", w.map_path or p.get("mesh_path", "")),
        ("pose frame", f"{p.get('base_frame_id', '')} in {p.get('global_frame_id', '')}"),
        ("camera extrinsic", v.extrinsic_source),
        ("image rate (Hz)", v.rates["image"].hz()),
        ("camera_info rate (Hz)", v.rates["camera_info"].hz()),
        ("prior_pose rate (Hz)", v.rates["prior_pose"].hz()),
        ("odom rate (Hz)", v.rates["odom"].hz()),
        ("frames received", v.rates["image"].count),
        ("camera_info received", v.rates["camera_info"].count),
        ("image arrival", image_arrival(v.rates).text()),
        ("frames ignored while inactive", v.ignored_inactive),
        ("frames dropped", w.dropped),
        ("frames queued", w.queued),
        ("keeping pace with the images", {None: "not measured yet", True: "yes: oldest frame first",
                                          False: "no: newest frame only"}[w.catching_up()]),
        ("latency (s)", w.last_latency_s),  # image arrival -> pose published, wall clock
        ("RSS after the last refinement (MB)", w.rss_after_refinement_mb),  # heap trimmed: live memory
        ("worker errors", w.errors),
        ("last error", w.last_error),
        ("renderer rebuilds", w.renderer_rebuilds),
        ("renderer renewals", w.renderer_renewals),  # after standalone refinements on llvmpipe (memory)
        ("map_to_odom", "yes" if v.has_map_to_odom else "no (no pose with odometry yet)"),
        ("relocalize requests pending", len(tr.pending_requests) if tr is not None else 0),
    ]
    if v.saved_pose_note:
        values.append(("saved pose", v.saved_pose_note))
    return values


def _tracker_values(tr: Tracker) -> list[tuple[str, Any]]:
    st = tr.stats
    values: list[tuple[str, Any]] = [
        ("frames processed", st.processed),
        ("frames published", st.published),
        ("frames propagated", st.propagated),
        ("frames carried", st.carried),
        ("failed in a row", st.failed_in_row),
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
    return values


def diagnostics_status(view: NodeView, tracker: Tracker | None, worker: Worker) -> DiagnosticStatus:
    """The node's DiagnosticStatus ("<node>: localization"; hardware id: the mesh)."""
    level, message = _level_message(view, tracker, worker)
    values = _node_values(view, tracker, worker)
    if tracker is not None:
        values += _tracker_values(tracker)
    return cv.diagnostic_status(f"{view.name}: localization", level, message,
                                hardware_id=worker.map_path or str(view.params.get("mesh_path", "")), values=values)


def publish_diagnostics(pub: Any, clock: Any, status: Callable[[], DiagnosticStatus], logger: Any) -> None:
    """Publish ``status()`` as a DiagnosticArray stamped ``clock.now()``; never raises."""
    try:
        arr = DiagnosticArray()
        arr.header.stamp = clock.now().to_msg()
        arr.status.append(status())
        pub.publish(arr)
    except Exception as err:  # noqa: BLE001 - diagnostics never take the node down
        logger.error(f"diagnostics failed: {type(err).__name__}: {err}", throttle_duration_sec=10.0)
