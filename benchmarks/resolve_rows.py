"""Solve a preset's last stages again from the beam results saved in ``bench_truth.py`` rows.

Each row of ``bench_truth.py --json`` keeps the poses its verdict read
(``diagnostics.judge_inputs.poses``: one per beam, after the stages the preset solved). This
script hands those poses to the preset's solved stages from ``--from-stage`` on
(``Refiner._align_stages``, as ``refine`` does after its beams), with the real renderer,
features and judge, and no new beam search. For the standalone preset's restart (its stages 4-6,
``restart_starts``) start at stage 3: Gauss-Newton at the fine level again from the saved results
(they stay put: it stopped there), whose results are what each beam keeps where none of its
restarted starts ends lower. The beams' search before is the saved run's; only the solved stages'
draws (the restart's start directions) come from ``--seed``.

    python benchmarks/resolve_rows.py --rows ROWS.json --set NAME:MESH:QUERIES_JSON
        [--preset standalone] [--from-stage 3] [--set-key stages.4.restart_starts=4] [--seed 0]
        --json OUT.json

Prints the set's summary before and after (as ``bench_truth.py``) and every query whose error
or verdict changed; ``--json`` writes ``bench_truth.py``'s format (``--replot`` reads it).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_truth import result_row, summarize, write_json  # noqa: E402

from mcloc_ros.geometry import up_vector  # noqa: E402
from mcloc_ros.presets import get_preset  # noqa: E402
from mcloc_ros.queries import load_image, load_queries  # noqa: E402
from mcloc_ros.refiner import TIMING_KEYS, Localizer, search_space  # noqa: E402


def line(name: str, s: dict) -> str:
    return (f"{name:8s} med {100 * s['median_t_m']:5.1f} cm {s['median_r_deg']:5.2f} deg | R5 {s['recall_5cm_5deg']:4.0%}"
            f" R10 {s['recall_10cm_5deg']:4.0%} | conv {s['converged']:2d}/{s['n']} fail {s['failures']} "
            f"(flagged {s['failures_flagged']}) farther {s['converged_farther']} | calib conv {s['calib_converged']:.3f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rows", type=Path, required=True, help="bench_truth.py --json file")
    p.add_argument("--set", required=True, help="NAME:MESH:QUERIES_JSON (NAME: the set's name in --rows)")
    p.add_argument("--preset", default="standalone")
    p.add_argument("--from-stage", type=int, default=3, help="first stage solved again (a solved stage)")
    p.add_argument("--set-key", action="append", default=[], help="refiner override KEY=VALUE (repeatable)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    conf = get_preset(args.preset)
    if args.set_key:
        conf = conf.replace_flat(dict(kv.split("=", 1) for kv in args.set_key))
    if not conf.searched_stages <= args.from_stage < len(conf.stages):
        p.error(f"--from-stage {args.from_stage}: the preset solves stages {conf.searched_stages} to "
                f"{len(conf.stages) - 1} (align_stages {conf.align_stages})")
    name, mesh, qpath = args.set.split(":")
    base_rows = json.loads(args.rows.read_text())["sets"][name]["rows"]
    queries = {q.extra.get("name", str(i)): (i, q) for i, q in enumerate(load_queries(Path(qpath)))}
    loc = Localizer(mesh)
    ref = loc.refiner
    rows = []
    for base in tqdm(base_rows, desc=name, unit="query"):
        i, q = queries[base["name"]]
        image = load_image(q.image, q.camera)
        pc = q.extra.get("prior_covariance")
        pc = None if pc is None else np.asarray(pc, dtype=float).reshape(6, 6)
        scale, corr = search_space(conf, pc, up_vector(q.extra.get("up_axis", "z")))
        start_cov = corr * np.outer(scale, scale)
        ji = base["extra"]["diagnostics"]["judge_inputs"]
        beams = [SimpleNamespace(best_pose=np.asarray(v, dtype=float).reshape(4, 4)) for v in ji["poses"]]
        ref._t, ref._n, ref.last_trace = dict.fromkeys(TIMING_KEYS, 0.0), 0, {}
        done = {"stages": [], "history": [], "steps": 0, "gated": 0, "depth_m": ji["depth_m"], "window": [],
                "path": []}
        t_start = time.perf_counter()
        res = ref._align_stages(image, q.camera, q.world_from_cam, conf, args.from_stage, beams, scale, start_cov,
                                np.linalg.inv(start_cov), t_start, {}, np.random.default_rng(args.seed + i), done)
        secs = time.perf_counter() - t_start
        row = result_row(base["name"], q.world_from_cam, q.gt_world_from_cam, res, secs)
        row["base"] = {k: base[k] for k in ("t1", "r1", "converged", "d2", "score", "seconds")}
        rows.append(row)
    loc.close()
    print(f"{name}: {len(rows)} rows from {args.rows}, stages {args.from_stage}-{len(conf.stages) - 1} solved again; "
          f"median {np.median([r['seconds'] for r in rows]):.1f} s a query for them")
    print(line("before", summarize(base_rows)))
    print(line("after", summarize(rows)))
    for r in rows:
        b = r["base"]
        if abs(r["t1"] - b["t1"]) > 0.005 or abs(r["r1"] - b["r1"]) > 0.25 or r["converged"] != b["converged"]:
            print(f"   {r['name']:20s} {100 * b['t1']:6.1f} cm {b['r1']:5.2f} deg conv {int(b['converged'])} d2 {b['d2']:7.1f}"
                  f" -> {100 * r['t1']:6.1f} cm {r['r1']:5.2f} deg conv {int(r['converged'])} d2 {r['d2']:7.1f}"
                  f"  {r['reason'][:60]}")
    if args.json:
        write_json(args.json, {"preset": args.preset, "overrides": args.set_key, "resolved_from": str(args.rows),
                               "from_stage": args.from_stage, "sets": {name: {"summary": summarize(rows), "rows": rows,
                                                                              "complete": True}}})


if __name__ == "__main__":
    main()
