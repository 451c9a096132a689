"""``mcloc refine-bag``: localize every frame of a bag offline, deterministically, no ROS graph.

The bag is read with :func:`mcloc_ros.bagio.read_sequence` and fed to the same
:class:`mcloc_ros.tracker.Tracker` the node uses, in stamp order: odometry and priors up to
each image stamp (plus the prior tolerance, as the node would have them by then), then the
image. Writes ``OUT/poses.tum`` (published poses: stamp, position, quaternion xyzw of the
camera optical frame in map), ``OUT/results.json`` (one entry per frame) and
``OUT/refine_bag.png`` (score and time per frame).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..render.base import BACKENDS
from ..tracker import DEFAULT_TRACKING_PRESET, FrameOutcome, InputError, Tracker, TrackerConf, build_refiner_confs

__all__ = ["main", "outcome_to_json", "add_arguments", "run"]

_OUTPUTS = ("poses.tum", "results.json", "refine_bag.png")


def outcome_to_json(o: FrameOutcome) -> dict[str, Any]:
    """One frame's entry of results.json."""
    res = o.result
    entry: dict[str, Any] = {
        "stamp_ns": int(o.stamp_ns),
        "stamp": o.stamp_ns * 1e-9,
        "status": o.status,
        "reason": o.reason,
        "state": o.state.value,
        "carried": bool(o.carried),
        "preset": o.preset,
        "prior_source": o.prior_source,
        "seconds": float(o.seconds),
        "score": float(res.score) if res is not None else None,
        "initial_score": float(res.initial_score) if res is not None else None,
        "converged": bool(res.converged) if res is not None else False,
        "refiner_reason": getattr(res, "reason", "") if res is not None else "",
        "steps": int(res.steps) if res is not None else 0,
        "candidates": int(res.n_candidates) if res is not None else 0,
        "covariance": [float(v) for v in o.covariance.reshape(-1)] if o.covariance is not None else None,
        "world_from_cam": o.world_from_cam.tolist() if o.world_from_cam is not None else None,
    }
    return entry


def main(mesh: Path, bag: Path, out: Path, preset_tracking: str = DEFAULT_TRACKING_PRESET,
         preset_standalone: str = "standalone",
         device: str = "cpu", seed: int = 0, up_axis: str = "z", max_frames: int | None = None,
         overwrite: bool = False, backbone: str = "efficientnet-lite0", checkpoint: str | None = None,
         overrides: dict[str, Any] | None = None, tracker_conf: TrackerConf | None = None,
         progress: bool = True, renderer: str = "batched") -> dict[str, Any]:
    """Run the tracker over ``bag``; writes OUT/poses.tum, OUT/results.json, OUT/refine_bag.png
    and returns the results.json content. ``overrides``: flat refiner keys prefixed by role
    (``tracking.stages.0.steps``, ``tracking_beams.beams``; ``tracker.ROLES``)."""
    from tqdm import tqdm

    from ..bagio import read_sequence
    from ..metrics import write_tum
    from ..refiner import Localizer

    out = Path(out)
    existing = [out / n for n in _OUTPUTS if (out / n).exists()]
    if existing and not overwrite:
        raise FileExistsError(f"'{existing[0]}' exists; pass --overwrite to replace it")
    tconf = dataclasses.replace(tracker_conf or TrackerConf(), seed=int(seed), up_axis=up_axis,
                                tracking_preset=preset_tracking, standalone_preset=preset_standalone)
    confs = build_refiner_confs(preset_tracking, preset_standalone, overrides)
    seq = read_sequence(bag)
    frames = seq.frames[:max_frames] if max_frames is not None else seq.frames
    if not frames:
        raise ValueError(f"bag '{bag}' has no image frames")
    loc = Localizer(mesh, backbone=backbone, device=device, checkpoint=checkpoint, renderer=renderer)
    tracker = Tracker(loc, tconf, confs)
    # Inputs in stamp order; each image sees what the node would have received by then.
    priors = sorted(seq.priors, key=lambda p: p.stamp_ns)
    odom = sorted(seq.odom, key=lambda p: p.stamp_ns)
    ip = io = 0
    look_ahead = int(max(tconf.prior_tolerance_s, 0.0) * 1e9)
    outcomes: list[FrameOutcome] = []
    rejected: list[str] = []
    bar = tqdm(frames, desc="refine-bag", unit="frame", disable=not progress)
    try:
        for fr in bar:
            while io < len(odom) and odom[io].stamp_ns <= fr.stamp_ns + look_ahead:
                try:
                    tracker.add_odom(odom[io].stamp_ns, odom[io].world_from_cam)
                except InputError as err:
                    rejected.append(str(err))
                io += 1
            while ip < len(priors) and priors[ip].stamp_ns <= fr.stamp_ns + look_ahead:
                try:
                    tracker.add_prior(priors[ip].stamp_ns, priors[ip].world_from_cam, priors[ip].covariance)
                except InputError as err:
                    rejected.append(str(err))
                ip += 1
            o = tracker.process_frame(fr.stamp_ns, fr.rgb, fr.camera)
            outcomes.append(o)
            if not o.published and progress:
                bar.write(f"frame {o.stamp_ns * 1e-9:.3f}: {o.status} ({o.preset or '-'}): {o.reason}")
            bar.set_postfix(state=o.state.value, status=o.status,
                            score=f"{o.result.score:.3f}" if o.result is not None else "-")
    finally:
        bar.close()
        loc.close()
    pub = [o for o in outcomes if o.published]
    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / "poses.tum", np.array([o.stamp_ns * 1e-9 for o in pub]),
              np.array([o.world_from_cam for o in pub]).reshape(-1, 4, 4))
    st = tracker.stats
    doc = {
        "bag": str(bag),
        "mesh": str(mesh),
        "tracker": {k: v for k, v in dataclasses.asdict(tconf).items() if k != "base_from_cam"},
        "refiner": {role: c.to_flat() for role, c in confs.items()},
        "summary": {
            "frames": len(outcomes),
            "published": len(pub),
            "failed": sum(o.status == "failed" for o in outcomes),
            "carried": st.carried,
            "skipped": dict(st.skipped),
            "failed_reasons": dict(st.failed_reasons),
            "rejected_inputs": dict(st.rejected_inputs),
            "priors_agreeing_with_track": st.priors_agreeing,
            "priors_disagreeing_with_track": st.priors_disagreeing,
            "tracking_retries_around_prior": st.tracking_retries,
            "median_seconds": float(np.median([o.seconds for o in outcomes if o.result is not None]))
            if any(o.result is not None for o in outcomes) else math.nan,
        },
        "rejected_inputs": rejected,
        "frames": [outcome_to_json(o) for o in outcomes],
    }
    (out / "results.json").write_text(json.dumps(doc, indent=1))
    _plot(outcomes, out / "refine_bag.png")
    return doc


