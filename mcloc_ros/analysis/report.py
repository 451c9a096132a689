"""The markdown report of ``mcloc bench``, written from the results dict (results.json)."""
from __future__ import annotations

from typing import Any

__all__ = ["scene_section", "accuracy_rows", "fmt_m", "fmt_deg", "fmt_pct", "fmt_ms"]


def fmt_m(v: float) -> str:
    return f"{v:.3f}"


def fmt_deg(v: float) -> str:
    return f"{v:.2f}"


def fmt_pct(v: float) -> str:
    return f"{100 * v:.0f}"


def fmt_ms(v: float) -> str:
    return f"{1e3 * v:.1f}"


def accuracy_rows(acc: dict) -> list[list[str]]:
    """[name, steps, cand/query, med t before, med r before, med t after, med r after,
    recall x3 (%), s/query] per preset (first row: the initial poses)."""
    b = acc["before"]
    rec_keys = list(b["recall"])
    rows = [["initial", "-", "-", fmt_m(b["median_trans_m"]), fmt_deg(b["median_rot_deg"]), "-", "-",
             *[fmt_pct(b["recall"][k]) for k in rec_keys], "-"]]
    for name, p in acc["presets"].items():
        a = p["after"]
        rows.append([name, str(p["steps"]), f"{p['timing']['candidates_per_query']:.0f}",
                     fmt_m(b["median_trans_m"]), fmt_deg(b["median_rot_deg"]),
                     fmt_m(a["median_trans_m"]), fmt_deg(a["median_rot_deg"]),
                     *[fmt_pct(a["recall"][k]) for k in rec_keys], f"{p['timing']['per_query_s']['total']:.1f}"])
    return rows


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]


