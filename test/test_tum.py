"""TUM RGB-D layout on the real fr3/teddy frames: colour-depth association, interpolated ground
truth, 5000-units depth, a fused mesh that reproduces a held-out frame's depth, and
make-queries with real stamps, retrieval-like neighbour priors and no prior covariance."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from mcloc_ros.geometry import Camera, invert_pose, pose_errors, pose_from_pq, rotvec_to_matrix
from mcloc_ros.metrics import read_tum
from mcloc_ros.queries import load_queries
from mcloc_ros.rgbd import (RGBDError, associate_stamps, detect_layout, interpolate_poses, load_sequence,
                            read_depth_m, read_intrinsics, read_stamped_list, read_tum_groundtruth)

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

VOXEL_M = 0.05


def tum_dir() -> Path:
    env = os.environ.get("MCLOC_TUM_DIR")
    d = Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data" / "tum_fr3_teddy"
    if not (d / "rgb.txt").is_file():
        pytest.skip(f"TUM fr3/teddy data not found at {d} (set MCLOC_TUM_DIR)")
    return d


def _subset(src: Path, dst: Path, n_lines: int) -> Path:
    """A TUM folder with the first ``n_lines`` entries of rgb.txt / depth.txt (images linked)."""
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("rgb.txt", "depth.txt"):
        lines = src.joinpath(name).read_text().splitlines()
        head = [ln for ln in lines if ln.startswith("#")]
        body = [ln for ln in lines if ln.strip() and not ln.startswith("#")][:n_lines]
        (dst / name).write_text("\n".join(head + body) + "\n")
        sub = name[:-4]
        (dst / sub).mkdir(exist_ok=True)
        for ln in body:
            rel = ln.split()[1]
            (dst / rel).symlink_to(src / rel)
    shutil.copy(src / "groundtruth.txt", dst / "groundtruth.txt")
    shutil.copy(src / "camera-intrinsics.txt", dst / "camera-intrinsics.txt")
    return dst


def test_full_sequence_counts_match_the_readme():
    """README: 188 of the 200 images get a depth within 20 ms and a pose."""
    seq = load_sequence(tum_dir())
    assert seq.layout == "tum" and seq.intrinsics == tum_dir() / "camera-intrinsics.txt"
    st = seq.stats
    assert st["n_rgb"] == 200 and st["n_frames"] == 188 == len(seq.frames)
    assert st["no_depth"] + st["outside_ground_truth"] + st["ground_truth_gap"] == 12
    stamps = np.array([f.stamp_s for f in seq.frames])
    assert np.all(np.diff(stamps) > 0)
    assert all(abs(f.stamp_s - f.depth_stamp_s) <= 0.02 for f in seq.frames)
    gt_t, _, _ = read_tum_groundtruth(tum_dir() / "groundtruth.txt")
    assert stamps.min() >= gt_t[0] and stamps.max() <= gt_t[-1]


def test_interpolated_pose_against_the_two_nearest_samples():
    """A frame's pose lies between the ground-truth samples around its stamp, in the
    proportion of its stamp (checked on the real file, with independent arithmetic)."""
    d = tum_dir()
    gt_t, gt_p, gt_q = read_tum_groundtruth(d / "groundtruth.txt")
    f = load_sequence(d).frames[40]
    k = int(np.searchsorted(gt_t, f.stamp_s))
    t0, t1 = gt_t[k - 1], gt_t[k]
    u = (f.stamp_s - t0) / (t1 - t0)
    T = f.world_from_cam()
    assert np.allclose(T[:3, 3], (1 - u) * gt_p[k - 1] + u * gt_p[k], atol=1e-9)
    A, B = pose_from_pq(gt_p[k - 1], gt_q[k - 1]), pose_from_pq(gt_p[k], gt_q[k])
    _, r_a = pose_errors(T, A)
    _, r_b = pose_errors(T, B)
    _, r_ab = pose_errors(A, B)
    assert r_a + r_b == pytest.approx(r_ab, abs=1e-6) and r_a == pytest.approx(u * r_ab, abs=1e-6)


def test_interpolation_statuses_and_slerp():
    t = np.array([0.0, 0.01, 0.02, 0.2, 0.21])
    P = np.arange(15, dtype=float).reshape(5, 3)
    axis = np.array([0.0, 0.0, 1.0])
    angles = np.array([0.0, 0.4, 0.8, 1.2, 1.6])
    from mcloc_ros.geometry import matrix_to_quat

    Q = matrix_to_quat(rotvec_to_matrix(axis[None] * angles[:, None]))
    Q[1] *= -1  # the same rotation, other hemisphere: slerp must take the short arc
    s = np.array([-0.1, 0.0, 0.005, 0.015, 0.1, 0.205, 0.21, 0.3])
    Pi, Qi, status = interpolate_poses(t, P, Q, s, max_gap_s=0.05)
    assert status.tolist() == [1, 0, 0, 0, 2, 0, 0, 1]
    assert np.allclose(Pi[2], (P[0] + P[1]) / 2) and np.allclose(Pi[6], P[4])
    from mcloc_ros.geometry import matrix_to_rotvec, quat_to_matrix

    rv = matrix_to_rotvec(quat_to_matrix(Qi[[2, 3, 5]]))
    assert np.allclose(rv, axis[None] * np.array([0.2, 0.6, 1.4])[:, None], atol=1e-9)
    assert np.all(np.isnan(Pi[[0, 4, 7]]))


def test_association_is_one_to_one_and_within_tolerance():
    a = np.array([0.0, 0.033, 0.066, 0.1, 0.5])
    b = np.array([0.001, 0.030, 0.031, 0.2, 0.515])
    i, j = associate_stamps(a, b, 0.02)
    assert list(zip(i.tolist(), j.tolist())) == [(0, 0), (1, 2), (4, 4)]
    assert len(set(j.tolist())) == len(j)


def test_depth_is_in_5000_units_per_metre():
    d = tum_dir()
    f = load_sequence(d).frames[0]
    from PIL import Image

    raw = np.asarray(Image.open(f.depth_path)).astype(float)
    m = f.depth_m()
    assert np.allclose(m, raw / 5000.0, atol=1e-6)
    assert np.allclose(read_depth_m(f.depth_path, 5000.0), m)
    assert 1.0 < np.median(m[m > 0]) < 4.0  # a teddy bear on a box 1-3 m away, walls farther


def test_bad_tum_files_name_file_and_line(tmp_path):
    d = _subset(tum_dir(), tmp_path / "t", 5)
    txt = (d / "rgb.txt").read_text()
    (d / "rgb.txt").write_text(txt + "12.5\n")
    with pytest.raises(RGBDError, match=r"rgb.txt:\d+: expected 'timestamp path'"):
        read_stamped_list(d / "rgb.txt")
    (d / "rgb.txt").write_text(txt)
    (d / "groundtruth.txt").write_text("1.0 0 0 0 0 0 0 2\n")
    with pytest.raises(RGBDError, match=r"groundtruth.txt:1: not a finite pose with a unit quaternion"):
        load_sequence(d)
    (d / "groundtruth.txt").unlink()
    with pytest.raises(RGBDError, match="lacks groundtruth.txt"):
        detect_layout(d)
    with pytest.raises(RGBDError, match="neither a SUN3D folder"):
        detect_layout(tmp_path)


def test_only_frames_outside_ground_truth_are_dropped(tmp_path):
    d = _subset(tum_dir(), tmp_path / "t", 12)
    seq = load_sequence(d)
    st = seq.stats
    assert st["n_rgb"] == 12 and st["outside_ground_truth"] >= 1
    assert st["n_frames"] == 12 - st["no_depth"] - st["outside_ground_truth"] - st["ground_truth_gap"]
    with pytest.raises(RGBDError, match="own stamps"):
        load_sequence(d, rate_hz=30.0)


@pytest.fixture(scope="module")
def fused(tmp_path_factory):
    """The first 30 rgb entries (about 23 posed frames), every 4th held out, 5 cm voxels."""
    pytest.importorskip("open3d", reason="TSDF fusion needs `pip install open3d-cpu` (+ apt libusb-1.0-0)")
    from mcloc_ros.tools.mesh_from_rgbd import main as mesh_main

    d = _subset(tum_dir(), tmp_path_factory.mktemp("tum") / "teddy", 30)
    out = tmp_path_factory.mktemp("mesh") / "mesh.ply"
    info = mesh_main(d, None, out, voxel_m=VOXEL_M, exclude_every=4, progress=False)
    return d, out, info


def test_sidecar_says_tum_and_counts(fused):
    d, out, info = fused
    side = json.loads(Path(str(out) + ".json").read_text())
    assert side["layout"] == "tum" and side["up_axis"] == "z"
    assert side["intrinsics"] == str((d / "camera-intrinsics.txt").resolve())
    names = [f.name for f in load_sequence(d).frames]
    assert side["n_frames"] == len(names) == side["frames"]["n_frames"]
    assert side["held_out_frames"] == names[3::4]
    assert not set(side["held_out_frames"]) & set(side["fused_frames"])
    assert side["held_out_dist_median_m"] < 2 * VOXEL_M


def test_render_at_held_out_frame_reproduces_its_depth(fused):
    from mcloc_ros.render import Renderer

    d, out, info = fused
    K = read_intrinsics(d / "camera-intrinsics.txt")
    frame = next(f for f in load_sequence(d).frames if f.name == info["held_out_frames"][1])
    depth = frame.depth_m()
    cam = Camera.from_K(K, depth.shape[1], depth.shape[0])
    with Renderer(out) as r:
        good = r.render(invert_pose(frame.world_from_cam())[None], cam).depth[0]
        T = frame.world_from_cam().copy()
        T[:3, 3] += 0.3 * T[:3, 0]
        moved = r.render(invert_pose(T)[None], cam).depth[0]
    valid = (depth > 0) & (depth < 3.0)
    for rd, lo, hi in ((good, 0, 1.0 * VOXEL_M), (moved, 2 * VOXEL_M, np.inf)):
        both = valid & (rd > 0)
        err = float(np.median(np.abs(rd[both] - depth[both])))
        assert lo <= err <= hi, f"median depth error {err:.3f} m"
    assert ((valid & (good > 0)).sum() / valid.sum()) > 0.7


def test_make_queries_real_stamps_and_neighbour_priors(fused, tmp_path):
    from mcloc_ros import bagio
    from mcloc_ros.tools.make_queries import main as make_queries

    d, out, info = fused
    side = Path(str(out) + ".json")
    q = tmp_path / "q"
    res = make_queries(None, side, q, prior_from_neighbour_s=0.2, with_prior_covariance=False, seed=1,
                       width=160, height=120, bag=True, progress=False)
    frames = {f.name: f for f in load_sequence(d).frames}
    held = info["held_out_frames"]
    assert res["layout"] == "tum" and res["names"] == held and res["start"] == "neighbour"
    stamps, gt = read_tum(q / "gt.tum")
    assert np.allclose(stamps, [float(n) for n in held], atol=1e-6)  # TUM names are the colour stamps
    qs = load_queries(q / "queries.json")
    assert all("prior_covariance" not in x.extra for x in qs)
    for x, prior_name, dt in zip(qs, res["neighbour"]["frames"], res["neighbour"]["dt_s"]):
        assert prior_name in info["fused_frames"]
        assert np.allclose(x.world_from_cam, frames[prior_name].world_from_cam(), atol=1e-6)
        assert abs(abs(dt) - 0.2) < 0.02  # 30 Hz: the nearest fused frame is within a frame or so
        assert x.extra["stamp"] == pytest.approx(frames[x.extra["name"]].stamp_s)
    t0, r0 = pose_errors(np.stack([x.world_from_cam for x in qs]), gt)
    assert np.allclose(t0, res["start_trans_m"]["all"]) and np.all(t0 > 0.005)
    seq = bagio.read_sequence(q / "bag")
    whole, frac = held[0].split(".")
    assert seq.frames[0].stamp_ns == int(whole) * 10**9 + int(frac.ljust(9, "0"))
    assert all(p.covariance is None for p in seq.priors)


def test_make_queries_refuses_a_layout_mismatch(fused, tmp_path):
    from mcloc_ros.tools.make_queries import main as make_queries

    d, out, _ = fused
    side = json.loads(Path(str(out) + ".json").read_text())
    side["layout"] = "sun3d"
    p = tmp_path / "m.ply.json"
    p.write_text(json.dumps(side))
    with pytest.raises(RGBDError, match="is a tum folder but mesh info"):
        make_queries(d, p, tmp_path / "q", progress=False)


def test_cli_reports_layout(fused, tmp_path, capsys):
    from mcloc_ros.cli import main as cli_main

    d, out, _ = fused
    rc = cli_main(["make-queries", "--mesh-info", str(out) + ".json", "--out", str(tmp_path / "q"),
                   "--prior-from-neighbour-s", "0.3", "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "tum layout" in text and "neighbour priors 0.3 s away" in text and "with prior covariance" in text
    qs = load_queries(tmp_path / "q" / "queries.json")
    assert all(len(x.extra["prior_covariance"]) == 36 for x in qs)
    assert cli_main(["make-queries", "--mesh-info", str(out) + ".json", "--out", str(tmp_path / "q2"),
                     "--prior-from-neighbour-s", "0.3", "--trans-m", "0.1", "--no-progress"]) == 2
