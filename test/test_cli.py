"""The offline CLI end to end: make-scene, refine (results file format), demo, errors."""
import json

import numpy as np
import pytest

from mcloc_ros import cli
from mcloc_ros.geometry import pose_errors
from mcloc_ros.queries import load_queries, pose_from_json


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    out = tmp_path_factory.mktemp("room") / "scene"
    assert cli.main(["make-scene", "--kind", "room", "--out", str(out), "--n-queries", "2",
                     "--init-trans-m", "0.1", "--init-rot-deg", "2", "--no-progress"]) == 0
    return out


def test_refine_writes_the_documented_results_file(room, tmp_path):
    out = tmp_path / "results.json"
    args = ["refine", "--mesh", str(room / "mesh.glb"), "--queries", str(room / "queries.json"), "--out", str(out),
            "--preset", "refine", "--set", "stages.0.steps=3", "--set", "stages.1.steps=3", "--set", "stages.2.steps=3"]
    assert cli.main(args) == 0
    data = json.loads(out.read_text())
    assert data["preset"] == "refine" and data["config"]["stages.0.steps"] == 3
    assert data["renderer"] == "batched"
    queries = load_queries(room / "queries.json")
    assert len(data["results"]) == len(queries) == 2
    for q, r in zip(queries, data["results"]):
        assert r["image"] == str(q.image.relative_to(room))  # the query entry is repeated
        assert r["K"] == [q.camera.fx, q.camera.fy, q.camera.cx, q.camera.cy]
        refined = pose_from_json(r["refined"])
        assert len(r["covariance"]) == 36
        C = np.array(r["covariance"]).reshape(6, 6)
        np.testing.assert_allclose(C, C.T)
        assert np.linalg.eigvalsh(C).min() > 0
        assert isinstance(r["converged"], bool) and r["steps"] == 9 and r["seconds"] > 0  # 3 + 3 + 3: min_steps is 3
        assert set(r["timings"]) == {"render", "features", "score", "other", "total"}
        t, rot = pose_errors(refined, q.gt_world_from_cam)
        assert r["errors"]["trans_m"] == pytest.approx(float(t))
        assert r["errors"]["initial_trans_m"] == pytest.approx(0.1)
    # no silent overwrite
    assert cli.main(args) == 2


def test_refine_with_the_reference_renderer(room, tmp_path):
    out = tmp_path / "results.json"
    args = ["refine", "--mesh", str(room / "mesh.glb"), "--queries", str(room / "queries.json"), "--out", str(out),
            "--preset", "refine", "--set", "stages.0.steps=2", "--renderer", "pyrender"]
    assert cli.main(args) == 0
    data = json.loads(out.read_text())
    assert data["renderer"] == "pyrender" and len(data["results"]) == 2
    assert all(np.isfinite(r["score"]) and len(r["covariance"]) == 36 for r in data["results"])
    with pytest.raises(SystemExit):  # argparse names the choices
        cli.main(args[:-1] + ["opengl"])


def test_refine_reports_bad_queries_by_value(room, tmp_path, capsys):
    bad = tmp_path / "bad.json"
    entry = json.loads((room / "queries.json").read_text())["queries"][0]
    entry["image"] = str(room / entry["image"])
    entry["world_from_cam"]["orientation_xyzw"] = [0.0, 0.0, 0.0, 2.0]
    bad.write_text(json.dumps({"queries": [entry]}))
    code = cli.main(["refine", "--mesh", str(room / "mesh.glb"), "--queries", str(bad), "--out",
                     str(tmp_path / "r.json")])
    assert code == 2
    assert "not a unit quaternion" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        cli.main(["no-such-command"])


def test_demo_runs_and_improves(tmp_path):
    from mcloc_ros.tools import demo

    s = demo.main(tmp_path / "demo", kind="room", n_queries=1, preset="tracking", init_trans_m=0.1,
                  init_rot_deg=2.0)
    assert s["median_trans_before_m"] == pytest.approx(0.1)
    assert (tmp_path / "demo" / "results.json").is_file()
    assert s["median_trans_after_m"] < s["median_trans_before_m"]


def test_demo_replaces_only_its_own_folder(tmp_path):
    from mcloc_ros.tools import demo

    s = demo.main(tmp_path / "demo", kind="room", n_queries=1, preset="refine", init_trans_m=0.1,
                  init_rot_deg=2.0)
    assert s["median_trans_before_m"] == pytest.approx(0.1) and (tmp_path / "demo" / "results.json").is_file()
    # a folder that is not an earlier demo's is left alone
    other = tmp_path / "precious"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(FileExistsError, match="precious"):
        demo.main(other, kind="room", n_queries=1, preset="refine")
    assert (other / "keep.txt").is_file()
