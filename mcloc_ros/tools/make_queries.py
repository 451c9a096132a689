"""``mcloc make-queries``: queries, ground truth and a bag from held-out RGB-D frames.

From the frames listed as held out in a ``mcloc mesh-from-rgbd`` sidecar (MESH.ply.json):
OUT/queries.json (``mcloc refine`` format, plus ``gt_world_from_cam``, ``name``, ``up_axis``
and ``prior_covariance`` per query), OUT/images/*.png resized to ``width x height``,
OUT/gt.tum and OUT/initial.tum (TUM trajectories), OUT/info.json (settings, mesh path, up
axis) and, with ``bag=True``, OUT/bag (rosbag2: images, camera info, priors, ground truth).
Initial poses are the true poses moved by exactly ``trans_m`` and rotated by exactly
``rot_deg`` (:func:`mcloc_ros.geometry.offset_poses`, seeded).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..geometry import Camera, offset_poses, up_vector
from ..metrics import write_tum
from ..queries import Query, pose_to_json, save_queries
from ..rgbd import RGBDError, estimate_up_axis, list_frames, read_intrinsics

__all__ = ["add_arguments", "run", "main", "prior_covariance", "SUN3D_RATE_HZ"]

# SUN3D was captured with an ASUS Xtion at its nominal 30 Hz; frame numbers are consecutive.
SUN3D_RATE_HZ = 30.0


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


def _resize(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    from PIL import Image

    if (rgb.shape[1], rgb.shape[0]) == (width, height):
        return rgb
    return np.asarray(Image.fromarray(rgb).resize((width, height), Image.Resampling.BOX))


def main(frames: str | Path, mesh_info: str | Path, out: str | Path, trans_m: float = 0.3,
         rot_deg: float = 10.0, seed: int = 0, width: int = 320, height: int = 240,
         up_axis: str = "auto", bag: bool = False, rate_hz: float = SUN3D_RATE_HZ,
         intrinsics: str | Path | None = None, overwrite: bool = False, progress: bool = True) -> dict:
    """Write the queries of the held-out frames of ``mesh_info`` into ``out``; returns info."""
    from PIL import Image
    from tqdm import tqdm

    out = Path(out)
    mesh_info = Path(mesh_info)
    if trans_m < 0 or rot_deg < 0:
        raise ValueError(f"offsets must be >= 0, got trans_m={trans_m}, rot_deg={rot_deg}")
    if width <= 0 or height <= 0:
        raise ValueError(f"invalid output size {width}x{height}")
    if rate_hz <= 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    try:
        info_in = json.loads(mesh_info.read_text())
        held_names = list(info_in["held_out_frames"])
    except OSError as err:
        raise RGBDError(f"cannot read mesh info '{mesh_info}': {err}") from err
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise RGBDError(f"mesh info '{mesh_info}' has no 'held_out_frames' list: {err}") from err
    if not held_names:
        raise RGBDError(f"mesh info '{mesh_info}' lists no held-out frames (fuse with --exclude-every N)")
    qpath = out / "queries.json"
    if qpath.exists() and not overwrite:
        raise FileExistsError(f"'{qpath}' exists; pass --overwrite to replace it")

    all_frames = list_frames(frames)
    by_name = {f.name: f for f in all_frames}
    missing = [n for n in held_names if n not in by_name]
    if missing:
        raise RGBDError(f"held-out frame {missing[0]!r} of '{mesh_info}' is not in '{frames}'")
    held = sorted((by_name[n] for n in held_names), key=lambda f: f.index)
    k_path = Path(intrinsics) if intrinsics else Path(info_in.get("intrinsics", Path(frames).parent / "camera-intrinsics.txt"))
    K = read_intrinsics(k_path)

    if up_axis == "auto":
        up = info_in.get("up_axis") or estimate_up_axis(np.stack([f.world_from_cam() for f in all_frames]))[0]
    else:
        up_vector(up_axis)  # validates
        up = up_axis
    gt = np.stack([f.world_from_cam() for f in held])
    init = offset_poses(gt, np.random.default_rng(seed), trans_m, rot_deg, up=up)
    cov = prior_covariance(trans_m, rot_deg, up)
    stamps = np.array([f.index / rate_hz for f in held])

    img_dir = out / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    queries, bag_frames = [], []
    for f, T0, Tgt in tqdm(list(zip(held, init, gt)), desc="queries", unit="frame", disable=not progress):
        rgb = f.color()
        cam = Camera.from_K(K, rgb.shape[1], rgb.shape[0]).scaled(width, height)
        small = _resize(rgb, width, height)
        img_path = img_dir / f"{f.name}.png"
        Image.fromarray(small).save(img_path)
        queries.append(Query(img_path, cam, T0, {
            "name": f.name, "gt_world_from_cam": pose_to_json(Tgt), "up_axis": up,
            "prior_covariance": [float(v) for v in cov.ravel()]}))
        bag_frames.append((small, cam))
    save_queries(qpath, queries)
    write_tum(out / "gt.tum", stamps, gt)
    write_tum(out / "initial.tum", stamps, init)

    mesh_path = mesh_info.parent / info_in.get("mesh", mesh_info.name[:-len(".json")])
    info = {
        "queries": qpath.name, "gt_tum": "gt.tum", "initial_tum": "initial.tum",
        "mesh": str(mesh_path.resolve()), "frames_dir": str(Path(frames).resolve()),
        "intrinsics": str(k_path.resolve()), "n_queries": len(held), "names": [f.name for f in held],
        "trans_m": trans_m, "rot_deg": rot_deg, "seed": seed, "width": width, "height": height,
        "up_axis": up, "rate_hz": rate_hz, "bag": None,
    }
    if bag:
        from ..bagio import BagFrame, PoseStamp, Sequence, write_sequence

        ns = [int(round(s * 1e9)) for s in stamps]
        seq = Sequence(
            frames=[BagFrame(n, rgb, cam, Tg) for n, (rgb, cam), Tg in zip(ns, bag_frames, gt)],
            priors=[PoseStamp(n, T, cov) for n, T in zip(ns, init)],
            ground_truth=[PoseStamp(n, T) for n, T in zip(ns, gt)],
        )
        write_sequence(out / "bag", seq, storage="mcap", overwrite=overwrite)
        info["bag"] = "bag"
    (out / "info.json").write_text(json.dumps(info, indent=1))
    return info


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", required=True, help="the SUN3D-layout frame folder the mesh was fused from")
    parser.add_argument("--mesh-info", required=True, help="MESH.ply.json written by mcloc mesh-from-rgbd")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--trans-m", type=float, default=0.3, help="initial translation error (exact), metres")
    parser.add_argument("--rot-deg", type=float, default=10.0, help="initial rotation error (exact), degrees")
    parser.add_argument("--seed", type=int, default=0, help="seed of the perturbation directions")
    parser.add_argument("--width", type=int, default=320, help="query image width (pixels)")
    parser.add_argument("--height", type=int, default=240, help="query image height (pixels)")
    parser.add_argument("--up-axis", default="auto",
                        help="world vertical: x, y, z, -x, -y, -z, or auto (from the camera poses)")
    parser.add_argument("--rate-hz", type=float, default=SUN3D_RATE_HZ,
                        help="frame rate turning frame numbers into stamps (SUN3D: 30 Hz)")
    parser.add_argument("--intrinsics", default=None, help="3x3 K file (default: the one in the mesh info)")
    parser.add_argument("--bag", action="store_true", help="also write a rosbag2 (mcap) of the held-out frames")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    try:
        info = main(args.frames, args.mesh_info, args.out, trans_m=args.trans_m, rot_deg=args.rot_deg,
                    seed=args.seed, width=args.width, height=args.height, up_axis=args.up_axis,
                    bag=args.bag, rate_hz=args.rate_hz, intrinsics=args.intrinsics,
                    overwrite=args.overwrite, progress=not args.no_progress)
    except (RGBDError, ValueError, FileExistsError, ImportError) as err:
        print(f"mcloc make-queries: error: {err}")
        return 1
    print(f"wrote {info['n_queries']} queries to {Path(args.out) / 'queries.json'} (up axis {info['up_axis']}, "
          f"start error {info['trans_m']} m / {info['rot_deg']} deg)" + (", bag" if info["bag"] else ""))
    return 0
