"""The markdown report of ``mcloc bench``, written from the results dict (results.json)."""
from __future__ import annotations

from typing import Any

__all__ = ["scene_section", "accuracy_rows", "sets_rows", "sets_overview", "fmt_m", "fmt_deg", "fmt_pct", "fmt_ms"]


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


def _pct_or_dash(v: float) -> str:
    return "-" if v != v else fmt_pct(v)  # NaN: no published result


SETS_HEADER = ["set", "n", "median t / R before", "median t (m)", "median R (deg)", "5 cm, 5 deg (%)",
               "10 cm, 5 deg (%)", "0.25 m, 2 deg (%)", "0.5 m, 5 deg (%)", "5 m, 10 deg (%)",
               "inside 95 % 6 dof / 3 dof (%, of published)", "not converged", "failures flagged / failures",
               "converged farther (t / R / either)", "s / query"]


def sets_rows(sets: dict) -> list[list[str]]:
    """One row per query set (see SETS_HEADER) from the ``sets`` analysis."""
    rows = []
    for name, v in sets.items():
        rec = v["recall"]
        cal = v["calibration_published"]
        fl, far = v["flags"], v["farther"]
        rows.append([name, str(v["n"]), f"{fmt_m(v['before']['median_trans_m'])} / {fmt_deg(v['before']['median_rot_deg'])}",
                     fmt_m(v["median_trans_m"]), fmt_deg(v["median_rot_deg"]),
                     *[fmt_pct(rec[k]) for k in ("0.05m_5deg", "0.1m_5deg", "0.25m_2deg", "0.5m_5deg", "5m_10deg")],
                     f"{_pct_or_dash(cal['inside_95_6dof'])} / {_pct_or_dash(cal['inside_95_3dof'])} (n={cal['n']})",
                     str(fl["n_not_converged"]), f"{fl['failures_flagged']} / {fl['n_failures']}",
                     f"{far['farther_trans']} / {far['farther_rot']} / {far['farther_either']}",
                     f"{v['seconds_per_query']['median']:.1f}"])
    return rows


def sets_overview(scenes: dict) -> list[str]:
    """Markdown: every scene's query sets in one table (empty when no scene ran them)."""
    rows = []
    for sname, r in scenes.items():
        if "sets" in r:
            rows += [[sname] + row for row in sets_rows(r["sets"]["sets"])]
    if not rows:
        return []
    return (["## Query sets on all scenes", "",
             "Failures: error above 10 cm or 5 deg. Published = flagged converged. Calibration: share of the "
             "published results whose error lies inside the 95 % ellipsoid of their covariance (chi-square, 6 dof; "
             "3 dof: position block only); 95 % when calibrated. Converged farther: converged results whose final "
             "translation / rotation / either error exceeds their start's.", ""]
            + _table(["scene"] + SETS_HEADER, rows) + [""])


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
    if "sets" in r:
        from .plots import SIGMA_NOTE

        b = r["bench"]
        L += ["### Query sets (issue 7)", "",
              f"Presets with steps x{b['steps_scale']:g}, working short side capped at {b['short_side_px']} px; "
              "starts exactly at the set's error from the truth (seeded directions; synthetic scenes: in free space); "
              "'cov': a prior covariance matched to the start error, 'no cov': none, as a user with a retrieval "
              "prior runs it.", ""]
        L += _table(SETS_HEADER, sets_rows(r["sets"]["sets"]))
        L += ["", f"![error vs reported sigma]({img_prefix}sigma.png)", "", SIGMA_NOTE, ""]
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
