"""mcloc evaluate on constructed trajectories with known errors and covariances."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mcloc_ros import bagio
from mcloc_ros.geometry import look_at, make_pose, offset_poses, rotvec_to_matrix
from mcloc_ros.metrics import write_tum
from mcloc_ros.tools import evaluate


def _gt(n: int, t0_s: float = 100.0, dt_s: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    stamps = t0_s + dt_s * np.arange(n)
    eye = np.stack([1.2 * dt_s * np.arange(n), 0.3 * np.sin(np.arange(n) / 5), np.full(n, 1.5)], -1)
    return stamps, look_at(eye, eye + np.array([5.0, 1.0, 0.0]))


def _pngs_ok(out: Path) -> None:
    for name in ("errors_over_time.png", "error_cdf.png"):
        with Image.open(out / name) as im:
            im.verify()
        with Image.open(out / name) as im:
            assert im.format == "PNG" and im.size[0] > 300 and im.size[1] > 200


def test_known_offsets_give_exact_medians_and_recalls(tmp_path: Path) -> None:
    stamps, T = _gt(20)
    rng = np.random.default_rng(0)
    # Errors per frame: 9 x (0.1 m, 1 deg), 5 x (0.4 m, 3 deg), 3 x (2 m, 8 deg), 1 x (8 m, 20 deg);
    # 2 frames get no estimate (one missing, one 50 ms off, beyond max_dt 20 ms).
    plan = [(0.1, 1.0)] * 9 + [(0.4, 3.0)] * 5 + [(2.0, 8.0)] * 3 + [(8.0, 20.0)]
    est_T = np.stack([offset_poses(T[i:i + 1], rng, tm, rd)[0] for i, (tm, rd) in enumerate(plan)])
    est_stamps = stamps[:18] + 0.005 * np.array([1, -1] * 9)  # within max_dt
    est_stamps = np.append(est_stamps, stamps[19] + 0.05)  # frame 18 missing, frame 19 too far off
    est_T = np.concatenate([est_T, T[19:20]])
    gt_tum, est_tum = tmp_path / "gt.tum", tmp_path / "est.tum"
    write_tum(gt_tum, stamps, T)
    write_tum(est_tum, est_stamps, est_T)
    m = evaluate.main(gt_tum, est_tum, tmp_path / "out")
    assert (m["n_gt"], m["n_est"], m["n_paired"]) == (20, 19, 18)
    assert m["fraction_with_pose"] == pytest.approx(18 / 20)
    # 18 paired: sorted errors 9 x 0.1, 5 x 0.4, ... -> median between the 9th and 10th = (0.1 + 0.4) / 2.
    assert m["median_trans_m"] == pytest.approx(0.25, abs=1e-6)
    assert m["median_rot_deg"] == pytest.approx(2.0, abs=1e-5)
    assert m["recall"]["0.25m_2deg"] == pytest.approx(9 / 18)
    assert m["recall"]["0.5m_5deg"] == pytest.approx(14 / 18)
    assert m["recall"]["5m_10deg"] == pytest.approx(17 / 18)
    assert m["recall_all_gt"]["0.25m_2deg"] == pytest.approx(9 / 20)
    assert m["recall_all_gt"]["5m_10deg"] == pytest.approx(17 / 20)
    assert m["calibration"]["fraction"] is None and "TUM" in m["calibration"]["reason"]
    saved = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert saved["recall"] == m["recall"] and saved["n_paired"] == 18
    assert len(saved["frames"]["unpaired_gt_stamp"]) == 2
    _pngs_ok(tmp_path / "out")
    with pytest.raises(FileExistsError, match="metrics.json"):
        evaluate.main(gt_tum, est_tum, tmp_path / "out")
    evaluate.main(gt_tum, est_tum, tmp_path / "out", overwrite=True, max_dt_s=0.06)
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["n_paired"] == 19


def _gaussian_estimates(T_gt: np.ndarray, cov: np.ndarray, scale: float, rng: np.random.Generator) -> np.ndarray:
    """Estimates whose residual (gt about est, fixed-axis rotation vector) is N(0, scale^2 cov)."""
    L = np.linalg.cholesky(cov)
    r = scale * rng.standard_normal((len(T_gt), 6)) @ L.T
    # gt = est + r[:3];  R_gt = exp(r[3:]) R_est  =>  est from gt:
    R_est = np.swapaxes(rotvec_to_matrix(r[:, 3:]), -1, -2) @ T_gt[:, :3, :3]
    return make_pose(R_est, T_gt[:, :3, 3] - r[:, :3])


@pytest.mark.parametrize("source", ["bag", "results"])
def test_calibration_of_gaussian_errors(tmp_path: Path, source: str) -> None:
    n = 600
    stamps, T = _gt(n, dt_s=0.1)
    rng = np.random.default_rng(42)
    A = rng.standard_normal((6, 6)) * 0.3
    cov = A @ A.T + np.diag([0.04, 0.04, 0.01, 3e-4, 3e-4, 1e-3])
    gt_bag = bagio.write_sequence(tmp_path / "gt_bag", bagio.Sequence(
        ground_truth=[bagio.PoseStamp(int(round(s * 1e9)), t) for s, t in zip(stamps, T)]))
    fractions, ratios = {}, {}
    for scale in (1.0, 3.0):
        est = _gaussian_estimates(T, cov, scale, rng)
        if source == "bag":
            est_path = bagio.write_poses(tmp_path / f"est_{scale}", {evaluate.EST_TOPIC: [
                bagio.PoseStamp(int(round(s * 1e9)) + 3_000_000, t, cov) for s, t in zip(stamps, est)]})
            m = evaluate.main(gt_bag, est_path, tmp_path / f"out_{scale}")
        else:
            est_path = tmp_path / f"est_{scale}.tum"
            write_tum(est_path, stamps, est)
            results = tmp_path / f"results_{scale}.json"
            frames = [{"stamp_ns": int(round(s * 1e9)), "stamp": float(s), "covariance": cov.reshape(-1).tolist(),
                       "score": 0.5, "converged": True, "seconds": 0.1} for s in stamps]
            frames.append({"stamp": 1.0, "covariance": None, "score": None, "converged": False, "seconds": 0.1})
            results.write_text(json.dumps({"frames": frames}))
            m = evaluate.main(gt_bag, est_path, tmp_path / f"out_{scale}", results=results)
        assert m["n_paired"] == n and m["calibration"]["n"] == n
        fractions[scale] = m["calibration"]["fraction"], m["calibration"]["fraction_3dof"]
        _pngs_ok(tmp_path / f"out_{scale}")
        with Image.open(tmp_path / f"out_{scale}" / "sigma.png") as im:
            assert im.format == "PNG" and im.size[0] > 200
        sig = m["frames"]["reported_sigma"]
        ratios[scale] = np.median(np.asarray(m["frames"]["trans_m"]) / np.asarray(sig["trans_sigma_along_m"]))
    assert fractions[1.0][0] == pytest.approx(0.95, abs=0.03) and fractions[1.0][1] == pytest.approx(0.95, abs=0.03)
    # 3x larger errors: P(chi2_6 <= 12.59 / 9) is about 0.03, P(chi2_3 <= 7.81 / 9) about 0.17.
    assert fractions[3.0][0] < 0.15 and fractions[3.0][1] < 0.3
    # The reported sigma along the error is the covariance's, whatever the error: the ratio scales with it.
    assert ratios[3.0] / ratios[1.0] == pytest.approx(3.0, rel=0.15)


def test_associate_nearest_within_window() -> None:
    gt = np.array([0, 100, 200, 300, 400]) * 1_000_000
    est = np.array([5, 95, 160, 310, 900]) * 1_000_000
    gi, ej = evaluate.associate(gt, est, 0.02)
    assert gi.tolist() == [0, 1, 3] and ej.tolist() == [0, 1, 3]
    gi, ej = evaluate.associate(gt, est, 0.05)
    assert gi.tolist() == [0, 1, 2, 3] and ej.tolist() == [0, 1, 2, 3]
    gi, ej = evaluate.associate(gt, est[:1], 1.0)
    assert gi.tolist() == [0, 1, 2, 3, 4] and ej.tolist() == [0] * 5


def test_cli_and_errors(tmp_path: Path) -> None:
    stamps, T = _gt(10)
    write_tum(tmp_path / "gt.tum", stamps, T)
    write_tum(tmp_path / "est.tum", stamps, T)
    proc = subprocess.run([sys.executable, "-m", "mcloc_ros.cli", "evaluate", "--gt", str(tmp_path / "gt.tum"),
                           "--est", str(tmp_path / "est.tum"), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "median error" in proc.stdout and "calibration   unavailable" in proc.stdout
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["median_trans_m"] < 1e-8 and m["recall"]["0.25m_2deg"] == 1.0
    with pytest.raises(evaluate.EvaluateError, match="nope.tum"):
        evaluate.main(tmp_path / "nope.tum", tmp_path / "est.tum", tmp_path / "x")
    (tmp_path / "bad.tum").write_text("1 2 3\n")
    with pytest.raises(evaluate.EvaluateError, match="bad.tum"):
        evaluate.main(tmp_path / "gt.tum", tmp_path / "bad.tum", tmp_path / "x")
    bag = bagio.write_sequence(tmp_path / "bag", bagio.Sequence(
        ground_truth=[bagio.PoseStamp(int(s * 1e9), t) for s, t in zip(stamps, T)]))
    with pytest.raises(evaluate.EvaluateError, match="/mcloc/pose"):
        evaluate.main(tmp_path / "gt.tum", bag, tmp_path / "x")
    # A bag recorded from mcloc_node without namespace: its ~/pose is /mcloc_node/pose.
    node_bag = bagio.write_poses(tmp_path / "node_bag", {"/mcloc_node/pose": [
        bagio.PoseStamp(int(round(s * 1e9)), t, np.eye(6) * 0.01) for s, t in zip(stamps, T)]})
    m = evaluate.main(bag, node_bag, tmp_path / "y")
    assert m["est"].endswith("/mcloc_node/pose") and m["n_paired"] == 10
    assert m["calibration"]["fraction"] == 1.0
