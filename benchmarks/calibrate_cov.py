"""Calibrate ``cov_image_sigma_deg`` on real results: how many errors each candidate value's
95 % ellipsoid holds.

Recomputes each result's covariance (``refiner.result_covariance``: the image term at the
found pose, the map floor, the agreeing beams' spread) from a ``bench_truth.py`` run's rows
(``--json``) and traces (``--traces``) for several values of the image-space sigma, and
prints the share of the converged results whose error lies inside the 95 % ellipsoid (6 dof),
per set and pooled. Only the covariance changes; the poses and ``converged`` are the run's.

    python benchmarks/calibrate_cov.py --set NAME:MESH:QUERIES:RUN.json:TRACE_DIR [--set ...]
        [--preset standalone] [--sigmas 0.1,0.15,0.2,0.25]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mcloc_ros.metrics import CHI2_6DOF_95, mahalanobis_sq
from mcloc_ros.presets import get_preset
from mcloc_ros.queries import load_queries
from mcloc_ros.refiner import Localizer, result_covariance


def load_set(spec: str):
    name, mesh, queries, run, traces = spec.split(":")
    rows = next(iter(json.loads(Path(run).read_text())["sets"].values()))["rows"]
    qs = load_queries(Path(queries))
    index = {q.extra.get("name", str(i)): i for i, q in enumerate(qs)}
    items = []
    for row in rows:
        i = index[row["name"]]
        files = list(Path(traces).glob(f"*_{i:03d}.npz"))
        if len(files) != 1:
            raise SystemExit(f"{name}: expected one trace for query {i} in {traces}, found {len(files)}")
        items.append((row, qs[i], np.load(files[0])))
    return name, mesh, items


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--set", action="append", required=True, help="NAME:MESH:QUERIES:RUN.json:TRACE_DIR")
    p.add_argument("--preset", default="standalone")
    p.add_argument("--sigmas", default="0.1,0.15,0.2,0.25,0.3")
    args = p.parse_args(argv)
    sigmas = [float(v) for v in args.sigmas.split(",")]
    conf = get_preset(args.preset)
    inside: dict[str, dict[float, list[bool]]] = {}
    for spec in args.set:
        name, mesh, items = load_set(spec)
        loc = Localizer(mesh)
        try:
            ref = loc.refiner
            inside[name] = {s: [] for s in sigmas}
            for row, q, z in tqdm(items, desc=name, unit="result"):
                if not row["converged"]:
                    continue
                cam = q.camera.with_short_side(conf.stages[-1].short_side_px)
                found, gt = z["found"], z["gt"]
                info, _ = ref._image_info(found[None], cam)[0]
                others = [b for b in z["best"] if not np.allclose(b, found)]
                for s in sigmas:
                    c = dataclasses.replace(conf, cov_image_sigma_deg=s)
                    cov, _ = result_covariance(c, info, z["scale"], cam.fx, float(z["depth_m"]), found, others)
                    d2 = float(mahalanobis_sq(found[None], gt[None], cov[None])[0])
                    inside[name][s].append(d2 <= CHI2_6DOF_95)
        finally:
            loc.close()
    print(f"{'cov_image_sigma_deg':>20s} " + " ".join(f"{n:>16s}" for n in inside) + f" {'pooled':>16s}")
    for s in sigmas:
        cells = [f"{np.mean(v[s]):6.0%} ({sum(v[s])}/{len(v[s])})" for v in inside.values()]
        pooled = [x for v in inside.values() for x in v[s]]
        print(f"{s:20.3f} " + " ".join(f"{c:>16s}" for c in cells) + f" {np.mean(pooled):6.0%} ({sum(pooled)}/{len(pooled)})".rjust(17))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
