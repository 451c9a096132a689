"""Is a wrong result the score's fault or the search's? The score along the path to the truth.

For each query of a ``bench_truth.py --traces`` run, scores the poses on the straight path
from the found pose to the true one (centre moved linearly, rotation vector scaled:
``geometry.apply_residuals``), a little beyond both ends, with each stage's own score (its
levels at its resolution). If the truth scores worse than the found pose, the score is wrong
there; if the score falls all the way from the found pose to the truth, the search stopped on
a slope; a rise in between is a barrier between two basins.

    python benchmarks/score_path.py --mesh MESH --queries QUERIES.json --traces DIR
        [--only 0,3] [--preset standalone] [--plot path.png] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mcloc_ros.geometry import apply_residuals, pose_errors, pose_residuals
from mcloc_ros.presets import get_preset
from mcloc_ros.queries import load_image, load_queries
from mcloc_ros.refiner import Localizer

# Path parameter: 0 the found pose, 1 the truth.
T_PATH = np.linspace(-0.2, 1.2, 15)


def verdict(s: np.ndarray, tol: float) -> str:
    """'score wrong' (truth worse than found by more than ``tol``), 'barrier' (a rise of more
    than ``tol`` above the found pose between the two) or 'slope' (neither: the search stopped
    short)."""
    i0, i1 = int(np.argmin(np.abs(T_PATH))), int(np.argmin(np.abs(T_PATH - 1)))
    if s[i1] > s[i0] + tol:
        return "score wrong"
    if s[i0:i1 + 1].max() > s[i0] + tol:
        return "barrier"
    return "slope"


def scan(loc: Localizer, image, camera, found, gt, conf) -> dict[str, list[float]]:
    ref = loc.refiner
    path = apply_residuals(found, T_PATH[:, None] * pose_residuals(gt, found)[None])
    out = {}
    for st in conf.stages:
        cam = camera.with_short_side(st.short_side_px)
        query = ref._query_features(image, cam, st.levels, {})
        out[f"{'+'.join(st.levels)}@{st.short_side_px}"] = ref._score(path, cam, query).tolist()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mesh", required=True)
    p.add_argument("--queries", type=Path, required=True)
    p.add_argument("--traces", type=Path, required=True, help="a bench_truth.py --traces folder (*_NNN.npz)")
    p.add_argument("--preset", default="standalone", help="whose stages score the path")
    p.add_argument("--only", default="", help="comma-separated query indices")
    p.add_argument("--tol", type=float, default=0.005, help="score change that counts (noise of the score)")
    p.add_argument("--plot", type=Path, default=None)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    conf = get_preset(args.preset)
    queries = load_queries(args.queries)
    only = {int(v) for v in args.only.split(",") if v.strip()}
    files = sorted(args.traces.glob("*_[0-9][0-9][0-9].npz"))
    files = [f for f in files if not only or int(f.stem[-3:]) in only]
    if not files:
        raise SystemExit(f"no traces (*_NNN.npz) in {args.traces}" + (f" for queries {sorted(only)}" if only else ""))
    loc = Localizer(args.mesh)
    rows = []
    try:
        for f in tqdm(files, desc="paths", unit="query"):
            i = int(f.stem[-3:])
            z = np.load(f)
            q = queries[i]
            found, gt = z["found"], z["gt"]
            t, r = pose_errors(found, gt)
            scores = scan(loc, load_image(q.image, q.camera), q.camera, found, gt, conf)
            rows.append({"query": i, "name": q.extra.get("name", str(i)), "err_m": float(t), "err_deg": float(r),
                         "scores": scores, "verdicts": {k: verdict(np.array(v), args.tol) for k, v in scores.items()}})
    finally:
        loc.close()
    i0, i1 = int(np.argmin(np.abs(T_PATH))), int(np.argmin(np.abs(T_PATH - 1)))
    print(f"{'query':>5s} {'error':>16s}  " + "  ".join(f"{k:>34s}" for k in rows[0]["scores"]))
    for row in rows:
        cells = [f"{v[i0]:.3f} -> {v[i1]:.3f} ({row['verdicts'][k]:>11s})" for k, v in row["scores"].items()]
        print(f"{row['query']:5d} {100 * row['err_m']:6.1f} cm {row['err_deg']:5.2f} deg  " + "  ".join(f"{c:>34s}" for c in cells))
    if args.json:
        args.json.write_text(json.dumps({"t": T_PATH.tolist(), "rows": rows}, indent=1))
    if args.plot:
        plot(rows, args.plot)
    return 0


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(rows[0]["scores"])
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.6), squeeze=False)
    for ax, k in zip(axes[0], keys):
        for row in rows:
            s = np.array(row["scores"][k])
            ax.plot(T_PATH, s - s[np.argmin(np.abs(T_PATH))], lw=1,
                    label=f"q{row['query']} {100 * row['err_m']:.0f} cm {row['err_deg']:.1f} deg")
        ax.axvline(0, color="k", lw=0.5)
        ax.axvline(1, color="g", lw=0.5)
        ax.set_title(k, fontsize=9)
        ax.set_xlabel("path: 0 found, 1 truth")
    axes[0][0].set_ylabel("score - score at the found pose (lower is better)")
    axes[0][-1].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
