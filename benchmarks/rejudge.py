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
        [--probe SET:MESH:QUERIES_JSON ...]

The ridge probes between the winner and another beam's minimum (``Refiner._ridges``) ran only
for the beams that the settings of the run asked for. A setting that asks for others
(``ambiguity_rel_score``, ``ridge_probes``) needs them probed again: ``--probe`` renders them
with the real renderer and features for that set's rows (its mesh and the queries file it ran),
under each combination; sets without ``--probe`` keep the saved ridges.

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
from mcloc_ros.queries import load_image, load_queries  # noqa: E402
from mcloc_ros.refiner import JudgeInputs, Localizer, judge, score_tolerance  # noqa: E402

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


class RidgeProber:
    """The ridge probes of saved rows rendered again (``Refiner._ridges``, as the refiner calls it
    at the last stage) on ``mesh`` for the queries of ``queries_json``, matched to the rows by name."""

    def __init__(self, mesh: str, queries_json: str) -> None:
        self.loc = Localizer(mesh)
        self.queries = {q.extra.get("name", str(i)): q for i, q in enumerate(load_queries(queries_json))}
        self._features: dict[str, dict] = {}

    def __call__(self, row: dict, conf, inp: JudgeInputs) -> None:
        q = self.queries.get(row["name"])
        if q is None:
            raise SystemExit(f"--probe: no query named {row['name']!r} in the queries file")
        ref, st = self.loc.refiner, conf.stages[-1]
        cam = q.camera.with_short_side(st.short_side_px)
        if row["name"] not in self._features:
            self._features[row["name"]] = ref._query_features(load_image(q.image, q.camera), cam, st.levels, {})
        w = int(np.argmin(inp.scores))
        tol = score_tolerance(conf, float(inp.scores[w]), inp.winner_last_median)
        inp.ridges = ref._ridges(conf, inp.poses, inp.scores, w, cam, self._features[row["name"]],
                                 st.map_triangles_per_px, tol, inp.info, inp.scale, inp.depth_m)

    def close(self) -> None:
        self.loc.close()


def rejudge(rows: list[dict], conf, prober: RidgeProber | None = None) -> dict[str, float]:
    """The verdicts on ``rows`` under ``conf`` (the ridges probed again by ``prober`` when given):
    counts and calibration figures."""
    conv, fail, flagged, d2s, stds = 0, 0, 0, [], []
    for row in rows:
        inp = JudgeInputs.from_json(row["extra"]["diagnostics"]["judge_inputs"])
        if prober is not None:
            prober(row, conf, inp)
        out = judge(conf, inp)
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
    p.add_argument("--probe", action="append", default=[],
                   help="SET:MESH:QUERIES_JSON: probe that set's ridges again (repeatable)")
    args = p.parse_args(argv)
    sets, skipped = load_rows(args.rows)
    if not sets:
        print(f"no rows with judge inputs ({skipped} without)")
        return 1
    probers = {}
    for item in args.probe:
        name, mesh, queries = (item.split(":", 2) + ["", ""])[:3]
        if name not in sets or not mesh or not queries:
            raise SystemExit(f"--probe {item!r}: expected SET:MESH:QUERIES_JSON with SET one of {', '.join(sets)}")
        probers[name] = RidgeProber(mesh, queries)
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
            f = rejudge(rows, conf, probers.get(name))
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
    for prober in probers.values():
        prober.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
