"""Pin the camera and pixel conventions of tasks/core/geometry.py."""

from __future__ import annotations

import numpy as np
import pytest

from tasks.core import geometry as geo


def test_principal_point_projects_to_image_centre_pixel():
    # 640x480 with the principal point at the image centre: our cx = (640 - 1) / 2.
    K = geo.intrinsics(525, 525, 319.5, 239.5)
    pose = geo.compose(np.eye(3), [0, 0, 0])
    uv, z = geo.project(K, pose, np.array([[0.0, 0.0, 2.0]]))
    np.testing.assert_allclose(uv, [[319.5, 239.5]])
    assert z[0] == 2.0
    # COLMAP puts the same principal point at (320, 240).
    np.testing.assert_allclose(geo.k_to_colmap(K)[:2, 2], [320.0, 240.0])
    np.testing.assert_allclose(geo.k_from_colmap(geo.k_to_colmap(K)), K)
    np.testing.assert_allclose(geo.pixels_to_colmap([[0.0, 0.0]]), [[0.5, 0.5]])


def test_camera_axes_x_right_y_down_z_forward():
    K = geo.intrinsics(100, 100, 50, 50)
    pose = geo.compose(np.eye(3), [0, 0, 0])
    uv, _ = geo.project(K, pose, np.array([[1.0, 0, 10], [0, 1.0, 10]]))
    assert uv[0, 0] > 50 and uv[0, 1] == 50  # +x is to the right
    assert uv[1, 1] > 50 and uv[1, 0] == 50  # +y is down


def test_pose_inverse_and_centre():
    R = geo.look_at([1.0, 2.0, 3.0], [0, 0, 0])[:, :3]
    pose = geo.look_at([1.0, 2.0, 3.0], [0, 0, 0])
    np.testing.assert_allclose(geo.camera_center(pose), [1, 2, 3], atol=1e-12)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0)
    back = geo.invert_pose(geo.invert_pose(pose))
    np.testing.assert_allclose(back, pose, atol=1e-12)
    stack = np.stack([pose, geo.look_at([0, 3, 1], [0, 0, 0])])
    np.testing.assert_allclose(geo.camera_center(stack)[1], [0, 3, 1], atol=1e-12)


def test_look_at_keeps_world_up_up_in_the_image():
    K = geo.intrinsics(100, 100, 50, 50)
    pose = geo.look_at([3.0, 0, 0], [0, 0, 0], up=(0, 0, 1))
    uv, z = geo.project(K, pose, np.array([[0.0, 0, 0], [0, 0, 1.0]]))
    assert z[0] == pytest.approx(3.0)
    np.testing.assert_allclose(uv[0], [50, 50], atol=1e-9)
    assert uv[1, 1] < 50  # a point above the target appears higher (smaller v)
    with pytest.raises(ValueError, match="parallel"):
        geo.look_at([0, 0, 3.0], [0, 0, 0], up=(0, 0, 1))


def test_backproject_inverts_project_with_z_depth():
    rng = np.random.default_rng(0)
    K = geo.intrinsics(525, 520, 319.5, 239.5)
    pose = geo.look_at([0.5, -1.5, 0.8], [0, 0, 0.1])
    pts = rng.uniform(-0.3, 0.3, (50, 3))
    uv, z = geo.project(K, pose, pts)
    np.testing.assert_allclose(geo.backproject(K, pose, uv, z), pts, atol=1e-9)


def test_depth_z_vs_ray_length():
    K = geo.intrinsics(100, 100, 1.0, 1.0)
    ray = np.full((3, 3), 2.0)
    z = geo.depth_z_from_ray_length(K, ray)
    assert z[1, 1] == pytest.approx(2.0)  # centre pixel: along the axis
    assert z[0, 0] == pytest.approx(2.0 / np.sqrt(1 + 2 * 0.01**2))


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3))
    R = geo.look_at([1, 2, 3], [0, 0, 0])[:, :3]
    dst = 2.5 * src @ R.T + [1.0, -2.0, 0.5]
    s, R_est, t = geo.umeyama(src, dst)
    assert s == pytest.approx(2.5)
    np.testing.assert_allclose(R_est, R, atol=1e-9)
    np.testing.assert_allclose(t, [1.0, -2.0, 0.5], atol=1e-9)
    assert geo.rotation_angle_deg(R_est @ R.T) == pytest.approx(0.0, abs=1e-6)


