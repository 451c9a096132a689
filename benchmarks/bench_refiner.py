"""Benchmark of the core refiner (issues 2 and 8): accuracy and cost per scene.

Scenes: the synthetic street and room (``mcloc make-scene``, queries from exactly 1.5 m /
10 deg, recall at (0.25 m, 2 deg) / (0.5 m, 5 deg)) and ``sun3d``, the real mesh a user gets:
the SUN3D fragment fused by ``mesh-from-rgbd`` at 1 cm voxels without simplification (a few
hundred thousand triangles; fused once into ``--work``, shared with ``bench_render.py``), its
10 held-out frames from exactly 0.3 m / 10 deg without prior covariance (recall at (5 cm,
5 deg) / (10 cm, 5 deg)); ``sun3d_track``: the same frames from exactly 5 cm / 1 deg, a
tracking frame's start (for ``--preset tracking`` or ``align``; issue 8's tracking bar). Per
scene: median translation and rotation error before and after,
recall, time per query, steps run per query, and the time per candidate split into render,
features, score and the rest. It also measures, in the same run, one render plus one feature
pass per candidate in isolation (same batch sizes, resolutions and levels as the preset's
stages) and prints the ratio of the refiner's cost per candidate to it. ``--no-early-stop``
runs every stage to its full step budget (``stop_spread_px`` 0), for the accuracy with and
without the early stop.

    python benchmarks/bench_refiner.py [--scenes street room sun3d sun3d_track] [--n 20] [--preset standalone]
        [--device cpu] [--renderer batched|pyrender] [--no-early-stop] [--work runs/bench_render]
        [--set-key stages.0.steps=4 ...]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench_render import sun3d_mesh

from mcloc_ros.geometry import invert_pose, pose_errors
from mcloc_ros.metrics import recall
from mcloc_ros.presets import get_preset
from mcloc_ros.queries import load_image, load_queries
from mcloc_ros.features import resize_image
from mcloc_ros.refiner import Localizer


def _solved(conf, si: int) -> bool:
    """Whether stage ``si`` solves by Gauss-Newton (``optimizer: align``, or among ``align_stages``)."""
    return conf.optimizer == "align" or si >= conf.searched_stages


def _renders_per_beam(conf, si: int) -> int:
    """Renders per beam and step of stage ``si``: its candidates; one (with depth) per start where
    it solves by Gauss-Newton."""
    return 1 if _solved(conf, si) else conf.stages[si].candidates_per_beam


def isolated_cost(loc: Localizer, image, camera, pose, conf, repeats: int = 3) -> float:
    """Seconds per candidate of one render plus one feature pass, weighted like the preset."""
    r = loc.refiner
    total, count = 0.0, 0
    for si, st in enumerate(conf.stages):
        cam = camera.with_short_side(st.short_side_px)
        n = conf.stage_beams(si) * _renders_per_beam(conf, si)
        poses = invert_pose(np.broadcast_to(pose, (n, 4, 4)).copy())
        r.extractor.extract_levels(resize_image(image, cam.width, cam.height)[None], st.levels)  # warm-up
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            out = r.renderer.render(poses, cam, depth=_solved(conf, si),
                                    max_triangles_per_px=st.map_triangles_per_px or None)
            r.extractor.extract_levels(out.rgb, st.levels)
            times.append((time.perf_counter() - t0) / n)
        total += float(np.median(times)) * n * st.steps
        count += n * st.steps
    return total / count


SYNTHETIC_THRESHOLDS = ((0.25, 2.0), (0.5, 5.0))
REAL_THRESHOLDS = ((0.05, 5.0), (0.10, 5.0))
# The real mesh's scenes: its held-out frames from exactly (m, deg) without prior covariance;
# sun3d_track is a tracking frame's start (odometry-like), for the tracking presets.
REAL_STARTS = {"sun3d": (0.3, 10.0), "sun3d_track": (0.05, 1.0)}
SCENES = ("street", "room") + tuple(REAL_STARTS)


def scene_queries(kind: str, n: int, workdir: Path, work: Path, sun3d_dir: Path, seed: int):
    """(mesh path, queries, recall thresholds) of a scene: synthetic ones are made in
    ``workdir``; the real one's mesh and queries are kept in ``work`` between runs."""
    if kind in REAL_STARTS:
        from mcloc_ros.tools.make_queries import main as make_queries

        mesh, _ = sun3d_mesh(work, sun3d_dir)
        trans_m, rot_deg = REAL_STARTS[kind]
        qdir = work / "sun3d" / f"q_{trans_m:g}_{rot_deg:g}_nc"
        if not (qdir / "queries.json").is_file():
            make_queries(None, str(mesh) + ".json", qdir, trans_m=trans_m, rot_deg=rot_deg, seed=seed,
                         with_prior_covariance=False, progress=False)
        return mesh, load_queries(qdir / "queries.json")[:n], REAL_THRESHOLDS
    from mcloc_ros.scenes import make_scene

    qpath = make_scene(kind, workdir / kind, n_queries=n, seed=seed, init_trans_m=1.5, init_rot_deg=10.0,
                       width=320, height=240)
    return workdir / kind / "mesh.glb", load_queries(qpath), SYNTHETIC_THRESHOLDS


