"""mcloc make-bag on real synthetic scenes, rendered with the real renderer, read back by rosbags."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from mcloc_ros import bagio  # noqa: E402
from mcloc_ros.geometry import camera_centers, invert_pose, look_at, pose_errors  # noqa: E402
from mcloc_ros.metrics import calibration_fraction  # noqa: E402
from mcloc_ros.tools import make_bag  # noqa: E402

SPEED = 1.2
RATE = 5.0
N = 8


@pytest.fixture(scope="module")
def street_bag(street_scene: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, make_bag.MakeBagReport]:
    out = tmp_path_factory.mktemp("bags") / "street"
    rep = make_bag.main(street_scene, out, frames=N, rate_hz=RATE, speed_mps=SPEED, prior_period_s=0.6,
                        domain_shift=0.0, progress=False)
    return out, rep


def test_topics_counts_and_stamps(street_bag: tuple[Path, make_bag.MakeBagReport]) -> None:
    from rosbags.rosbag2 import Reader

    path, rep = street_bag
    with Reader(path) as reader:
        topics = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
    assert topics == {
        bagio.IMAGE_TOPIC: ("sensor_msgs/msg/Image", N),
        bagio.CAMERA_INFO_TOPIC: ("sensor_msgs/msg/CameraInfo", N),
        bagio.ODOM_TOPIC: ("nav_msgs/msg/Odometry", 2 * N - 1),
        bagio.PRIOR_TOPIC: ("geometry_msgs/msg/PoseWithCovarianceStamped", 3),
        bagio.GT_TOPIC: ("geometry_msgs/msg/PoseStamped", N),
    }
    assert (rep.n_frames, rep.n_odom, rep.n_priors) == (N, 2 * N - 1, 3)
    seq = bagio.read_sequence(path)
    stamps = np.array([f.stamp_ns for f in seq.frames])
    np.testing.assert_array_equal(np.diff(stamps), int(1e9 / RATE))
    assert [p.stamp_ns for p in seq.ground_truth] == stamps.tolist()
    # Priors every 0.6 s, on image stamps, with the requested covariance.
    prior_ns = np.array([p.stamp_ns for p in seq.priors])
    np.testing.assert_array_equal(np.diff(prior_ns), 600_000_000)
    assert set(prior_ns) <= set(stamps)
    np.testing.assert_allclose(seq.priors[0].covariance,
                               np.diag([0.25] * 3 + [np.deg2rad(5.0) ** 2] * 3), rtol=1e-12)
    cam = seq.frames[0].camera
    assert (cam.width, cam.height) == (160, 120)
    assert seq.odom[0].frame_id == "odom" and seq.odom[0].child_frame_id == "camera_optical_frame"
    assert rep.bag_bytes > N * 160 * 120 * 3


def test_ground_truth_speed_and_height(street_bag: tuple[Path, make_bag.MakeBagReport]) -> None:
    seq = bagio.read_sequence(street_bag[0], with_images=False)
    stamps, T = seq.gt_arrays()
    c = camera_centers(T)
    speed = np.linalg.norm(np.diff(c, axis=0), axis=1) / np.diff(stamps)
    np.testing.assert_allclose(speed, SPEED, rtol=0.02)
    assert np.all((c[:, 2] > 1.2) & (c[:, 2] < 1.8))
    # Level camera, no roll: the optical x axis stays horizontal.
    assert np.abs(T[:, 2, 0]).max() < 1e-9


def test_images_are_renders_at_ground_truth(street_scene: Path, street_bag: tuple[Path, make_bag.MakeBagReport],
                                            tmp_path: Path) -> None:
    from mcloc_ros.render import Renderer

    seq = bagio.read_sequence(street_bag[0])
    _, T = seq.gt_arrays()
    with Renderer(street_scene / "mesh.glb") as r:
        ref = r.render(invert_pose(T), seq.frames[0].camera).rgb
        off = r.render(invert_pose(T @ _shift_x(0.5)), seq.frames[0].camera).rgb
    got = np.stack([f.rgb for f in seq.frames])
    np.testing.assert_array_equal(got, ref)  # domain shift off: exactly the render at the truth
    assert np.abs(got.astype(int) - off).mean() > 5  # and not a render elsewhere
    # With the default domain shift the images differ from the renders but stay close to them.
    rep = make_bag.main(street_scene, tmp_path / "shifted", frames=3, rate_hz=RATE, speed_mps=SPEED, progress=False,
                        image_format="png", storage="sqlite3")
    sh = bagio.read_sequence(rep.path)
    with Renderer(street_scene / "mesh.glb") as r:
        ref = r.render(invert_pose(sh.gt_arrays()[1]), sh.frames[0].camera).rgb
    for f, rr in zip(sh.frames, ref):
        a, b = f.rgb.astype(float).ravel(), rr.astype(float).ravel()
        assert not np.array_equal(f.rgb, rr)
        assert np.corrcoef(a, b)[0, 1] > 0.8


def _shift_x(m: float) -> np.ndarray:
    S = np.eye(4)
    S[0, 3] = m
    return S


def test_odometry_drift_grows_but_stays_bounded() -> None:
    rng = np.random.default_rng(0)
    t = np.arange(601) / 10.0  # 60 s at 10 Hz
    eye = np.stack([SPEED * t, 0.5 * np.sin(t / 6), np.full_like(t, 1.5)], -1)
    T = look_at(eye, eye + np.stack([np.ones_like(t), np.cos(t / 6) / 12, np.zeros_like(t)], -1))
    odo, covs, drawn = make_bag.simulate_odometry(T, t, "z", rng)
    np.testing.assert_allclose(odo[0], T[0])
    err_t, err_r = pose_errors(odo, T)
    dist = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(eye, axis=0), axis=1))])
    q = [150, 300, 450, 600]
    assert err_t[q[0]] < err_t[q[1]] < err_t[q[3]]
    assert err_r[q[0]] < err_r[q[3]]
    # Bounded by the model: scale error and heading drift over the distance run (generous).
    bound = 3 * abs(drawn["scale_error"]) * dist + dist * np.deg2rad(abs(drawn["heading_drift_deg_s"])) * t + 0.2
    assert np.all(err_t <= bound)
    assert err_t[-1] < 0.15 * dist[-1]
    # The nominal covariance grows.
    var = covs[:, 0, 0]
    assert np.all(np.diff(var) >= 0) and var[-1] > 100 * var[1]
    exact, _, _ = make_bag.simulate_odometry(T, t, "z", rng, drift=0.0)
    assert pose_errors(exact, T)[0].max() < 1e-9


def test_prior_noise_is_calibrated() -> None:
    rng = np.random.default_rng(5)
    T = np.repeat(look_at(np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]])), 2000, axis=0)
    priors, C = make_bag.noisy_priors(T, 0.5, 5.0, rng)
    t, r = pose_errors(priors, T)
    assert np.median(t) == pytest.approx(0.5 * 1.5382, rel=0.08)  # median of a 3-D Gaussian norm
    assert calibration_fraction(priors, T, np.broadcast_to(C, (2000, 6, 6))) == pytest.approx(0.95, abs=0.02)


def test_room_loop_stays_inside_the_query_region(tmp_path: Path) -> None:
    from mcloc_ros.scenes import ROOM_SIZE_M, sample_camera_poses

    centres = camera_centers(sample_camera_poses("room", 30, np.random.default_rng(2)))
    pose = make_bag.camera_path("room", centres, "z", 0.6, 30.0, np.random.default_rng(0))
    t = np.arange(0, 30.0, 0.1)
    T = pose(t)
    c = camera_centers(T)
    np.testing.assert_allclose(np.linalg.norm(np.diff(c, axis=0), axis=1) / 0.1, 0.6, rtol=0.02)
    lo, hi = centres.min(0), centres.max(0)
    assert np.all(c[:, :2] >= lo[:2] - 1e-6) and np.all(c[:, :2] <= hi[:2] + 1e-6)
    assert np.all(np.abs(c[:, 0]) < ROOM_SIZE_M[0] / 2 - 0.5)
    # It loops: the heading turns through more than a full circle in 30 s.
    fwd = T[:, :3, 2]
    yaw = np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0]))
    assert abs(yaw[-1] - yaw[0]) > 2 * np.pi


def test_cli_and_errors(street_scene: Path, tmp_path: Path) -> None:
    from mcloc_ros.cli import main as cli

    out = tmp_path / "cli_bag"
    args = ["make-bag", "--scene", str(street_scene), "--out", str(out), "--frames", "3", "--width", "80",
            "--storage", "sqlite3", "--image-format", "jpeg", "--odom-drift", "0"]
    assert cli(args) == 0
    seq = bagio.read_sequence(out)
    assert seq.frames[0].rgb.shape == (60, 80, 3)
    assert bagio.bag_topics(out)[bagio.COMPRESSED_IMAGE_TOPIC].count == 3
    # odom_drift 0: odometry equals ground truth at the image stamps.
    odom = {o.stamp_ns: o.world_from_cam for o in seq.odom}
    for g in seq.ground_truth:
        assert pose_errors(odom[g.stamp_ns], g.world_from_cam)[0] < 1e-9
    assert cli(args) == 2  # exists: not overwritten
    assert cli(args + ["--overwrite"]) == 0
    with pytest.raises(make_bag.MakeBagError, match="mesh.glb"):
        make_bag.main(tmp_path, tmp_path / "x", progress=False)
    with pytest.raises(make_bag.MakeBagError, match="rate_hz"):
        make_bag.main(street_scene, tmp_path / "x", rate_hz=0.0, progress=False)
    with pytest.raises(bagio.BagError, match="exists"):
        make_bag.main(street_scene, out, frames=2, progress=False)
