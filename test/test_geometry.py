"""Pose conventions pinned with independently computed values (scipy, hand-derived)."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mcloc_ros import geometry as g


def test_quaternion_order_is_xyzw_like_ros_and_scipy():
    # 90 deg about z: (x, y, z, w) = (0, 0, sin 45, cos 45) maps x onto y.
    R = g.quat_to_matrix(np.array([0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)]))
    np.testing.assert_allclose(R @ [1.0, 0, 0], [0.0, 1.0, 0.0], atol=1e-12)
    q = Rotation.random(200, random_state=3).as_quat()  # scipy: scalar last
    np.testing.assert_allclose(g.quat_to_matrix(q), Rotation.from_quat(q).as_matrix(), atol=1e-12)
    back = g.matrix_to_quat(Rotation.from_quat(q).as_matrix())
    assert np.all(back[:, 3] >= 0)
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-12)


def test_matrix_to_quat_near_pi_rotations():
    for axis in np.eye(3):
        R = Rotation.from_rotvec(axis * (np.pi - 1e-9)).as_matrix()
        np.testing.assert_allclose(g.quat_to_matrix(g.matrix_to_quat(R)), R, atol=1e-9)


def test_rotvec_roundtrip_and_small_angles():
    v = Rotation.random(50, random_state=1).as_rotvec()
    np.testing.assert_allclose(g.rotvec_to_matrix(v), Rotation.from_rotvec(v).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(g.matrix_to_rotvec(Rotation.from_rotvec(v).as_matrix()), v, atol=1e-9)
    tiny = np.array([[1e-10, -2e-10, 3e-10]])
    np.testing.assert_allclose(g.matrix_to_rotvec(g.rotvec_to_matrix(tiny)), tiny, atol=1e-16)


def test_invert_and_pq_roundtrip():
    rng = np.random.default_rng(0)
    T = g.pose_from_pq(rng.normal(size=(10, 3)), Rotation.random(10, random_state=2).as_quat())
    np.testing.assert_allclose(g.invert_pose(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    p, q = g.pose_to_pq(T)
    np.testing.assert_allclose(g.pose_from_pq(p, q), T, atol=1e-12)


def test_opencv_to_opengl_camera_axes():
    # An OpenCV camera at the origin looking along world +x, z up (look_at): optical z = +x,
    # image right (x) = -y, image down (y) = -z.
    T_cv = g.look_at(np.zeros(3), np.array([1.0, 0.0, 0.0]), "z")
    np.testing.assert_allclose(T_cv[:3, :3], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-12)
    T_gl = g.opengl_from_opencv_pose(T_cv)
    # OpenGL camera: looks along its -z, y up, x right.
    np.testing.assert_allclose(-T_gl[:3, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(T_gl[:3, 1], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(T_gl[:3, 0], T_cv[:3, 0], atol=1e-12)


def test_up_vector_and_errors():
    np.testing.assert_array_equal(g.up_vector("-y"), [0, -1, 0])
    with pytest.raises(ValueError, match="'w'"):
        g.up_vector("w")


def test_camera_scaling_is_pixel_centre_aware():
    cam = g.Camera(500.0, 500.0, 319.5, 239.5, 640, 480)
    half = cam.scaled(320, 240)
    assert (half.fx, half.cx, half.cy) == (250.0, 159.5, 119.5)
    assert cam.with_short_side(120).width == 160
    with pytest.raises(ValueError, match="fx=-1"):
        g.Camera(-1.0, 1.0, 0, 0, 10, 10)


def test_perturbation_statistics_vertical_reduced_and_rotation_bounded():
    rng = np.random.default_rng(5)
    T = np.broadcast_to(g.look_at(np.zeros(3), np.array([0.0, 1.0, 0.0])), (20000, 4, 4))
    P = g.perturb_poses(T, rng, trans_std_m=1.0, vert_std_m=0.1, rot_max_deg=10.0, up="z")
    d = P[:, :3, 3] - T[:, :3, 3]
    np.testing.assert_allclose(d.std(axis=0), [1.0, 1.0, 0.1], rtol=0.05)
    _, rot = g.pose_errors(P, T)
    assert rot.max() <= 10.0 + 1e-9 and abs(rot.mean() - 5.0) < 0.15  # uniform in [0, 10]
    # up = y reduces the y component instead (glTF scenes)
    Py = g.perturb_poses(T, rng, 1.0, 0.1, 0.0, up="y")
    np.testing.assert_allclose((Py[:, :3, 3] - T[:, :3, 3]).std(axis=0), [1.0, 0.1, 1.0], rtol=0.05)


def test_rotation_noise_composes_on_world_to_camera_rotation():
    # R_cw' = R_delta R_cw: the rotation axis is expressed in the camera frame.
    T = g.look_at(np.zeros(3), np.array([1.0, 0.0, 0.0]))[None]
    rng = np.random.default_rng(0)
    P = g.perturb_poses(T, rng, 0.0, 0.0, 30.0)
    R_cw, R_cw_new = T[0, :3, :3].T, P[0, :3, :3].T
    R_delta = R_cw_new @ R_cw.T
    angle = np.linalg.norm(Rotation.from_matrix(R_delta).as_rotvec())
    _, err = g.pose_errors(P, T)
    assert abs(np.rad2deg(angle) - err[0]) < 1e-9
    np.testing.assert_allclose(P[0, :3, 3], 0.0)


def test_offset_poses_exact_magnitudes():
    rng = np.random.default_rng(1)
    T = np.broadcast_to(np.eye(4), (100, 4, 4))
    O = g.offset_poses(T, rng, 1.5, 10.0, up="z")
    t, r = g.pose_errors(O, T)
    np.testing.assert_allclose(t, 1.5)
    np.testing.assert_allclose(r, 10.0)
    assert np.abs(O[:, 2, 3]).mean() < 0.3  # mostly horizontal


def test_offset_poses_with_gaussian_vertical_agree_with_the_prior_covariance():
    """make-queries writes a prior covariance beside exact offsets: with a Gaussian vertical
    part the offsets' distances under it stay inside its 99.9 % bound (22.46, 6 dof); the
    scaled direction alone puts 9 % of the vertical parts beyond 3 vertical std."""
    from mcloc_ros.tools.make_queries import prior_covariance

    T = np.broadcast_to(np.eye(4), (4000, 4, 4))
    cov_inv = np.linalg.inv(prior_covariance(0.3, 10.0, "z"))
    sigma_v = 0.1 * 0.3 / np.sqrt(2.0)
    for gaussian, beyond_3_sigma in ((False, (0.06, 0.12)), (True, (0.0, 0.006))):
        O = g.offset_poses(T, np.random.default_rng(0), 0.3, 10.0, up="z", gaussian_vertical=gaussian)
        t, r = g.pose_errors(O, T)
        np.testing.assert_allclose(t, 0.3)
        np.testing.assert_allclose(r, 10.0)
        share = np.mean(np.abs(O[:, 2, 3]) > 3 * sigma_v)
        assert beyond_3_sigma[0] <= share <= beyond_3_sigma[1], (gaussian, share)
        res = g.pose_residuals(O, T)
        d2 = np.einsum("ni,ij,nj->n", res, cov_inv, res)
        if gaussian:
            assert np.std(O[:, 2, 3]) == pytest.approx(sigma_v, rel=0.05)
            assert np.mean(d2 > 22.46) < 0.002
    # The same draws: the horizontal directions and rotations do not change.
    A = g.offset_poses(T[:50], np.random.default_rng(3), 0.3, 10.0, up="z")
    B = g.offset_poses(T[:50], np.random.default_rng(3), 0.3, 10.0, up="z", gaussian_vertical=True)
    np.testing.assert_allclose(A[:, :3, :3], B[:, :3, :3])
    ha, hb = A[:, :2, 3], B[:, :2, 3]
    np.testing.assert_allclose(ha / np.linalg.norm(ha, axis=1, keepdims=True),
                               hb / np.linalg.norm(hb, axis=1, keepdims=True), atol=1e-12)


def test_pose_errors_hand_computed():
    A = np.eye(4)
    B = g.make_pose(Rotation.from_euler("z", 30, degrees=True).as_matrix(), [3.0, 4.0, 0.0])
    t, r = g.pose_errors(A, B)
    assert t == pytest.approx(5.0) and r == pytest.approx(30.0)


def test_pose_residuals_about_world_axes():
    ref = g.make_pose(Rotation.from_euler("x", 40, degrees=True).as_matrix(), [1.0, 2.0, 3.0])
    # rotate by 0.1 rad about the WORLD z axis: R = Rz R_ref
    T = g.make_pose(Rotation.from_rotvec([0, 0, 0.1]).as_matrix() @ ref[:3, :3], [1.5, 2.0, 3.0])
    np.testing.assert_allclose(g.pose_residuals(T, ref), [0.5, 0, 0, 0, 0, 0.1], atol=1e-12)
