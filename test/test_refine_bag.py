"""``mcloc refine-bag`` on a tiny synthetic bag: outputs, determinism, no overwrite, evaluate."""
import json
import math

import numpy as np
import pytest

from mcloc_ros.cli import main as cli_main
from mcloc_ros.presets import get_preset

N = 4
# One beam, the last stage at 120 px and 8 candidates a step; the step budgets stay the
# presets' own (the early stop ends a stage once the search has settled, and a result counts
# as converged only then). _run tracks with the beams of the tracking preset; the default
# (align, Gauss-Newton) has its own test.
TINY = [
    "tracking.beams=1", "tracking.stages.0.candidates_per_beam=8", "tracking.stages.1.candidates_per_beam=8",
    "tracking.stages.1.short_side_px=120", "tracking.stages.2.short_side_px=120",
    "standalone.beams=1", "standalone.stages.0.candidates_per_beam=8", "standalone.stages.1.candidates_per_beam=8",
    "standalone.stages.2.candidates_per_beam=8", "standalone.stages.2.short_side_px=120",
]


@pytest.fixture(scope="module")
def bag(tmp_path_factory, street_walk):
    """Street mesh and a 4-frame bag (160x120, 5 Hz) of the street walk from seed 1: exact
    odometry of the camera, one prior 0.3 m / 3 deg off on the first frame, ground truth."""
    from mcloc_ros.bagio import BagFrame, PoseStamp, Sequence, write_sequence
    from mcloc_ros.geometry import make_pose, rotvec_to_matrix

    d = tmp_path_factory.mktemp("refine_bag")
    walk = street_walk(1, N)
    mesh, poses, rgb, cam = walk.mesh, walk.poses, walk.rgb, walk.camera
    stamps = [5_000_000_000 + 200_000_000 * i for i in range(N)]
    prior = make_pose(rotvec_to_matrix(np.array([0.0, 0.0, math.radians(3.0)])) @ poses[0][:3, :3],
                      poses[0][:3, 3] + [0.2, -0.22, 0.0])
    seq = Sequence(
        frames=[BagFrame(s, rgb[i], cam, poses[i]) for i, s in enumerate(stamps)],
        odom=[PoseStamp(s, poses[i], frame_id="odom") for i, s in enumerate(stamps)],
        priors=[PoseStamp(stamps[0], prior, np.diag([0.09, 0.09, 0.0025] + [math.radians(5.0) ** 2] * 3))],
    )
    return {"dir": d, "mesh": mesh, "bag": write_sequence(d / "bag", seq), "poses": poses, "stamps": stamps}


def _run(bag, out, *extra):
    args = ["refine-bag", "--mesh", str(bag["mesh"]), "--bag", str(bag["bag"]), "--out", str(out),
            "--preset-tracking", "tracking"]
    for s in TINY:
        args += ["--set", s]
    return cli_main(args + list(extra))


def test_refine_bag_outputs_and_determinism(bag, capsys):
    from mcloc_ros.geometry import pose_errors
    from mcloc_ros.metrics import read_tum

    out1, out2 = bag["dir"] / "out1", bag["dir"] / "out2"
    assert _run(bag, out1) == 0
    doc = json.loads((out1 / "results.json").read_text())
    frames = doc["frames"]
    assert [f["stamp_ns"] for f in frames] == bag["stamps"]
    assert frames[0]["preset"] == "standalone" and frames[0]["prior_source"] == "prior_pose"
    assert all(f["preset"] == "tracking" for f in frames[1:] if f["status"] == "published")
    pub = [f for f in frames if f["status"] == "published"]
    assert len(pub) >= N - 1, [(f["status"], f["reason"]) for f in frames]
    for f in pub:
        cov = np.asarray(f["covariance"]).reshape(6, 6)
        assert np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > 0
        assert f["converged"] and f["seconds"] > 0 and math.isfinite(f["score"])
    stamps, T = read_tum(out1 / "poses.tum")
    assert np.allclose(stamps, [f["stamp_ns"] * 1e-9 for f in pub])
    idx = [bag["stamps"].index(f["stamp_ns"]) for f in pub]
    t, r = pose_errors(T, bag["poses"][idx])
    assert float(np.median(t)) < 0.15 and float(np.median(r)) < 1.5, (t, r)
    assert (out1 / "refine_bag.png").stat().st_size > 0
    # Same bag, same seed: the same poses, bit for bit.
    assert _run(bag, out2) == 0
    assert (out1 / "poses.tum").read_text() == (out2 / "poses.tum").read_text()
    # Outputs are never replaced without --overwrite.
    capsys.readouterr()
    assert _run(bag, out1) == 2
    assert "--overwrite" in capsys.readouterr().out
    # evaluate reads both outputs (covariances from results.json).
    from mcloc_ros.tools import evaluate

    m = evaluate.main(bag["bag"], out1 / "poses.tum", bag["dir"] / "eval", results=out1 / "results.json")
    assert json.dumps(m)  # serialisable
    assert (bag["dir"] / "eval" / "metrics.json").exists()


