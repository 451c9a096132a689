"""``mcloc demo``: the embedded default job.

Makes the synthetic street scene, perturbs its query poses by a known error, refines them
with a preset and prints the errors before and after and the time per query.
"""
from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np

from ..presets import preset_names
from . import refine as refine_tool

__all__ = ["main", "add_arguments", "run"]


def main(out: Path = Path("runs/demo"), kind: str = "street", n_queries: int = 5, preset: str = "standalone",
         init_trans_m: float = 1.5, init_rot_deg: float = 10.0, device: str = "cpu", seed: int = 0,
         overwrite: bool = True) -> dict:
    """Run the demo into ``out``; returns the median errors and time per query."""
    from ..scenes import make_scene

    out = Path(out)
    if out.exists():
        previous_demo = (out / "scene" / "scene.json").is_file() or not any(out.iterdir())
        if not overwrite or not previous_demo:
            raise FileExistsError(f"'{out}' exists and is not an earlier demo's output; choose another --out")
        shutil.rmtree(out)
    print(f"making the synthetic {kind} scene with {n_queries} queries "
          f"({init_trans_m} m / {init_rot_deg} deg initial error) in {out}")
    queries = make_scene(kind, out / "scene", n_queries=n_queries, seed=seed, init_trans_m=init_trans_m,
                         init_rot_deg=init_rot_deg)
    print(f"refining with the '{preset}' preset on {device}")
    results = refine_tool.main(out / "scene" / "mesh.glb", queries, out / "results.json", preset=preset,
                               device=device, seed=seed, overwrite=True)
    refine_tool.print_summary(results)
    errs = [r["errors"] for r in results]
    summary = {
        "median_trans_before_m": float(np.median([e["initial_trans_m"] for e in errs])),
        "median_rot_before_deg": float(np.median([e["initial_rot_deg"] for e in errs])),
        "median_trans_after_m": float(np.median([e["trans_m"] for e in errs])),
        "median_rot_after_deg": float(np.median([e["rot_deg"] for e in errs])),
        "median_seconds_per_query": float(np.median([r["seconds"] for r in results])),
    }
    print(f"results in {out / 'results.json'}")
    return summary


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("runs/demo"))
    p.add_argument("--kind", default="street", choices=["street", "room"])
    p.add_argument("--n-queries", type=int, default=5)
    p.add_argument("--preset", default="standalone", choices=preset_names())
    p.add_argument("--init-trans-m", type=float, default=1.5)
    p.add_argument("--init-rot-deg", type=float, default=10.0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--seed", type=int, default=0)


def run(args: argparse.Namespace) -> int:
    main(args.out, args.kind, args.n_queries, args.preset, args.init_trans_m, args.init_rot_deg, args.device,
         args.seed)
    return 0
