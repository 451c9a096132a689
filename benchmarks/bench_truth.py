"""Truth on real photos (issue 7): accuracy, honesty of `converged` and covariance calibration.

Runs one refiner configuration over query sets (queries.json files written by
``mcloc make-queries`` or ``mcloc make-scene``) and prints, per set: median errors, recall at
(5 cm, 5 deg) and (10 cm, 5 deg), how many results are flagged converged, how many of the
failures (error > 10 cm or > 5 deg) are flagged not converged, how many converged results
ended farther from the truth than they started, the share of converged results whose error
lies inside the 95 % ellipsoid of their covariance (6 dof), and time per query. With
``--diagnose`` it also scores the true pose and the found pose at every feature level (the
evidence for "score wrong" vs "search wrong").

    python benchmarks/bench_truth.py --set sun3d:MESH.ply:q/queries_nocov.json [--set ...]
        [--preset standalone] [--set-key stages.0.steps=10] [--renderer-option cull_faces=true] [--n 10]
        [--json out.json] [--diagnose]
        [--plot sigma.png]
    python benchmarks/bench_truth.py --replot a.json b.json --plot sigma.png

``--plot`` draws each result's error against the 2-sigma its covariance reports along the
error's direction (one column per set; crosses: flagged not converged). Files of runs before
the rows carried their covariance give the square root of the covariance block's trace
instead, and the title says so.

``--json`` is rewritten after every query (atomically): a set still running, or a run that was
stopped, has ``"complete": false`` and its finished rows, without a summary.
"""
from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mcloc_ros.geometry import pose_errors
from mcloc_ros.metrics import CHI2_6DOF_95, mahalanobis_sq, reported_sigma
from mcloc_ros.presets import get_preset
from mcloc_ros.queries import load_image, load_queries
from mcloc_ros.refiner import Localizer

FAIL_M, FAIL_DEG = 0.10, 5.0


def summarize(rows: list[dict]) -> dict:
    t0 = np.array([r["t0"] for r in rows])
    t1, r1 = np.array([r["t1"] for r in rows]), np.array([r["r1"] for r in rows])
    conv = np.array([r["converged"] for r in rows])
    d2 = np.array([r["d2"] for r in rows])
    fail = (t1 > FAIL_M) | (r1 > FAIL_DEG)
    return {
        "n": len(rows),
        "median_t_m": float(np.median(t1)), "median_r_deg": float(np.median(r1)),
        "recall_5cm_5deg": float(np.mean((t1 <= 0.05) & (r1 <= 5.0))),
        "recall_10cm_5deg": float(np.mean((t1 <= 0.10) & (r1 <= 5.0))),
        "converged": int(conv.sum()),
        "failures": int(fail.sum()), "failures_flagged": int((fail & ~conv).sum()),
        "converged_farther": int((conv & (t1 > t0)).sum()),
        "calib_converged": float(np.mean(d2[conv] <= CHI2_6DOF_95)) if conv.any() else float("nan"),
        "calib_all": float(np.mean(d2 <= CHI2_6DOF_95)),
        "median_s": float(np.median([r["seconds"] for r in rows])),
    }


def result_row(name: str, start: np.ndarray, gt: np.ndarray, res, secs: float) -> dict:
    """One query's row: start and final errors, verdict, covariance (and its Mahalanobis
    distance^2 to the truth), scores, seconds, poses and the result's quality and diagnostics."""
    t0, r0 = pose_errors(start, gt)
    t1, r1 = pose_errors(res.world_from_cam, gt)
    d2 = float(mahalanobis_sq(res.world_from_cam[None], gt[None], res.covariance[None])[0])
    return {"name": name, "t0": float(t0), "r0": float(r0), "t1": float(t1),
            "r1": float(r1), "converged": bool(res.converged), "reason": res.reason, "d2": d2,
            "std_t_m": float(np.sqrt(np.trace(res.covariance[:3, :3]))),
            "std_r_deg": float(np.rad2deg(np.sqrt(np.trace(res.covariance[3:, 3:])))),
            "score": res.score, "initial_score": res.initial_score, "seconds": secs,
            "covariance": res.covariance.ravel().tolist(), "found": res.world_from_cam.ravel().tolist(),
            "gt": gt.ravel().tolist(),
            "extra": {k: v for k, v in res.to_json().items() if k in ("quality", "diagnostics")}}


