"""tasks.core.warp: DIBR and MPI on scenes whose every view is known in closed form."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tasks.core import warp
from tasks.core.geometry import compose, intrinsics

W, H = 160, 120
K = intrinsics(150.0, 150.0, (W - 1) / 2, (H - 1) / 2)


def pose_at(centre) -> np.ndarray:
    """cam_from_world of a camera at ``centre`` looking down +z (no rotation)."""
    return compose(np.eye(3), -np.asarray(centre, np.float64))


def texture(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """(..., 3) colours of a smooth world-space pattern on a plane."""
    r = 128 + 70 * np.sin(9.0 * X) * np.cos(7.0 * Y)
    g = 128 + 70 * np.cos(11.0 * X + 3.0 * Y)
    b = 128 + 70 * np.sin(5.0 * X - 13.0 * Y)
    return np.stack([r, g, b], axis=-1)


def render_planes(centre, planes, width=W, height=H):
    """Closed-form image and z-depth of fronto-parallel rectangles ``(z, x0, x1, y0, y1)``
    (world frame; the last plane given is the background, unbounded) from a camera at
    ``centre``; the nearest plane hit wins."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rx, ry = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    c = np.asarray(centre, np.float64)
    depth = np.full((height, width), np.inf)
    rgb = np.zeros((height, width, 3))
    for z, x0, x1, y0, y1 in planes:
        s = z - c[2]
        X, Y = c[0] + s * rx, c[1] + s * ry
        hit = (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1) & (s < depth)
        depth[hit] = s
        rgb[hit] = texture(X[hit], Y[hit])
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8), depth.astype(np.float32)


BACKGROUND = (3.0, -10, 10, -10, 10)


def source_at(centre, planes, name="s") -> warp.Source:
    rgb, depth = render_planes(centre, planes)
    return warp.Source(name, rgb, K, depth, K, pose_at(centre))


def psnr(a, b, mask) -> float:
    d = (a.astype(np.float64) - b.astype(np.float64))[mask]
    return float(10 * np.log10(255.0**2 / np.mean(d**2)))


def test_relative_pose_composes_to_the_target():
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation

    a = compose(Rotation.random(random_state=1).as_matrix(), rng.normal(size=3))
    b = compose(Rotation.random(random_state=2).as_matrix(), rng.normal(size=3))
    R, t = warp.relative_pose(a, b)
    X = rng.normal(size=(5, 3))
    x_a = X @ a[:, :3].T + a[:, 3]
    x_b = X @ b[:, :3].T + b[:, 3]
    np.testing.assert_allclose(x_a @ R.T + t, x_b, atol=1e-12)


