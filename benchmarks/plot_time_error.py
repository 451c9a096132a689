"""Time per query against median error, one point per set of each ``bench_truth.py --json`` file
(or per scene of each ``bench_refiner.py --json`` file, or one per ``mcloc refine`` results file
whose queries carry ground truth).

    python benchmarks/plot_time_error.py A.json[:LABEL[:SET]] B.json[:LABEL[:SET]] ... --out time_error.png

Each point is one set of one file (its label: LABEL, else the file's preset, and the set's
name: SET, else the set's own name; a results file's set is its file name without SET); the x
axis is the median seconds per query (log scale), the y axis the median position error (cm)
with the median rotation error (deg) written beside the point. Points of one set
share a colour, so that presets and schedules on the same queries compare at a glance. Only
compare files whose seconds were taken at the same load (say which in the caption).
"""
from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path


def load_points(specs: list[str]) -> list[dict]:
    points = []
    for spec in specs:
        path, _, rest = spec.partition(":")
        label, _, set_as = rest.partition(":")
        doc = json.loads(Path(path).read_text())
        if isinstance(doc, list):  # bench_refiner.py: one report per scene
            for rep in doc:
                points.append({"label": label or str(rep["preset"]), "set": set_as or str(rep["scene"]),
                               "s": float(rep["median_seconds_per_query"]),
                               "t_cm": 100.0 * float(rep["median_after"][0]), "r_deg": float(rep["median_after"][1])})
            continue
        name = label or str(doc.get("preset", Path(path).stem))
        if "results" in doc:  # mcloc refine: one set, errors per query
            rows = doc["results"]
            if not rows or any("errors" not in r for r in rows):
                raise SystemExit(f"{path}: a results file needs every query's errors (queries with ground truth)")
            points.append({"label": name, "set": set_as or Path(path).stem,
                           "s": statistics.median(float(r["seconds"]) for r in rows),
                           "t_cm": 100.0 * statistics.median(float(r["errors"]["trans_m"]) for r in rows),
                           "r_deg": statistics.median(float(r["errors"]["rot_deg"]) for r in rows)})
            continue
        for set_name, s in doc["sets"].items():
            su = s["summary"]
            points.append({"label": name, "set": set_as or set_name, "s": float(su["median_s"]),
                           "t_cm": 100.0 * float(su["median_t_m"]), "r_deg": float(su["median_r_deg"])})
    return points


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("files", nargs="+", help="bench_truth.py or bench_refiner.py --json files, each optionally "
                   "FILE:LABEL")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--title", default="time per query against median error")
    args = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = load_points(args.files)
    sets = sorted({q["set"] for q in points})
    colours = {name: plt.get_cmap("tab10")(i % 10) for i, name in enumerate(sets)}
    fig, ax = plt.subplots(figsize=(7, 4.5))
    seen: dict[str, int] = {}
    for q in points:
        ax.scatter(q["s"], q["t_cm"], color=colours[q["set"]], s=36)
        k = seen[q["set"]] = seen.get(q["set"], -1) + 1  # points of one set often lie close: labels alternate
        ax.annotate(f"{q['label']} ({q['r_deg']:.2f} deg)", (q["s"], q["t_cm"]), fontsize=7,
                    xytext=(4, 3 + 10 * (k % 3)) if k % 2 == 0 else (4, -10 - 10 * (k % 3)),
                    textcoords="offset points")
    for name in sets:
        ax.scatter([], [], color=colours[name], label=name)
    ax.set_xscale("log")
    ax.set_xlabel("median seconds per query (log)")
    ax.set_ylabel("median position error (cm)")
    ax.set_ylim(bottom=0)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, title="query set")
    ax.set_title(args.title, fontsize=10)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out} ({len(points)} points)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