def test_refine_bag_tracks_with_the_align_preset_by_default(bag):
    """Without ``--preset-tracking`` the tracking frames (odometry) run the align preset,
    Gauss-Newton on the features (a few renders a frame), are published, and stay near the truth."""
    from mcloc_ros.geometry import pose_errors

    out = bag["dir"] / "out_align"
    args = ["refine-bag", "--mesh", str(bag["mesh"]), "--bag", str(bag["bag"]), "--out", str(out)]
    for s in TINY:
        if s.startswith("standalone."):
            args += ["--set", s]
    assert cli_main(args) == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["tracker"]["tracking_preset"] == "align"
    frames = doc["frames"]
    tracked = [f for f in frames[1:] if f["preset"] == "tracking"]
    assert len(tracked) == N - 1 and all(f["status"] == "published" and f["converged"] for f in tracked), \
        [(f["preset"], f["status"], f["reason"]) for f in frames]
    align = get_preset("align")
    conf_steps = sum(st.steps for st in align.stages)  # the step budget: one render per start and step
    probes = 13 if align.minimum_probe_px else 0  # the result and its 12 minimum probes
    assert all(f["steps"] <= conf_steps and f["candidates"] <= align.beams * conf_steps + 1 + probes for f in tracked)
    idx = [bag["stamps"].index(f["stamp_ns"]) for f in tracked]
    T = np.stack([np.asarray(f["world_from_cam"]).reshape(4, 4) for f in tracked])
    t, r = pose_errors(T, bag["poses"][idx])
    assert float(t.max()) < 0.05 and float(r.max()) < 0.5, (t, r)


def test_refine_bag_errors(bag, tmp_path, capsys):
    assert cli_main(["refine-bag", "--mesh", str(bag["mesh"]), "--bag", str(tmp_path / "nope"),
                     "--out", str(tmp_path / "o")]) == 2
    assert "nope" in capsys.readouterr().out
    assert cli_main(["refine-bag", "--mesh", str(bag["mesh"]), "--bag", str(bag["bag"]), "--out",
                     str(tmp_path / "o"), "--set", "tracking.bogus=1"]) == 2
    assert "bogus" in capsys.readouterr().out


@pytest.mark.parametrize("damage", ["truncated", "garbage"])
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_refine_bag_truncated_or_corrupt_bag(bag, tmp_path, capsys, storage, damage):
    """A bag cut short (a copy that stopped half way) or with its first records overwritten
    gives one clear error line naming the bag, never a traceback. (Damage inside a message's
    payload cannot be seen: neither format checks the data it reads.)"""
    from mcloc_ros.bagio import read_sequence, write_sequence

    seq = read_sequence(bag["bag"])
    path = write_sequence(tmp_path / storage, seq, storage=storage)
    data_file = next(f for f in path.iterdir() if f.name != "metadata.yaml")
    raw = bytearray(data_file.read_bytes())
    if damage == "truncated":
        raw = raw[: len(raw) // 2]
    else:
        raw[8:4008] = b"\xab" * 4000
    data_file.write_bytes(bytes(raw))
    rc = cli_main(["refine-bag", "--mesh", str(bag["mesh"]), "--bag", str(path), "--out", str(tmp_path / "o")])
    out = capsys.readouterr()
    assert rc == 2 and "Traceback" not in out.err
    assert str(path) in out.out and ("truncated or corrupt" in out.out or "corrupt" in out.out), out.out
