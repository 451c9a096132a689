"""``mcloc make-bag``: a synthetic rosbag2 sequence of a camera moving through a scene.

Input: a folder written by ``mcloc make-scene`` (``mesh.glb``; ``scene.json`` with ``"kind"``
and ``"up"``; ``queries.json`` whose first entry gives ``K``, ``width``, ``height``, and whose
(ground-truth) camera centres outline where a camera can stand).

Motion (camera optical frame, OpenCV axes, no roll):
* ``street``: a straight drive along the main horizontal axis of the query centres, centred on
  them, with a gentle lateral sway (<= 0.3 m) and a slow yaw oscillation (+-6 deg);
* ``room`` (and other kinds): a slow elliptical loop through 80 % of the box spanned by the
  query centres, as many laps as the duration needs, looking along the direction of travel
  (+-6 deg yaw).
The path is reparameterised by arc length, so the centre moves at exactly ``speed_mps``, at the
median height of the query centres (about 1.5 m in the synthetic scenes).

Topics (see :mod:`mcloc_ros.bagio`): images rendered by :class:`mcloc_ros.render.Renderer` at
the true pose, then :func:`mcloc_ros.scenes.domain_shift`; CameraInfo per image;
/ground_truth per image; /odom at ``odom_rate_hz`` (default twice the image rate);
/prior_pose every ``prior_period_s`` at the nearest image stamp.

Odometry (``odom`` frame = ``map`` at the first stamp, so ``odom_from_cam(t0) =
map_from_cam(t0)``; child frame = camera optical frame): the true relative motion between
consecutive odometry stamps, with its translation scaled by ``1 + scale_error`` (one value per
bag) plus white noise, and its rotation turned by a constant heading drift about the up axis
plus white noise, integrated from the true first pose. Every term is multiplied by
``odom_drift`` (0 = exact odometry). Its pose covariance is a nominal estimate from the same
model that grows with distance and time.

Priors: ``map_from_cam`` of the true pose moved by a residual ``r ~ N(0, C)``, ``C =
diag(s_t^2, s_t^2, s_t^2, s_r^2, s_r^2, s_r^2)`` (isotropic, x y z rot_x rot_y rot_z), centre +
r[:3] and ``R = exp(r[3:]) R_true`` (fixed axes): exactly the parameterisation of the published
covariance, so priors are calibrated by construction.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..bagio import ODOM_FRAME, BagError, BagFrame, PoseStamp, Sequence, write_sequence
from ..geometry import Camera, invert_pose, look_at, up_vector
from ..odometry import OdomModel, noisy_priors, odom_twist_covariance, simulate_odometry

__all__ = ["MakeBagError", "OdomModel", "MakeBagReport", "SceneInfo", "load_scene_info", "camera_path",
           "simulate_odometry", "odom_twist_covariance", "noisy_priors", "main", "add_arguments", "run"]


class MakeBagError(ValueError):
    """A scene folder or an option of ``mcloc make-bag`` that cannot be used."""


@dataclass
class SceneInfo:
    """What make-bag needs from a scene folder: mesh path, kind, up axis, camera, and (N, 3)
    camera centres of the queries (ground truth where given)."""

    mesh: Path
    kind: str
    up: str
    camera: Camera
    centres: np.ndarray


@dataclass
class MakeBagReport:
    path: Path
    n_frames: int
    n_odom: int
    n_priors: int
    duration_s: float
    path_length_m: float
    render_s: float
    write_s: float
    bag_bytes: int
    odom_final_error_m: float
    scale_error: float
    heading_drift_deg_s: float
    extra: dict[str, Any] = field(default_factory=dict)


def load_scene_info(scene_dir: str | Path) -> SceneInfo:
    """Read mesh.glb / scene.json / queries.json of a make-scene folder; MakeBagError names
    the missing or malformed file."""
    from ..queries import QueryError, load_queries

    d = Path(scene_dir)
    mesh = d / "mesh.glb"
    if not mesh.is_file():
        raise MakeBagError(f"scene folder '{d}' has no mesh.glb (write one with `mcloc make-scene`)")
    try:
        meta = json.loads((d / "scene.json").read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise MakeBagError(f"cannot read '{d / 'scene.json'}': {err}") from err
    if not isinstance(meta, dict):
        raise MakeBagError(f"'{d / 'scene.json'}': expected an object with 'kind' and 'up'")
    kind = str(meta.get("kind", "unknown"))
    up = str(meta.get("up", "z"))
    try:
        up_vector(up)
    except ValueError as err:
        raise MakeBagError(f"'{d / 'scene.json'}': {err}") from err
    try:
        queries = load_queries(d / "queries.json")
    except QueryError as err:
        raise MakeBagError(str(err)) from err
    if not queries:
        raise MakeBagError(f"'{d / 'queries.json'}' holds no queries: need one for the camera and centres")
    centres = np.array([(q.gt_world_from_cam if q.gt_world_from_cam is not None else q.world_from_cam)[:3, 3]
                        for q in queries])
    return SceneInfo(mesh, kind, up, queries[0].camera, centres)


def _horizontal(up_v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.eye(3)[int(np.argmin(np.abs(up_v)))]
    e1 = np.cross(up_v, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up_v, e1)


def camera_path(
    kind: str, centres: np.ndarray, up: str, speed_mps: float, duration_s: float, rng: np.random.Generator,
) -> Callable[[np.ndarray], np.ndarray]:
    """A smooth camera path through the region of ``centres`` (N, 3): returns ``pose(t)``
    mapping (M,) seconds since start to (M, 4, 4) world_from_cam (OpenCV axes) whose centre
    moves at ``speed_mps`` along the path (see the module docstring)."""
    up_v = up_vector(up)
    c = np.asarray(centres, dtype=float).reshape(-1, 3)
    height = float(np.median(c @ up_v))
    e1, e2 = _horizontal(up_v)
    h2 = np.stack([c @ e1, c @ e2], -1)
    mean = h2.mean(0)
    cov = np.cov((h2 - mean).T) if len(h2) > 2 else np.eye(2)
    evals, evecs = np.linalg.eigh(cov)
    major, minor = evecs[:, 1], evecs[:, 0]
    sd_minor = np.sqrt(max(evals[0], 1e-6))
    length = speed_mps * duration_s
    yaw_amp, yaw_period = np.deg2rad(6.0), 7.0
    yaw_phase = rng.uniform(0, 2 * np.pi)

    if kind == "street":
        sign = rng.choice([-1.0, 1.0])
        sway = min(0.3, 0.5 * sd_minor)
        sway_period_m = 12.0
        u = np.linspace(-0.5 * length - 1.0, 0.5 * length + 1.0, max(2000, int(50 * length)))
        pts2 = (mean + sign * u[:, None] * major
                + sway * np.sin(2 * np.pi * u / sway_period_m + yaw_phase)[:, None] * minor)
        s_start = 1.0  # the path starts 1 m into the sampled curve
        inward_yaw, pitch = 0.0, 0.0
    else:
        # An ellipse inside the box of the query centres (they are known free space).
        lo, hi = h2.min(0), h2.max(0)
        mean = 0.5 * (lo + hi)
        major, minor = np.array([1.0, 0.0]), np.array([0.0, 1.0])
        a, b = (max(0.3, 0.4 * float(v)) for v in (hi - lo))
        circumference = np.pi * (3 * (a + b) - np.sqrt((3 * a + b) * (a + 3 * b)))  # Ramanujan
        laps = int(np.ceil(length / circumference)) + 1
        phi = np.linspace(0, 2 * np.pi * laps, max(2000, 400 * laps)) + rng.uniform(0, 2 * np.pi)
        pts2 = mean + a * np.cos(phi)[:, None] * major + b * np.sin(phi)[:, None] * minor
        s_start = 0.0
        inward_yaw, pitch = np.deg2rad(50.0), np.deg2rad(-8.0)
    seg = np.linalg.norm(np.diff(pts2, axis=0), axis=1)
    s_tab = np.concatenate([[0.0], np.cumsum(seg)])

    def at(s: np.ndarray) -> np.ndarray:
        x = np.interp(s, s_tab, pts2[:, 0])
        y = np.interp(s, s_tab, pts2[:, 1])
        return np.stack([x, y], -1)

    def pose(t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        s = s_start + speed_mps * t
        p2 = at(s)
        ds = 0.05
        tangent = at(s + ds) - at(s - ds)
        tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], -1)
        # On the loop, turn the view towards the inside so that it looks across the room.
        inward = np.sign(np.sum(normal * (mean - p2), axis=-1))[:, None]
        yaw = yaw_amp * np.sin(2 * np.pi * t / yaw_period + yaw_phase) + inward_yaw * inward[:, 0]
        cy, sy = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        look2 = cy * tangent + sy * normal
        eye = p2[:, :1] * e1 + p2[:, 1:] * e2 + height * up_v
        fwd = look2[:, :1] * e1 + look2[:, 1:] * e2 + np.tan(pitch) * up_v
        return look_at(eye, eye + fwd, up_v)

    return pose


def _dir_bytes(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def _check_options(frames: int, batch: int, rate_hz: float, speed_mps: float, prior_period_s: float,
                   prior_trans_std_m: float, prior_rot_std_deg: float, odom_drift: float, domain_shift: float,
                   odom_rate_hz: float | None) -> float:
    """MakeBagError for an option of :func:`main` out of its range; returns the odometry rate (Hz)."""
    for name, v in (("frames", frames), ("batch", batch)):
        if int(v) < 1:
            raise MakeBagError(f"{name} must be >= 1, got {v!r}")
    for name, v in (("rate_hz", rate_hz), ("speed_mps", speed_mps), ("prior_period_s", prior_period_s)):
        if not (v > 0 and np.isfinite(v)):
            raise MakeBagError(f"{name} must be a positive number, got {v!r}")
    for name, v in (("prior_trans_std_m", prior_trans_std_m), ("prior_rot_std_deg", prior_rot_std_deg),
                    ("odom_drift", odom_drift), ("domain_shift", domain_shift)):
        if not (v >= 0 and np.isfinite(v)):
            raise MakeBagError(f"{name} must be >= 0, got {v!r}")
    odom_rate = 2.0 * rate_hz if odom_rate_hz is None else float(odom_rate_hz)
    if not odom_rate > 0:
        raise MakeBagError(f"odom_rate_hz must be > 0, got {odom_rate_hz!r}")
    return odom_rate


def _render_images(mesh: Path, camera: Camera, T_img: np.ndarray, frames: int, batch: int,
                   shift_rng: np.random.Generator, domain_shift: float, progress: bool
                   ) -> tuple[list[np.ndarray], float]:
    """Render the (N, 4, 4) world_from_cam poses ``T_img`` in batches, then the domain shift;
    returns the (H, W, 3) images and the seconds it took."""
    from tqdm import tqdm

    from ..render import Renderer
    from ..scenes import domain_shift as shift

    t_r = time.perf_counter()
    rgbs: list[np.ndarray] = []
    renderer = Renderer(mesh)
    try:
        with tqdm(total=frames, desc="make-bag render", unit="frame", disable=not progress) as bar:
            for i in range(0, frames, batch):
                res = renderer.render(invert_pose(T_img[i:i + batch]), camera)
                for rgb in res.rgb:
                    rgbs.append(shift(rgb, shift_rng, strength=domain_shift) if domain_shift > 0 else rgb)
                bar.update(len(res.rgb))
    finally:
        renderer.close()
    render_s = time.perf_counter() - t_r
    return rgbs, render_s


def main(
    scene: str | Path,
    out: str | Path,
    storage: str = "mcap",
    frames: int = 60,
    rate_hz: float = 5.0,
    speed_mps: float = 1.2,
    prior_period_s: float = 2.0,
    prior_trans_std_m: float = 0.5,
    prior_rot_std_deg: float = 5.0,
    odom_drift: float = 1.0,
    odom_rate_hz: float | None = None,
    odom_model: OdomModel = OdomModel(),
    seed: int = 0,
    image_format: str = "raw",
    width: int | None = None,
    height: int | None = None,
    domain_shift: float = 1.0,
    start_time_s: float = 1_700_000_000.0,
    overwrite: bool = False,
    progress: bool = True,
    batch: int = 8,
) -> MakeBagReport:
    """Render and write the bag (see the module docstring); returns a MakeBagReport.
    Raises MakeBagError for a bad scene folder or option, BagError when ``out`` exists."""
    out = Path(out)
    odom_rate = _check_options(frames, batch, rate_hz, speed_mps, prior_period_s, prior_trans_std_m,
                               prior_rot_std_deg, odom_drift, domain_shift, odom_rate_hz)
    if out.exists() and not overwrite:
        raise BagError(f"bag '{out}' exists already; pass --overwrite to replace it")
    info = load_scene_info(scene)
    camera = info.camera
    if width is not None or height is not None:
        w = int(width) if width is not None else round(camera.width * int(height) / camera.height)
        h = int(height) if height is not None else round(camera.height * int(width) / camera.width)
        camera = camera.scaled(w, h)

    rng = np.random.default_rng(seed)
    path_rng, odom_rng, prior_rng, shift_rng = rng.spawn(4)
    t_img = np.arange(frames) / rate_hz
    duration = float(t_img[-1])
    t_odom = np.arange(int(np.floor(duration * odom_rate + 1e-9)) + 1) / odom_rate
    pose = camera_path(info.kind, info.centres, info.up, speed_mps, duration, path_rng)
    T_img = pose(t_img)
    T_odom_true = pose(t_odom)
    odom_T, odom_cov, drawn = simulate_odometry(T_odom_true, t_odom, info.up, odom_rng, odom_model, odom_drift)
    k_prior = np.unique(np.round(np.arange(0.0, duration + 1e-9, prior_period_s) * rate_hz).astype(int))
    k_prior = k_prior[k_prior < frames]
    prior_T, prior_C = noisy_priors(T_img[k_prior], prior_trans_std_m, prior_rot_std_deg, prior_rng)

    t0_ns = int(round(start_time_s * 1e9))
    img_ns = t0_ns + np.round(t_img * 1e9).astype(np.int64)
    odom_ns = t0_ns + np.round(t_odom * 1e9).astype(np.int64)

    rgbs, render_s = _render_images(info.mesh, camera, T_img, frames, batch, shift_rng, domain_shift, progress)

    twist_cov = odom_twist_covariance(odom_model, drawn, speed_mps * (1.0 + drawn["scale_error"]), odom_rate, odom_drift)
    seq = Sequence(
        frames=[BagFrame(int(s), np.ascontiguousarray(rgb, dtype=np.uint8), camera, T)
                for s, rgb, T in zip(img_ns, rgbs, T_img)],
        odom=[PoseStamp(int(s), T, C, ODOM_FRAME) for s, T, C in zip(odom_ns, odom_T, odom_cov)],
        priors=[PoseStamp(int(img_ns[k]), T, prior_C) for k, T in zip(k_prior, prior_T)],
        ground_truth=[PoseStamp(int(s), T) for s, T in zip(img_ns, T_img)],
    )
    t_w = time.perf_counter()
    write_sequence(out, seq, storage=storage, image_format=image_format, overwrite=overwrite,  # type: ignore[arg-type]
                   odom_twist_covariance=twist_cov)
    write_s = time.perf_counter() - t_w
    length = float(np.sum(np.linalg.norm(np.diff(T_odom_true[:, :3, 3], axis=0), axis=1)))
    return MakeBagReport(
        path=out, n_frames=frames, n_odom=len(t_odom), n_priors=len(k_prior), duration_s=duration,
        path_length_m=length, render_s=render_s, write_s=write_s, bag_bytes=_dir_bytes(out),
        odom_final_error_m=float(np.linalg.norm(odom_T[-1, :3, 3] - T_odom_true[-1, :3, 3])),
        scale_error=drawn["scale_error"], heading_drift_deg_s=drawn["heading_drift_deg_s"],
        extra={"kind": info.kind, "camera": [camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height]},
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", type=Path, required=True, help="folder written by `mcloc make-scene`")
    parser.add_argument("--out", type=Path, required=True, help="output rosbag2 folder")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    parser.add_argument("--frames", type=int, default=60, help="number of images")
    parser.add_argument("--rate-hz", type=float, default=5.0, help="image rate")
    parser.add_argument("--speed-mps", type=float, default=1.2, help="camera speed along the path")
    parser.add_argument("--prior-period-s", type=float, default=2.0, help="one /prior_pose every this many s")
    parser.add_argument("--prior-trans-std-m", type=float, default=0.5, help="prior position noise std (per axis)")
    parser.add_argument("--prior-rot-std-deg", type=float, default=5.0, help="prior rotation noise std (per axis)")
    parser.add_argument("--odom-drift", type=float, default=1.0,
                        help="multiplier of the odometry error model (scale error 1-3 %%, heading drift "
                        "0.05 deg/s, white noise); 0 = exact odometry")
    parser.add_argument("--odom-rate-hz", type=float, default=None, help="odometry rate (default 2x image rate)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--image-format", choices=("raw", "jpeg", "png"), default="raw")
    parser.add_argument("--width", type=int, default=None, help="render width (intrinsics scaled)")
    parser.add_argument("--height", type=int, default=None, help="render height (intrinsics scaled)")
    parser.add_argument("--domain-shift", type=float, default=1.0, help="strength of scenes.domain_shift (0 = off)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing bag")


def run(args: argparse.Namespace) -> int:
    try:
        rep = main(args.scene, args.out, storage=args.storage, frames=args.frames, rate_hz=args.rate_hz,
                   speed_mps=args.speed_mps, prior_period_s=args.prior_period_s,
                   prior_trans_std_m=args.prior_trans_std_m, prior_rot_std_deg=args.prior_rot_std_deg,
                   odom_drift=args.odom_drift, odom_rate_hz=args.odom_rate_hz, seed=args.seed,
                   image_format=args.image_format, width=args.width, height=args.height,
                   domain_shift=args.domain_shift, overwrite=args.overwrite, progress=True)
    except (MakeBagError, BagError) as err:
        print(f"mcloc make-bag: error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {rep.path}: {rep.n_frames} images, {rep.n_odom} odometry, {rep.n_priors} priors over "
          f"{rep.duration_s:.1f} s, path {rep.path_length_m:.1f} m, {rep.bag_bytes / 1e6:.1f} MB; "
          f"render {1e3 * rep.render_s / rep.n_frames:.1f} ms/frame, write {1e3 * rep.write_s / rep.n_frames:.1f} "
          f"ms/frame; odometry drift {rep.odom_final_error_m:.2f} m at the end "
          f"(scale {100 * rep.scale_error:+.1f} %, heading {rep.heading_drift_deg_s:+.2f} deg/s)")
    return 0