def without_early_stop(conf):
    """The same preset with every stage run to its full step budget."""
    return conf.replace_flat({f"stages.{i}.stop_spread_px": 0.0 for i in range(len(conf.stages))})


def bench_scene(kind: str, n: int, preset: str, device: str, workdir: Path, seed: int,
                renderer: str = "batched", early_stop: bool = True, work: Path | None = None,
                sun3d_dir: Path | None = None, overrides: dict | None = None) -> dict:
    mesh, queries, thresholds = scene_queries(kind, n, workdir, work, sun3d_dir, seed)
    conf = get_preset(preset).replace_flat(overrides) if overrides else get_preset(preset)
    conf = conf if early_stop else without_early_stop(conf)
    loc = Localizer(mesh, device=device, renderer=renderer)
    rows = []
    for i, q in enumerate(tqdm(queries, desc=f"{kind} {preset}", unit="query")):
        image = load_image(q.image, q.camera)
        res = loc.refine(image, q.camera, q.world_from_cam, conf, seed=i)
        gt = q.gt_world_from_cam
        t0, r0 = pose_errors(q.world_from_cam, gt)
        t1, r1 = pose_errors(res.world_from_cam, gt)
        rows.append({"t0": float(t0), "r0": float(r0), "t1": float(t1), "r1": float(r1),
                     "converged": res.converged, "candidates": res.n_candidates, "steps": res.steps,
                     "stage_seconds": [st["seconds"] for st in res.diagnostics["stages"]],
                     "stage_candidates": [len(st["best_scores"]) * _renders_per_beam(conf, si) * st["steps"]
                                          for si, st in enumerate(res.diagnostics["stages"])],
                     **res.timings})
    q0 = queries[0]
    iso = isolated_cost(loc, load_image(q0.image, q0.camera), q0.camera, q0.gt_world_from_cam, conf)
    loc_triangles = loc.refiner.renderer.triangle_count
    loc.close()
    t0, r0 = np.array([r["t0"] for r in rows]), np.array([r["r0"] for r in rows])
    t1, r1 = np.array([r["t1"] for r in rows]), np.array([r["r1"] for r in rows])
    n_cand = sum(r["candidates"] for r in rows)
    per_cand = {k: sum(r[k] for r in rows) / n_cand for k in ("render", "features", "score", "other", "total")}
    return {
        "scene": kind, "preset": preset, "overrides": dict(overrides or {}), "early_stop": early_stop, "mesh": str(mesh),
        "triangles": int(loc_triangles), "n": len(rows),
        "median_before": [float(np.median(t0)), float(np.median(r0))],
        "median_after": [float(np.median(t1)), float(np.median(r1))],
        "thresholds": [list(th) for th in thresholds],
        "recall_before": recall(t0, r0, thresholds),
        "recall_after": recall(t1, r1, thresholds),
        "converged": float(np.mean([r["converged"] for r in rows])),
        "median_seconds_per_query": float(np.median([r["total"] for r in rows])),
        "candidates_per_query": n_cand / len(rows),
        "median_steps_per_query": float(np.median([r["steps"] for r in rows])),
        "per_candidate_ms": {k: 1e3 * v for k, v in per_cand.items()},
        "stages": [f"{'+'.join(st.levels)}@{st.short_side_px}" for st in conf.stages],
        "median_stage_seconds": np.median([r["stage_seconds"] for r in rows], axis=0).tolist(),
        "median_stage_candidates": np.median([r["stage_candidates"] for r in rows], axis=0).tolist(),
        "isolated_render_plus_features_ms": 1e3 * iso,
        "ratio_to_isolated": per_cand["total"] / iso,
        "rows": rows,
    }


