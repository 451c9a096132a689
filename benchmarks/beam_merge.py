"""How many of a search's beams are distinct hypotheses, step by step (issue 8's beam merging).

Reads the traces that ``bench_truth.py --traces DIR`` saves (each step's best pose and score per
beam) and prints, per step, the median number of beams left when, from the lowest score up, a
beam within ``--within-px`` of image motion of a kept one is dropped (the rule of
``StageConf.merge_within_px``: focal x (angle + centre distance / scene depth), at each stage's
resolution). It also lists the queries whose search a merge would change at the standalone
preset's mid and fine starts (the 6 and 3 lowest beams; a query not listed searches exactly as
without merging, so only the listed ones need running again with the same seed).

    python benchmarks/beam_merge.py TRACES_DIR [--within-px 16] [--stage-px 120,120,240]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcloc_ros.refiner import _distinct_poses  # noqa: E402


def distinct(poses: np.ndarray, scores: np.ndarray, within_px: float, focal_px: float, depth_m: float) -> list[int]:
    """The refiner's own rule, applied to traced poses (NaN rows: beams pruned before)."""
    ok = np.flatnonzero(np.isfinite(scores))
    return [int(ok[k]) for k in _distinct_poses(poses[ok], scores[ok], within_px, focal_px, depth_m)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("traces", type=Path)
    p.add_argument("--within-px", type=float, default=16.0)
    p.add_argument("--stage-px", default="120,120,240", help="short side of each searched stage (px)")
    p.add_argument("--kept", default="6,3", help="beams kept at the starts of stages 1 and 2 before merging")
    a = p.parse_args()
    sides = [float(v) for v in a.stage_px.split(",")]
    kept = [int(v) for v in a.kept.split(",")]
    files = sorted(a.traces.glob("*.npz"))
    if not files:
        raise SystemExit(f"no traces (*.npz) in {a.traces}")
    counts, changed = [], []
    for f in files:
        z = np.load(f)
        st, best, sc = z["path_stage"], z["path_best"], z["path_scores"]
        depth = float(z["depth_m"])
        f_of = lambda s: float(z["focal_px"]) * sides[int(s)] / sides[-1]  # noqa: E731 - focal at stage s
        counts.append([len(distinct(best[k], sc[k], a.within_px, f_of(st[k]), depth)) for k in range(len(st))])
        merges = []
        for s, n in zip((1, 2), kept):
            end = np.where(st == s - 1)[0]
            if not len(end):
                continue
            e = end[-1]
            top = np.argsort(sc[e], kind="stable")[:n]
            if len(distinct(best[e][top], sc[e][top], a.within_px, f_of(s), depth)) < len(top):
                merges.append(s)
        if merges:
            changed.append((f.stem, merges))
    n = min(len(c) for c in counts)
    med = np.median(np.array([c[:n] for c in counts]), axis=0)
    stages = np.load(files[0])["path_stage"][:n]
    print(f"{len(files)} traces, within {a.within_px:g} px: median distinct beams per step (stage:count)")
    print(" ".join(f"{s}:{int(v)}" for s, v in zip(stages, med)))
    print(f"{len(changed)} of {len(files)} searches would merge beams (query: stages):")
    print(", ".join(f"{name} {'+'.join(map(str, m))}" for name, m in changed) or "none")
    return 0


if __name__ == "__main__":
    sys.exit(main())
