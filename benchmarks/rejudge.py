"""Judge saved refinements again under other covariance and ``converged`` settings.

Each result of ``bench_truth.py --json`` keeps what its verdict read
(``diagnostics.judge_inputs``: the beams' best poses and scores, the winner's noise, the
image-motion information, the start uncertainty, ...). This script runs
``mcloc_ros.refiner.judge`` on them again for every combination of the values given, with no
new search, and prints per set and pooled over all sets: how many results converge, how many of
the failures (error > 10 cm or > 5 deg) are flagged not converged, how many of the converged
results lie inside their 95 % ellipsoid (6 dof), the median Mahalanobis distance squared of the
converged (5.35 for a calibrated 6-dof covariance) and the median reported position std.

    python benchmarks/rejudge.py docs/results/SET/*.json \\
        --grid cov_image_sigma_deg=0.1,0.15,0.25 --grid map_accuracy_m=0.005,0.01 [--preset standalone]

Rows saved before the judge inputs were kept (2026-12-18) are skipped and counted.
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcloc_ros.geometry import pose_errors  # noqa: E402
from mcloc_ros.metrics import mahalanobis_sq  # noqa: E402
from mcloc_ros.presets import get_preset  # noqa: E402
from mcloc_ros.refiner import JudgeInputs, judge  # noqa: E402

CHI2_6DOF_95 = 12.591587243743977
FAIL_M, FAIL_DEG = 0.10, 5.0


def load_rows(paths: list[Path]) -> tuple[dict[str, list[dict]], int]:
    """Set name -> rows that carry judge inputs; and how many rows had none."""
    sets: dict[str, list[dict]] = {}
    skipped = 0
    for p in paths:
        doc = json.loads(p.read_text())
        for name, s in doc["sets"].items():
            for row in s["rows"]:
                if "judge_inputs" in row.get("extra", {}).get("diagnostics", {}):
                    sets.setdefault(name, []).append(row)
                else:
                    skipped += 1
    return sets, skipped


def rejudge(rows: list[dict], conf) -> dict[str, float]:
    """The verdicts on ``rows`` under ``conf``: counts and calibration figures."""
    conv, fail, flagged, d2s, stds = 0, 0, 0, [], []
    for row in rows:
        out = judge(conf, JudgeInputs.from_json(row["extra"]["diagnostics"]["judge_inputs"]))
        found = np.asarray(row["found"], dtype=float).reshape(4, 4)
        gt = np.asarray(row["gt"], dtype=float).reshape(4, 4)
        t, r = pose_errors(found, gt)
        failed = t > FAIL_M or r > FAIL_DEG
        fail += failed
        if not out["converged"]:
            flagged += failed
            continue
        conv += 1
        d2s.append(float(mahalanobis_sq(found[None], gt[None], out["cov"][None])[0]))
        stds.append(float(np.sqrt(np.trace(out["cov"][:3, :3]))))
    d2 = np.asarray(d2s)
    return {"n": len(rows), "converged": conv, "failures": fail, "flagged": flagged,
            "inside": int((d2 <= CHI2_6DOF_95).sum()), "median_d2": float(np.median(d2)) if len(d2) else float("nan"),
            "median_std_cm": 100 * float(np.median(stds)) if stds else float("nan")}


def _grid(items: list[str]) -> list[tuple[str, list[str]]]:
    out = []
    for item in items:
        key, _, values = item.partition("=")
        if not key or not values:
            raise SystemExit(f"--grid {item!r}: expected KEY=V1,V2,...")
        out.append((key, values.split(",")))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("rows", nargs="+", type=Path, help="bench_truth.py --json outputs")
    p.add_argument("--grid", action="append", default=[], help="KEY=V1,V2,... (a refiner key; repeatable)")
    p.add_argument("--preset", default="standalone", help="the preset the rows were run with")
    args = p.parse_args(argv)
    sets, skipped = load_rows(args.rows)
    if not sets:
        print(f"no rows with judge inputs ({skipped} without)")
        return 1
    base = get_preset(args.preset)
    grid = _grid(args.grid)
    keys = [k for k, _ in grid]
    print(f"{sum(len(r) for r in sets.values())} rows in {len(sets)} sets ({skipped} without judge inputs skipped)")
    head = " ".join(f"{k:>20}" for k in keys)
    print(f"{head} {'set':>28} {'n':>3} {'conv':>4} {'fail':>4} {'flag':>4} {'inside':>9} {'med d2':>7} {'std cm':>6}")
    for values in itertools.product(*[v for _, v in grid]) if grid else [()]:
        conf = base.replace_flat(dict(zip(keys, values)))
        pooled = {k: 0 for k in ("n", "converged", "failures", "flagged", "inside")}
        d2_all = []
        for name, rows in sets.items():
            f = rejudge(rows, conf)
            for k in pooled:
                pooled[k] += f[k]
            d2_all.append(f)
            print(" ".join(f"{v:>20}" for v in values) + f" {name[-28:]:>28} {f['n']:>3} {f['converged']:>4} "
                  f"{f['failures']:>4} {f['flagged']:>4} {f['inside']:>4}/{f['converged']:<4} "
                  f"{f['median_d2']:>7.2f} {f['median_std_cm']:>6.2f}")
        share = pooled["inside"] / pooled["converged"] if pooled["converged"] else float("nan")
        print(" ".join(f"{v:>20}" for v in values) + f" {'ALL':>28} {pooled['n']:>3} {pooled['converged']:>4} "
              f"{pooled['failures']:>4} {pooled['flagged']:>4} {pooled['inside']:>4}/{pooled['converged']:<4} "
              f"({100 * share:.0f} % inside)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