def _plot(outcomes: list[FrameOutcome], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t0 = outcomes[0].stamp_ns
    colours = {"published": "tab:green", "failed": "tab:red", "skipped": "tab:grey"}
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for status, c in colours.items():
        sel = [o for o in outcomes if o.status == status]
        if not sel:
            continue
        t = [(o.stamp_ns - t0) * 1e-9 for o in sel]
        a1.scatter(t, [o.result.score if o.result is not None else np.nan for o in sel], s=12, c=c, label=status)
        a2.scatter(t, [o.seconds for o in sel], s=12, c=c)
    a1.set_ylabel("score (lower is better)")
    a1.legend(loc="best", fontsize=8)
    a2.set_ylabel("refinement time (s)")
    a2.set_xlabel("time since first frame (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..presets import preset_names

    p.add_argument("--mesh", type=Path, required=True, help="mesh file (glb, gltf, obj, ply)")
    p.add_argument("--bag", type=Path, required=True, help="rosbag2 folder (mcap or sqlite3)")
    p.add_argument("--out", type=Path, required=True, help="output folder for poses.tum and results.json")
    p.add_argument("--preset-tracking", default=DEFAULT_TRACKING_PRESET, choices=preset_names())
    p.add_argument("--preset-standalone", default="standalone", choices=preset_names())
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--renderer", default="batched", choices=BACKENDS,
                   help="render backend: batched (one draw per step, level of detail) or pyrender (the reference)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--up-axis", default="z", choices=["x", "y", "z", "-x", "-y", "-z"])
    p.add_argument("--max-frames", type=int, default=None, help="only the first N frames")
    p.add_argument("--backbone", default="efficientnet-lite0")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--prior-tolerance", type=float, default=TrackerConf.prior_tolerance_s,
                   help="a prior within this many seconds of an image is used for it")
    p.add_argument("--priors-when-tracking", action="store_true",
                   help="while tracking, run the standalone preset around every prior_pose (default: only "
                        "around priors that disagree with the track)")
    p.add_argument("--prior-gate-chi2", type=float, default=TrackerConf.prior_gate_chi2,
                   help="a prior disagrees with the track beyond this squared Mahalanobis distance")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="ROLE.KEY=VALUE",
                   help="override a refiner setting, e.g. tracking.stages.0.steps=4 or standalone.beams=2; "
                        "ROLE: tracking, standalone, or tracking_beams (the tracking preset's beams that "
                        "a frame without odometry runs while the tracking preset is align)")
    p.add_argument("--overwrite", action="store_true")


def run(args: argparse.Namespace) -> int:
    from ..bagio import BagError
    from .refine import parse_overrides

    tconf = TrackerConf(prior_tolerance_s=args.prior_tolerance, tracking_uses_priors=args.priors_when_tracking,
                        prior_gate_chi2=args.prior_gate_chi2)
    try:
        doc = main(args.mesh, args.bag, args.out, args.preset_tracking, args.preset_standalone, args.device,
                   args.seed, args.up_axis, args.max_frames, args.overwrite, args.backbone, args.checkpoint,
                   parse_overrides(args.overrides), tconf, renderer=args.renderer)
    except (BagError, FileExistsError, ValueError) as err:
        print(f"error: {err}")
        return 2
    s = doc["summary"]
    print(f"{s['published']} of {s['frames']} frames published, {s['failed']} failed ({s['carried']} of them carried "
          f"by odometry), skipped {s['skipped']}, "
          f"median {s['median_seconds']:.2f} s per refinement")
    print(f"wrote {args.out / 'poses.tum'}, {args.out / 'results.json'}")
    return 0
