"""The node's worker thread: builds the localizer, takes frames from a bounded queue, reloads maps.

Mesh, renderer and network are made in this thread (EGL contexts are bound to the thread that
made them), and every refinement runs in it. Frames that arrive while the worker is busy wait
in a queue of at most ``frame_queue_size``. The worker takes them oldest first while it can
catch up (its mean time per frame, relocalizations left out, is under the mean image period:
a queue drains only then), so that a slow camera or a slowed replay gets a pose for every
frame, the backlog of a relocalization included; otherwise it takes the newest and drops the
rest (a 30 Hz camera against 1 s refinements, where a backlog would only grow stale). The node
owns one :class:`Worker` for its life and starts a thread of it at each configure; the node is
reached only through :class:`WorkerHost`.
"""
from __future__ import annotations

import collections
import threading
import time
from pathlib import Path
from typing import Any, Mapping, Protocol

import numpy as np

from ..features import FeatureError
from ..refiner import Localizer
from ..render import MeshLoadError, RendererError, load_mesh
from ..tracker import FrameOutcome, Tracker
from .conversions import CameraModel
from .memory import malloc_trim, rss_mb

__all__ = ["LoadError", "Worker", "WorkerHost", "close_quietly"]

PACE_WINDOW = 10   # frames over which the mean handling time and the mean image period are taken


class LoadError(RuntimeError):
    """Mesh, renderer or network could not be made (message for the log and diagnostics)."""


class WorkerHost(Protocol):
    """What the worker uses of the node."""

    tracker: Tracker | None
    context: Any

    @property
    def params(self) -> Mapping[str, Any]: ...

    @property
    def active(self) -> bool: ...

    def get_logger(self) -> Any: ...

    def frame_from_msg(self, msg: Any) -> tuple[int, np.ndarray, CameraModel]: ...

    def update_extrinsic(self, image_frame: str) -> np.ndarray: ...

    def publish_outcome(self, o: FrameOutcome, msg: Any, rgb: np.ndarray, cam: CameraModel) -> None: ...

    def report_request(self, rid: int, status: str, text: str, o: FrameOutcome | None = None) -> None: ...

    def settle(self, msg: Any) -> None: ...


def close_quietly(loc: Any, logger: Any) -> None:
    """Close a localizer whose GL context may be broken (a failed render): never raises."""
    try:
        loc.close()
    except Exception as err:  # noqa: BLE001 - the old context is gone either way
        logger.warning(f"closing the old renderer: {type(err).__name__}: {err}")


