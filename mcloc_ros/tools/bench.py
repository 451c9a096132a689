"""``mcloc bench``: query sets with calibration, accuracy, convergence, basin, ablation and
cost report with plots.

For each scene (street, room, street-fused, room-fused, sun3d, tum or a folder with
queries.json), writes OUT/<scene>/*.png, and for all of them OUT/report.md and
OUT/results.json (every number of the report comes from results.json). The ``sets`` analysis
runs issue 7's query sets (standalone from 0.3 m / 10 deg, 0.6 m / 20 deg and 1 m / 30 deg,
each with and without prior covariance, and the refine preset from 0.1 m / 5 deg) and reports
per set the medians, recalls, covariance calibration, convergence flags, results farther than
their start and time (``mcloc_ros.metrics.summarize_set``), with an error-vs-reported-sigma
plot. ``--quick`` shrinks everything to a few minutes on a 2-core CPU.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

from ..render.base import BACKENDS

__all__ = ["add_arguments", "run", "main", "ANALYSES", "cpu_model"]

ANALYSES = ("views", "sets", "accuracy", "convergence", "basin", "ablations", "cost")


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _machine() -> dict:
    import torch

    cpu = cpu_model()
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parents[2], timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return {"cpu": cpu, "cores": os.cpu_count(), "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(), "os": platform.platform(), "commit": commit,
            "date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def _count_runs(bc, scene, analyses, n_backbones: int) -> int:
    nq = len(scene.queries)
    n = 0
    if "sets" in analyses:
        n += nq * len(bc.sets)
    if "accuracy" in analyses:
        n += nq * len(bc.presets)
    if "convergence" in analyses:
        n += len(bc.grid_trans_m) * len(bc.grid_rot_deg) * bc.seeds
    if "basin" in analyses:
        n += len(scene.meshes) * min(bc.basin_queries, nq)
    if "ablations" in analyses:
        k = min(bc.ablation_queries, nq)
        n += k * (2 + len(bc.beams_list) + (n_backbones if n_backbones > 1 else 0))
    if "cost" in analyses:
        n += (len(bc.cand_list) + len(bc.res_list)) * bc.cost_repeats
    return n


def _bench_scene(scene, bc, analyses, out_dir: Path, device: str, resnet18_checkpoint: str | None,
                 progress: bool, renderer: str = "batched") -> dict:
    from tqdm import tqdm

    from ..analysis import analyses as A
    from ..analysis import plots as P
    from ..features import FeatureExtractor
    from ..refiner import Refiner
    from ..render import Renderer

    t0 = time.perf_counter()
    fx = FeatureExtractor("efficientnet-lite0", device=device)
    extractors = {"efficientnet-lite0": fx}
    backbone_note = ""
    if resnet18_checkpoint:
        extractors["resnet18"] = FeatureExtractor("resnet18", device=device, checkpoint=resnet18_checkpoint)
    else:
        backbone_note = ("ResNet-18 (the paper's backbone) was not run: it needs a torchvision-format "
                         "checkpoint given with --resnet18-checkpoint, and none is bundled or downloadable "
                         "here; EfficientNet-Lite0 (weights from its wheel) is the only pre-trained backbone "
                         "available, so the backbone ablation is features vs photometric only.")
    renderers = {k: Renderer(p, backend=renderer) for k, p in scene.meshes.items()}
    main_key = next(k for k in ("textured", "colour", "raw") if k in renderers)
    refiner = Refiner(renderers[main_key], fx)
    total = _count_runs(bc, scene, analyses, len(extractors))
    bar = tqdm(total=total, desc=f"bench {scene.name}", unit="run", disable=not progress)
    step = lambda: bar.update(1)  # noqa: E731
    res: dict = {"scene": {"name": scene.name, "meshes": {k: str(v) for k, v in scene.meshes.items()},
                           "n_queries": len(scene.queries), "up": scene.up, "scale": scene.scale,
                           "notes": scene.notes}}
    try:
        if "views" in analyses:
            v = A.run_views(scene, renderers, bc)
            P.plot_views(v, out_dir / "views.png", scene.name)
            res["views"] = {k: v[k] for k in ("initial_trans_m", "initial_rot_deg")}
        if "sets" in analyses:
            res["sets"] = A.run_sets(scene, refiner, bc, step)
            P.plot_sigma_scatter({k: {**v["per_result"]} for k, v in res["sets"]["sets"].items()},
                                 out_dir / "sigma.png", scene.name)
        if "accuracy" in analyses:
            res["accuracy"] = A.run_accuracy(scene, refiner, bc, step)
            P.plot_accuracy(res["accuracy"], out_dir / "accuracy.png", scene.name)
        if "convergence" in analyses:
            res["convergence"] = A.run_convergence(scene, refiner, bc, step)
            P.plot_convergence(res["convergence"], out_dir / "convergence.png", scene.name)
        if "basin" in analyses:
            res["basin"] = A.run_basin(scene, renderers, fx, bc, step)
            P.plot_basin_levels(res["basin"], out_dir / "basin_levels.png", scene.name, main_key)
            P.plot_basin_variants(res["basin"], out_dir / "basin_variants.png", scene.name)
        if "ablations" in analyses:
            res["ablation_score"] = A.run_score_ablation(scene, renderers[main_key], fx, bc, step)
            res["ablation_beams"] = A.run_beams_ablation(scene, refiner, bc, step)
            if len(extractors) > 1:
                res["ablation_backbone"] = A.run_backbone_ablation(scene, renderers[main_key], extractors, bc, step)
            res["backbone_note"] = backbone_note
            P.plot_ablations(res["ablation_score"], res["ablation_beams"], res.get("ablation_backbone"),
                             out_dir / "ablations.png", scene.name)
        if "cost" in analyses:
            res["cost"] = A.run_cost(scene, refiner, bc, step)
            if "accuracy" in res:
                P.plot_cost(res["cost"], res["accuracy"], out_dir / "cost.png", scene.name)
    finally:
        bar.close()
        _close_all(renderers.values())
    res["seconds"] = time.perf_counter() - t0
    return res


def _close_all(renderers) -> None:
    """Close renderers, the first error re-raised after all were tried. pyrender's EGL
    platform terminates the process-wide EGL display when one context is deleted, so closing
    the second of two live renderers can fail inside EGL; that failure is harmless here (the
    display is already gone) and is not re-raised."""
    first = True
    for r in renderers:
        try:
            r.close()
        except Exception:  # noqa: BLE001 (EGLError after the shared display was terminated)
            if first:
                raise
        first = False


def main(scenes: list[str], out: str | Path, quick: bool = False, device: str = "cpu",
         presets: list[str] | None = None, seeds: int | None = None, n_queries: int | None = None,
         analyses: list[str] | None = None, resnet18_checkpoint: str | None = None,
         width: int | None = None, height: int | None = None, short_side_px: int | None = None,
         steps_scale: float | None = None, conv_steps: tuple[int, int, int] | None = None,
         grid_trans_m: list[float] | None = None, grid_rot_deg: list[float] | None = None,
         work_dir: str | Path | None = None, sun3d_dir: str | Path | None = None,
         mesh: str | Path | None = None, up_axis: str | None = None, scale: float | None = None,
         command: str = "", overwrite: bool = False, progress: bool = True, sets: list[str] | None = None,
         tum_dir: str | Path | None = None, simplify_to: int | None = None, renderer: str = "batched") -> dict:
    """Run the analyses on each scene; writes OUT/report.md, OUT/results.json and
    OUT/<scene>/*.png; returns the results dict."""
    from ..analysis.analyses import FULL, QUICK
    from ..analysis.analyses import QUERY_SETS
    from ..analysis.report import scene_section
    from ..analysis.scene import prepare_scene
    from ..presets import get_preset

    out = Path(out)
    for p in (out / "report.md", out / "results.json"):
        if p.exists() and not overwrite:
            raise FileExistsError(f"'{p}' exists; pass --overwrite to replace it")
    analyses = list(analyses or ANALYSES)
    bad = [a for a in analyses if a not in ANALYSES]
    if bad:
        raise ValueError(f"unknown analysis {bad[0]!r}; choose from {', '.join(ANALYSES)}")
    bc = QUICK if quick else FULL
    upd = {}
    if presets:
        for p in presets:
            get_preset(p)  # validates the name
        upd["presets"] = tuple(presets)
    for key, val in (("seeds", seeds), ("n_queries", n_queries), ("short_side_px", short_side_px),
                     ("steps_scale", steps_scale)):
        if val is not None:
            upd[key] = val
    if conv_steps is not None:
        upd["conv_steps"] = tuple(int(v) for v in conv_steps)
    if grid_trans_m:
        upd["grid_trans_m"] = tuple(grid_trans_m)
    if grid_rot_deg:
        upd["grid_rot_deg"] = tuple(grid_rot_deg)
    if sets:
        known = [q.name for q in QUERY_SETS]
        bad_sets = [x for x in sets if x not in known]
        if bad_sets:
            raise ValueError(f"unknown query set {bad_sets[0]!r}; choose from: {'; '.join(known)}")
        upd["sets"] = tuple(sets)
    bc = dataclasses.replace(bc, **upd)
    w = width or (160 if quick else 320)
    h = height or (120 if quick else 240)
    work = Path(work_dir) if work_dir else out / "scenes"
    machine = _machine()
    results: dict = {"command": command, "quick": quick, "machine": machine,
                     "bench": {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(bc).items()},
                     "scenes": {}}
    sections = []
    t_all = time.perf_counter()
    for s in scenes:
        tri = simplify_to if simplify_to is not None else (15000 if quick else 100000)
        scene = prepare_scene(s, work, n_queries=bc.n_queries, width=w, height=h, sun3d_dir=sun3d_dir,
                              simplify_to=tri, mesh=mesh, up=up_axis, scale=scale, tum_dir=tum_dir, quick=quick)
        sdir = out / scene.name
        sdir.mkdir(parents=True, exist_ok=True)
        r = _bench_scene(scene, bc, analyses, sdir, device, resnet18_checkpoint, progress, renderer)
        r["bench"] = results["bench"]
        results["scenes"][scene.name] = r
        sections.append(scene_section(scene.name, r, img_prefix=f"{scene.name}/"))
        # Write after every scene so that a cut-off run keeps what it finished.
        results["seconds"] = time.perf_counter() - t_all
        _write(out, results, sections)
    return results


def _write(out: Path, results: dict, sections: list[str]) -> None:
    from ..analysis.report import sets_overview

    m = results["machine"]
    head = [f"# mcloc bench report{' (quick)' if results['quick'] else ''}", "",
            f"Command: `{results['command']}`", "",
            f"Machine: {m['cpu']}, {m['cores']} cores, torch {m['torch']} ({m['torch_threads']} threads), "
            f"Python {m['python']}, {m['os']}; commit {m['commit'] or 'unknown'}; {m['date_utc']}. "
            f"Total wall time {results['seconds']:.0f} s.", ""]
    head += sets_overview(results["scenes"])
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=1))
    (out / "report.md").write_text("\n".join(head) + "\n" + "\n".join(sections))


def _floats(s: str | None) -> list[float] | None:
    return [float(v) for v in s.split(",")] if s else None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", required=True,
                        help="comma-separated: street, room, street-fused, room-fused, sun3d, tum, or a folder with "
                             "queries.json (+ info.json)")
    parser.add_argument("--out", required=True, help="output folder (report.md, results.json, <scene>/*.png)")
    parser.add_argument("--quick", action="store_true", help="minimal sizes: a few minutes on a 2-core CPU")
    parser.add_argument("--device", default="cpu", help="torch device of the features (cpu, cuda)")
    parser.add_argument("--renderer", default="batched", choices=BACKENDS,
                        help="render backend: batched (default) or pyrender (the reference)")
    parser.add_argument("--presets", default=None, help="comma-separated presets of the accuracy table")
    parser.add_argument("--seeds", type=int, default=None, help="seeds per convergence cell")
    parser.add_argument("--queries", type=int, default=None, help="queries per scene")
    parser.add_argument("--analyses", default=None, help=f"comma-separated subset of {','.join(ANALYSES)}")
    parser.add_argument("--resnet18-checkpoint", default=None, help="torchvision-format ResNet-18 weights")
    parser.add_argument("--width", type=int, default=None, help="query image width of generated scenes")
    parser.add_argument("--height", type=int, default=None, help="query image height of generated scenes")
    parser.add_argument("--short-side", type=int, default=None, help="working short side (px) of the refiner")
    parser.add_argument("--steps-scale", type=float, default=None, help="factor on the presets' step counts")
    parser.add_argument("--conv-steps", default=None, help="coarse,mid,fine steps of the bench schedule")
    parser.add_argument("--grid-trans", default=None, help="convergence grid translations (m, x scene scale)")
    parser.add_argument("--grid-rot", default=None, help="convergence grid rotations (deg)")
    parser.add_argument("--work", default=None, help="folder for generated scenes (default OUT/scenes)")
    parser.add_argument("--sun3d-dir", default=None, help="SUN3D study-room folder (default ../shared/data/...)")
    parser.add_argument("--tum-dir", default=None, help="TUM fr3/teddy folder (default ../shared/data/tum_fr3_teddy)")
    parser.add_argument("--sets", default=None,
                        help="';'-separated query sets of the sets analysis (default: all seven, e.g. "
                             "'standalone 0.3 m / 10 deg no cov;refine 0.1 m / 5 deg no cov')")
    parser.add_argument("--simplify-to", type=int, default=None,
                        help="triangles of the TSDF meshes (real and fused scenes; default 100000, quick 15000; 0 = all)")
    parser.add_argument("--mesh", default=None, help="folder scenes: the mesh (default: from info.json)")
    parser.add_argument("--up-axis", default=None, help="folder scenes: world vertical (default: info.json or z)")
    parser.add_argument("--scale", type=float, default=None,
                        help="scale of the grid / basin translations (default: street 1, room and sun3d 0.1, folders 1)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing report")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from ..analysis.scene import BenchSceneError
    from ..presets import ConfError

    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    conv = [int(v) for v in args.conv_steps.split(",")] if args.conv_steps else None
    if conv is not None and len(conv) != 3:
        print("mcloc bench: error: --conv-steps needs three numbers (coarse,mid,fine)")
        return 2
    try:
        res = main([s for s in args.scene.split(",") if s], args.out, quick=args.quick, device=args.device,
                   presets=args.presets.split(",") if args.presets else None, seeds=args.seeds,
                   n_queries=args.queries, analyses=args.analyses.split(",") if args.analyses else None,
                   resnet18_checkpoint=args.resnet18_checkpoint, width=args.width, height=args.height,
                   short_side_px=args.short_side, steps_scale=args.steps_scale, conv_steps=conv,
                   grid_trans_m=_floats(args.grid_trans), grid_rot_deg=_floats(args.grid_rot),
                   work_dir=args.work, sun3d_dir=args.sun3d_dir, mesh=args.mesh, up_axis=args.up_axis,
                   scale=args.scale, sets=[x.strip() for x in args.sets.split(";") if x.strip()] if args.sets else None,
                   tum_dir=args.tum_dir, simplify_to=args.simplify_to,
                   command="mcloc " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["bench"]
                   else "mcloc bench " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
                   overwrite=args.overwrite, progress=not args.no_progress, renderer=args.renderer)
    except (BenchSceneError, ConfError, ValueError, FileExistsError, ImportError) as err:
        print(f"mcloc bench: error: {err}")
        return 1
    print(f"wrote {Path(args.out) / 'report.md'} ({', '.join(res['scenes'])}; {res['seconds']:.0f} s)")
    return 0