def diagnose(loc: Localizer, image, camera, found, gt, conf) -> dict:
    """Score of the true and the found pose at each stage's level and resolution."""
    out = {}
    for st in conf.stages:
        cam = camera.with_short_side(st.short_side_px)
        s = loc.scorer.score_level(image, cam, st.level, np.stack([gt, found]))
        out[f"{st.level}@{st.short_side_px}"] = {"gt": float(s[0]), "found": float(s[1])}
    return out


def run_set(loc: Localizer, qpath: Path, conf, n: int | None, seed: int, do_diag: bool, desc: str,
            trace_dir: Path | None = None, only: list[int] | None = None,
            on_row: Callable[[list[dict]], None] | None = None) -> list[dict]:
    """One row per query; ``on_row(rows_so_far)`` after each (to save partial results)."""
    queries = list(enumerate(load_queries(qpath)))[: n or None]
    if only:
        queries = [(i, q) for i, q in queries if i in only]
    rows = []
    for i, q in tqdm(queries, desc=desc, unit="query", leave=False):
        image = load_image(q.image, q.camera)
        pc = q.extra.get("prior_covariance")
        pc = None if pc is None else np.asarray(pc, dtype=float).reshape(6, 6)
        up = q.extra.get("up_axis", "z")
        t_start = time.perf_counter()
        res = loc.refine(image, q.camera, q.world_from_cam, conf, seed=seed + i, prior_cov=pc, up=up)
        secs = time.perf_counter() - t_start
        gt = q.gt_world_from_cam
        row = result_row(q.extra.get("name", str(i)), q.world_from_cam, gt, res, secs)
        if do_diag:
            row["diag"] = diagnose(loc, image, q.camera, res.world_from_cam, gt, conf)
        if trace_dir is not None:
            tr = loc.refiner.last_trace
            w = tr["window"]
            if not w:
                raise SystemExit(f"--traces: {desc} query {i} has no beam search to trace (optimizer align)")
            # Each step's beams (padded with NaN where a stage kept fewer): the search's path.
            nb = max(len(x[2]) for x in tr["path"])
            pad = lambda a, shape: np.concatenate([a, np.full((nb - len(a),) + shape, np.nan)])
            np.savez_compressed(trace_dir / f"{desc}_{i:03d}.npz", gt=gt, init=q.world_from_cam, found=res.world_from_cam,
                                poses=np.stack([x[0] for x in w]), scores=np.stack([x[1] for x in w]),
                                centres=np.stack([x[2] for x in w]), covs=np.stack([x[3] for x in w]),
                                best=np.stack(tr["best"]), best_scores=np.array(tr["best_scores"]),
                                scale=tr["scale"], depth_m=tr["depth_m"], focal_px=tr["focal_px"],
                                path_stage=np.array([x[0] for x in tr["path"]]),
                                path_best=np.stack([pad(x[1], (4, 4)) for x in tr["path"]]),
                                path_scores=np.stack([pad(x[2], ()) for x in tr["path"]]),
                                path_spread_px=np.stack([pad(x[3], ()) for x in tr["path"]]))
        rows.append(row)
        if on_row is not None:
            on_row(rows)
    return rows