def print_report(r: dict) -> None:
    pc = r["per_candidate_ms"]
    stop = "early stop" if r["early_stop"] else "no early stop: every stage runs its full budget"
    over = "".join(f", {k}={v}" for k, v in r["overrides"].items())
    print(f"\n== {r['scene']} ({r['triangles']} triangles, {r['n']} queries, preset {r['preset']}{over}, {stop})")
    print(f"median error before: {r['median_before'][0]:.3f} m / {r['median_before'][1]:.2f} deg")
    print(f"median error after:  {r['median_after'][0]:.3f} m / {r['median_after'][1]:.2f} deg")
    (ta, ra), (tb, rb) = r["thresholds"]
    print(f"recall ({ta:g} m, {ra:g} deg) / ({tb:g} m, {rb:g} deg): before {r['recall_before'][0]:.2f} / "
          f"{r['recall_before'][1]:.2f}"
          f", after {r['recall_after'][0]:.2f} / {r['recall_after'][1]:.2f}; converged {r['converged']:.2f}")
    print(f"time per query (median): {r['median_seconds_per_query']:.1f} s, "
          f"{r['candidates_per_query']:.0f} candidates and {r['median_steps_per_query']:.0f} steps per query (median)")
    print(f"per candidate: render {pc['render']:.2f} ms, features {pc['features']:.2f} ms, score {pc['score']:.3f} ms,"
          f" other {pc['other']:.2f} ms, total {pc['total']:.2f} ms")
    print("per stage (median s / candidates): " + ", ".join(
        f"{name} {sec:.1f} s / {n:.0f}" for name, sec, n in
        zip(r["stages"], r["median_stage_seconds"], r["median_stage_candidates"])))
    print(f"isolated render + feature pass per candidate: {r['isolated_render_plus_features_ms']:.2f} ms; "
          f"ratio {r['ratio_to_isolated']:.3f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", nargs="+", default=["street", "room", "sun3d"], choices=SCENES)
    p.add_argument("--n", type=int, default=20)
    p.add_argument("--preset", default="standalone")
    p.add_argument("--device", default="cpu")
    p.add_argument("--renderer", default="batched", choices=["batched", "pyrender"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set-key", action="append", default=[], help="refiner override KEY=VALUE (repeatable)")
    p.add_argument("--no-early-stop", action="store_true", help="run every stage to its full step budget")
    p.add_argument("--work", type=Path, default=Path(__file__).resolve().parents[1] / "runs" / "bench_render",
                   help="where the real mesh and its queries are kept between runs (shared with bench_render.py)")
    p.add_argument("--sun3d-dir", type=Path,
                   default=Path(__file__).resolve().parents[1].parent / "shared" / "data" / "sun3d_studyroom")
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = p.parse_args()
    import torch

    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, device {args.device}, "
          f"renderer {args.renderer}")
    with tempfile.TemporaryDirectory() as tmp:
        reports = [bench_scene(k, args.n, args.preset, args.device, Path(tmp), args.seed, args.renderer,
                               early_stop=not args.no_early_stop, work=args.work, sun3d_dir=args.sun3d_dir,
                               overrides=dict(kv.split("=", 1) for kv in args.set_key))
                   for k in args.scenes]
    for r in reports:
        print_report(r)
    if args.json:
        args.json.write_text(json.dumps(reports, indent=1))


if __name__ == "__main__":
    main()
