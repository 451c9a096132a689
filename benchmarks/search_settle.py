"""When does the search settle? From the per-step paths that ``bench_truth.py --traces DIR``
saves (each beam's best pose, score and noise spread after every step), per stage: the step
after which a beam's best pose moves less than ``--px`` pixels (at the stage's resolution, a
turn plus a shift at the scene's depth) until the stage ends, for the winning beam and for all
beams, and the beams' noise at the stage end (what the early stop, ``stop_spread_px``, compares).

    python benchmarks/bench_truth.py --set S:MESH:Q/queries.json --n 8 --traces DIR
    python benchmarks/search_settle.py DIR [--px 1.0]
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mcloc_ros.geometry import pose_residuals
from mcloc_ros.presets import get_preset


def image_motion_px(a: np.ndarray, b: np.ndarray, focal_px: float, depth_m: float) -> float:
    """Pixels the image moves from pose ``a`` to ``b`` (4, 4): focal x (turn + shift / depth)."""
    r = pose_residuals(a[None], b)[0]
    return float(focal_px * (np.linalg.norm(r[3:]) + np.linalg.norm(r[:3]) / depth_m))


def settle_step(path: list[np.ndarray], focal_px: float, depth_m: float, px: float) -> int:
    """The first step (1-based) after which every later best pose lies within ``px`` of the last."""
    moves = [image_motion_px(p, path[-1], focal_px, depth_m) for p in path]
    return next(j + 1 for j in range(len(moves)) if max(moves[j:]) < px)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("traces", type=Path)
    p.add_argument("--preset", default="standalone", help="the preset the traces ran (for the stages' resolutions)")
    p.add_argument("--px", type=float, default=1.0)
    args = p.parse_args()
    stages = get_preset(args.preset).stages
    files = sorted(args.traces.glob("*.npz"))
    if not files:
        p.error(f"no traces (*.npz) in {args.traces}")
    per = {i: {"win": [], "all": [], "noise": [], "steps": []} for i in range(len(stages))}
    for f in files:
        z = np.load(f)
        if "path_stage" not in z:
            p.error(f"{f} has no search path (saved before the traces kept one)")
        stage, best, scores, spread = z["path_stage"], z["path_best"], z["path_scores"], z["path_spread_px"]
        # The trace's focal length is the last stage's; each stage works at its own resolution.
        f_last, depth = float(z["focal_px"]), float(z["depth_m"])
        for si in np.unique(stage):
            idx = np.flatnonzero(stage == si)
            focal = f_last * stages[si].short_side_px / stages[-1].short_side_px
            n_beams = int(np.sum(~np.isnan(scores[idx[0]])))
            winner = int(np.nanargmin(scores[idx[-1]]))
            for b in range(n_beams):
                s = settle_step([best[k, b] for k in idx], focal, depth, args.px)
                per[si]["all"].append(s)
                if b == winner:
                    per[si]["win"].append(s)
                per[si]["noise"].append(float(spread[idx[-1], b]))
            per[si]["steps"].append(len(idx))
    print(f"{len(files)} queries; settled: the best pose moves less than {args.px:g} px until the stage ends")
    for si, o in per.items():
        if not o["steps"]:
            continue
        st, n = stages[si], int(np.median(o["steps"]))
        early = np.mean(np.array(o["all"]) <= n - 3)
        print(f"{'+'.join(st.levels)}@{st.short_side_px} ({n} steps): winner settles at step {np.median(o['win']):.0f} "
              f"(range {min(o['win'])}-{max(o['win'])}), all beams {np.median(o['all']):.0f}; "
              f"{early:.0%} of beams settled 3 or more steps before the end; noise at the end "
              f"{np.median(o['noise']):.1f} px (median; the early stop needs every beam below {st.stop_spread_px:g})")


if __name__ == "__main__":
    main()
