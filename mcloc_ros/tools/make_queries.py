"""``mcloc make-queries``: queries, ground truth and a bag from held-out RGB-D frames.

From the frames listed as held out in a ``mcloc mesh-from-rgbd`` sidecar (MESH.ply.json),
SUN3D or TUM RGB-D layout (detected; must match the sidecar's): OUT/queries.json (``mcloc
refine`` format, plus ``gt_world_from_cam``, ``name``, ``stamp``, ``up_axis`` and, unless
``prior_covariance=False``, ``prior_covariance`` per query), OUT/images/*.png resized to
``width x height``, OUT/gt.tum and OUT/initial.tum (TUM trajectories, stamps in seconds:
TUM's own, SUN3D frame number / rate), OUT/info.json (settings, layout, realised start
errors) and, with ``bag=True``, OUT/bag (rosbag2: images, camera info, priors, ground truth;
with ``bag_odom_drift`` also /odom, a drifting odometry of the camera over every posed frame of
the sequence, the error model of ``mcloc make-bag`` scaled by the value; with
``bag_prior_every=N`` a prior on every N-th held-out frame only, as a retrieval node that
answers now and then).

Initial poses, one of:
* exact offsets: the true pose moved by exactly ``trans_m`` and rotated by exactly
  ``rot_deg`` (:func:`mcloc_ros.geometry.offset_poses`, seeded), the vertical part of the move
  Gaussian with the prior covariance's vertical std (``gaussian_vertical``: until 2026-12-17
  the scaled direction put some starts, the first of every set among them, beyond the
  covariance's 99.9 % bound, where a correct landing fails the prior gate);
* retrieval-like (``prior_from_neighbour_s=S``): the pose of the fused (mapping) frame
  nearest in time to S seconds before or after the query (direction drawn per query,
  seeded; the other one where the sequence ends), as an image-retrieval prior would give.
  The prior covariance is then matched to the set's median realised start error.
"""
from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np

from ..geometry import Camera, offset_poses, pose_errors, up_vector
from ..metrics import write_tum
from ..queries import Query, pose_to_json, save_queries
from ..rgbd import SUN3D_RATE_HZ, RGBDError, estimate_up_axis, load_sequence, read_intrinsics

__all__ = ["add_arguments", "run", "main", "prior_covariance", "neighbour_priors", "SUN3D_RATE_HZ"]


def prior_covariance(trans_m: float, rot_deg: float, up: str, vert_ratio: float = 0.1) -> np.ndarray:
    """(6, 6) covariance (x, y, z, rot_x, rot_y, rot_z; m^2, rad^2) matching an offset of
    ``trans_m`` (mostly horizontal, vertical std ``vert_ratio`` of horizontal) and ``rot_deg``
    about a random axis: the std per horizontal axis is trans_m / sqrt(2), per rotation axis
    rot / sqrt(3), so that the expected norms equal the offsets."""
    u = up_vector(up)
    s_h = trans_m / np.sqrt(2.0)
    P_up = np.outer(u, u)
    cov_t = s_h ** 2 * (np.eye(3) - P_up) + (vert_ratio * s_h) ** 2 * P_up
    s_r = np.deg2rad(rot_deg) / np.sqrt(3.0)
    cov = np.zeros((6, 6))
    cov[:3, :3] = cov_t
    cov[3:, 3:] = s_r ** 2 * np.eye(3)
    # Keep it invertible when trans_m or rot_deg is zero.
    return cov + 1e-12 * np.eye(6)


