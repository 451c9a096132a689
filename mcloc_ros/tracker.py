"""Frame-by-frame localization logic shared by the ROS node and ``mcloc refine-bag``.

No rclpy here: inputs are arrays and integer-nanosecond stamps, so offline runs on a bag
reproduce what the node does online.

Frames:
    * ``world_from_cam``: (4, 4) camera optical frame (OpenCV axes) in the global frame.
    * ``odom_from_base``: (4, 4) odometry pose of the robot base.
    * ``base_from_cam``: (4, 4) camera extrinsic (identity by default).
    * Covariances: (6, 6), (x, y, z, rot_x, rot_y, rot_z), m^2 / rad^2, rotations about the
      fixed world axes (the ROS convention, see :func:`mcloc_ros.geometry.pose_residuals`).

Which prior a frame gets, in order:
    1. a pending relocalization request (``initialpose``, ``~/relocalize``, a saved or
       configured initial pose) -> standalone; a request with a pose stamped earlier is first
       moved by the odometry between its stamp and the frame's (as AMCL does), and a 2-D pose
       (z, roll and pitch variances <= ``planar_var_max``, e.g. rviz's "2D Pose Estimate")
       keeps height, roll and pitch from the track (or a level base when there is none) and
       its heading is searched over a wide fan of yaws before the refinement;
    2. a ``prior_pose`` within ``prior_tolerance_s`` of the image stamp -> standalone, with
       the prior's covariance passed on to the refiner; while tracking only when the tracked
       pose lies outside the prior's ``prior_gate_chi2`` ellipsoid (or always with
       ``tracking_uses_priors``);
    3. tracking: the last good pose moved by the odometry motion between the two image
       stamps (without odometry, at the velocity of the last two good poses when
       ``constant_velocity`` and they are at most ``velocity_max_gap_s`` apart, else where it
       was) -> tracking preset; when that fails and the frame has a prior_pose,
       ``retry_with_prior`` runs the standalone preset around it for the same frame; lost
       with ``auto_relocalize``: the same propagated pose
       with a widened covariance -> standalone; while tracking, a frame for which odometry
       says the base moved less than ``update_min_d`` (m) and ``update_min_a`` (rad) since the
       last refinement is not refined: the propagated pose is returned ("propagated");
    4. otherwise the frame is skipped ("no prior").

A frame that fails while tracking (not converged, gated, an error; not a relocalization
request's) is not published, and the track carries on by odometry through up to
``max_failed_frames`` failures in a row and ``lost_after_s`` since the last published pose;
beyond either, the state is lost.

A stamp older than the newest of its stream by more than ``time_jump_tolerance_s`` (a bag
loop, a simulation reset) resets the tracker: buffers, track and gate are cleared and the
state goes back to waiting (``reset_on_time_jump``).
"""
from __future__ import annotations

import bisect
import collections
import enum
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Protocol

import numpy as np

from . import geometry
from .geometry import (Camera, camera_motion, complete_planar_pose, interpolate_pose, invert_pose, make_pose,
                       rotation_about, rotation_angle, unit_up)
from .refiner import RefineCancelled
from .uncertainty import base_to_cam, cam_to_base, floor_covariance, is_planar, planar_covariance, position_heading_std

__all__ = [
    "TrackerState",
    "TrackerConf",
    "FrameOutcome",
    "TrackerStats",
    "InputError",
    "Tracker",
    "LocalizerLike",
    "frame_seed",
    "validate_pose",
    "validate_covariance",
    "ROLES",
    "DEFAULT_TRACKING_PRESET",
    "TRACKING_BEAMS_PRESET",
    "role_presets",
    "build_refiner_confs",
]

# The refiner's roles: "tracking" (frames while tracking), "standalone" (priors, initial poses,
# relocalization) and "tracking_beams" (a tracking frame predicted without odometry while the
# tracking role solves with Gauss-Newton, whose basin is an odometry start's: it searches with
# the beams of the ``tracking`` preset instead; that preset is fixed, its keys can be set).
ROLES = ("tracking", "standalone", "tracking_beams")
DEFAULT_TRACKING_PRESET = "align"   # the tracking role's preset (TrackerConf, the node, refine-bag)
TRACKING_BEAMS_PRESET = "tracking"  # the tracking_beams role's preset

_NS = 1_000_000_000


class TrackerState(str, enum.Enum):
    """Localization state reported in diagnostics."""

    WAITING = "waiting for input"
    RELOCALIZING = "relocalizing"
    TRACKING = "tracking"
    LOST = "lost"


class InputError(ValueError):
    """An input (prior, odometry, image stamp) was rejected; the message names the value."""


class LocalizerLike(Protocol):
    """What the tracker needs from :class:`mcloc_ros.refiner.Localizer`: ``refine``; and, for the
    yaw search of 2-D poses only, a ``scorer`` attribute (:class:`mcloc_ros.scorer.Scorer`,
    ``score_level``): a localizer without one gets no yaw search."""

    def refine(self, image: np.ndarray, camera: Camera, world_from_cam_init: np.ndarray, preset_or_conf: Any,
               seed: int = 0, prior_cov: np.ndarray | None = None, up: str = "z") -> Any: ...