class Worker:
    """The frame queue and the worker thread of ``host`` (one thread per configure), with the
    counters that /diagnostics reports (kept over configure cycles)."""

    def __init__(self, host: WorkerHost) -> None:
        self._host = host
        self._cond = threading.Condition()
        self._queue: collections.deque[tuple[Any, float]] = collections.deque()   # (message, arrival time)
        self._slot_seen: float | None = None            # when the queue last went from empty to not
        self._arrivals: collections.deque[float] = collections.deque(maxlen=PACE_WINDOW + 1)
        self._handling_s: collections.deque[float] = collections.deque(maxlen=PACE_WINDOW)
        self._reload: str | None = None
        self.stop = threading.Event()                   # the running thread's own stop event
        self.thread: threading.Thread | None = None
        self._loaded = threading.Event()
        self.load_error = ""
        self.map_path = ""
        self.map_error = ""
        self.dropped = 0
        self.errors = 0
        self.last_error = ""
        self.renderer_rebuilds = 0
        self.renderer_renewals = 0
        self.last_latency_s = float("nan")
        self.rss_after_refinement_mb = float("nan")
        self.last_outcome: FrameOutcome | None = None

    # ------------------------------------------------------------------ control (node threads)
    def start(self) -> str:
        """Start a worker thread and wait until it built the localizer; "" or why it could not."""
        # A stop event of its own per worker: a worker that outlived its teardown's join (a
        # refinement past join_timeout_s) still sees its stop set, never cleared by the next
        # configure.
        self.stop = threading.Event()
        self._loaded.clear()
        self.load_error = ""
        self.thread = threading.Thread(target=self._work, args=(self.stop,), name="mcloc-worker", daemon=True)
        self.thread.start()
        self._loaded.wait()
        return self.load_error

    def cancel(self) -> None:
        """Set the running thread's stop event and wake it; returns without waiting."""
        self.stop.set()
        self.wake()

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def join(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the thread (not from itself) and forget it; True if it
        is still running (in a refinement)."""
        w = self.thread
        running = False
        if w is not None and w.is_alive() and w is not threading.current_thread():
            w.join(timeout=timeout_s)
            running = w.is_alive()
        self.thread = None
        return running

    def died(self) -> bool:
        """The thread ended without being asked to."""
        t = self.thread
        return t is not None and not t.is_alive() and not self.stop.is_set()

    def offer(self, msg: Any) -> None:
        """Queue an image. Past ``frame_queue_size`` (1 while the worker cannot catch up) the
        oldest waiting frame is dropped (counted)."""
        with self._cond:
            now = time.monotonic()
            self._arrivals.append(now)
            if not self._queue:
                self._slot_seen = now
            self._queue.append((msg, now))
            keep = self._queue_size() if self.catching_up() is not False else 1
            while len(self._queue) > keep:
                self._drop(self._queue.popleft())
            self._cond.notify_all()

    def clear_queue(self) -> None:
        with self._cond:
            self._queue.clear()

    @property
    def queued(self) -> int:
        """Frames waiting now."""
        return len(self._queue)

    def catching_up(self) -> bool | None:
        """Whether the worker keeps pace with the images: its mean time per frame (the last
        PACE_WINDOW handled, standalone refinements left out) under the mean interval between
        the last images (a queue drains only then); None until both are measured."""
        with self._cond:   # re-entrant: also called under it (offer, take)
            if len(self._handling_s) == 0 or len(self._arrivals) < 3:
                return None
            a = self._arrivals
            period = (a[-1] - a[0]) / (len(a) - 1)
            return sum(self._handling_s) / len(self._handling_s) < period

    def _queue_size(self) -> int:
        return max(1, int(self._host.params.get("frame_queue_size", 1)))

    def _drop(self, entry: tuple[Any, float]) -> None:
        self.dropped += 1
        self._host.settle(entry[0])

    def request_reload(self, path: str) -> None:
        """Load the mesh at ``path`` in the worker; the current map stays until it is ready."""
        with self._cond:
            self._reload = path
            self._cond.notify_all()

    # ------------------------------------------------------------------ the thread
    def _work(self, stop: threading.Event) -> None:
        """The worker: builds the localizer, then handles frames and map reloads until
        ``stop`` (its own event, set by teardown) is set. It keeps to the tracker configure
        made for it: a later configure makes a new one for the next worker."""
        host = self._host
        loc = None
        tr = host.tracker
        try:
            loc = self._build_localizer(host.params["mesh_path"], stop)
            if tr is not None:
                tr.localizer = loc
        except LoadError as err:
            self.load_error = str(err)
        except Exception as err:  # noqa: BLE001 - configure must hear about anything
            self.load_error = f"localizer unavailable: {type(err).__name__}: {err}"
        finally:
            self._loaded.set()
        if loc is None:
            return
        try:
            while not stop.is_set():
                with self._cond:
                    while not stop.is_set() and self._reload is None and not (self._queue and host.active):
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
                close_quietly(cur, host.get_logger())
            close_quietly(loc, host.get_logger())

    def _take_and_handle(self, stop: threading.Event) -> bool:
        """Wait input_settle_s after the queue filled, then take a frame (the oldest while
        catching up, else the newest) and handle it."""
        host = self._host
        settle = float(host.params.get("input_settle_s", 0.0))
        with self._cond:
            seen = self._slot_seen or time.monotonic()
            while not stop.is_set() and time.monotonic() < seen + settle:
                self._cond.wait(seen + settle - time.monotonic())
            if stop.is_set() or not self._queue or not host.active:
                return False
            if self.catching_up() is False:
                msg, arrived = self._queue.pop()
                while self._queue:
                    self._drop(self._queue.popleft())
            else:
                msg, arrived = self._queue.popleft()
            self._slot_seen = self._queue[0][1] if self._queue else None
        t0 = time.monotonic()
        standalone = False
        try:
            standalone = self._handle(msg, arrived, stop)
        except Exception as err:  # noqa: BLE001 - reported; the node keeps running
            self.errors += 1
            self.last_error = f"{type(err).__name__}: {err}"
            host.get_logger().error(f"frame failed: {self.last_error}")
        finally:
            host.settle(msg)
            if not standalone:   # a relocalization is not the pace of tracking
                with self._cond:
                    self._handling_s.append(time.monotonic() - t0)
        return True

    def _build_localizer(self, mesh_path: str, stop: threading.Event) -> Localizer:
        p = self._host.params
        try:
            scene = load_mesh(Path(mesh_path).expanduser())
            loc = Localizer(scene, backbone=p["backbone"], device=p["device"], checkpoint=p["checkpoint"] or None)
            loc.refiner.cancel = stop  # renderer + extractor, made in this thread; stopping ends a refinement
        except MeshLoadError as err:
            raise LoadError(f"mesh unreadable: {err}") from err
        except (RendererError, FeatureError, ValueError, OSError, RuntimeError) as err:
            raise LoadError(f"localizer unavailable: {type(err).__name__}: {err}") from err
        self.map_path, self.map_error = mesh_path, ""
        self._host.get_logger().info(f"localizer ready: mesh '{mesh_path}', {p['backbone']} on {p['device']}")
        return loc

    def _reload_map(self, loc: Any, path: str, stop: threading.Event) -> Any:
        logger = self._host.get_logger()
        try:
            new = self._build_localizer(path, stop)
        except LoadError as err:
            self.map_error = f"mesh_path '{path}' not loaded ({err}); still using '{self.map_path}'"
            logger.error(self.map_error)
            return loc
        close_quietly(loc, logger)
        tr = self._host.tracker
        if tr is not None:
            tr.localizer = new
            tr.reset(f"new map '{path}'")
        return new

    def _handle(self, msg: Any, arrived: float, stop: threading.Event) -> bool:
        """Refine one frame and report it; True if it ran the standalone preset."""
        host = self._host
        tr = host.tracker
        if tr is None:
            return False
        try:
            stamp, rgb, cam = host.frame_from_msg(msg)
        except ValueError as err:
            reason = str(err)
            if reason.startswith(("unsupported image encoding", "cv_bridge")):
                reason = "image encoding: " + reason
            tr.note_skipped(reason)
            host.get_logger().warning(f"frame skipped: {reason}", throttle_duration_sec=2.0)
            return False
        host.update_extrinsic(msg.header.frame_id)
        o = tr.process_frame(stamp, rgb, cam.camera)
        standalone = o.preset == "standalone"
        if standalone and o.error is None:
            self._renew_software_renderer(tr)
        if o.preset is not None:
            # A refinement frees tens of MB of per-step buffers into the heap arenas; give them
            # back so that RSS between refinements is the node's live memory, not the high-water
            # mark of its worst step (street, issue 9: 601-642 -> 529-545 MB, 5-10 ms a call).
            # That RSS, on /diagnostics, is the figure a leak would raise whatever the workload.
            malloc_trim()
            self.rss_after_refinement_mb = rss_mb()
        if stop.is_set() or not host.context.ok():
            return standalone  # stopped (cleanup, shutdown, Ctrl-C) while this frame was refined: nothing to publish
        self.last_outcome = o
        if o.error is not None:
            self.last_error = f"{type(o.error).__name__}: {o.error}"
            self._maybe_rebuild(o.error, stop)
        self._report(o, stamp, msg, rgb, cam, arrived)
        return standalone

    def _report(self, o: FrameOutcome, stamp: int, msg: Any, rgb: np.ndarray, cam: CameraModel,
                arrived: float) -> None:
        """Publish a frame's pose (if any), log its outcome, answer its requests."""
        host = self._host
        if o.has_pose:
            if o.published:
                host.get_logger().info(f"frame {stamp * 1e-9:.3f}: {o.preset} from {o.prior_source}, score "
                                       f"{o.result.score:.4f}, {o.seconds:.2f} s")
            host.publish_outcome(o, msg, rgb, cam)
            self.last_latency_s = time.monotonic() - arrived
        elif o.status == "failed":
            host.get_logger().warning(f"frame {stamp * 1e-9:.3f} not published: {o.reason}")
        else:
            host.get_logger().info(f"frame {stamp * 1e-9:.3f} skipped: {o.reason}", throttle_duration_sec=2.0)
        for rid in o.request_ids:
            host.report_request(rid, o.status, o.reason or f"{o.preset} from {o.prior_source}", o)

    def _renew_software_renderer(self, tr: Any) -> None:
        """After a standalone refinement, on a software GL driver (llvmpipe), a new renderer: the
        driver keeps the memory of a relocalization's large draws until its context closes
        (street soak, RSS after a refinement over 10 minutes: 1047 -> 1216 MB without, 832 -> 849 MB
        with it). Costs about 1.3 s a relocalization (of 30-55 s) on the fused street."""
        loc = tr.localizer
        if loc is None or "llvmpipe" not in str(self._gl_renderer(loc)).lower():
            return
        try:
            loc.renew_renderer()
        except (RendererError, MeshLoadError, ValueError, OSError, RuntimeError) as err:
            # the old renderer is still there (the new one is made first): carry on with it
            self._host.get_logger().warning(f"renderer not renewed: {type(err).__name__}: {err}")
            return
        self.renderer_renewals += 1

    @staticmethod
    def _gl_renderer(loc: Any) -> str:
        try:
            return loc.refiner.renderer.info().get("gl_renderer", "")
        except Exception:  # noqa: BLE001 - a renderer that cannot say is not renewed
            return ""

    def _maybe_rebuild(self, err: BaseException, stop: threading.Event) -> None:
        """A render that failed leaves pyrender's context unusable: make a new renderer."""
        tr = self._host.tracker
        if not isinstance(err, RendererError) or tr is None or tr.localizer is None:
            return
        logger = self._host.get_logger()
        old = tr.localizer
        try:
            new = self._build_localizer(self.map_path, stop)
        except LoadError as e:
            self.map_error = f"renderer rebuild failed: {e}"
            logger.error(self.map_error)
            return
        tr.localizer = new
        self.renderer_rebuilds += 1
        close_quietly(old, logger)
        logger.warning(f"renderer rebuilt after: {type(err).__name__}: {err}")
