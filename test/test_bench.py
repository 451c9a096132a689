"""A tiny ``mcloc bench`` run on the synthetic room: report, plots and results.json agree."""
from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

PNGS = ("views", "sigma", "accuracy", "convergence", "basin_levels", "basin_variants", "ablations", "cost")
SETS = ["standalone 0.3 m / 10 deg no cov", "refine 0.1 m / 5 deg no cov"]


@pytest.fixture(scope="module")
def bench_run(tmp_path_factory):
    from mcloc_ros.tools.bench import main

    out = tmp_path_factory.mktemp("bench")
    res = main(["room"], out, quick=True, presets=["standalone", "refine"], n_queries=1, width=160, height=120,
               steps_scale=0.1, grid_trans_m=[0.25, 5.0], grid_rot_deg=[5.0, 30.0], command="test_bench",
               progress=False, sets=SETS)
    return out, res


def _row(report: str, first_cell: str) -> list[str]:
    for line in report.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells and cells[0] == first_cell:
            return cells
    raise AssertionError(f"no table row starting with {first_cell!r}")


def test_report_and_plots_written(bench_run):
    from PIL import Image

    out, res = bench_run
    report = (out / "report.md").read_text()
    for name in PNGS:
        p = out / "room" / f"{name}.png"
        with Image.open(p) as im:
            assert im.format == "PNG" and im.size[0] > 200
        assert f"](room/{name}.png)" in report
    assert not re.search(r"\bnan\b|TODO|placeholder", report, re.IGNORECASE)
    assert json.loads((out / "results.json").read_text()) == json.loads(json.dumps(res))


def test_accuracy_numbers_match_json(bench_run):
    out, res = bench_run
    report = (out / "report.md").read_text()
    acc = res["scenes"]["room"]["accuracy"]
    before = acc["before"]
    # The initial poses are exactly at the room's start error (0.3 m, 10 deg).
    assert np.allclose(before["trans_m"], 0.3, atol=1e-6) and np.allclose(before["rot_deg"], 10.0, atol=1e-3)
    for name in ("standalone", "refine"):
        a = acc["presets"][name]["after"]
        assert a["median_trans_m"] == pytest.approx(float(np.median(a["trans_m"])))
        assert all(np.isfinite(a["trans_m"])) and all(np.isfinite(a["rot_deg"]))
        row = _row(report, name)
        assert row[3] == f"{before['median_trans_m']:.3f}" and row[4] == f"{before['median_rot_deg']:.2f}"
        assert row[5] == f"{a['median_trans_m']:.3f}" and row[6] == f"{a['median_rot_deg']:.2f}"
        recalls = [f"{100 * v:.0f}" for v in a["recall"].values()]
        assert row[7:10] == recalls
        t = acc["presets"][name]["timing"]
        assert t["candidates_per_query"] > 0 and t["per_query_s"]["total"] > 0
        parts = sum(t["per_query_s"][k] for k in ("render", "features", "score", "other"))
        assert parts == pytest.approx(t["per_query_s"]["total"], rel=1e-6)


