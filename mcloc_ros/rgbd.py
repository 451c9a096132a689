"""Posed RGB-D frames in the SUN3D / 3DMatch and the TUM RGB-D layouts, and their TSDF fusion.

Layouts (:func:`detect_layout` tells them apart from the folder's files):

* ``sun3d``: a folder of ``frame-XXXXXX.color.png`` (RGB), ``frame-XXXXXX.depth.png``
  (uint16, millimetres, 0 = no reading) and ``frame-XXXXXX.pose.txt`` (4x4 world_from_cam,
  metres, OpenCV camera axes); 30 Hz, frame numbers consecutive, stamps = number / rate;
  ``camera-intrinsics.txt`` (3x3 K, colour = depth) in the folder or beside it.
* ``tum``: ``rgb.txt`` and ``depth.txt`` (``stamp path`` per line, ``#`` comments),
  ``groundtruth.txt`` (``stamp tx ty tz qx qy qz qw``, world_from_cam of the colour camera,
  OpenCV axes), depth PNGs at 5000 units per metre registered to colour, and
  ``camera-intrinsics.txt`` in the folder. Colour and depth are associated by nearest stamp
  (one to one, within ``max_dt_s``); ground truth is interpolated to the colour stamps
  (linear position, slerp rotation); frames without depth, outside the ground truth's span or
  across a gap of it are dropped and counted (:attr:`RGBDSequence.stats`).

Fusion uses Open3D (optional extra, imported lazily) with a ``UniformTSDFVolume``; its
``ScalableTSDFVolume`` returned empty meshes on the development machine.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

__all__ = [
    "RGBDError",
    "frame_to_mesh_registration",
    "registration_target",
    "Open3DMissingError",
    "LAYOUTS",
    "SUN3D_RATE_HZ",
    "SUN3D_DEPTH_UNITS_PER_M",
    "TUM_DEPTH_UNITS_PER_M",
    "RGBDFrame",
    "RGBDSequence",
    "detect_layout",
    "load_sequence",
    "list_frames",
    "default_intrinsics",
    "read_stamped_list",
    "associate_stamps",
    "read_tum_groundtruth",
    "interpolate_poses",
    "read_intrinsics",
    "read_pose",
    "read_depth_m",
    "read_color",
    "split_every",
    "parse_frame_ranges",
    "select_frames",
    "estimate_up_axis",
    "backproject",
    "fusion_bounds",
    "fuse_tsdf",
    "simplify_mesh",
    "frame_to_mesh_distance",
    "frames_to_mesh_distance",
    "mesh_alignment",
]

_FRAME_RE = re.compile(r"^(frame-(\d+))\.color\.png$")
LAYOUTS = ("sun3d", "tum")
# SUN3D was captured with an ASUS Xtion at its nominal 30 Hz; frame numbers are consecutive.
SUN3D_RATE_HZ = 30.0
SUN3D_DEPTH_UNITS_PER_M = 1000.0
TUM_DEPTH_UNITS_PER_M = 5000.0
_TUM_FILES = ("rgb.txt", "depth.txt", "groundtruth.txt")
INTRINSICS_NAME = "camera-intrinsics.txt"


class RGBDError(ValueError):
    """A frame folder, frame file or intrinsics file is missing or malformed (names the path)."""


class Open3DMissingError(ImportError):
    """Open3D, needed for TSDF fusion, is not importable."""


@dataclass(frozen=True)
class RGBDFrame:
    """One posed RGB-D frame on disk.

    ``name``: SUN3D ``frame-003160``, TUM the colour image's stamp as written (``1341841873.273798``).
    ``index``: SUN3D frame number, TUM line of the colour image among rgb.txt's entries.
    ``stamp_s``: seconds (SUN3D number / rate, TUM the colour stamp). The pose is read from
    ``pose_path`` (SUN3D) or held as ``pose_pq`` = (tx, ty, tz, qx, qy, qz, qw) (TUM, interpolated).
    """

    name: str
    color_path: Path
    depth_path: Path
    index: int
    stamp_s: float
    depth_units_per_m: float = SUN3D_DEPTH_UNITS_PER_M
    pose_path: Path | None = None
    pose_pq: tuple[float, ...] | None = None
    depth_stamp_s: float | None = None

    def world_from_cam(self) -> np.ndarray:
        """(4, 4) world_from_cam, OpenCV axes, metres."""
        if self.pose_pq is not None:
            from .geometry import pose_from_pq

            a = np.asarray(self.pose_pq, dtype=float)
            return pose_from_pq(a[:3], a[3:])
        if self.pose_path is None:
            raise RGBDError(f"frame {self.name}: no pose")
        return read_pose(self.pose_path)

    def depth_m(self) -> np.ndarray:
        """(H, W) float32 depth in metres along the optical axis, 0 = invalid."""
        return read_depth_m(self.depth_path, self.depth_units_per_m)

    def color(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        return read_color(self.color_path)


@dataclass
class RGBDSequence:
    """The usable frames of a folder, sorted by stamp. ``stats``: counts of what was read and
    dropped (TUM: ``n_rgb``, ``n_depth``, ``no_depth``, ``outside_ground_truth``,
    ``ground_truth_gap``, ``n_frames``; SUN3D: ``n_frames``)."""

    layout: str
    root: Path
    frames: list[RGBDFrame]
    intrinsics: Path | None
    stats: dict = field(default_factory=dict)


def detect_layout(frames_dir: str | Path) -> str:
    """'tum' when the folder holds rgb.txt, depth.txt and groundtruth.txt, 'sun3d' when it
    holds frame-XXXXXX.color.png files; RGBDError naming the folder otherwise."""
    d = Path(frames_dir)
    if not d.is_dir():
        raise RGBDError(f"frames folder '{d}' does not exist or is not a folder")
    have_tum = [n for n in _TUM_FILES if (d / n).is_file()]
    if len(have_tum) == len(_TUM_FILES):
        return "tum"
    if any(_FRAME_RE.match(p.name) for p in d.iterdir()):
        return "sun3d"
    if have_tum:
        missing = [n for n in _TUM_FILES if n not in have_tum]
        raise RGBDError(f"'{d}' looks like a TUM RGB-D folder ({', '.join(have_tum)}) but lacks {', '.join(missing)}")
    raise RGBDError(f"'{d}' is neither a SUN3D folder (no 'frame-XXXXXX.color.png' files) nor a TUM RGB-D "
                    f"folder (no {' / '.join(_TUM_FILES)})")


def default_intrinsics(frames_dir: str | Path) -> Path | None:
    """``camera-intrinsics.txt`` in the folder (TUM, or SUN3D copied together), else beside
    it (the SUN3D data of this project: one K for both fragments); None if neither exists."""
    d = Path(frames_dir)
    for p in (d / INTRINSICS_NAME, d.parent / INTRINSICS_NAME):
        if p.is_file():
            return p
    return None


def _sun3d_frames(d: Path, rate_hz: float) -> list[RGBDFrame]:
    frames = []
    for p in sorted(d.iterdir()):
        m = _FRAME_RE.match(p.name)
        if not m:
            continue
        name, num = m.group(1), int(m.group(2))
        f = RGBDFrame(name, p, d / f"{name}.depth.png", num, num / rate_hz, SUN3D_DEPTH_UNITS_PER_M,
                      pose_path=d / f"{name}.pose.txt")
        for q in (f.depth_path, f.pose_path):
            if not q.is_file():
                raise RGBDError(f"frame {name}: missing file '{q}'")
        frames.append(f)
    if not frames:
        raise RGBDError(f"no 'frame-XXXXXX.color.png' files in '{d}'")
    return frames


def read_stamped_list(path: str | Path) -> tuple[np.ndarray, list[str], list[str]]:
    """TUM ``rgb.txt`` / ``depth.txt``: ((N,) stamps in s, stamps as written, relative paths);
    ``#`` lines and blank lines skipped; RGBDError naming file and line otherwise."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise RGBDError(f"cannot read '{path}': {err}") from err
    stamps, raw, files = [], [], []
    for i, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 2:
            raise RGBDError(f"{path}:{i}: expected 'timestamp path', got {line!r}")
        try:
            s = float(parts[0])
        except ValueError as err:
            raise RGBDError(f"{path}:{i}: timestamp {parts[0]!r} is not a number") from err
        if not np.isfinite(s):
            raise RGBDError(f"{path}:{i}: timestamp {parts[0]!r} is not finite")
        stamps.append(s)
        raw.append(parts[0])
        files.append(parts[1])
    if not stamps:
        raise RGBDError(f"'{path}' lists no images")
    return np.asarray(stamps, dtype=float), raw, files