def test_forward_warp_of_a_fronto_parallel_plane_shifts_it_by_f_b_over_z():
    """A plane at z = 2 m seen from 0.1 m to the right: depth 2 m everywhere it lands, and
    the plane's left edge moves left by f b / z = 150 * 0.1 / 2 = 7.5 px."""
    plane = [(2.0, -0.4, 10, -10, 10)]  # left edge at X = -0.4 m
    src = source_at((0, 0, 0), plane)
    z = warp.forward_warp_depth(src.depth_z_m, K, src.cam_from_world, K, pose_at((0.1, 0, 0)),
                                W, H)  # fmt: skip
    on = np.isfinite(z)
    np.testing.assert_allclose(z[on], 2.0, rtol=1e-5)
    edge_src = np.argmax(np.isfinite(src.depth_z_m[H // 2]))
    edge_dst = np.argmax(on[H // 2])
    assert edge_src - edge_dst == pytest.approx(7.5, abs=1.0)
    # no cracks on the plane; the target's right 7.5 px saw what the source did not
    assert on[:, edge_dst + 1 : W - 9].all()
    assert not on[:, W - 6 :].any()


def test_dibr_reproduces_a_plane_from_two_sources():
    plane = [(2.0, -10, 10, -10, 10)]
    srcs = [source_at((-0.05, 0, 0), plane, "l"), source_at((0.08, 0.02, 0), plane, "r")]
    target = (0.01, -0.03, 0.05)
    truth, truth_z = render_planes(target, plane)
    out = warp.dibr(srcs, K, pose_at(target), W, H)
    assert out.covered.mean() > 0.97
    np.testing.assert_allclose(out.depth_z_m[out.covered], truth_z[out.covered], rtol=1e-4)
    assert psnr(out.rgb, truth, out.covered) > 38.0


def test_dibr_leaves_the_disocclusion_uncovered_and_fills_it():
    """A square in front of the background, one source to the left: the strip of background
    the source cannot see is not covered; the rest matches the closed-form view."""
    planes = [(1.0, -0.15, 0.15, -0.15, 0.15), BACKGROUND]
    src = source_at((-0.1, 0, 0), planes)
    target = (0.0, 0.0, 0.0)
    truth, truth_z = render_planes(target, planes)
    out = warp.dibr([src], K, pose_at(target), W, H)
    # background just right of the square's right edge: hidden from the left source
    # (its width: f b (1/z_fg - 1/z_bg) = 150 * 0.1 * (1 - 1/3) = 10 px)
    row = H // 2
    right_edge = int(np.nonzero(truth_z[row] < 2)[0].max())
    hidden = out.covered[row, right_edge + 2 : right_edge + 8]
    assert not hidden.any()
    assert out.covered.mean() > 0.85
    assert psnr(out.rgb, truth, out.covered) > 30.0
    assert (out.rgb[row, right_edge + 3] > 0).any()  # filled, not black


def test_backward_colour_at_given_pixels_is_the_whole_images_there():
    """dibr fetches colours only at the known target pixels, packed in rows: the same
    colours and visibility as the fetch over the whole image."""
    planes = [(1.0, -0.15, 0.15, -0.15, 0.15), BACKGROUND]
    src = source_at((-0.1, 0, 0), planes)
    _, zt = render_planes((0.02, 0.01, 0.0), planes)
    zt = zt.astype(np.float32)
    zt[::3, ::5] = np.nan
    pose = pose_at((0.02, 0.01, 0.0))
    col, vis = warp.backward_colour(src, zt, K, pose, 0.02)
    at = np.flatnonzero(np.isfinite(zt))
    u = (at % W).astype(np.float32).reshape(1, -1)
    v = (at // W).astype(np.float32).reshape(1, -1)
    col_at, vis_at = warp.backward_colour_at(src, u, v, zt.reshape(1, -1)[:, at], K, pose, 0.02)
    assert vis.reshape(-1)[at].mean() > 0.8  # most of them seen
    np.testing.assert_array_equal(vis_at[0], vis.reshape(-1)[at])
    np.testing.assert_array_equal(col_at[0], col.reshape(-1, 3)[at])


def test_dibr_packed_and_whole_image_paths_agree(monkeypatch):
    """dibr fetches and blends the known target pixels packed into rows when few are known,
    over the whole image otherwise: the same picture, coverage and depth bit for bit."""
    planes = [(1.0, -0.15, 0.15, -0.15, 0.15), BACKGROUND]
    srcs = [source_at((-0.1, 0, 0), planes, "l"), source_at((0.05, 0.03, 0), planes, "r")]
    half = np.where(np.arange(W)[None] < W // 2, srcs[1].depth_z_m, np.nan)
    srcs[1] = dataclasses.replace(srcs[1], depth_z_m=half.astype(np.float32))
    pose = pose_at((0.0, 0.01, 0.02))
    out = {}
    for share in (0.0, 1.01):  # never packed, always packed
        monkeypatch.setattr(warp, "PACK_BELOW", share)
        out[share] = warp.dibr(srcs, K, pose, W, H)
    a, b = out[0.0], out[1.01]
    assert 0.5 < a.covered.mean() < 1.0
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.covered, b.covered)
    np.testing.assert_array_equal(a.depth_z_m, b.depth_z_m)


def test_remove_speckles_drops_small_islands_and_keeps_surfaces():
    """A plane with a slope (neighbours 0.1 % apart, one surface), a 5 x 4 island at another
    depth, a 3 x 3 island touching the plane at the plane's depth (part of it), and a 30 x 30
    square at another depth: at most 50 pixels go; the 20-pixel island alone does."""
    z = np.tile(np.linspace(2.0, 2.3, 160, dtype=np.float32), (120, 1))
    z[10:15, 10:14] = 1.0  # island: 20 px
    z[50:53, 50:53] = z[50, 49]  # same depth as the plane around it: not an island
    z[60:90, 100:130] = 1.5  # a surface of 900 px
    z[:, :3] = np.nan
    out = warp.remove_speckles(z, 50, 0.02)
    gone = np.isfinite(z) & ~np.isfinite(out)
    expected = np.zeros_like(gone)
    expected[10:15, 10:14] = True
    np.testing.assert_array_equal(gone, expected)
    np.testing.assert_array_equal(out[~gone], z[~gone])  # the rest untouched (NaN stays NaN)
    np.testing.assert_array_equal(warp.remove_speckles(z, 0, 0.02), z)  # 0: unchanged


def test_merge_depths_drops_a_lone_near_sample():
    z = np.full((3, 1, 2), 2.0, np.float32)
    z[0, 0, 0] = 0.5  # one source's noise in front
    z[1:, 0, 1] = np.nan  # the second pixel: only one source
    z[0, 0, 1] = 1.0
    out = warp.merge_depths(z, 0.02)
    assert out[0, 0] == pytest.approx(2.0)
    assert out[0, 1] == pytest.approx(1.0)


def test_plane_homography_at_identity_pose_maps_pixels_to_themselves():
    H_ = warp.plane_homography(K, K, np.eye(3), np.zeros(3), 2.0)
    np.testing.assert_allclose(H_, np.eye(3), atol=1e-12)


def test_mpi_planes_are_uniform_in_inverse_depth_far_to_near():
    d = warp.mpi_plane_depths(1.0, 4.0, 4)
    np.testing.assert_allclose(1 / d, [0.25, 0.5, 0.75, 1.0])
    with pytest.raises(ValueError):
        warp.mpi_plane_depths(2.0, 1.0, 8)


def test_mpi_of_a_two_plane_scene_reproduces_the_target_view():
    """Foreground square at 1 m over a background at 3 m: with planes at exactly those depths
    (near = 1, far = 3), the MPI composited at another camera is the closed-form view over the
    pixels it covers; the background strip the source cannot see is not covered."""
    planes = [(1.0, -0.15, 0.15, -0.15, 0.15), BACKGROUND]
    src = source_at((-0.1, 0, 0), planes)
    target = (0.0, 0.0, 0.0)
    truth, truth_z = render_planes(target, planes)
    depths = warp.mpi_plane_depths(1.0, 3.0, 8)
    idx = warp.build_mpi(src.depth_z_m, depths)
    assert set(np.unique(idx)) == {0, 7}  # far plane first, the square on the nearest
    acc, alpha, z = warp.render_mpi(src.rgb, idx, depths, K, src.cam_from_world, K,
                                    pose_at(target), W, H)  # fmt: skip
    inner = alpha > 0.999
    rgb = np.clip(np.rint(acc), 0, 255).astype(np.uint8)
    assert psnr(rgb, truth, inner) > 30.0
    # the plane depths, but on the square's one-pixel outline (source pixels are either in
    # or out: the sampling of its edges)
    assert np.mean(np.isclose(z[inner], truth_z[inner], rtol=1e-4)) > 0.99
    row = H // 2
    right_edge = int(np.nonzero(truth_z[row] < 2)[0].max())
    assert (alpha[row, right_edge + 2 : right_edge + 8] < 0.5).all()
    out = warp.mpi([src], K, pose_at(target), W, H, n_planes=8)
    assert psnr(out.rgb, truth, out.covered) > 30.0
    assert not out.covered[row, right_edge + 2 : right_edge + 8].any()


def test_nanmedian_axis0_is_numpys_nanmedian():
    from tasks.core.warp import nanmedian_axis0

    rng = np.random.default_rng(3)
    for k in (1, 2, 5, 9):
        a = rng.normal(size=(k, 4000)).astype(np.float32)
        a[rng.random(a.shape) < 0.4] = np.nan
        a[0, np.isnan(a).all(axis=0)] = 1.0
        assert np.array_equal(nanmedian_axis0(a), np.nanmedian(a, axis=0))
    # even counts: the mean of the middle two
    assert nanmedian_axis0(np.array([[1.0], [4.0], [np.nan], [2.0], [8.0]]))[0] == 3.0