@dataclass(frozen=True)
class TrackerConf:
    """Tracker parameters (each is also a ROS parameter of the node, same name)."""

    prior_tolerance_s: float = 0.1       # prior_pose accepted within this of the image stamp
    # While tracking, a prior_pose runs the standalone preset only when it disagrees with the
    # track (tracked pose outside the prior's chi2 ellipsoid), or always with this set. Measured
    # on the synthetic street (60 frames, priors 0.5 m / 5 deg std every 2 s): standalone runs
    # from such priors landed 0.3-0.6 m off while tracking held 1-2 cm, so by default a prior
    # that agrees with the track is not used.
    tracking_uses_priors: bool = False
    prior_gate_chi2: float = 16.81       # chi2 (6 dof) 99 %: a prior beyond this disagrees
    auto_relocalize: bool = True         # when lost, relocalize from the propagated last pose
    # A tracking refinement that fails (not converged, gated; not an exception) on a frame with
    # a prior_pose within prior_tolerance_s:
    # run the standalone preset around that prior for the same frame (instead of losing the
    # frame and relocalizing on the next one).
    retry_with_prior: bool = True
    odom_tolerance_s: float = 0.25       # odometry may end this long before an image stamp
    # Without odometry, move the track on at the velocity of the last two good poses (their
    # motion in the camera frame, scaled to the time since the last), when both gaps are at
    # most velocity_max_gap_s and the later pose was tracked (a relocalization may jump); else
    # the last pose stays where it was. Held-out frames of the
    # real scenes (every 10th of TUM fr3/teddy, 3 Hz; every 5th of SUN3D, 6 Hz) move 9-17 cm /
    # 2-13 deg and 6-9 cm / 0.4-2.6 deg from frame to frame; the constant-velocity prediction
    # was off by 1.4-9.0 cm / 1.4-7.8 deg and 1.2-2.4 cm / 0.4-3.0 deg (ground truth).
    constant_velocity: bool = True
    velocity_max_gap_s: float = 1.0
    # A tracking frame's start uncertainty, as AMCL predicts its particles: the tracking
    # preset's default width, plus the last published pose's covariance, plus an error of the
    # predicted motion that grows with it: std odom_noise_ratio (by odometry) or
    # velocity_noise_ratio (at constant velocity) of the motion's length across the ground (m
    # per m; along the up axis of the move's vertical part only) and of its turn (rad per rad,
    # about every axis). A pose that stays where it was (no motion model) gets the default
    # width alone; 0 and 0: the default width and the last covariance alone.
    odom_noise_ratio: float = 0.2
    velocity_noise_ratio: float = 0.5
    seed: int = 0
    up_axis: str = "z"
    cov_floor_trans_m: float = 0.01      # std floor on position (m)
    cov_floor_rot_deg: float = 0.1       # std floor on rotation (deg)
    gate_window: int = 10                # scores kept for the gate
    gate_min_history: int = 3            # gate only once this many scores are known
    # Reject a tracking score > median + k * max(1.4826 MAD, rel * |median|, abs) of the recent
    # ones. Scores change with the view by up to 2x between frames of a normal track (measured
    # on the synthetic street), so the default threshold is never below 2.5x the median; and
    # never below median + 0.03: where the camera sees the map itself every score is about
    # 0.001 and differences of 0.002 are the renderer's noise, not evidence (docs/DECISIONS.md).
    gate_k: float = 3.0
    gate_rel_floor: float = 0.5
    gate_abs_floor: float = 0.01
    # Tolerance of doubt (AMCL keeps its particles through a bad scan): a tracking frame that
    # fails (not converged, gated, an error) is not published and the track carries on by
    # odometry, its start uncertainty growing with the motion since the last published pose,
    # until more than max_failed_frames frames in a row failed or the last published pose is
    # more than lost_after_s older than the frame; then the state is lost. 0 and 0: lost at
    # the first failure. An explicit relocalization request that fails is not carried.
    max_failed_frames: int = 5
    lost_after_s: float = 10.0
    lost_trans_std_m: float = 1.0        # prior std when relocalizing from the propagated last pose
    lost_rot_deg: float = 10.0
    # Frames predicted by odometry: Gauss-Newton (align); without odometry the tracking preset's
    # beams run instead (see process_frame). On the real bags with odometry align tracked as
    # well as the beams in about a tenth of the time (docs/DECISIONS.md).
    tracking_preset: str = DEFAULT_TRACKING_PRESET
    standalone_preset: str = "standalone"
    base_from_cam: tuple[float, ...] = tuple(np.eye(4).ravel())  # (16,) row-major
    # Motion gate (AMCL's update_min_d / update_min_a): while tracking, no refinement until the
    # base moved more than this (m, rad) by odometry since the last one. 0: refine every frame
    # (the default here and in refine-bag; the node's parameters default to AMCL's 0.25 / 0.2).
    update_min_d: float = 0.0
    update_min_a: float = 0.0
    # An initial pose whose z, roll and pitch variances are all <= this is a 2-D pose (m^2, rad^2).
    planar_var_max: float = 1e-4
    # 2-D initial poses: yaws within yaw_search_sigmas * its yaw std (at least one step) are
    # scored every yaw_search_step_deg before the refinement starts from the best (0: off).
    yaw_search_step_deg: float = 10.0
    yaw_search_sigmas: float = 3.0
    planar_yaw_std_deg: float = 15.0     # yaw std of a 2-D pose that gives none (AMCL: pi / 12)
    reset_on_time_jump: bool = True
    time_jump_tolerance_s: float = 1.0   # a stamp this much older than its stream's newest is a jump

    def base_from_cam_matrix(self) -> np.ndarray:
        return np.asarray(self.base_from_cam, dtype=float).reshape(4, 4)


@dataclass(frozen=True)
class FrameOutcome:
    """What happened to one image.

    status: "published" (pose and covariance valid and trusted), "propagated" (not refined:
    the base moved less than the motion gate; the last refined pose moved by odometry, with
    the last covariance), "failed" (refined but not trusted: not converged, gated, invalid,
    error) or "skipped" (not refined). ``reason`` says why for the last three.
    ``world_from_cam`` / ``covariance`` are set when published or propagated (and for
    "failed" when a result exists, for reporting only). ``error``: the exception of a failed
    refinement, if any. ``carried``: a failed frame that did not lose the track (it carries on
    by odometry, see ``TrackerConf.max_failed_frames``).
    """

    stamp_ns: int
    status: str
    reason: str
    state: TrackerState
    preset: str | None = None        # role that ran: "tracking" or "standalone"
    prior_source: str | None = None
    result: Any = None
    world_from_cam: np.ndarray | None = None
    covariance: np.ndarray | None = None
    seconds: float = 0.0
    request_ids: tuple[int, ...] = ()
    error: BaseException | None = None
    carried: bool = False            # failed, and the track carries on by odometry (not lost)

    @property
    def published(self) -> bool:
        """Refined and trusted."""
        return self.status == "published"

    @property
    def has_pose(self) -> bool:
        """A pose to publish: refined and trusted, or propagated by the motion gate."""
        return self.status in ("published", "propagated")


# --------------------------------------------------------------------------- pure helpers
def frame_seed(base_seed: int, stamp_ns: int) -> int:
    """Deterministic 32-bit seed for the frame at ``stamp_ns``."""
    s = int(stamp_ns)
    ss = np.random.SeedSequence([int(base_seed) & 0xFFFFFFFF, s & 0xFFFFFFFF, (s >> 32) & 0xFFFFFFFF])
    return int(ss.generate_state(1)[0])