def neighbour_priors(query_stamps_s: np.ndarray, map_stamps_s: np.ndarray, offset_s: float,
                     rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """For each query stamp (Q,), the index into ``map_stamps_s`` (M,) of the mapping frame
    nearest to ``stamp -offset_s`` or ``stamp + offset_s`` (direction drawn per query; the
    other direction where the first target lies beyond the map's span), and the realised
    time offsets map - query (Q,) in seconds."""
    q = np.asarray(query_stamps_s, dtype=float)
    m = np.asarray(map_stamps_s, dtype=float)
    if m.size == 0:
        raise RGBDError("no fused (mapping) frames to take neighbour priors from")
    if not offset_s > 0:
        raise ValueError(f"prior_from_neighbour_s must be positive, got {offset_s}")
    sign = np.where(rng.random(q.size) < 0.5, -1.0, 1.0)
    target = q + sign * offset_s
    beyond = (target < m.min()) | (target > m.max())
    target = np.where(beyond, q - sign * offset_s, target)
    idx = np.argmin(np.abs(m[None, :] - target[:, None]), axis=1)
    return idx, m[idx] - q


def _resize(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    from PIL import Image

    if (rgb.shape[1], rgb.shape[0]) == (width, height):
        return rgb
    return np.asarray(Image.fromarray(rgb).resize((width, height), Image.Resampling.BOX))


def main(frames: str | Path | None, mesh_info: str | Path, out: str | Path, trans_m: float = 0.3,
         rot_deg: float = 10.0, seed: int = 0, width: int = 320, height: int = 240,
         up_axis: str = "auto", bag: bool = False, rate_hz: float | None = None,
         intrinsics: str | Path | None = None, with_prior_covariance: bool = True,
         prior_from_neighbour_s: float | None = None, bag_odom_drift: float | None = None,
         bag_prior_every: int = 1, overwrite: bool = False, progress: bool = True) -> dict:
    """Write the queries of the held-out frames of ``mesh_info`` into ``out``; returns info.

    ``frames`` None: the sidecar's ``frames_dir``. ``rate_hz``: SUN3D stamps (default
    30 Hz; TUM frames have their own). ``with_prior_covariance=False`` writes no
    ``prior_covariance`` (and all-zero = unknown covariances in the bag's priors), as a user
    with a retrieval prior runs it. ``prior_from_neighbour_s``: retrieval-like starts (see
    the module docstring) instead of the exact ``trans_m`` / ``rot_deg`` offsets.
    ``bag_odom_drift``: /odom in the bag (None: none; 0: exact; 1: make-bag's error model);
    ``bag_prior_every``: priors on every N-th held-out frame of the bag (the queries keep all)."""
    from PIL import Image
    from tqdm import tqdm

    out = Path(out)
    mesh_info = Path(mesh_info)
    if trans_m < 0 or rot_deg < 0:
        raise ValueError(f"offsets must be >= 0, got trans_m={trans_m}, rot_deg={rot_deg}")
    if width <= 0 or height <= 0:
        raise ValueError(f"invalid output size {width}x{height}")
    if rate_hz is not None and not rate_hz > 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    if prior_from_neighbour_s is not None and not prior_from_neighbour_s > 0:
        raise ValueError(f"prior_from_neighbour_s must be positive seconds, got {prior_from_neighbour_s}")
    if bag_odom_drift is not None and not (bag_odom_drift >= 0 and np.isfinite(bag_odom_drift)):
        raise ValueError(f"bag_odom_drift must be a finite value >= 0, got {bag_odom_drift}")
    if int(bag_prior_every) != bag_prior_every or bag_prior_every < 1:
        raise ValueError(f"bag_prior_every must be an integer >= 1, got {bag_prior_every}")
    try:
        info_in = json.loads(mesh_info.read_text())
        held_names = list(info_in["held_out_frames"])
    except OSError as err:
        raise RGBDError(f"cannot read mesh info '{mesh_info}': {err}") from err
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise RGBDError(f"mesh info '{mesh_info}' has no 'held_out_frames' list: {err}") from err
    if not held_names:
        raise RGBDError(f"mesh info '{mesh_info}' lists no held-out frames (fuse with --exclude-every N)")
    if frames is None:
        if not info_in.get("frames_dir"):
            raise RGBDError(f"mesh info '{mesh_info}' names no frames_dir; pass the frames folder (--frames)")
        frames = info_in["frames_dir"]
    qpath = out / "queries.json"
    if qpath.exists() and not overwrite:
        raise FileExistsError(f"'{qpath}' exists; pass --overwrite to replace it")

    seq = load_sequence(frames, rate_hz=rate_hz)
    if info_in.get("layout") and info_in["layout"] != seq.layout:
        raise RGBDError(f"'{frames}' is a {seq.layout} folder but mesh info '{mesh_info}' was fused from a "
                        f"{info_in['layout']} folder")
    all_frames = seq.frames
    by_name = {f.name: f for f in all_frames}
    missing = [n for n in held_names if n not in by_name]
    if missing:
        raise RGBDError(f"held-out frame {missing[0]!r} of '{mesh_info}' is not in '{frames}'")
    held = sorted((by_name[n] for n in held_names), key=lambda f: f.stamp_s)
    if intrinsics:
        k_path = Path(intrinsics)
    elif info_in.get("intrinsics"):
        k_path = Path(info_in["intrinsics"])
    elif seq.intrinsics is not None:
        k_path = seq.intrinsics
    else:
        raise RGBDError(f"no intrinsics: mesh info '{mesh_info}' names none and '{frames}' has no "
                        "camera-intrinsics.txt in or beside it (pass --intrinsics)")
    K = read_intrinsics(k_path)

    if up_axis == "auto":
        up = info_in.get("up_axis") or estimate_up_axis(np.stack([f.world_from_cam() for f in all_frames]))[0]
    else:
        up_vector(up_axis)  # validates
        up = up_axis
    gt = np.stack([f.world_from_cam() for f in held])
    stamps = np.array([f.stamp_s for f in held])
    rng = np.random.default_rng(seed)
    neighbour = None
    if prior_from_neighbour_s is None:
        init = offset_poses(gt, rng, trans_m, rot_deg, up=up, gaussian_vertical=True)
        cov = prior_covariance(trans_m, rot_deg, up)
    else:
        fused_names = [n for n in info_in.get("fused_frames", []) if n in by_name]
        if not fused_names:
            raise RGBDError(f"mesh info '{mesh_info}' lists no fused frames of '{frames}' to take neighbour "
                            "priors from")
        fused = sorted((by_name[n] for n in fused_names), key=lambda f: f.stamp_s)
        idx, dt = neighbour_priors(stamps, np.array([f.stamp_s for f in fused]), prior_from_neighbour_s, rng)
        init = np.stack([fused[i].world_from_cam() for i in idx])
        te, re = pose_errors(init, gt)
        cov = prior_covariance(float(np.median(te)), float(np.median(re)), up)
        neighbour = {"offset_s": float(prior_from_neighbour_s), "frames": [fused[i].name for i in idx],
                     "dt_s": dt.tolist()}
    t_err, r_err = pose_errors(init, gt)

    img_dir = out / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    queries, bag_frames = [], []
    for k, (f, T0, Tgt) in enumerate(tqdm(list(zip(held, init, gt)), desc="queries", unit="frame",
                                          disable=not progress)):
        rgb = f.color()
        cam = Camera.from_K(K, rgb.shape[1], rgb.shape[0]).scaled(width, height)
        small = _resize(rgb, width, height)
        img_path = img_dir / f"{f.name}.png"
        Image.fromarray(small).save(img_path)
        extra = {"name": f.name, "stamp": float(f.stamp_s), "gt_world_from_cam": pose_to_json(Tgt), "up_axis": up}
        if neighbour is not None:
            extra["prior_frame"] = neighbour["frames"][k]
        if with_prior_covariance:
            extra["prior_covariance"] = [float(v) for v in cov.ravel()]
        queries.append(Query(img_path, cam, T0, extra))
        bag_frames.append((small, cam))
    save_queries(qpath, queries)
    write_tum(out / "gt.tum", stamps, gt)
    write_tum(out / "initial.tum", stamps, init)

    mesh_path = mesh_info.parent / info_in.get("mesh", mesh_info.name[:-len(".json")])
    info = {
        "queries": qpath.name, "gt_tum": "gt.tum", "initial_tum": "initial.tum",
        "mesh": str(mesh_path.resolve()), "layout": seq.layout, "frames_dir": str(Path(frames).resolve()),
        "intrinsics": str(k_path.resolve()), "n_queries": len(held), "names": [f.name for f in held],
        "start": "neighbour" if neighbour else "offset",
        "trans_m": None if neighbour else trans_m, "rot_deg": None if neighbour else rot_deg,
        "neighbour": neighbour,
        "start_trans_m": {"median": float(np.median(t_err)), "max": float(np.max(t_err)), "all": t_err.tolist()},
        "start_rot_deg": {"median": float(np.median(r_err)), "max": float(np.max(r_err)), "all": r_err.tolist()},
        "prior_covariance": with_prior_covariance, "seed": seed, "width": width, "height": height,
        "up_axis": up, "rate_hz": seq.stats.get("rate_hz"), "frames": seq.stats, "bag": None,
    }
    if bag:
        from ..bagio import BagFrame, PoseStamp, Sequence, write_sequence

        ns = [_stamp_ns(f, seq.layout) for f in held]
        prior_cov = cov if with_prior_covariance else None
        every = int(bag_prior_every)
        odom, twist_cov = [], None
        if bag_odom_drift is not None:
            from ..bagio import ODOM_FRAME
            from .make_bag import OdomModel, odom_twist_covariance, simulate_odometry

            # The camera's odometry over every posed frame (fused and held out, in stamp
            # order): the odometry's own rate is the sequence's frame rate.
            posed = sorted(all_frames, key=lambda f: f.stamp_s)
            T_true = np.stack([f.world_from_cam() for f in posed])
            t_s = np.array([f.stamp_s for f in posed])
            model = OdomModel()
            odom_T, odom_C, drawn = simulate_odometry(T_true, t_s, up, np.random.default_rng([seed, 1]), model,
                                                      float(bag_odom_drift))
            odom = [PoseStamp(_stamp_ns(f, seq.layout), T, C, ODOM_FRAME) for f, T, C in zip(posed, odom_T, odom_C)]
            rate = (len(t_s) - 1) / max(float(t_s[-1] - t_s[0]), 1e-9)
            speed = float(np.sum(np.linalg.norm(np.diff(T_true[:, :3, 3], axis=0), axis=1))) / max(
                float(t_s[-1] - t_s[0]), 1e-9)
            d = float(bag_odom_drift)
            twist_cov = odom_twist_covariance(model, drawn, speed, rate, d)
            info["bag_odom"] = {"drift": d, "n": len(odom), "rate_hz": rate, **drawn,
                                "final_error_m": float(np.linalg.norm(odom_T[-1, :3, 3] - T_true[-1, :3, 3]))}
        seq_out = Sequence(
            frames=[BagFrame(n, rgb, cam, Tg) for n, (rgb, cam), Tg in zip(ns, bag_frames, gt)],
            odom=odom,
            priors=[PoseStamp(n, T, prior_cov) for k, (n, T) in enumerate(zip(ns, init)) if k % every == 0],
            ground_truth=[PoseStamp(n, T) for n, T in zip(ns, gt)],
        )
        write_sequence(out / "bag", seq_out, storage="mcap", overwrite=overwrite, odom_twist_covariance=twist_cov)
        info["bag"] = "bag"
        info["bag_prior_every"] = every
    (out / "info.json").write_text(json.dumps(info, indent=1))
    return info


def _stamp_ns(frame, layout: str) -> int:
    """Integer nanoseconds of a frame's stamp; TUM stamps from their decimal text (no float
    rounding at 1e9 s), SUN3D from number / rate."""
    name = frame.name
    if layout == "tum" and re.fullmatch(r"\d+(\.\d+)?", name):
        whole, _, frac = name.partition(".")
        return int(whole) * 1_000_000_000 + int((frac + "000000000")[:9])
    return int(round(frame.stamp_s * 1e9))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", default=None,
                        help="the SUN3D or TUM RGB-D folder the mesh was fused from (default: the mesh info's)")
    parser.add_argument("--mesh-info", required=True, help="MESH.ply.json written by mcloc mesh-from-rgbd")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--trans-m", type=float, default=None, help="initial translation error (exact), metres (0.3)")
    parser.add_argument("--rot-deg", type=float, default=None, help="initial rotation error (exact), degrees (10)")
    parser.add_argument("--prior-from-neighbour-s", type=float, default=None, metavar="S",
                        help="retrieval-like starts instead: the pose of the fused frame nearest to S seconds "
                             "before or after each query")
    parser.add_argument("--no-prior-covariance", action="store_true",
                        help="write no prior_covariance (bag priors: unknown covariance), as from a retrieval prior")
    parser.add_argument("--seed", type=int, default=0, help="seed of the perturbation directions")
    parser.add_argument("--width", type=int, default=320, help="query image width (pixels)")
    parser.add_argument("--height", type=int, default=240, help="query image height (pixels)")
    parser.add_argument("--up-axis", default="auto",
                        help="world vertical: x, y, z, -x, -y, -z, or auto (from the camera poses)")
    parser.add_argument("--rate-hz", type=float, default=None,
                        help=f"SUN3D only: frame rate turning frame numbers into stamps (default {SUN3D_RATE_HZ:g} Hz)")
    parser.add_argument("--intrinsics", default=None, help="3x3 K file (default: the one in the mesh info)")
    parser.add_argument("--bag", action="store_true", help="also write a rosbag2 (mcap) of the held-out frames")
    parser.add_argument("--bag-odom-drift", type=float, default=None, metavar="D",
                        help="also write /odom into the bag: the camera's drifting odometry over every posed frame, "
                             "make-bag's error model times D (0: exact; default: no odometry)")
    parser.add_argument("--bag-prior-every", type=int, default=1, metavar="N",
                        help="a prior on every N-th held-out frame of the bag only (default 1: every frame)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if args.prior_from_neighbour_s is not None and (args.trans_m is not None or args.rot_deg is not None):
        print("mcloc make-queries: error: --prior-from-neighbour-s replaces --trans-m / --rot-deg; give one or the other")
        return 2
    try:
        info = main(args.frames, args.mesh_info, args.out,
                    trans_m=0.3 if args.trans_m is None else args.trans_m,
                    rot_deg=10.0 if args.rot_deg is None else args.rot_deg,
                    seed=args.seed, width=args.width, height=args.height, up_axis=args.up_axis,
                    bag=args.bag, rate_hz=args.rate_hz, intrinsics=args.intrinsics,
                    with_prior_covariance=not args.no_prior_covariance,
                    prior_from_neighbour_s=args.prior_from_neighbour_s,
                    bag_odom_drift=args.bag_odom_drift, bag_prior_every=args.bag_prior_every,
                    overwrite=args.overwrite, progress=not args.no_progress)
    except (RGBDError, ValueError, FileExistsError, ImportError) as err:
        print(f"mcloc make-queries: error: {err}")
        return 1
    st, sr = info["start_trans_m"], info["start_rot_deg"]
    start = (f"neighbour priors {info['neighbour']['offset_s']:g} s away" if info["neighbour"]
             else f"exact offsets {info['trans_m']} m / {info['rot_deg']} deg")
    print(f"wrote {info['n_queries']} queries ({info['layout']} layout) to {Path(args.out) / 'queries.json'} "
          f"(up axis {info['up_axis']}; {start}: start error median {100 * st['median']:.1f} cm / "
          f"{sr['median']:.1f} deg, max {100 * st['max']:.1f} cm / {sr['max']:.1f} deg; "
          + ("with" if info["prior_covariance"] else "without") + " prior covariance)"
          + (", bag" if info["bag"] else ""))
    return 0