def associate_stamps(a: np.ndarray, b: np.ndarray, max_dt_s: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one pairs (i, j) of stamps a[i], b[j] (s) with |a[i] - b[j]| <= max_dt_s: the
    closest pairs first (each stamp used once), returned sorted by i."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.size == 0 or b.size == 0:
        return np.zeros(0, int), np.zeros(0, int)
    order = np.argsort(b, kind="stable")
    bs = b[order]
    cand = []
    for i, t in enumerate(a):
        k = int(np.searchsorted(bs, t))
        lo, hi = max(k - 3, 0), min(k + 3, bs.size)  # a few neighbours: enough for one-to-one
        for kk in range(lo, hi):
            dt = abs(bs[kk] - t)
            if dt <= max_dt_s:
                cand.append((dt, i, int(order[kk])))
    cand.sort()
    used_a, used_b, pairs = set(), set(), []
    for _, i, j in cand:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    pairs.sort()
    if not pairs:
        return np.zeros(0, int), np.zeros(0, int)
    ij = np.asarray(pairs, dtype=int)
    return ij[:, 0], ij[:, 1]


def read_tum_groundtruth(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TUM ``groundtruth.txt`` -> ((N,) stamps s, (N, 3) positions m, (N, 4) unit quaternions
    xyzw), sorted by stamp; RGBDError naming file and line for a malformed row."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise RGBDError(f"cannot read '{path}': {err}") from err
    rows = []
    for i, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise RGBDError(f"{path}:{i}: expected 8 values 'timestamp tx ty tz qx qy qz qw', got {len(parts)}")
        try:
            v = [float(x) for x in parts]
        except ValueError as err:
            raise RGBDError(f"{path}:{i}: not a number in {line!r}") from err
        q = np.asarray(v[4:])
        n = float(np.linalg.norm(q))
        if not np.all(np.isfinite(v)) or abs(n - 1.0) > 1e-2:
            raise RGBDError(f"{path}:{i}: not a finite pose with a unit quaternion (norm {n:.4f}): {line!r}")
        rows.append(v)
    if not rows:
        raise RGBDError(f"'{path}' holds no poses")
    a = np.asarray(rows, dtype=float)
    a = a[np.argsort(a[:, 0], kind="stable")]
    return a[:, 0], a[:, 1:4], a[:, 4:] / np.linalg.norm(a[:, 4:], axis=1, keepdims=True)


def _slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions xyzw, (N,) fractions in [0, 1] -> (N, 4), shortest arc."""
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    s = np.sin(theta)
    near = s < 1e-9
    w0 = np.where(near, 1.0 - u, np.sin((1.0 - u) * theta) / np.where(near, 1.0, s))
    w1 = np.where(near, u, np.sin(u * theta) / np.where(near, 1.0, s))
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def interpolate_poses(gt_stamps: np.ndarray, positions: np.ndarray, quats_xyzw: np.ndarray,
                      stamps: np.ndarray, max_gap_s: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses at ``stamps`` (M,) from samples (N,) sorted by stamp: linear in position, slerp
    in rotation between the two samples around each stamp. Returns ((M, 3), (M, 4) xyzw,
    (M,) status: 0 ok, 1 outside the samples' span, 2 the samples around it are more than
    ``max_gap_s`` apart); rows with status != 0 are NaN."""
    t = np.asarray(gt_stamps, dtype=float)
    s = np.asarray(stamps, dtype=float)
    m = s.size
    status = np.zeros(m, dtype=int)
    P = np.full((m, 3), np.nan)
    Q = np.full((m, 4), np.nan)
    k = np.searchsorted(t, s, side="right")  # t[k-1] <= s < t[k]
    exact_last = s == t[-1]
    k = np.where(exact_last, t.size - 1, k)
    outside = (s < t[0]) | (s > t[-1])
    status[outside] = 1
    ok = ~outside
    i0 = np.clip(k - 1, 0, t.size - 1)
    i1 = np.clip(k, 0, t.size - 1)
    gap = ok & (t[i1] - t[i0] > max_gap_s)
    status[gap] = 2
    ok &= ~gap
    if np.any(ok):
        a, b = i0[ok], i1[ok]
        span = t[b] - t[a]
        u = np.where(span > 0, (s[ok] - t[a]) / np.where(span > 0, span, 1.0), 0.0)
        P[ok] = (1 - u)[:, None] * positions[a] + u[:, None] * positions[b]
        Q[ok] = _slerp(quats_xyzw[a], quats_xyzw[b], u)
    return P, Q, status


def _tum_sequence(d: Path, max_dt_s: float, max_gt_gap_s: float) -> tuple[list[RGBDFrame], dict]:
    rgb_t, rgb_raw, rgb_f = read_stamped_list(d / "rgb.txt")
    dep_t, _, dep_f = read_stamped_list(d / "depth.txt")
    gt_t, gt_p, gt_q = read_tum_groundtruth(d / "groundtruth.txt")
    ia, jb = associate_stamps(rgb_t, dep_t, max_dt_s)
    P, Q, status = interpolate_poses(gt_t, gt_p, gt_q, rgb_t[ia], max_gt_gap_s)
    frames = []
    for n, (i, j) in enumerate(zip(ia, jb)):
        if status[n] != 0:
            continue
        cp, dp = d / rgb_f[i], d / dep_f[j]
        for q in (cp, dp):
            if not q.is_file():
                raise RGBDError(f"frame {rgb_raw[i]}: missing file '{q}'")
        frames.append(RGBDFrame(rgb_raw[i], cp, dp, int(i), float(rgb_t[i]), TUM_DEPTH_UNITS_PER_M,
                                pose_pq=tuple(float(v) for v in (*P[n], *Q[n])), depth_stamp_s=float(dep_t[j])))
    stats = {"n_rgb": int(rgb_t.size), "n_depth": int(dep_t.size), "no_depth": int(rgb_t.size - ia.size),
             "outside_ground_truth": int(np.sum(status == 1)), "ground_truth_gap": int(np.sum(status == 2)),
             "n_frames": len(frames), "max_dt_s": float(max_dt_s), "max_gt_gap_s": float(max_gt_gap_s)}
    if not frames:
        raise RGBDError(f"TUM folder '{d}': no colour image has a depth within {max_dt_s} s and a ground-truth "
                        f"pose ({stats})")
    frames.sort(key=lambda f: f.stamp_s)
    return frames, stats


def load_sequence(frames_dir: str | Path, rate_hz: float | None = None, max_dt_s: float = 0.02,
                  max_gt_gap_s: float = 0.05) -> RGBDSequence:
    """The usable posed frames of a SUN3D or TUM folder (layout detected from its files).
    ``rate_hz``: SUN3D stamps (default 30 Hz); TUM frames have their own stamps (giving it
    is an error). ``max_dt_s``: colour-depth association tolerance, ``max_gt_gap_s``: largest
    gap between the two ground-truth samples a TUM pose is interpolated from."""
    d = Path(frames_dir)
    layout = detect_layout(d)
    if layout == "sun3d":
        rate = SUN3D_RATE_HZ if rate_hz is None else float(rate_hz)
        if not rate > 0:
            raise RGBDError(f"rate_hz must be positive, got {rate_hz}")
        frames = _sun3d_frames(d, rate)
        stats = {"n_frames": len(frames), "rate_hz": rate}
    else:
        if rate_hz is not None:
            raise RGBDError(f"'{d}' is a TUM RGB-D folder: its frames carry their own stamps, do not give a rate "
                            f"(got rate_hz={rate_hz})")
        if not max_dt_s >= 0 or not max_gt_gap_s > 0:
            raise RGBDError(f"invalid tolerances max_dt_s={max_dt_s}, max_gt_gap_s={max_gt_gap_s}")
        frames, stats = _tum_sequence(d, max_dt_s, max_gt_gap_s)
    return RGBDSequence(layout, d, frames, default_intrinsics(d), stats)


def list_frames(frames_dir: str | Path, rate_hz: float | None = None) -> list[RGBDFrame]:
    """All usable frames of a SUN3D or TUM folder, sorted by stamp (see :func:`load_sequence`)."""
    return load_sequence(frames_dir, rate_hz=rate_hz).frames


def _read_matrix(path: Path, shape: tuple[int, int], what: str) -> np.ndarray:
    path = Path(path)
    try:
        M = np.loadtxt(path, dtype=float)
    except OSError as err:
        raise RGBDError(f"cannot read {what} file '{path}': {err}") from err
    except ValueError as err:
        raise RGBDError(f"{what} file '{path}' is not a matrix of numbers: {err}") from err
    if M.shape != shape or not np.all(np.isfinite(M)):
        raise RGBDError(f"{what} file '{path}': expected a finite {shape[0]}x{shape[1]} matrix, got shape {M.shape}")
    return M


def read_intrinsics(path: str | Path) -> np.ndarray:
    """(3, 3) calibration matrix K (pixels) from a whitespace-separated text file."""
    K = _read_matrix(Path(path), (3, 3), "intrinsics")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise RGBDError(f"intrinsics file '{path}': not a pinhole K matrix: {K.tolist()}")
    return K


def read_pose(path: str | Path) -> np.ndarray:
    """(4, 4) world_from_cam from a text file; checks the rotation is orthonormal (to 1e-3)
    and returns it snapped to the nearest rotation matrix."""
    T = _read_matrix(Path(path), (4, 4), "pose")
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6) or not np.allclose(R.T @ R, np.eye(3), atol=1e-3):
        raise RGBDError(f"pose file '{path}': not a rigid 4x4 transform: {T.tolist()}")
    # Files keep ~6 decimals: snap R to the nearest rotation so that pose math stays exact.
    U, _, Vt = np.linalg.svd(R)
    T[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return T


def read_depth_m(path: str | Path, units_per_m: float = SUN3D_DEPTH_UNITS_PER_M) -> np.ndarray:
    """(H, W) float32 metres from a uint16 PNG of ``units_per_m`` units per metre (SUN3D
    1000 = millimetres, TUM 5000); 0 stays 0 = invalid."""
    from PIL import Image

    path = Path(path)
    try:
        with Image.open(path) as im:
            a = np.asarray(im)
    except (OSError, ValueError) as err:
        raise RGBDError(f"cannot read depth image '{path}': {err}") from err
    if a.ndim != 2 or a.dtype not in (np.uint16, np.int32, np.uint32):
        raise RGBDError(f"depth image '{path}': expected a single-channel 16-bit PNG, got {a.dtype} {a.shape}")
    return (a.astype(np.float64) / float(units_per_m)).astype(np.float32)


def read_color(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    from PIL import Image

    path = Path(path)
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except (OSError, ValueError) as err:
        raise RGBDError(f"cannot read colour image '{path}': {err}") from err


def split_every(frames: Sequence[RGBDFrame], every: int) -> tuple[list[RGBDFrame], list[RGBDFrame]]:
    """(fused, held_out): every ``every``-th frame (the 5th, 10th, ... for 5) is held out;
    ``every <= 0`` holds out nothing."""
    if every <= 0:
        return list(frames), []
    if every == 1:
        raise RGBDError("exclude_every=1 would hold out every frame and leave nothing to fuse")
    held = [f for i, f in enumerate(frames) if (i + 1) % every == 0]
    fused = [f for i, f in enumerate(frames) if (i + 1) % every != 0]
    return fused, held


def parse_frame_ranges(spec: str, n: int) -> list[int]:
    """Sorted unique positions (0-based, in the sequence's frame order) chosen by ``spec``:
    comma-separated Python-slice-like items ``START:STOP[:STEP]`` (START/STOP may be empty or
    negative, as in Python; STEP a positive integer) or single positions ``I``, over ``n``
    frames. RGBDError naming the bad item where one does not parse, has STEP <= 0, lies out
    of range or selects nothing."""
    if not isinstance(spec, str) or not spec.strip():
        raise RGBDError(f"empty frame range {spec!r}: expected START:STOP[:STEP][,...] (e.g. 0:25 or 25:50:2)")
    chosen: set[int] = set()
    for item in spec.split(","):
        item = item.strip()
        parts = item.split(":")
        try:
            vals = [int(v) if v.strip() else None for v in parts]
        except ValueError:
            raise RGBDError(f"bad frame range {item!r} in {spec!r}: expected START:STOP[:STEP] or I, "
                            "integers") from None
        if len(parts) == 1:
            i = vals[0]
            if i is None or not -n <= i < n:
                raise RGBDError(f"frame position {item!r} in {spec!r} is outside the sequence's {n} frames")
            chosen.add(i % n)
            continue
        if len(parts) > 3:
            raise RGBDError(f"bad frame range {item!r} in {spec!r}: at most START:STOP:STEP")
        step = vals[2] if len(vals) == 3 else None
        if step is not None and step <= 0:
            raise RGBDError(f"bad frame range {item!r} in {spec!r}: STEP must be a positive integer, got {step}")
        sel = range(n)[slice(vals[0], vals[1], step)]
        if len(sel) == 0:
            raise RGBDError(f"frame range {item!r} in {spec!r} selects none of the sequence's {n} frames")
        chosen.update(sel)
    return sorted(chosen)


def select_frames(frames: Sequence[RGBDFrame], spec: str) -> list[RGBDFrame]:
    """The frames at the positions of :func:`parse_frame_ranges` (``spec`` over ``frames``), in order."""
    return [frames[i] for i in parse_frame_ranges(spec, len(frames))]


def estimate_up_axis(world_from_cam: np.ndarray) -> tuple[str, float]:
    """World vertical from camera poses: the signed world axis closest to the mean of the
    cameras' up directions (-y of the OpenCV camera). Returns (axis like 'y' or '-z',
    angle in degrees between that axis and the mean camera up)."""
    T = np.asarray(world_from_cam, dtype=float).reshape(-1, 4, 4)
    up = -T[:, :3, 1].mean(axis=0)
    up /= max(np.linalg.norm(up), 1e-12)
    k = int(np.argmax(np.abs(up)))
    axis = ("-" if up[k] < 0 else "") + "xyz"[k]
    angle = float(np.degrees(np.arccos(np.clip(abs(up[k]), -1.0, 1.0))))
    return axis, angle


def backproject(depth_m: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray | None = None,
                stride: int = 1, max_depth_m: float = np.inf) -> np.ndarray:
    """(M, 3) points of the valid pixels of a (H, W) depth map (every ``stride``-th pixel),
    in camera coordinates or, with ``world_from_cam`` (4, 4), in world coordinates."""
    d = np.asarray(depth_m, dtype=float)[::stride, ::stride]
    v, u = np.mgrid[0:depth_m.shape[0]:stride, 0:depth_m.shape[1]:stride]
    ok = (d > 0) & (d <= max_depth_m)
    z = d[ok]
    x = (u[ok] - K[0, 2]) / K[0, 0] * z
    y = (v[ok] - K[1, 2]) / K[1, 1] * z
    P = np.stack([x, y, z], axis=-1)
    if world_from_cam is not None:
        T = np.asarray(world_from_cam, dtype=float)
        P = P @ T[:3, :3].T + T[:3, 3]
    return P


def _frame_points(frames: Iterable, K: np.ndarray, max_depth_m: float) -> list[np.ndarray]:
    """Per frame, its depth points (every 8th pixel, world) with the camera centre appended."""
    out = []
    for f in frames:
        T = f.world_from_cam()
        P = backproject(f.depth_m(), K, T, stride=8, max_depth_m=max_depth_m)
        out.append(np.concatenate([P, T[None, :3, 3]]))
    return out


def fusion_bounds(frames: Iterable[RGBDFrame], K: np.ndarray, max_depth_m: float,
                  margin_m: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box (min (3,), max (3,), metres, world) holding the frames' depth points
    (0.2 / 99.8 percentiles, so that stray readings do not inflate it) plus ``margin_m``."""
    pts = [backproject(f.depth_m(), K, f.world_from_cam(), stride=8, max_depth_m=max_depth_m) for f in frames]
    return _robust_box(pts, max_depth_m, margin_m)


def _robust_box(pts: list[np.ndarray], max_depth_m: float, margin_m: float) -> tuple[np.ndarray, np.ndarray]:
    P = np.concatenate([p for p in pts if len(p)] or [np.zeros((0, 3))])
    if len(P) == 0:
        raise RGBDError(f"no valid depth within {max_depth_m} m in any frame")
    lo = np.percentile(P, 0.2, axis=0) - margin_m
    hi = np.percentile(P, 99.8, axis=0) + margin_m
    return lo, hi


def _import_open3d():
    try:
        import open3d as o3d  # noqa: PLC0415 (optional extra, imported lazily)
    except ImportError as err:
        raise Open3DMissingError(
            "TSDF fusion needs Open3D: `pip install open3d-cpu` (or `open3d`) and, on Debian, "
            f"`apt-get install libusb-1.0-0` for its native library ({err})") from err
    return o3d


# A UniformTSDFVolume holds side^3 voxels of 48 bytes (measured, Open3D 0.20 with RGB8 colour):
# 256^3 is 0.8 GB. Scenes wider than one such cube are fused tile by tile (same voxel lattice).
TILE_SIDE = 256
# Largest box accepted (voxels in all): about 8 tiles of 256^3 per 100 M.
MAX_VOXELS = 2_000_000_000


def _integrate(o3d, volume, frames, K, h, w, max_depth_m, bar=None) -> None:
    intr = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    for f in frames:
        color, depth = f.color(), f.depth_m()
        if color.shape[:2] != (h, w) or depth.shape != (h, w):
            raise RGBDError(f"frame {f.name}: colour {color.shape[:2]} / depth {depth.shape} differ from {(h, w)}")
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(color)), o3d.geometry.Image(np.ascontiguousarray(depth)),
            depth_scale=1.0, depth_trunc=float(max_depth_m), convert_rgb_to_intensity=False)
        volume.integrate(rgbd, intr, np.linalg.inv(f.world_from_cam()))
        if bar is not None:
            bar.update(1)


def _extract(volume) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    m = volume.extract_triangle_mesh()
    V, F = np.asarray(m.vertices), np.asarray(m.triangles)
    C = np.clip(np.asarray(m.vertex_colors) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return V, F, C


def fuse_tsdf(frames: Sequence[RGBDFrame], K: np.ndarray, voxel_m: float = 0.02,
              max_depth_m: float = 6.0, trunc_voxels: float = 4.0, progress: bool = True,
              tile_side: int = TILE_SIDE):
    """TSDF-fuse posed RGB-D frames into a vertex-coloured ``trimesh.Trimesh`` (world frame,
    metres). K: (3, 3) for colour and depth (registered); depth beyond ``max_depth_m`` is
    ignored; truncation distance ``trunc_voxels * voxel_m``. Frames: anything with ``name``,
    ``color()``, ``depth_m()`` and ``world_from_cam()`` (RGBDFrame). A box wider than
    ``tile_side`` voxels is fused in cubes of that side on one voxel lattice, each from the
    frames whose view (camera and depth points) reaches it, triangles kept by the tile that
    holds their centroid; otherwise one cube centred on the box."""
    import trimesh
    from tqdm import tqdm

    if voxel_m <= 0 or not np.isfinite(voxel_m):
        raise RGBDError(f"voxel size must be a positive number of metres, got {voxel_m}")
    if max_depth_m <= 0:
        raise RGBDError(f"max depth must be positive, got {max_depth_m}")
    if not frames:
        raise RGBDError("no frames to fuse")
    if int(tile_side) < 16:
        raise RGBDError(f"tile side must be at least 16 voxels, got {tile_side}")
    o3d = _import_open3d()
    pts = _frame_points(frames, K, max_depth_m)
    lo, hi = _robust_box([p[:-1] for p in pts], max_depth_m, 2 * trunc_voxels * voxel_m)
    n_vox = np.ceil((hi - lo) / voxel_m).astype(int)
    if int(np.prod(n_vox.astype(np.int64))) > MAX_VOXELS:
        raise RGBDError(
            f"the scene spans {np.round(hi - lo, 2).tolist()} m: {n_vox.tolist()} voxels at {voxel_m} m exceed "
            f"{MAX_VOXELS:.1e} voxels; use a larger voxel or a smaller max depth")
    h, w = frames[0].color().shape[:2]
    trunc = trunc_voxels * voxel_m
    colour_type = o3d.pipelines.integration.TSDFVolumeColorType.RGB8
    side = int(n_vox.max())
    if side <= tile_side:
        length = side * voxel_m
        origin = (lo + hi) / 2 - length / 2  # cube centred on the box
        volume = o3d.pipelines.integration.UniformTSDFVolume(
            length=length, resolution=side, sdf_trunc=trunc, color_type=colour_type, origin=origin.reshape(3, 1))
        with tqdm(total=len(frames), desc="TSDF fusion", unit="frame", disable=not progress) as bar:
            _integrate(o3d, volume, frames, K, h, w, max_depth_m, bar)
        V, F, C = _extract(volume)
    else:
        # The same cube and voxel lattice as the single-volume case, cut into tiles; tiles that
        # no frame reaches are skipped.
        pad = 2  # voxels around each tile's core, so that marching cubes sees the core's cells whole
        core = int(tile_side) - 2 * pad
        cube_lo = (lo + hi) / 2 - side * voxel_m / 2
        cube_hi = cube_lo + side * voxel_m
        counts = int(np.ceil(side / core))
        # A frame reaches the voxels between its camera and its depth points (+ truncation);
        # its points are sampled every 8th pixel, hence the few voxels more.
        reach = trunc + 4 * voxel_m
        boxes = [(p.min(axis=0) - reach, p.max(axis=0) + reach) for p in pts]
        tiles = []
        for idx in np.ndindex(counts, counts, counts):
            c_lo = cube_lo + np.asarray(idx) * core * voxel_m
            c_hi = np.minimum(c_lo + core * voxel_m, cube_hi)
            sel = [i for i, (b0, b1) in enumerate(boxes) if np.all(b0 <= c_hi) and np.all(b1 >= c_lo)]
            if sel:
                tiles.append((c_lo, c_hi, sel))
        Vs, Fs, Cs, n_v = [], [], [], 0
        with tqdm(total=sum(len(t[2]) for t in tiles), desc=f"TSDF fusion ({len(tiles)} tiles)", unit="frame",
                  disable=not progress) as bar:
            for c_lo, c_hi, sel in tiles:
                volume = o3d.pipelines.integration.UniformTSDFVolume(
                    length=tile_side * voxel_m, resolution=int(tile_side), sdf_trunc=trunc, color_type=colour_type,
                    origin=(c_lo - pad * voxel_m).reshape(3, 1))
                _integrate(o3d, volume, [frames[i] for i in sel], K, h, w, max_depth_m, bar)
                V, F, C = _extract(volume)
                del volume
                if len(F) == 0:
                    continue
                cen = V[F].mean(axis=1)
                keep = F[np.all((cen >= c_lo) & (cen < c_hi), axis=1)]
                used, inv = np.unique(keep.ravel(), return_inverse=True)
                Vs.append(V[used])
                Cs.append(C[used])
                Fs.append(inv.reshape(-1, 3) + n_v)
                n_v += len(used)
        V = np.concatenate(Vs) if Vs else np.zeros((0, 3))
        F = np.concatenate(Fs) if Fs else np.zeros((0, 3), int)
        C = np.concatenate(Cs) if Cs else np.zeros((0, 3), np.uint8)
    if len(F) == 0:
        raise RGBDError("TSDF fusion produced an empty mesh (check poses, depth units and max depth)")
    return trimesh.Trimesh(V, F, vertex_colors=np.concatenate([C, np.full((len(C), 1), 255, np.uint8)], 1),
                           process=False)


def simplify_mesh(mesh, n_triangles: int):
    """Quadric decimation (fast-simplification) to about ``n_triangles``; vertex colours are
    carried over from the nearest original vertex. Returns a new ``trimesh.Trimesh``."""
    import fast_simplification
    import trimesh
    from scipy.spatial import cKDTree

    if n_triangles <= 0:
        raise RGBDError(f"target triangle count must be positive, got {n_triangles}")
    F = np.asarray(mesh.faces)
    if n_triangles >= len(F):
        return mesh
    V = np.asarray(mesh.vertices, dtype=np.float64)
    V2, F2 = fast_simplification.simplify(V, F.astype(np.int64), target_reduction=1.0 - n_triangles / len(F))
    colors = np.asarray(mesh.visual.vertex_colors)
    _, idx = cKDTree(V).query(V2)
    return trimesh.Trimesh(V2, F2, vertex_colors=colors[idx], process=False)


def frames_to_mesh_distance(mesh, frames: Sequence[RGBDFrame], K: np.ndarray, stride: int = 4,
                            max_depth_m: float = 6.0, to: str = "surface") -> list[np.ndarray]:
    """Per frame, (M,) distances (m) from its depth points (every ``stride``-th pixel, moved
    to world with its pose) to the mesh: to its triangles (``to="surface"``, Open3D
    RaycastingScene) or to its nearest vertex (``"vertices"``, scipy; an overestimate by up
    to half the vertex spacing). A renderer-free check that frames agree with a mesh."""
    if to == "surface":
        o3d = _import_open3d()
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                            o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))

        def dist(P: np.ndarray) -> np.ndarray:
            return scene.compute_distance(o3d.core.Tensor(P.astype(np.float32))).numpy().astype(np.float64)
    elif to == "vertices":
        from scipy.spatial import cKDTree

        tree = cKDTree(np.asarray(mesh.vertices))

        def dist(P: np.ndarray) -> np.ndarray:
            return tree.query(P)[0]
    else:
        raise ValueError(f"invalid distance target {to!r}: expected 'surface' or 'vertices'")
    out = []
    for f in frames:
        P = backproject(f.depth_m(), K, f.world_from_cam(), stride=stride, max_depth_m=max_depth_m)
        out.append(dist(P) if len(P) else np.zeros(0))
    return out


def frame_to_mesh_distance(mesh, frame: RGBDFrame, K: np.ndarray, stride: int = 4,
                           max_depth_m: float = 6.0, to: str = "surface") -> np.ndarray:
    """(M,) distances (m) from one frame's depth points to the mesh (see
    :func:`frames_to_mesh_distance`)."""
    return frames_to_mesh_distance(mesh, [frame], K, stride, max_depth_m, to)[0]


# Registration of a frame's own depth to the map (make-queries --truth map): point-to-plane ICP
# at shrinking correspondence distances; a result is trusted when at least REGISTER_MIN_FITNESS
# of the frame's points lie within the last distance of the mesh and the correction stays under
# REGISTER_MAX_SHIFT (beyond, ICP has likely slid along a surface: the frame keeps its pose).
REGISTER_DISTANCES_M = (0.10, 0.05, 0.02)
REGISTER_MIN_FITNESS = 0.5
REGISTER_MAX_SHIFT = (0.15, 5.0)   # m, deg


def frame_to_mesh_registration(mesh, frame: RGBDFrame, K: np.ndarray, world_from_cam: np.ndarray | None = None,
                               stride: int = 2, max_depth_m: float = 6.0, target=None) -> dict:
    """The pose that puts one frame's depth points (every ``stride``-th pixel, up to
    ``max_depth_m``) onto the mesh: Open3D point-to-plane ICP from ``world_from_cam`` (default
    the frame's own pose) against the mesh's vertices and normals, at
    :data:`REGISTER_DISTANCES_M`. Returns {"world_from_cam": (4, 4), "trans_m", "rot_deg" (the
    correction), "fitness" (share of the points within the last distance), "rmse_m",
    "trusted" (fitness and correction within :data:`REGISTER_MIN_FITNESS` /
    :data:`REGISTER_MAX_SHIFT`)}. ``target``: :func:`registration_target` of ``mesh``, made
    once for many frames (default: made here)."""
    from .geometry import pose_errors

    o3d = _import_open3d()
    T0 = frame.world_from_cam() if world_from_cam is None else np.asarray(world_from_cam, dtype=float)
    target = target if target is not None else registration_target(mesh)
    P = backproject(frame.depth_m(), K, None, stride=stride, max_depth_m=max_depth_m)
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(P, dtype=float)))
    T = T0.copy()
    reg = None
    for d in REGISTER_DISTANCES_M:
        reg = o3d.pipelines.registration.registration_icp(
            src, target, d, T, o3d.pipelines.registration.TransformationEstimationPointToPlane())
        T = np.asarray(reg.transformation).copy()
    t, r = pose_errors(T, T0)
    fit = float(reg.fitness) if reg is not None and len(P) else 0.0
    return {"world_from_cam": T, "trans_m": float(t), "rot_deg": float(r), "fitness": fit,
            "rmse_m": float(reg.inlier_rmse) if reg is not None else float("nan"),
            "trusted": bool(fit >= REGISTER_MIN_FITNESS and t <= REGISTER_MAX_SHIFT[0] and r <= REGISTER_MAX_SHIFT[1])}


def registration_target(mesh):
    """The mesh as an Open3D point cloud of its vertices with their normals (ICP's target)."""
    o3d = _import_open3d()
    import trimesh

    m = mesh if isinstance(mesh, trimesh.Trimesh) else trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(m.vertices, dtype=float)))
    pc.normals = o3d.utility.Vector3dVector(np.array(m.vertex_normals, dtype=float))
    return pc


def mesh_alignment(mesh_src, mesh_dst, max_dist_m: float = 0.1, sample_m: float = 0.03) -> dict:
    """Rigid ICP (point-to-plane, Open3D) of one mesh's vertices onto another's, to check
    whether two fragments share a world frame. Returns {"dst_from_src": (4, 4) list,
    "trans_m", "rot_deg" (size of the correction), "fitness" (fraction of source points
    matched within ``max_dist_m``), "rmse_m"}."""
    from .geometry import pose_errors

    o3d = _import_open3d()
    clouds = []
    for m in (mesh_src, mesh_dst):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(m.vertices, dtype=float)))
        pc = pc.voxel_down_sample(sample_m)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * sample_m, max_nn=30))
        clouds.append(pc)
    reg = o3d.pipelines.registration.registration_icp(
        clouds[0], clouds[1], max_dist_m, np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPlane())
    T = np.asarray(reg.transformation)
    t, r = pose_errors(T, np.eye(4))
    return {"dst_from_src": T.tolist(), "trans_m": float(t), "rot_deg": float(r),
            "fitness": float(reg.fitness), "rmse_m": float(reg.inlier_rmse)}