def validate_pose(T: np.ndarray, what: str = "pose") -> np.ndarray:
    """:func:`mcloc_ros.geometry.validate_pose` raising InputError."""
    return geometry.validate_pose(T, what, error=InputError)


def validate_covariance(cov: np.ndarray, what: str = "covariance") -> np.ndarray:
    """:func:`mcloc_ros.geometry.validate_covariance` raising InputError."""
    return geometry.validate_covariance(cov, what, error=InputError)


def _as_conf(conf: Any) -> Any:
    """The RefinerConf of a preset name or RefinerConf."""
    from .presets import get_preset

    return get_preset(conf) if isinstance(conf, str) else conf


def role_presets(tracking_preset: str = DEFAULT_TRACKING_PRESET,
                 standalone_preset: str = "standalone") -> dict[str, str]:
    """Role -> preset name, for every role of ``ROLES`` (tracking_beams: ``TRACKING_BEAMS_PRESET``)."""
    return {"tracking": tracking_preset, "standalone": standalone_preset, "tracking_beams": TRACKING_BEAMS_PRESET}


def build_refiner_confs(tracking_preset: str = DEFAULT_TRACKING_PRESET, standalone_preset: str = "standalone",
                        overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """{role: RefinerConf} for every role of ``ROLES`` from the preset names (the tracking_beams
    role's is ``TRACKING_BEAMS_PRESET``) and flat keys prefixed by the role
    (``tracking.stages.0.steps``, ``standalone.beams``, ``tracking_beams.beams``). Unknown roles
    or keys raise ``presets.ConfError`` naming them."""
    from .presets import ConfError, get_preset

    per_role: dict[str, dict[str, Any]] = {r: {} for r in ROLES}
    for key, value in (overrides or {}).items():
        role, sep, rest = key.partition(".")
        if not sep or role not in per_role:
            raise ConfError(f"refiner override {key!r}: expected '<role>.<flat key>' with role in {ROLES}")
        per_role[role][rest] = value
    names = role_presets(tracking_preset, standalone_preset)
    return {r: get_preset(names[r]).replace_flat(per_role[r]) for r in ROLES}


# --------------------------------------------------------------------------- the tracker
@dataclass
class _Request:
    rid: int
    world_from_base: np.ndarray | None   # None: around the frame's prior or the propagated last pose
    cov: np.ndarray | None               # of world_from_base, (6, 6)
    source: str
    stamp_ns: int = 0                    # the pose's stamp (0: now), for odometry propagation
    planar: bool = False


@dataclass
class _Plan:
    """How one frame is refined, decided under the lock: the conf and extrinsic of that moment,
    the requests it answers, its prior_pose, the start (world_from_cam, covariance) and role."""

    conf: TrackerConf
    base_from_cam: np.ndarray                       # (4, 4)
    rids: tuple[int, ...]
    prior: tuple[np.ndarray, np.ndarray | None] | None
    init: np.ndarray | None = None
    cov: np.ndarray | None = None
    preset: str | None = None                       # the role: "tracking" or "standalone"
    source: str | None = None
    sweep: tuple[np.ndarray, np.ndarray] | None = None   # a 2-D pose's (world_from_base, cov): yaw search first
    beams_conf: Any = None  # a preset name or conf that replaces the role's conf for this frame


@dataclass
class TrackerStats:
    """Counters for diagnostics."""

    frames_in: int = 0
    processed: int = 0                  # refinements run (a retried frame counts twice)
    published: int = 0
    tracking_retries: int = 0           # failed tracking refinements retried around the frame's prior_pose
    propagated: int = 0                 # frames not refined (motion gate), propagated pose returned
    failed: int = 0
    carried: int = 0                    # failed frames the track carried on through by odometry
    failed_in_row: int = 0              # consecutive failed frames since the last published pose
    skipped: collections.Counter = field(default_factory=collections.Counter)
    failed_reasons: collections.Counter = field(default_factory=collections.Counter)
    rejected_inputs: collections.Counter = field(default_factory=collections.Counter)
    priors_agreeing: int = 0            # priors while tracking that agreed with the track (not used)
    priors_disagreeing: int = 0         # ... that disagreed (standalone run around them)
    time_jumps: int = 0                 # resets after a stamp jumped back
    resets: int = 0                     # all resets (time jumps, new maps)
    last_score: float = float("nan")
    last_seconds: float = float("nan")
    last_reason: str = ""
    position_std_m: float = float("nan")
    heading_std_deg: float = float("nan")


def _reason_key(reason: str) -> str:
    return reason.split(":", 1)[0].strip()


class Tracker:
    """Stateful per-frame localization over a :class:`LocalizerLike`.

    ``refiner_confs`` maps the roles (``ROLES``) to refiner configurations (``RefinerConf``, see
    :func:`build_refiner_confs`); a role missing there is passed to ``localizer.refine`` as the
    preset name of ``conf.tracking_preset`` / ``standalone_preset`` / ``TRACKING_BEAMS_PRESET``.
    Thread-safe: inputs may be added from other threads while ``process_frame`` runs.
    ``initial_pose_on_reset``: (world_from_base, covariance, planar) requested again after a
    reset (the node's configured initial pose), or None.
    """

    def __init__(self, localizer: LocalizerLike | None, conf: TrackerConf = TrackerConf(),
                 refiner_confs: Mapping[str, Any] | None = None,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.localizer = localizer
        self.conf = conf
        self.refiner_confs = dict(refiner_confs or {})
        self._clock = clock
        self._lock = threading.RLock()
        self._priors: list[tuple[int, np.ndarray, np.ndarray | None]] = []   # sorted by stamp
        self._odom: list[tuple[int, np.ndarray]] = []                       # sorted by stamp
        self._requests: list[_Request] = []
        self._next_rid = 1
        self._last_good: tuple[int, np.ndarray, np.ndarray] | None = None   # stamp, pose, cov
        self._prev_good: tuple[int, np.ndarray] | None = None               # the one before: stamp, pose
        self._last_stamp: int | None = None
        self._newest: dict[str, int] = {}                                   # stream -> newest stamp
        self._scores: collections.deque = collections.deque(maxlen=max(1, conf.gate_window))
        self._state = TrackerState.WAITING
        self._disabled_reason = ""
        self._running: str | None = None
        self.initial_pose_on_reset: tuple[np.ndarray, np.ndarray | None, bool] | None = None
        self.on_reset: Callable[[str], None] | None = None   # called (under the lock) with the reason
        self.stats = TrackerStats()

    # ------------------------------------------------------------------ inputs
    @property
    def state(self) -> TrackerState:
        with self._lock:
            if self._requests or (self._running is not None and self._running != "tracking"):
                return TrackerState.RELOCALIZING
            return self._state

    @property
    def last_good(self) -> tuple[int, np.ndarray, np.ndarray] | None:
        """(stamp ns, world_from_cam, covariance) of the last published pose, or None."""
        with self._lock:
            return self._last_good

    @property
    def pending_requests(self) -> tuple[int, ...]:
        """Ids of the relocalization requests that wait for a frame."""
        with self._lock:
            return tuple(r.rid for r in self._requests)

    def set_conf(self, conf: TrackerConf) -> None:
        """Replace the configuration (run-time parameter changes); the gate window keeps its scores."""
        with self._lock:
            if conf.gate_window != self.conf.gate_window:
                self._scores = collections.deque(self._scores, maxlen=max(1, conf.gate_window))
            self.conf = conf

    def disable(self, reason: str) -> None:
        """Refuse to localize (e.g. unreadable mesh): every frame is skipped with ``reason``."""
        with self._lock:
            self._disabled_reason = reason

    def note_rejected(self, kind: str, reason: str) -> None:
        """Count an input rejected before it reached the tracker (node-side conversion errors)."""
        with self._lock:
            self.stats.rejected_inputs[kind] += 1
            self.stats.last_reason = f"{kind}: {reason}"

    def note_skipped(self, reason: str) -> None:
        """Count an image skipped before it reached the tracker (no camera_info, bad encoding...)."""
        with self._lock:
            self.stats.frames_in += 1
            self.stats.skipped[_reason_key(reason)] += 1
            self.stats.last_reason = reason

    def reset(self, reason: str, time_jump: bool = False) -> None:
        """Forget the track and all buffered inputs (a clock that jumped back, a new map);
        state -> waiting. Pending relocalization requests stay (their stamps are dropped);
        the configured ``initial_pose_on_reset`` is requested again."""
        with self._lock:
            self._reset_locked(reason, time_jump)

    def _reset_locked(self, reason: str, time_jump: bool = True) -> None:
        self._priors.clear()
        self._odom.clear()
        self._newest.clear()
        for r in self._requests:
            r.stamp_ns = 0
        self._last_good = None
        self._prev_good = None
        self._last_stamp = None
        self._scores.clear()
        self._state = TrackerState.WAITING
        self.stats.failed_in_row = 0
        self.stats.time_jumps += int(time_jump)
        self.stats.resets += 1
        self.stats.last_reason = f"reset: {reason}"
        if self.initial_pose_on_reset is not None:
            T, cov, planar = self.initial_pose_on_reset
            self._queue(T, cov, "initial pose (after reset)", 0, planar)
        if self.on_reset is not None:
            self.on_reset(reason)

    def _note_stamp(self, stream: str, stamp_ns: int) -> None:
        """Track the newest stamp per input stream; a jump back beyond the tolerance resets."""
        last = self._newest.get(stream)
        tol = int(self.conf.time_jump_tolerance_s * _NS)
        if last is not None and stamp_ns < last - tol and self.conf.reset_on_time_jump:
            self._reset_locked(f"time jumped back by {(last - stamp_ns) / _NS:.3f} s on {stream} "
                               f"({last} ns -> {stamp_ns} ns)")
            last = None
        self._newest[stream] = stamp_ns if last is None else max(last, stamp_ns)

    def _check_cov(self, cov: np.ndarray | None, what: str) -> np.ndarray | None:
        if cov is None:
            return None
        try:
            return validate_covariance(cov, what)
        except InputError:
            # A covariance that is symmetric PSD but singular still tells the scale: floor it.
            cov = np.asarray(cov, dtype=float)
            if cov.shape == (6, 6) and np.all(np.isfinite(cov)) and np.allclose(cov, cov.T) \
                    and np.linalg.eigvalsh(cov).min() >= -1e-12 and np.any(cov):
                return floor_covariance(cov, self.conf.cov_floor_trans_m, math.radians(self.conf.cov_floor_rot_deg))
            raise

    def add_prior(self, stamp_ns: int, world_from_cam: np.ndarray, cov: np.ndarray | None = None) -> None:
        """A prior camera pose (e.g. from retrieval) at ``stamp_ns``; raises InputError when invalid."""
        try:
            T = validate_pose(world_from_cam, "prior_pose")
            cov = self._check_cov(cov, "prior_pose covariance")
        except InputError as err:
            self.note_rejected("prior_pose", str(err))
            raise
        with self._lock:
            self._note_stamp("prior_pose", int(stamp_ns))
            bisect.insort(self._priors, (int(stamp_ns), T.copy(), cov), key=lambda e: e[0])
            if len(self._priors) > 1000:
                del self._priors[: len(self._priors) - 1000]

    def add_odom(self, stamp_ns: int, odom_from_base: np.ndarray) -> None:
        """An odometry pose of the base at ``stamp_ns``; raises InputError when invalid."""
        try:
            T = validate_pose(odom_from_base, "odometry")
        except InputError as err:
            self.note_rejected("odom", str(err))
            raise
        with self._lock:
            self._note_stamp("odom", int(stamp_ns))
            entry = (int(stamp_ns), T.copy())
            if not self._odom or entry[0] >= self._odom[-1][0]:
                self._odom.append(entry)  # the usual case, O(1)
            else:
                bisect.insort(self._odom, entry, key=lambda e: e[0])
            if len(self._odom) > 20000:
                del self._odom[: len(self._odom) - 20000]

    def _queue(self, world_from_base: np.ndarray | None, cov: np.ndarray | None, source: str,
               stamp_ns: int = 0, planar: bool = False) -> int:
        rid = self._next_rid
        self._next_rid += 1
        self._requests.append(_Request(rid, world_from_base, cov, source, int(stamp_ns), planar))
        return rid

    def request_relocalization(self, world_from_cam: np.ndarray | None = None, cov: np.ndarray | None = None,
                               source: str = "relocalize") -> int:
        """Make the next frame run the standalone preset, around ``world_from_cam`` (camera
        pose, 6-DoF) when given, else around the frame's prior or the propagated last pose.
        Returns a request id that appears in the outcome's ``request_ids``."""
        if world_from_cam is None:
            with self._lock:
                return self._queue(None, None, source)
        T, cov = self._checked(world_from_cam, cov, source)
        Tb, cb = cam_to_base(T, cov, self.conf.base_from_cam_matrix())
        with self._lock:
            return self._queue(Tb, cb, source)

    def set_initial_pose(self, stamp_ns: int, world_from_base: np.ndarray, cov: np.ndarray | None = None,
                         source: str = "initialpose", planar: bool | None = None) -> int:
        """Relocalize around a base pose (4, 4) in the global frame, like AMCL's initialpose.

        ``stamp_ns`` > 0: the pose is moved by the odometry between that stamp and the frame's.
        ``planar`` (None: decided by :func:`is_planar` with ``planar_var_max``): a 2-D pose
        whose height, roll and pitch come from the track (or a level base), whose heading is
        searched over a fan of yaws. Returns the request id."""
        T, cov = self._checked(world_from_base, cov, source, singular_ok=True)
        if planar is None:
            planar = is_planar(cov, self.conf.planar_var_max, self.conf.up_axis)
        with self._lock:
            return self._queue(T, cov, source, stamp_ns, bool(planar))

    def _checked(self, T: np.ndarray, cov: np.ndarray | None, source: str,
                 singular_ok: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
        try:
            T = validate_pose(T, source).copy()
            if cov is not None and singular_ok:
                c = np.asarray(cov, dtype=float)
                if c.shape == (6, 6) and np.all(np.isfinite(c)) and np.allclose(c, c.T) \
                        and np.linalg.eigvalsh(c).min() >= -1e-12:
                    return T, c.copy()  # singular (a 2-D pose): completed later
            cov = self._check_cov(cov, f"{source} covariance")
        except InputError as err:
            self.note_rejected(source, str(err))
            raise
        return T, cov

    # ------------------------------------------------------------------ prior selection
    def _nearest_prior(self, stamp_ns: int) -> tuple[np.ndarray, np.ndarray | None] | None:
        if not self._priors:
            return None
        tol = int(self.conf.prior_tolerance_s * _NS)
        stamps = [e[0] for e in self._priors]
        i = bisect.bisect_left(stamps, stamp_ns)
        best = None
        for j in (i - 1, i):
            if 0 <= j < len(stamps) and abs(stamps[j] - stamp_ns) <= tol:
                if best is None or abs(stamps[j] - stamp_ns) < abs(stamps[best] - stamp_ns):
                    best = j
        if best is None:
            return None
        return self._priors[best][1], self._priors[best][2]

    def odom_at(self, stamp_ns: int) -> np.ndarray | None:
        """Odometry pose interpolated at ``stamp_ns`` (held within ``odom_tolerance_s`` of the ends)."""
        with self._lock:
            if not self._odom:
                return None
            tol = int(self.conf.odom_tolerance_s * _NS)
            i = bisect.bisect_left(self._odom, stamp_ns, key=lambda e: e[0])
            if i < len(self._odom) and self._odom[i][0] == stamp_ns:
                return self._odom[i][1].copy()
            if i == 0:
                return self._odom[0][1].copy() if self._odom[0][0] - stamp_ns <= tol else None
            if i == len(self._odom):
                return self._odom[-1][1].copy() if stamp_ns - self._odom[-1][0] <= tol else None
            (t0, T0), (t1, T1) = self._odom[i - 1], self._odom[i]
            return interpolate_pose(T0, T1, (stamp_ns - t0) / (t1 - t0))

    def _propagated_last(self, stamp_ns: int) -> tuple[np.ndarray, str] | None:
        p = self._predicted(stamp_ns)
        return None if p is None else (p[0], p[1])

    def _predicted(self, stamp_ns: int) -> tuple[np.ndarray, str, np.ndarray | None] | None:
        """(the last published pose moved on to ``stamp_ns``, how, the motion cam_last_from_cam_now
        or None where the pose stays where it was), or None before the first pose."""
        if self._last_good is None:
            return None
        t0, T0, _ = self._last_good
        o0, o1 = self.odom_at(t0), self.odom_at(stamp_ns)
        if o0 is None or o1 is None:
            v = self._velocity_motion(stamp_ns)
            if v is not None:
                return T0 @ v, "constant velocity", v
            return T0.copy(), "last_pose", None
        m = camera_motion(o0, o1, self.conf.base_from_cam_matrix())
        return T0 @ m, "odometry", m

    def tracking_start_cov(self, motion: np.ndarray | None, how: str) -> np.ndarray:
        """(6, 6) start uncertainty of a tracking frame (world_from_cam, the refiner's
        convention): the tracking preset's default width, plus the last published pose's
        covariance, plus ``odom_noise_ratio`` (by odometry) or ``velocity_noise_ratio`` (at
        constant velocity) of the predicted ``motion``'s (cam_last_from_cam_now) length and
        turn as std: across the ground the whole length, along the up axis the move's vertical
        part, the turn about every axis; none where the pose stays where it was."""
        from .refiner import search_space

        c = self.conf
        conf = _as_conf(self._conf_for("tracking"))
        scale, _ = search_space(conf, None, geometry.up_vector(c.up_axis))
        cov = np.diag(scale ** 2)
        if self._last_good is not None:
            cov = cov + self._last_good[2]
        ratio = {"odometry": c.odom_noise_ratio, "constant velocity": c.velocity_noise_ratio}.get(how, 0.0)
        if motion is not None and ratio > 0 and self._last_good is not None:
            # Across the ground the error grows with the whole move (a heading error turns it
            # sideways); along the up axis only with the move's own vertical part, so that a
            # robot driving on a floor keeps the preset's narrow vertical search.
            u = geometry.up_vector(c.up_axis)
            d = self._last_good[1][:3, :3] @ motion[:3, 3]  # the move in the world frame
            P_up = np.outer(u, u)
            cov_t = ratio ** 2 * (float(d @ d) * (np.eye(3) - P_up) + float(d @ u) ** 2 * P_up)
            s_r = ratio * rotation_angle(motion[:3, :3])
            cov[:3, :3] += cov_t
            cov[3:, 3:] += s_r ** 2 * np.eye(3)
        return 0.5 * (cov + cov.T)

    def _velocity_motion(self, stamp_ns: int) -> np.ndarray | None:
        """cam_last_from_cam_now at the velocity of the last two good poses, or None (off, no
        two poses, or a gap beyond velocity_max_gap_s)."""
        c = self.conf
        if not c.constant_velocity or self._prev_good is None or self._last_good is None:
            return None
        (tp, Tp), (t0, T0) = self._prev_good, self._last_good[:2]
        gap, ahead, max_ns = t0 - tp, stamp_ns - t0, c.velocity_max_gap_s * _NS
        if not (0 < gap <= max_ns and 0 <= ahead <= max_ns):
            return None
        rel = invert_pose(Tp) @ T0
        f = ahead / gap
        R = geometry.rotvec_to_matrix(f * geometry.matrix_to_rotvec(rel[:3, :3]))
        return make_pose(R, f * rel[:3, 3])

    def _motion_since_refinement(self, stamp_ns: int) -> tuple[float, float] | None:
        """(m, rad) the base moved by odometry since the last refined pose, or None (no odometry)."""
        if self._last_good is None:
            return None
        o0, o1 = self.odom_at(self._last_good[0]), self.odom_at(stamp_ns)
        if o0 is None or o1 is None:
            return None
        rel = invert_pose(o0) @ o1
        return float(np.linalg.norm(rel[:3, 3])), rotation_angle(rel[:3, :3])

    def _prior_distance(self, prior: tuple[np.ndarray, np.ndarray | None], stamp_ns: int) -> float:
        """Squared Mahalanobis distance of the propagated track from a prior (its covariance
        plus the track's); 0 without a prior covariance (nothing to judge it by)."""
        if prior[1] is None or self._last_good is None:
            return 0.0 if prior[1] is None else math.inf
        prop = self._propagated_last(stamp_ns)
        if prop is None:
            return math.inf
        from .geometry import pose_residuals

        r = pose_residuals(prop[0], prior[0])
        C = prior[1] + self._last_good[2]
        return float(r @ np.linalg.solve(C, r))

    def _request_pose(self, req: _Request, stamp_ns: int) -> tuple[np.ndarray, np.ndarray | None, str]:
        """A request's base pose at ``stamp_ns``: moved by odometry from its stamp, completed when 2-D."""
        c = self.conf
        T, cov, notes = req.world_from_base, req.cov, []
        if req.stamp_ns > 0 and req.stamp_ns != stamp_ns:
            o0, o1 = self.odom_at(req.stamp_ns), self.odom_at(stamp_ns)
            if o0 is not None and o1 is not None:
                T = T @ invert_pose(o0) @ o1
                notes.append(f"moved by odometry over {(stamp_ns - req.stamp_ns) / _NS:.3f} s")
        if req.planar:
            B = c.base_from_cam_matrix()
            ref = None if self._last_good is None else self._last_good[1] @ invert_pose(B)
            T = complete_planar_pose(T, ref, c.up_axis, error=InputError)
            u = unit_up(c.up_axis)
            yaw_var = float(u @ cov[3:, 3:] @ u) if cov is not None else 0.0
            if yaw_var <= c.planar_var_max:
                yaw_var = math.radians(c.planar_yaw_std_deg) ** 2
            xy = cov if cov is not None else np.diag([0.25, 0.25, 0.0, 0.0, 0.0, 0.0])
            cov = floor_covariance(planar_covariance(xy, yaw_var, c.up_axis), c.cov_floor_trans_m,
                                   math.radians(c.cov_floor_rot_deg))
            notes.append("2-D: height, roll, pitch from the " + ("track" if ref is not None else "extrinsic (level base)"))
        elif cov is not None:
            cov = self._check_cov(cov, f"{req.source} covariance")
        return T, cov, "; ".join(notes)

    def _yaw_sweep(self, image: np.ndarray, camera: Camera, world_from_base: np.ndarray, cov: np.ndarray,
                   conf: Any) -> tuple[np.ndarray, np.ndarray, str]:
        """Score a fan of yaws about the up axis (through the base origin) at the level and
        resolution of the standalone conf's first stage, in one batch of renders, and return
        the best base pose, its covariance (yaw std one step) and a note. Needs a localizer
        with a ``scorer`` (LocalizerLike); without one the pose is returned as it is."""
        c = self.conf
        u = unit_up(c.up_axis)
        scorer = getattr(self.localizer, "scorer", None)
        if scorer is None or not hasattr(scorer, "score_level"):
            return world_from_base, cov, "no yaw search (the localizer has no renderer to score with)"
        st = _as_conf(conf).stages[0]
        step = math.radians(c.yaw_search_step_deg)
        half = min(math.pi, max(step, c.yaw_search_sigmas * math.sqrt(float(u @ cov[3:, 3:] @ u))))
        n = int(half // step)
        yaws = np.arange(-n, n + 1) * step
        B = c.base_from_cam_matrix()
        bases = np.stack([make_pose(rotation_about(u, d) @ world_from_base[:3, :3], world_from_base[:3, 3]) for d in yaws])
        cam = camera.with_short_side(st.short_side_px)
        scores = scorer.score_level(image, cam, st.level, bases @ B)
        if not np.any(np.isfinite(scores)):
            raise FloatingPointError(f"yaw search: no finite score over {len(yaws)} yaws")
        k = int(np.nanargmin(scores))
        cov = cov.copy()
        P = np.eye(3) - np.outer(u, u)
        cov[3:, 3:] = P @ cov[3:, 3:] @ P + step ** 2 * np.outer(u, u)
        cov[3:, :3] = 0.0
        cov[:3, 3:] = 0.0
        note = f"yaw search: {math.degrees(yaws[k]):+.0f} deg best of {len(yaws)} in +-{math.degrees(n * step):.0f}"
        return bases[k], cov, note

    # ------------------------------------------------------------------ frames
    def _skip(self, stamp_ns: int, reason: str, rids: tuple[int, ...] = ()) -> FrameOutcome:
        self.stats.skipped[_reason_key(reason)] += 1
        self.stats.last_reason = reason
        return FrameOutcome(stamp_ns, "skipped", reason, self.state, request_ids=rids)

    def _lost_cov(self) -> np.ndarray:
        c = self.conf
        return np.diag([c.lost_trans_std_m ** 2] * 3 + [math.radians(c.lost_rot_deg) ** 2] * 3)

    def _conf_for(self, role: str) -> Any:
        return self.refiner_confs.get(role, self._preset_name(role))

    def _preset_name(self, role: str) -> str:
        return role_presets(self.conf.tracking_preset, self.conf.standalone_preset)[role]

    def process_frame(self, stamp_ns: int, image: np.ndarray, camera: Camera) -> FrameOutcome:
        """Localize one (H, W, 3) uint8 RGB image taken at ``stamp_ns`` with ``camera``."""
        stamp_ns = int(stamp_ns)
        with self._lock:
            img = self._admit(stamp_ns, image, camera)
            if isinstance(img, FrameOutcome):
                return img
            plan = self._plan(stamp_ns)
            if isinstance(plan, FrameOutcome):
                return plan
            self._running = plan.preset
        return self._run(stamp_ns, img, camera, plan)

    def _admit(self, stamp_ns: int, image: np.ndarray, camera: Camera) -> np.ndarray | FrameOutcome:
        """Count a frame and check it (under the lock): its image as an array, or the skip."""
        self.stats.frames_in += 1
        if self._disabled_reason:
            return self._skip(stamp_ns, self._disabled_reason)
        self._note_stamp("image", stamp_ns)
        if self._last_stamp is not None and stamp_ns <= self._last_stamp:
            return self._skip(stamp_ns, f"stamp went backwards: {stamp_ns} ns is not after the last frame "
                                        f"{self._last_stamp} ns")
        img = np.asarray(image)
        if img.dtype != np.uint8 or img.shape != (camera.height, camera.width, 3):
            return self._skip(stamp_ns, f"image size mismatch: image {img.shape} {img.dtype}, camera "
                                        f"{camera.width}x{camera.height}")
        self._last_stamp = stamp_ns
        if self.localizer is None:
            return self._skip(stamp_ns, "no localizer")
        return img

    def _plan(self, stamp_ns: int) -> _Plan | FrameOutcome:
        """Which prior the frame gets (under the lock; see the module docstring), or the skip
        (or the propagated pose of the motion gate). Takes the pending requests."""
        requests, self._requests = self._requests, []
        c = self.conf
        prior = self._nearest_prior(stamp_ns)
        plan = _Plan(c, c.base_from_cam_matrix(), tuple(r.rid for r in requests), prior)
        req = requests[-1] if requests else None
        if req is not None and req.world_from_base is not None:
            try:
                Tb, cov_b, note = self._request_pose(req, stamp_ns)
            except InputError as err:
                self.stats.rejected_inputs[req.source] += 1
                return self._skip(stamp_ns, f"{req.source} rejected: {err}", plan.rids)
            plan.preset, plan.source = "standalone", req.source + (f" ({note})" if note else "")
            if req.planar and c.yaw_search_step_deg > 0 and cov_b is not None:
                plan.sweep = (Tb, cov_b)
            plan.init, plan.cov = base_to_cam(Tb, cov_b, plan.base_from_cam)
        elif prior is not None and (req is not None or self._state != TrackerState.TRACKING or c.tracking_uses_priors):
            plan.init, plan.cov, plan.preset, plan.source = prior[0], prior[1], "standalone", "prior_pose"
        elif prior is not None and (d2 := self._prior_distance(prior, stamp_ns)) > c.prior_gate_chi2:
            self.stats.priors_disagreeing += 1
            plan.init, plan.cov, plan.preset, plan.source = (prior[0], prior[1], "standalone",
                                                             f"prior_pose (disagrees: d2 {d2:.1f})")
        else:
            if prior is not None:
                self.stats.priors_agreeing += 1
            propagated = self._plan_from_track(stamp_ns, req is not None, plan)
            if propagated is not None:
                return propagated
        if plan.init is None:
            if self._state == TrackerState.LOST and not c.auto_relocalize:
                return self._skip(stamp_ns, "no prior: lost, waiting for prior_pose or initialpose", plan.rids)
            return self._skip(stamp_ns, "no prior", plan.rids)
        return plan

    def _plan_from_track(self, stamp_ns: int, requested: bool, plan: _Plan) -> FrameOutcome | None:
        """Fill ``plan`` from the last pose moved on to ``stamp_ns`` (a relocalization request
        without a pose, tracking, or the auto relocalization when lost); the propagated outcome
        where the motion gate holds the frame back, else None."""
        c = plan.conf
        prop = self._predicted(stamp_ns)
        if prop is not None and requested:
            plan.init, plan.cov, plan.preset, plan.source = prop[0], None, "standalone", f"relocalize ({prop[1]})"
        elif prop is not None and self._state == TrackerState.TRACKING:
            moved = self._motion_since_refinement(stamp_ns) if prop[1] == "odometry" else None
            if moved is not None and moved[0] <= c.update_min_d and moved[1] <= c.update_min_a \
                    and (c.update_min_d > 0 or c.update_min_a > 0):
                self.stats.propagated += 1
                return FrameOutcome(stamp_ns, "propagated",
                                    f"moved {moved[0]:.3f} m / {moved[1]:.3f} rad since the last refinement "
                                    f"(update_min_d {c.update_min_d:g} m, update_min_a {c.update_min_a:g} rad)",
                                    self.state, None, "odometry", None, prop[0], self._last_good[2].copy(),
                                    0.0, plan.rids)
            plan.init, plan.cov, plan.preset, plan.source = (prop[0], self.tracking_start_cov(prop[2], prop[1]),
                                                             "tracking", prop[1])
            if prop[1] != "odometry" and _as_conf(self._conf_for("tracking")).optimizer == "align":
                # Gauss-Newton's basin is an odometry start's: from a constant-velocity or
                # last-pose prediction (decimetres off) it settled in wrong minima flagged
                # converged on a real bag (docs/DECISIONS.md). Such frames search with beams
                # (the tracking_beams role: the tracking preset and its tracking_beams.* keys).
                plan.beams_conf = self._conf_for("tracking_beams")
                plan.source = f"{prop[1]}; the tracking preset's beams (align needs odometry)"
        elif prop is not None and self._state == TrackerState.LOST and c.auto_relocalize:
            plan.init, plan.cov, plan.preset, plan.source = (prop[0], self._lost_cov(), "standalone",
                                                             f"auto relocalize ({prop[1]})")
        return None

    def _run(self, stamp_ns: int, img: np.ndarray, camera: Camera, plan: _Plan) -> FrameOutcome:
        """Refine a planned frame outside the lock: the yaw search of a 2-D pose first; a
        tracking refinement that fails on a frame with a prior_pose is retried around it."""
        c, prior = plan.conf, plan.prior
        init, cov, preset, source = plan.init, plan.cov, plan.preset, plan.source
        seed = frame_seed(c.seed, stamp_ns)
        t0 = self._clock()
        res, err = None, None
        if plan.sweep is not None:
            try:
                Tb, cov_b, note = self._yaw_sweep(img, camera, plan.sweep[0], plan.sweep[1], self._conf_for("standalone"))
                init, cov = base_to_cam(Tb, cov_b, plan.base_from_cam)
                source = f"{source}; {note}"
            except Exception as e:  # noqa: BLE001 - reported, the caller keeps running
                err = e
        if err is None:
            res, err = self._refine(img, camera, init, preset, seed, cov, plan.beams_conf)
        secs = self._clock() - t0
        # A tracking refinement that fails (not an error) on a frame that has its own prior_pose:
        # the frame is not given up, the standalone preset runs around that prior at once.
        retry = preset == "tracking" and prior is not None and c.retry_with_prior and err is None
        with self._lock:
            self._running = None
            out = self._judge(stamp_ns, res, err, preset, source, secs, plan.rids, count_failure=not retry)
            if out.status != "failed" or not retry:
                return out
            self.stats.tracking_retries += 1
            self._running = "standalone"
        why = out.reason
        res, err = self._refine(img, camera, prior[0], "standalone", seed, prior[1])
        secs = self._clock() - t0
        with self._lock:
            self._running = None
            return self._judge(stamp_ns, res, err, "standalone", f"prior_pose (tracking failed: {why})", secs, plan.rids)

    def _refine(self, img: np.ndarray, camera: Camera, init: np.ndarray, role: str, seed: int,
                cov: np.ndarray | None, conf: Any = None) -> tuple[Any, Exception | None]:
        """(result, None) or (None, the exception): a failing refinement is reported, the caller
        keeps running. ``conf``: a preset or conf instead of the role's."""
        try:
            return self.localizer.refine(img, camera, init, self._conf_for(role) if conf is None else conf, seed=seed,
                                         prior_cov=cov, up=self.conf.up_axis), None
        except Exception as e:  # noqa: BLE001
            return None, e

    def _carry(self, stamp_ns: int, rids: tuple[int, ...]) -> bool:
        """Count a failed frame (under the lock); whether the track carries on through it by
        odometry (see ``max_failed_frames``): while tracking, for a frame that answers no
        relocalization request, within both limits."""
        c = self.conf
        self.stats.failed_in_row += 1
        if self._state != TrackerState.TRACKING or rids or self._last_good is None:
            return False
        age_s = (stamp_ns - self._last_good[0]) / _NS
        if self.stats.failed_in_row > c.max_failed_frames or age_s > c.lost_after_s:
            return False
        self.stats.carried += 1
        return True

    def _judge(self, stamp_ns: int, res: Any, err: Exception | None, preset: str, source: str, secs: float,
               rids: tuple[int, ...], count_failure: bool = True) -> FrameOutcome:
        """The outcome of a refinement; ``count_failure=False``: a failure is not counted as the
        frame's (another refinement of the same frame follows)."""
        if isinstance(err, RefineCancelled):
            # The owner is stopping (the refiner's cancel event): the frame is given up, and the
            # track and the failure counts stay as they were.
            return self._skip(stamp_ns, f"cancelled: {err}", rids)
        c = self.conf
        self.stats.processed += 1
        self.stats.last_seconds = secs

        def fail(reason: str, T=None, cov=None) -> FrameOutcome:
            carried = False
            if count_failure:
                self.stats.failed += 1
                self.stats.failed_reasons[_reason_key(reason)] += 1
                carried = self._carry(stamp_ns, rids)
                if carried:
                    reason = (f"{reason}; carried by odometry ({self.stats.failed_in_row} of max_failed_frames "
                              f"{c.max_failed_frames})")
            self.stats.last_reason = reason
            if count_failure and not carried:
                self._state = TrackerState.LOST
            e = err.with_traceback(None) if err is not None else None  # no frames (and arrays) kept alive
            return FrameOutcome(stamp_ns, "failed", reason, self.state, preset, source, res, T, cov, secs, rids, e,
                                carried)

        if err is not None:
            return fail(f"refiner error: {type(err).__name__}: {err}")
        T = np.asarray(res.world_from_cam, dtype=float)
        score = float(res.score)
        self.stats.last_score = score
        try:
            validate_pose(T, "refined pose")
            raw = np.asarray(res.covariance, dtype=float)
            if raw.shape != (6, 6) or not np.all(np.isfinite(raw)):
                raise InputError(f"refined covariance: not a finite (6, 6) matrix (shape {raw.shape})")
            cov = validate_covariance(floor_covariance(raw, c.cov_floor_trans_m, math.radians(c.cov_floor_rot_deg)),
                                      "refined covariance")
        except InputError as e:
            return fail(f"invalid result: {e}")
        if not math.isfinite(score):
            return fail(f"invalid result: score {score} is not finite", T, cov)
        if not bool(res.converged):
            why = getattr(res, "reason", "") or "refiner says so"
            return fail(f"not converged: {why} (score {score:.4g}, initial {float(res.initial_score):.4g})", T, cov)
        if preset == "tracking" and len(self._scores) >= max(1, c.gate_min_history):
            s = np.asarray(self._scores, dtype=float)
            med = float(np.median(s))
            spread = max(1.4826 * float(np.median(np.abs(s - med))), c.gate_rel_floor * abs(med), c.gate_abs_floor)
            thr = med + c.gate_k * spread
            if score > thr:
                return fail(f"score gated: {score:.4g} > {thr:.4g} (median {med:.4g} of last {len(s)})", T, cov)
        if preset != "tracking":
            self._scores.clear()
        self._scores.append(score)
        # The velocity needs two poses of one continuous track: a relocalization (standalone)
        # may jump, so the track's velocity starts again after it.
        prev = self._last_good if preset == "tracking" else None
        self._prev_good = None if prev is None else (prev[0], prev[1])
        self._last_good = (stamp_ns, T.copy(), cov.copy())
        self._state = TrackerState.TRACKING
        self.stats.published += 1
        self.stats.failed_in_row = 0
        self.stats.position_std_m, self.stats.heading_std_deg = position_heading_std(cov, c.up_axis)
        return FrameOutcome(stamp_ns, "published", "", self.state, preset, source, res, T, cov, secs, rids)