def scene_section(name: str, r: dict[str, Any], img_prefix: str = "") -> str:
    """Markdown for one scene's results; PNG links relative to the report (``img_prefix``)."""
    L: list[str] = [f"## Scene: {name}", ""]
    meta = r["scene"]
    L.append(f"Mesh variants: {', '.join(meta['meshes'])}; {meta['n_queries']} queries; up axis "
             f"`{meta['up']}`; scene scale x{meta['scale']:g} (convergence-grid translations and "
             f"basin offsets are multiplied by it).")
    for n in meta.get("notes", []):
        L.append(f"\n{n}")
    L.append("")
    if "views" in r:
        L += [f"![views]({img_prefix}views.png)", ""]
    if "accuracy" in r:
        acc = r["accuracy"]
        L += [f"### Accuracy (start error {fmt_m(acc['start_trans_m'])} m / {fmt_deg(acc['start_rot_deg'])} deg, "
              "prior covariance matched to it)", ""]
        rec = [f"recall {t:g} m / {d:g} deg (%)" for t, d in acc["thresholds"]]
        L += _table(["preset", "steps", "candidates / query", "median t before (m)", "median R before (deg)",
                     "median t after (m)", "median R after (deg)", *rec, "s / query"], accuracy_rows(acc))
        L += ["", f"Presets run with steps x{r['bench']['steps_scale']:g} and working short side capped at "
              f"{r['bench']['short_side_px']} px (CPU budget).", "", f"![accuracy]({img_prefix}accuracy.png)", ""]
    if "convergence" in r:
        c = r["convergence"]
        L += ["### Convergence (paper supplementary)", "",
              f"{c['steps']} steps (coarse, mid, fine), {c['candidates_per_step']} candidates per step, "
              f"{c['seeds']} seed(s) per cell; noise from a prior covariance matched to each cell's start error. "
              "Median final translation error (m):", ""]
        hdr = ["t0 (m) \\ R0 (deg)"] + [f"{x:g}" for x in c["rot_deg"]]
        L += _table(hdr, [[f"{t:g}"] + [fmt_m(v) for v in row] for t, row in zip(c["trans_m"], c["median_trans_m"])])
        L += ["", "Median final rotation error (deg):", ""]
        L += _table(hdr, [[f"{t:g}"] + [fmt_deg(v) for v in row] for t, row in zip(c["trans_m"], c["median_rot_deg"])])
        L += ["", f"![convergence]({img_prefix}convergence.png)", ""]
    if "basin" in r:
        b = r["basin"]
        L += ["### Basin (paper Fig. 3 and Fig. 4)", "",
              f"Score (eq. 2) against yaw about the vertical (+-{max(b['yaw_deg']):g} deg) and a sideways "
              f"offset (+-{max(b['trans_m']):g} m) from the true pose, averaged over "
              f"{r['bench']['basin_queries']} queries. Score at the true pose (0 would be a perfect match; "
              "the gap between the photo and the render keeps it above 0):", ""]
        L += _table(["render"] + ["coarse", "mid", "fine"],
                    [[v] + [f"{d['at_true_pose'][lv]:.3f}" for lv in ("coarse", "mid", "fine")]
                     for v, d in b["variants"].items()])
        L += ["", f"![basin per level]({img_prefix}basin_levels.png)", "",
              f"![basin per render]({img_prefix}basin_variants.png)", ""]
    if "ablation_score" in r:
        s, bm = r["ablation_score"], r["ablation_beams"]
        L += ["### Ablations", "", f"Same schedule ({s['steps']} steps) on {s['n_queries']} queries from the "
              "accuracy start poses.", ""]
        rows = [["dense features (EfficientNet-Lite0)", fmt_m(s["features"]["median_trans_m"]),
                 fmt_deg(s["features"]["median_rot_deg"]), f"{s['features']['seconds_per_query']:.1f}"],
                ["photometric (grey level)", fmt_m(s["photometric"]["median_trans_m"]),
                 fmt_deg(s["photometric"]["median_rot_deg"]), f"{s['photometric']['seconds_per_query']:.1f}"]]
        rows += [[f"{b} beam(s)", fmt_m(v["median_trans_m"]), fmt_deg(v["median_rot_deg"]),
                  f"{v['seconds_per_query']:.1f}"] for b, v in bm["beams"].items()]
        bb = r.get("ablation_backbone", {})
        rows += [[f"backbone {k}", fmt_m(v["median_trans_m"]), fmt_deg(v["median_rot_deg"]),
                  f"{v['seconds_per_query']:.1f}"] for k, v in bb.items() if isinstance(v, dict)]
        L += _table(["variant", "median t (m)", "median R (deg)", "s / query"], rows)
        if r.get("backbone_note"):
            L += ["", r["backbone_note"]]
        L += ["", f"![ablations]({img_prefix}ablations.png)", ""]
    if "cost" in r and "accuracy" in r:
        acc, cost = r["accuracy"], r["cost"]
        L += ["### Cost", "", "Per query and per candidate, from the accuracy runs (ms per candidate; "
              "'other' is pose sampling, bookkeeping and resizing):", ""]
        rows = []
        for name, p in acc["presets"].items():
            pc = p["timing"]["per_candidate_s"]
            rows.append([name, f"{p['timing']['per_query_s']['total']:.2f}",
                         *[fmt_ms(pc[k]) for k in ("render", "features", "score", "other", "total")]])
        L += _table(["preset", "s / query", "render", "features", "score", "other", "total"], rows)
        L += ["", "Seconds per step against candidates per step (one beam, mid level, short side "
              f"{cost['short_side_px']} px) and against resolution ({cost['resolution_candidates']} candidates):", ""]
        rows = [[f"{k} candidates", *[f"{v['per_step_s'][x]:.3f}" for x in ("render", "features", "score", "other", "total")]]
                for k, v in cost["candidates"].items()]
        rows += [[k, *[f"{v['per_step_s'][x]:.3f}" for x in ("render", "features", "score", "other", "total")]]
                 for k, v in cost["resolution"].items()]
        L += _table(["setting", "render", "features", "score", "other", "total"], rows)
        L += ["", f"![cost]({img_prefix}cost.png)", ""]
    L.append(f"Scene wall time: {r['seconds']:.0f} s.")
    return "\n".join(L) + "\n"