def test_shape_errors_show_the_bad_shape():
    with pytest.raises(ValueError, match=r"pose.shape=\(4, 4\)"):
        geo.check_pose(np.eye(4))


def test_project_uvz_is_project_up_to_rounding():
    """The texture's form of the projection (principal point after the division) gives the
    pixels and depths of :func:`project`."""
    rng = np.random.default_rng(3)
    K = np.array([[500.0, 0.7, 319.5], [0.0, 505.0, 239.5], [0.0, 0.0, 1.0]])
    pose = geo.look_at([0.3, -2.0, 0.5], [0.0, 0.0, 0.0])
    X = rng.normal(size=(500, 3))
    uv, z = geo.project(K, pose, X)
    u, v, z2 = geo.project_uvz(K, pose, X)
    np.testing.assert_allclose(np.stack([u, v], axis=1), uv, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(z2, z)


def test_compass_orientation_of_a_terrain_camera():
    eye = np.array([100.0, 200.0, 50.0])
    north = geo.cam_from_ypr(eye, 0.0, 0.0, 0.0)
    # looking north (+y): a point north of the camera is on the optical axis
    uv, z = geo.project(geo.intrinsics(500, 500, 320, 240), north, eye + [[0, 10.0, 0]])
    assert np.allclose(uv, [[320, 240]]) and np.allclose(z, [10.0])
    K = geo.intrinsics(500, 500, 320, 240)
    # east (+x) is right in the image, up (+z) is up (smaller v)
    ((u_e, v_e),), _ = geo.project(K, north, eye + [[1.0, 10.0, 0.0]])
    ((u_u, v_u),), _ = geo.project(K, north, eye + [[0.0, 10.0, 1.0]])
    assert u_e > 320 and np.isclose(v_e, 240) and v_u < 240 and np.isclose(u_u, 320)
    east = geo.cam_from_ypr(eye, np.pi / 2, 0.0, 0.0)  # yaw clockwise from north
    assert np.allclose(east[2, :3], [1.0, 0.0, 0.0])
    up = geo.cam_from_ypr(eye, 0.0, np.radians(30), 0.0)  # pitch: above the horizon
    assert np.isclose(up[2, 2], np.sin(np.radians(30)))
    rolled = geo.cam_from_ypr(eye, 0.0, 0.0, np.radians(10))  # clockwise from behind
    assert rolled[0, 2] < 0  # the image's right side goes down
    # a horizon point to the right now appears higher in the image (tilts up to the right)
    ((_, v_r),), _ = geo.project(K, rolled, eye + [[5.0, 100.0, 0.0]])
    assert v_r < 240
    for ypr in ((0.3, -0.2, 0.1), (-2.5, 0.4, -0.3), (3.0, 0.0, 0.02)):
        pose = geo.cam_from_ypr(eye, *ypr)
        assert np.allclose(geo.ypr_from_cam(pose), ypr)
        assert np.allclose(geo.camera_center(pose), eye)
        assert np.allclose(pose[:, :3] @ pose[:, :3].T, np.eye(3))
        assert np.isclose(np.linalg.det(pose[:, :3]), 1.0)


def test_interpolate_pose_moves_the_centre_straight_and_turns_half_way():
    a = geo.look_at([0.0, -1.0, 0.0], [0.0, 0.0, 0.0])
    b = geo.look_at([2.0, -1.0, 0.0], [4.0, 0.0, 0.0])
    np.testing.assert_allclose(geo.interpolate_pose(a, b, 0.0), a, atol=1e-12)
    np.testing.assert_allclose(geo.interpolate_pose(a, b, 1.0), b, atol=1e-12)
    mid = geo.interpolate_pose(a, b, 0.5)
    np.testing.assert_allclose(geo.camera_center(mid), [1.0, -1.0, 0.0], atol=1e-12)
    full = geo.rotation_angle_deg(b[:, :3] @ a[:, :3].T)  # 63.4 deg about the world's z
    assert geo.rotation_angle_deg(mid[:, :3] @ a[:, :3].T) == pytest.approx(full / 2, abs=1e-9)
    assert geo.rotation_angle_deg(b[:, :3] @ mid[:, :3].T) == pytest.approx(full / 2, abs=1e-9)
    np.testing.assert_allclose(mid[:, :3] @ mid[:, :3].T, np.eye(3), atol=1e-12)