def test_convergence_and_basin_match_json(bench_run):
    out, res = bench_run
    report = (out / "report.md").read_text()
    r = res["scenes"]["room"]
    c = r["convergence"]
    assert c["trans_m"] == pytest.approx([0.025, 0.5])  # x0.1 indoors
    for t, row_t in zip(c["trans_m"], c["median_trans_m"]):
        assert _row(report, f"{t:g}")[1:] == [f"{v:.3f}" for v in row_t]
    basin = r["basin"]
    assert set(basin["variants"]) == {"textured", "colour", "raw"}
    for variant, d in basin["variants"].items():
        assert _row(report, variant)[1:] == [f"{d['at_true_pose'][lv]:.3f}" for lv in ("coarse", "mid", "fine")]
        for lv in ("coarse", "mid", "fine"):
            yaw = np.asarray(d[lv]["yaw"])
            assert yaw.shape == (len(basin["yaw_deg"]),) and np.all((yaw >= 0) & (yaw <= 4))
    # The textured render at the true pose beats a 30 deg yaw at the coarse level.
    tex = basin["variants"]["textured"]["coarse"]["yaw"]
    assert tex[len(tex) // 2] < min(tex[0], tex[-1])


def test_ablations_and_cost_in_report(bench_run):
    out, res = bench_run
    report = (out / "report.md").read_text()
    r = res["scenes"]["room"]
    s = r["ablation_score"]
    assert _row(report, "photometric (grey level)")[1] == f"{s['photometric']['median_trans_m']:.3f}"
    assert set(r["ablation_beams"]["beams"]) == {"1", "2", "3", "5"}
    for b, v in r["ablation_beams"]["beams"].items():
        assert _row(report, f"{b} beam(s)")[2] == f"{v['median_rot_deg']:.2f}"
    assert "ResNet-18" in report and "not run" in report
    cost = r["cost"]
    for k, v in cost["candidates"].items():
        assert _row(report, f"{k} candidates")[5] == f"{v['per_step_s']['total']:.3f}"
    assert set(cost["resolution"]) and all(v["per_step_s"]["render"] > 0 for v in cost["resolution"].values())


def test_refuses_to_overwrite(bench_run):
    from mcloc_ros.tools.bench import main

    out, _ = bench_run
    with pytest.raises(FileExistsError, match="overwrite"):
        main(["room"], out, quick=True, progress=False)


def test_query_sets_match_json(bench_run):
    from mcloc_ros.geometry import pose_errors
    from mcloc_ros.queries import load_queries, pose_from_json

    out, res = bench_run
    gt = load_queries(out / "scenes" / "room_160x120_n1_s0" / "queries.json")[0].gt_world_from_cam
    report = (out / "report.md").read_text()
    sets = res["scenes"]["room"]["sets"]["sets"]
    assert list(sets) == SETS
    for name, v in sets.items():
        assert v["n"] == 1 and len(v["results"]) == 1
        pr = v["per_result"]
        assert v["before"]["median_trans_m"] == pytest.approx(v["start_trans_m"], abs=1e-6)
        assert pr["rot0_deg"][0] == pytest.approx(v["start_rot_deg"], abs=1e-3)
        # The per-result errors are those of the refined poses in the results.
        est = pose_from_json(v["results"][0]["refined"])
        assert v["median_trans_m"] == pytest.approx(pr["trans_err_m"][0])
        assert v["flags"]["n_not_converged"] == sum(not r["converged"] for r in v["results"])
        assert v["calibration_published"]["n"] == sum(r["converged"] for r in v["results"])
        t, r = pose_errors(est, gt)
        assert pr["trans_err_m"][0] == pytest.approx(float(t), abs=1e-9)
        assert pr["rot_err_deg"][0] == pytest.approx(float(r), abs=1e-4)
        row = _row(report, name)
        assert row[3] == f"{v['median_trans_m']:.3f}" and row[4] == f"{v['median_rot_deg']:.2f}"
        assert row[5] == f"{100 * v['recall']['0.05m_5deg']:.0f}" and row[14] == f"{v['seconds_per_query']['median']:.1f}"
    assert sets[SETS[1]]["preset"] == "refine" and sets[SETS[0]]["prior_cov"] is False
    assert "## Query sets on all scenes" in report and "error vs reported sigma" in report


def test_fused_and_tum_scenes(tmp_path):
    """The bench builds room-fused and a TUM folder (a 30-image subset) itself and runs a set."""
    from mcloc_ros.tools.bench import main

    tum = Path(__file__).resolve().parents[2] / "shared" / "data" / "tum_fr3_teddy"
    if not (tum / "rgb.txt").is_file():
        pytest.skip(f"TUM data not found at {tum}")
    pytest.importorskip("open3d")
    import test_tum

    sub = test_tum._subset(tum, tmp_path / "teddy", 30)
    res = main(["room-fused", "tum"], tmp_path / "out", quick=True, n_queries=1, width=80, height=60,
               analyses=["sets"], sets=SETS[1:], steps_scale=0.1, tum_dir=sub, progress=False, command="t")
    for name in ("room-fused", "tum"):
        r = res["scenes"][name]
        assert r["sets"]["sets"][SETS[1]]["n"] == 1
        assert (tmp_path / "out" / name / "sigma.png").is_file()
    assert "fused back from" in " ".join(res["scenes"]["room-fused"]["scene"]["notes"])
    assert "TUM RGB-D fr3/teddy" in " ".join(res["scenes"]["tum"]["scene"]["notes"])