def write_json(path: Path, doc: dict) -> None:
    """Write atomically (a killed run leaves the previous complete file, never half of one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(path)


def sigma_groups(sets: dict) -> tuple[dict, bool]:
    """Set name -> the lists of ``analysis.plots.plot_sigma_scatter``, and whether every row
    had its covariance (else the trace-based std stands in for the sigma along the error)."""
    groups, exact = {}, True
    for name, s in sets.items():
        rows = s["rows"]
        conv = [bool(r["converged"]) for r in rows]
        if rows and all("covariance" in r for r in rows):
            g = reported_sigma(np.array([r["found"] for r in rows]).reshape(-1, 4, 4),
                               np.array([r["gt"] for r in rows]).reshape(-1, 4, 4),
                               np.array([r["covariance"] for r in rows]).reshape(-1, 6, 6))
        else:
            exact = False
            g = {"trans_err_m": [r["t1"] for r in rows], "trans_sigma_along_m": [r["std_t_m"] for r in rows],
                 "rot_err_deg": [r["r1"] for r in rows], "rot_sigma_along_deg": [r["std_r_deg"] for r in rows]}
        groups[name] = {**g, "converged": conv}
    return groups, exact


def plot(sets: dict, path: Path, title: str) -> None:
    from mcloc_ros.analysis.plots import plot_sigma_scatter

    groups, exact = sigma_groups(sets)
    plot_sigma_scatter(groups, path, title if exact else title + " (sigma: sqrt of the block's trace)")
    print(f"wrote {path}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--set", dest="sets", action="append", default=[],
                   help="NAME:MESH:QUERIES_JSON (repeatable)")
    p.add_argument("--replot", nargs="+", type=Path, default=None,
                   help="no runs: draw --plot from these --json files")
    p.add_argument("--plot", type=Path, default=None, help="error vs reported 2-sigma per set (PNG)")
    p.add_argument("--preset", default="standalone")
    p.add_argument("--set-key", action="append", default=[], help="refiner override KEY=VALUE (repeatable)")
    p.add_argument("--renderer-option", action="append", default=[],
                   help="batched renderer option KEY=VALUE, the value as JSON (e.g. cull_faces=true; repeatable)")
    p.add_argument("--n", type=int, default=None, help="first N queries of each set")
    p.add_argument("--only", default=None, help="comma-separated query indices to run")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--diagnose", action="store_true", help="score the true and found poses per level")
    p.add_argument("--rows", action="store_true", help="print every query's row")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--traces", type=Path, default=None, help="save each query's last-stage samples (npz) here")
    args = p.parse_args()
    if args.replot:
        if not args.plot:
            p.error("--replot needs --plot")
        docs = [(f, json.loads(f.read_text())) for f in args.replot]
        names = [name for _, d in docs for name in d["sets"]]
        # Sets of the same name from several files (one scene's query sets) keep the file's name.
        sets = {(f"{name} {f.stem} ({d['preset']})" if names.count(name) > 1 else f"{name} ({d['preset']})"): v
                for f, d in docs for name, v in d["sets"].items()}
        plot(sets, args.plot, "bench_truth")
        return
    if not args.sets:
        p.error("--set is required (or --replot)")
    conf = get_preset(args.preset)
    if args.set_key:
        conf = conf.replace_flat(dict(kv.split("=", 1) for kv in args.set_key))
    render_opts = {k: json.loads(v) for k, v in (kv.split("=", 1) for kv in args.renderer_option)}
    locs: dict[str, Localizer] = {}
    report = {"preset": args.preset, "overrides": args.set_key, "renderer_options": render_opts, "sets": {}}
    for spec in args.sets:
        name, mesh, qpath = spec.split(":")
        loc = locs.setdefault(mesh, Localizer(mesh, renderer_options=render_opts))
        if args.traces:
            args.traces.mkdir(parents=True, exist_ok=True)
        only = [int(v) for v in args.only.split(",")] if args.only else None

        def save_partial(rows: list[dict], name: str = name) -> None:
            # Rows as they come: a run stopped half-way still leaves its finished queries.
            report["sets"][name] = {"complete": False, "rows": rows}
            if args.json:
                write_json(args.json, report)

        rows = run_set(loc, Path(qpath), conf, args.n, args.seed, args.diagnose, name, args.traces, only,
                       on_row=save_partial)
        s = summarize(rows)
        report["sets"][name] = {"summary": s, "rows": rows, "complete": True}
        print(f"{name:28s} med {100 * s['median_t_m']:5.1f} cm {s['median_r_deg']:5.2f} deg | R5 {s['recall_5cm_5deg']:4.0%}"
              f" R10 {s['recall_10cm_5deg']:4.0%} | conv {s['converged']:2d}/{s['n']} fail {s['failures']} "
              f"(flagged {s['failures_flagged']}) farther {s['converged_farther']} | calib conv "
              f"{s['calib_converged']:.2f} all {s['calib_all']:.2f} | {s['median_s']:.1f} s", flush=True)
        if args.rows:
            for r in rows:
                d = " ".join(f"{k} {v['gt']:.3f}/{v['found']:.3f}" for k, v in r.get("diag", {}).items())
                print(f"   {r['name']:14s} {100 * r['t0']:5.1f}->{100 * r['t1']:5.1f} cm {r['r0']:5.1f}->{r['r1']:5.2f} deg"
                      f" conv {int(r['converged'])} std {100 * r['std_t_m']:4.1f} cm {r['std_r_deg']:4.2f} deg"
                      f" d2 {r['d2']:7.1f} {r['reason'][:40]} {d}", flush=True)
    for loc in locs.values():
        loc.close()
    if args.json:
        write_json(args.json, report)
    if args.plot:
        plot(report["sets"], args.plot, f"bench_truth, preset {args.preset}")


if __name__ == "__main__":
    main()
