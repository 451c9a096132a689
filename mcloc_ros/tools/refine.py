"""``mcloc refine``: refine the initial poses of a queries file against a mesh."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..geometry import pose_errors
from ..presets import RefinerConf, get_preset, preset_names
from ..queries import Query, QueryError, load_image, load_queries, query_to_json
from ..render.base import BACKENDS

__all__ = ["main", "parse_overrides", "add_arguments", "run"]


def parse_overrides(items: list[str]) -> dict[str, str]:
    """['stages.0.steps=10', 'beams=2'] -> {'stages.0.steps': '10', 'beams': '2'}."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def main(mesh: Path, queries: Path, out: Path, preset: str = "standalone", device: str = "cpu",
         up_axis: str | None = None, backbone: str = "efficientnet-lite0", checkpoint: str | None = None,
         overrides: dict[str, str] | None = None, seed: int = 0, overwrite: bool = False,
         progress: bool = True, renderer: str = "batched") -> list[dict]:
    """Refine every query; writes ``out`` (results JSON) and returns its entries.

    ``up_axis`` None: each query's optional ``up_axis`` key, else "z"."""
    from tqdm import tqdm

    from ..refiner import Localizer

    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"'{out}' exists; pass --overwrite to replace it")
    conf: RefinerConf = get_preset(preset).replace_flat(overrides or {})
    qs: list[Query] = load_queries(queries)
    loc = Localizer(mesh, backbone=backbone, device=device, checkpoint=checkpoint, renderer=renderer)
    base = Path(queries).resolve().parent
    results = []
    try:
        for i, q in enumerate(tqdm(qs, desc="refine", unit="query", disable=not progress)):
            image = load_image(q.image, q.camera)
            prior_cov = q.extra.get("prior_covariance")
            prior_cov = None if prior_cov is None else np.asarray(prior_cov, dtype=float).reshape(6, 6)
            up = up_axis or q.extra.get("up_axis", "z")
            res = loc.refine(image, q.camera, q.world_from_cam, conf, seed=seed + i, prior_cov=prior_cov, up=up)
            entry = query_to_json(Query(q.image.resolve(), q.camera, q.world_from_cam, q.extra), base)
            entry.update(res.to_json())
            gt = q.gt_world_from_cam
            if gt is not None:
                t0, r0 = pose_errors(q.world_from_cam, gt)
                t1, r1 = pose_errors(res.world_from_cam, gt)
                entry["errors"] = {"initial_trans_m": float(t0), "initial_rot_deg": float(r0),
                                   "trans_m": float(t1), "rot_deg": float(r1)}
            results.append(entry)
    finally:
        loc.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"preset": preset, "renderer": renderer, "config": conf.to_flat(), "results": results},
                              indent=1))
    return results


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mesh", type=Path, required=True, help="mesh file (glb, gltf, obj, ply)")
    p.add_argument("--queries", type=Path, required=True, help="queries JSON file")
    p.add_argument("--out", type=Path, required=True, help="results JSON file to write")
    p.add_argument("--preset", default="standalone", choices=preset_names())
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--renderer", default="batched", choices=BACKENDS,
                   help="render backend: batched (one draw per step, level of detail) or pyrender (the reference)")
    p.add_argument("--up-axis", default=None, choices=["x", "y", "z", "-x", "-y", "-z"],
                   help="the scene's vertical axis (ROS maps: z; glTF: y); default: each query's "
                        "'up_axis' key, else z")
    p.add_argument("--backbone", default="efficientnet-lite0")
    p.add_argument("--checkpoint", default=None, help="weights file for the backbone (resnet18 needs one)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a refiner setting by its flat key, e.g. stages.0.steps=10")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overwrite", action="store_true")


def run(args: argparse.Namespace) -> int:
    try:
        results = main(args.mesh, args.queries, args.out, args.preset, args.device, args.up_axis, args.backbone,
                       args.checkpoint, parse_overrides(args.overrides), args.seed, args.overwrite,
                       renderer=args.renderer)
    except (QueryError, FileExistsError, ValueError) as err:
        print(f"error: {err}")
        return 2
    print_summary(results)
    print(f"wrote {args.out}")
    return 0


def print_summary(results: list[dict]) -> None:
    """Per-query line and medians, when the queries carry ground truth."""
    rows = [r for r in results if "errors" in r]
    for i, r in enumerate(results):
        e = r.get("errors")
        err = (f"{e['initial_trans_m']:.3f} m {e['initial_rot_deg']:.2f} deg -> "
               f"{e['trans_m']:.3f} m {e['rot_deg']:.2f} deg  " if e else "")
        print(f"[{i:3d}] {err}score {r['initial_score']:.4f} -> {r['score']:.4f}  "
              f"converged {r['converged']!s:5}  {r['seconds']:.1f} s")
    if rows:
        med = {k: float(np.median([r["errors"][k] for r in rows]))
               for k in ("initial_trans_m", "initial_rot_deg", "trans_m", "rot_deg")}
        print(f"median error: before {med['initial_trans_m']:.3f} m / {med['initial_rot_deg']:.2f} deg, "
              f"after {med['trans_m']:.3f} m / {med['rot_deg']:.2f} deg")
    if results:
        print(f"median time per query: {np.median([r['seconds'] for r in results]):.1f} s")
