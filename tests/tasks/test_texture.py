"""Tests of tasks.surface.texture: visibility, MRF labelling, photo-consistency, atlas, exports.

The scenes are tiny synthetic textured quads / cubes whose "photos" are rendered by ray casting
(tasks.analysis.heldout.render_textured) from a ground-truth texture, so every answer is known.
"""

from __future__ import annotations

import dataclasses
import logging
from itertools import product

import numpy as np
import pytest

from pipeline.graph import GraphBuilder
from pipeline.taskdef import defaults, task, taskdef
from tasks.analysis.heldout import compare, render_textured
from tasks.core.artifacts import (
    ImageArtifact,
    InputError,
    SparseModel,
    TexturedMesh,
    ViewSelection,
)
from tasks.core.geometry import intrinsics, look_at, project_uvz
from tasks.core.outputs import IngestOutput, MeshOutput, SfmOutput, TextureOutput, ViewsOutput
from tasks.core.raycast import RayCaster
from tasks.surface import atlas as atlas_mod
from tasks.surface import exports, labelling, visibility
from tasks.surface import texture as tx

W, H = 320, 240
K = intrinsics(300.0, 300.0, 159.5, 119.5)
TEX = 256


def gt_texture(seed: int = 0) -> np.ndarray:
    """(TEX, TEX, 3) uint8 texture: smooth colour blobs plus a little detail (no aliasing)."""
    import cv2

    rng = np.random.default_rng(seed)
    coarse = rng.uniform(0, 255, (16, 16, 3)).astype(np.float32)
    img = cv2.resize(coarse, (TEX, TEX), interpolation=cv2.INTER_CUBIC)
    fine = cv2.resize(rng.uniform(-40, 40, (64, 64, 3)).astype(np.float32), (TEX, TEX))
    return np.clip(img + fine, 0, 255).astype(np.uint8)


def grid_quad(n: int = 16, size: float = 2.0, z: float = 0.0, normal_up: bool = True):
    """(V, 3), (F, 3), (F, 3, 2) texture positions of an n x n grid quad in the plane z."""
    s = np.linspace(-size / 2, size / 2, n + 1)
    xx, yy = np.meshgrid(s, s)
    V = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)], 1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    F = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )
    if not normal_up:
        F = F[:, ::-1]
    tex_xy = (V[:, :2] - V[:, :2].min(0)) / size * (TEX - 1)  # atlas px of every vertex
    tex_xy[:, 1] = (TEX - 1) - tex_xy[:, 1]
    return V, F.astype(np.int64), tex_xy[F].astype(np.float32)


def gt_mesh(V, F, corner_px, atlas=None) -> TexturedMesh:
    return TexturedMesh(
        vertices=V,
        faces=F.astype(np.int32),
        atlas=gt_texture() if atlas is None else atlas,
        corner_px=corner_px,
        face_view=np.zeros(len(F), np.int32),
        face_patch=np.zeros(len(F), np.int32),
    )


def photo(gt: TexturedMesh, pose, background=(20, 30, 40)) -> np.ndarray:
    rgb, covered, _ = render_textured(gt, K, pose, W, H)
    rgb[~covered] = background
    return rgb


def view(name, gt, pose) -> tx.TextureView:
    return tx.TextureView(name=name, rgb=photo(gt, pose), K=K, cam_from_world=pose)


def cam(eye, target=(0.0, 0.0, 0.0)):
    return look_at(eye, target, up=(0.0, 1.0, 0.0))


def mrf(**overrides) -> dict:
    """texture=mrf's values with ``overrides`` (what a run passes the task)."""
    return defaults(tx.MrfTextureConfig, **overrides)


def vtx(**overrides) -> dict:
    return defaults(tx.VertexTextureConfig, **overrides)


P = mrf(seam_levelling=False)


# ------------------------------------------------------------------------------------------
# Geometry helpers
# ------------------------------------------------------------------------------------------


def test_face_adjacency_of_a_grid():
    _, F, _ = grid_quad(3)
    pairs, verts = labelling.face_adjacency(F)
    # a 3x3 grid of squares, each two triangles: 9 diagonals + 2 * 3 * 2 inner grid edges
    assert len(pairs) == 9 + 12
    for (f, g), (a, b) in zip(pairs, verts):
        assert {a, b} <= set(F[f]) and {a, b} <= set(F[g])


def test_bilinear_matches_cv2_remap():
    import cv2

    rng = np.random.default_rng(1)
    img = rng.integers(0, 255, (30, 40, 3)).astype(np.uint8)
    x = rng.uniform(0, 39, 500).astype(np.float32)
    y = rng.uniform(0, 29, 500).astype(np.float32)
    ref = cv2.remap(img.astype(np.float32), x[None], y[None], cv2.INTER_LINEAR)[0]
    assert np.allclose(visibility.bilinear(img, x, y), ref, atol=1e-3)


# ------------------------------------------------------------------------------------------
# MRF labelling
# ------------------------------------------------------------------------------------------


def _brute_force(D, pairs, w):
    L, n = D.shape
    best = (np.inf, None)
    for lab in product(range(L), repeat=n):
        lab = np.array(lab)
        if not np.isfinite(D[lab, np.arange(n)]).all():
            continue
        e = labelling.potts_energy(D, lab, pairs, w)
        best = min(best, (e, tuple(lab)), key=lambda t: t[0])
    return best


def test_alpha_expansion_two_labels_is_the_exact_minimum():
    rng = np.random.default_rng(0)
    for _ in range(5):
        n = 10
        D = rng.uniform(-1, 0, (2, n))
        pairs = np.array([(i, i + 1) for i in range(n - 1)] + [(0, 5), (2, 7)])
        lab, info = labelling.alpha_expansion(D, pairs, 0.4)
        e_best, _ = _brute_force(D, pairs, 0.4)
        assert info["energy"] == pytest.approx(e_best, abs=1e-9)
        assert labelling.potts_energy(D, lab, pairs, 0.4) == pytest.approx(info["energy"])


def test_alpha_expansion_three_labels_within_the_potts_bound_and_never_worse():
    rng = np.random.default_rng(3)
    n = 9
    pairs = np.array([(i, i + 1) for i in range(n - 1)] + [(0, 4), (3, 8), (1, 6)])
    for _ in range(4):
        D = rng.uniform(-1, 0, (3, n))
        D[rng.integers(0, 3, 3), rng.integers(0, n, 3)] = np.inf  # some labels not allowed
        lab, info = labelling.alpha_expansion(D, pairs, 0.3)
        assert np.isfinite(D[lab, np.arange(n)]).all()
        assert info["energy"] <= info["energy_start"] + 1e-12
        e_best, _ = _brute_force(D, pairs, 0.3)
        # alpha-expansion is within 2x of the optimum for Potts; on these tiny graphs it is
        # (nearly) exact
        assert info["energy"] <= e_best + 0.3 + 1e-9


def test_face_with_no_allowed_label_stays_unlabelled():
    D = np.array([[-1.0, np.inf, -0.5], [-0.2, np.inf, -0.6]])
    lab, _ = labelling.alpha_expansion(D, np.array([[0, 1], [1, 2]]), 1.0)
    assert lab[1] == -1 and lab[0] >= 0 and lab[2] >= 0


# ------------------------------------------------------------------------------------------
# Visibility and view choice on synthetic scenes
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def quad():
    V, F, cp = grid_quad(16)
    return V, F, gt_mesh(V, F, cp)


def test_frontal_view_wins(quad):
    V, F, gt = quad
    views = [
        view("oblique", gt, cam([0.0, -2.6, 1.5])),  # 60 deg off the normal
        view("frontal", gt, cam([0.0, 0.0, 3.0])),
        view("far", gt, cam([0.0, 0.3, 6.0])),  # frontal but at twice the distance
    ]
    times = {}
    tm = tx.texture_mrf(V, F, views, P, times=times)
    assert np.all(tm.face_view == 1), np.bincount(tm.face_view + 1)
    assert tm.stats["texture.seam_edges"] == 0 and tm.stats["texture.faces_unseen"] == 0
    # the phases' seconds go to the caller, not into the (cached) result
    assert set(times) == {
        "visibility",
        "outliers",
        "labelling",
        "levelling",
        "atlas",
        "blending",
        "total",
    }
    assert not any("seconds" in k for k in tm.stats)


def test_retextured_render_matches_the_photo(quad):
    V, F, gt = quad
    poses = [cam([0.8, -0.5, 3.0]), cam([-1.2, 0.4, 2.8]), cam([0.2, 1.5, 2.7])]
    views = [view(f"v{k}", gt, P_) for k, P_ in enumerate(poses)]
    tm = tx.texture_mrf(V, F, views, P)
    held = cam([0.3, 0.2, 3.2])  # a pose none of the views has
    real = photo(gt, held)
    rgb, covered, _ = render_textured(tm, K, held, W, H)
    m = compare(rgb, real, covered)
    assert covered.mean() > 0.3
    assert m["psnr_db"] > 30.0 and m["ssim"] > 0.9, m


def test_occluded_view_is_excluded():
    V, F, cp = grid_quad(16)
    # an occluder (a small untextured quad) above the left half, between it and view "left"
    Vo, Fo, cpo = grid_quad(2, size=0.8, z=1.5)
    Vo[:, 0] -= 0.9
    Va = np.vstack([V, Vo])
    Fa = np.vstack([F, Fo + len(V)])
    atlas = gt_texture()
    atlas[:8, :8] = (255, 0, 0)
    cpa = np.concatenate([cp, np.full((len(Fo), 3, 2), 3.0, np.float32)])
    scene = gt_mesh(Va, Fa, cpa, atlas)
    left = cam([-0.9, 0.0, 3.0], (-0.9, 0.0, 0.0))  # frontal to the left half
    right = cam([0.9, -0.3, 3.0], (0.3, 0.0, 0.0))
    views = [view("left", scene, left), view("right", scene, right)]
    obs = visibility.observe_faces(Va, Fa, views, mrf())
    # ground truth: the centroid ray of the face towards "left" hits the occluder
    normals, cent, _ = visibility.face_geometry(Va, Fa)
    c = -left[:, :3].T @ left[:, 3]
    d = cent[: len(F)] - c
    s = (1.5 - c[2]) / d[:, 2]
    hit = c[None, :2] + s[:, None] * d[:, :2]
    behind = (np.abs(hit[:, 0] + 0.9) < 0.4 - 0.05) & (np.abs(hit[:, 1]) < 0.4 - 0.05)
    assert behind.sum() > 20
    assert not obs.visible[0, : len(F)][behind].any()
    tm = tx.texture_mrf(Va, Fa, views, P)
    lab = tm.face_view[: len(F)]
    seen_right = obs.visible[1, : len(F)]
    assert np.all(lab[behind & seen_right] == 1)
    assert np.all(lab[behind & ~seen_right] == -1)


def test_views_that_see_a_face_at_an_occlusion_edge_are_penalised():
    V, F, cp = grid_quad(16)
    Vo, Fo, _ = grid_quad(2, size=0.3, z=1.0)  # an occluder over the quad's centre
    Va = np.vstack([V, Vo])
    Fa = np.vstack([F, Fo + len(V)])
    cpa = np.concatenate([cp, np.full((len(Fo), 3, 2), 3.0, np.float32)])
    scene = gt_mesh(Va, Fa, cpa)
    near = cam([0.0, 0.0, 3.0])  # closer: the best data term, but the occluder's edges
    far = cam([0.0, -1.2, 4.2])
    views = [view("near", scene, near), view("far", scene, far)]
    obs = visibility.observe_faces(Va, Fa, views, mrf(edge_penalty=1.0))
    _, cent, _ = visibility.face_geometry(Va, Fa)

    def near_edges(pose):  # corners or centroid in the edge band, as texture_mrf tests
        band = visibility.depth_edges(RayCaster(Va, Fa).cast(K, pose, W, H)[0], 0.03, 2)
        out = np.zeros(len(F), bool)
        for X in (cent[: len(F)], V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]):
            u, v, _ = project_uvz(K, pose, X)
            out |= visibility.sample_mask(band, u, v, W, H)
        return out

    at_edge = near_edges(near) & ~near_edges(far)
    at_edge &= obs.visible[0, : len(F)] & obs.visible[1, : len(F)]
    assert at_edge.sum() >= 4
    flat = {**P, "smoothness": 0.0}
    plain = tx.texture_mrf(Va, Fa, views, {**flat, "edge_penalty": 1.0}).face_view[: len(F)]
    edged = tx.texture_mrf(Va, Fa, views, {**flat, "edge_penalty": 0.1}).face_view[: len(F)]
    assert np.mean(plain[at_edge] == 0) > 0.8  # the near view wins on the data term alone
    assert np.all(edged[at_edge] == 1)  # ... but not at its occlusion edge
    away = obs.visible[0, : len(F)] & ~near_edges(near)
    assert np.mean(edged[away] == 0) > 0.8


def test_faces_seen_by_no_view_get_empty_color(quad):
    V, F, gt = quad
    # a second quad facing away from every camera (normal -z), below the first
    V2, F2, cp2 = grid_quad(4, z=-0.5, normal_up=False)
    Va = np.vstack([V, V2])
    Fa = np.vstack([F, F2 + len(V)])
    views = [view("top", gt, cam([0.2, 0.1, 3.0]))]
    p = {**P, "empty_color": [255, 0, 255]}
    tm = tx.texture_mrf(Va, Fa, views, p)
    unseen = tm.face_view < 0
    assert np.array_equal(np.flatnonzero(unseen), np.arange(len(F), len(Fa)))
    assert tm.stats["texture.faces_unseen"] == len(F2)
    xy = tm.corner_px[unseen].reshape(-1, 2)
    assert np.all(visibility.bilinear(tm.atlas, xy[:, 0], xy[:, 1]) == [255, 0, 255])
    tv = tx.texture_vertex(Va, Fa, views, p)
    assert np.all(tv.vertex_colors[len(V) :] == [255, 0, 255])
    assert not np.any(np.all(tv.vertex_colors[: len(V)] == [255, 0, 255], axis=1))


def test_a_mesh_no_view_sees_is_all_empty_color(quad):
    V, F, gt = quad
    behind = [view("under", gt, cam([0.0, 0.1, -3.0]))]  # sees the quad's back only
    tm = tx.texture_mrf(V, F, behind, mrf(empty_color=[0, 255, 0]))
    assert np.all(tm.face_view == -1) and not tm.face_seen.any()
    assert tm.stats["texture.faces_unseen"] == len(F) and tm.stats["texture.patches"] == 0
    xy = tm.corner_px.reshape(-1, 2)
    assert np.all(visibility.bilinear(tm.atlas, xy[:, 0], xy[:, 1]) == [0, 255, 0])
    rgb, covered, hit = render_textured(tm, K, cam([0.0, 0.0, 3.0]), W, H)
    assert hit.any() and not covered.any()


def test_smoothness_reduces_seam_edges(quad):
    V, F, gt = quad
    # two symmetric oblique views of equal quality: without smoothness the labels follow noise
    views = [view("a", gt, cam([1.2, 0.0, 2.8])), view("b", gt, cam([-1.2, 0.0, 2.8]))]
    t0 = tx.texture_mrf(V, F, views, {**P, "smoothness": 0.0})
    t1 = tx.texture_mrf(V, F, views, {**P, "smoothness": 1.0})
    assert t1.stats["texture.seam_edges"] < t0.stats["texture.seam_edges"]
    assert t1.stats["texture.patches"] < t0.stats["texture.patches"]
    assert t1.stats["texture.energy"] <= t1.stats["texture.energy_start"]


def test_photo_consistency_rejects_a_moving_object(quad):
    V, F, gt = quad
    poses = [cam([0.0, 0.0, 3.0]), cam([0.9, 0.4, 3.0]), cam([-0.9, 0.4, 3.0]), cam([0, -1, 3])]
    views = [view(f"v{k}", gt, P_) for k, P_ in enumerate(poses)]
    # "a person" in a striped shirt in front of the quad, in the frontal view only: strong
    # gradients, so the data term alone prefers that view there
    yy, xx = np.mgrid[90:150, 130:190]
    stripes = ((xx // 3 + yy // 3) % 2).astype(bool)
    views[0].rgb[90:150, 130:190] = np.where(stripes[..., None], (255, 40, 230), (150, 0, 110))
    normals, cent, _ = visibility.face_geometry(V, F)
    u, v, _ = project_uvz(K, poses[0], cent)
    inside = (u > 135) & (u < 185) & (v > 95) & (v < 145)
    on = tx.texture_mrf(V, F, views, {**P, "smoothness": 0.0})
    off = tx.texture_mrf(V, F, views, {**P, "smoothness": 0.0, "outlier_rejection": False})
    assert np.all(off.face_view[inside] == 0)
    # where the quad's own colour differs from the shirt's, the frontal view is rejected
    obs = visibility.observe_faces(V, F, views, mrf())
    differs = np.linalg.norm(obs.colour[0].astype(float) - obs.colour[1], axis=1) > 80
    assert (inside & differs).sum() > 15
    assert not np.any(on.face_view[inside & differs] == 0)
    assert on.stats["texture.rejected_observations"] >= (inside & differs).sum()
    away = (u < 115) | (u > 205) | (v < 75) | (v > 165)  # faces not touching the shirt
    assert np.all(on.face_view[away] == off.face_view[away])


def test_seam_levelling_removes_an_exposure_step(quad):
    V, F, gt = quad
    a = view("a", gt, cam([-0.9, 0.0, 3.0], (-0.9, 0, 0)))
    b = view("b", gt, cam([0.9, 0.0, 3.0], (0.9, 0, 0)))
    b.rgb = np.clip(b.rgb.astype(int) + 30, 0, 255).astype(np.uint8)  # brighter exposure
    # one view per face (blending would level the step itself)
    p = mrf(smoothness=1.0, outlier_rejection=False, blend_views=1)
    off = tx.texture_mrf(V, F, [a, b], {**p, "seam_levelling": False})
    on = tx.texture_mrf(V, F, [a, b], {**p, "seam_levelling": True})
    assert off.stats["texture.seam_edges"] > 0
    # the exposure step between the two sides, as a frontal render shows it
    front = cam([0.0, 0.0, 3.0])
    ref = photo(gt, front).astype(float)
    _, prim, _ = RayCaster(V, F).cast(K, front, W, H)
    steps = []
    for tm in (off, on):
        rgb, cov, _ = render_textured(tm, K, front, W, H)
        err = (rgb.astype(float) - ref).mean(axis=2)
        side = np.where(cov, tm.face_view[np.where(cov, prim, 0).astype(int)], -1)
        steps.append(err[side == 1].mean() - err[side == 0].mean())
    assert steps[0] == pytest.approx(30.0, abs=3.0)
    assert abs(steps[1]) < 3.0, steps
    assert on.stats["texture.seam_offset_mean_abs"] > 5.0


def test_blend_atlas_gives_the_weighted_mean_inside_the_faces_only():
    # one face, its atlas triangle in a 40 x 40 atlas; two views of uniform colour
    V = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.0, 0.5, 0.0]])
    F = np.array([[0, 1, 2]])
    corner_px = np.array([[[5.0, 30.0], [30.0, 30.0], [17.5, 5.0]]], np.float32)
    atlas = np.full((40, 40, 3), 7, np.uint8)
    views = [
        tx.TextureView(name=n, rgb=np.full((H, W, 3), c, np.uint8), K=K, cam_from_world=pose)
        for n, c, pose in (("a", 100, cam([0.3, 0.0, 3.0])), ("b", 200, cam([-0.3, 0.1, 3.0])))
    ]
    weights = np.array([[1.0], [3.0]])
    out, n = atlas_mod.blend_atlas(atlas, corner_px, V, F, np.array([0]), weights, views)
    ids = atlas_mod.rasterize_faces(corner_px, np.array([0]), (40, 40))
    inside = ids == 0
    assert n == inside.sum() > 200  # the triangle's area is 312 texels
    assert np.all(out[inside] == 175)  # (1 * 100 + 3 * 200) / 4
    assert np.all(out[~inside] == 7)
    gains = np.array([[2.0, 2.0, 2.0], [1.0, 1.0, 1.0]])
    out, _ = atlas_mod.blend_atlas(atlas, corner_px, V, F, np.array([0]), weights, views, gains)
    assert np.all(out[inside] == 200)  # (1 * 200 + 3 * 200) / 4


def test_blending_the_views_averages_their_noise(quad):
    V, F, gt = quad
    rng = np.random.default_rng(3)
    poses = [cam([0.8, -0.5, 3.0]), cam([-1.2, 0.4, 2.8]), cam([0.2, 1.5, 2.7]), cam([0, 0, 3])]
    views = []
    for k, pose in enumerate(poses):
        v = view(f"v{k}", gt, pose)
        v.rgb = np.clip(v.rgb + rng.normal(0, 12, v.rgb.shape), 0, 255).astype(np.uint8)
        views.append(v)
    held = cam([0.3, 0.2, 3.2])
    real = photo(gt, held)
    psnr = {}
    for k in (1, 0):
        tm = tx.texture_mrf(V, F, views, mrf(blend_views=k, outlier_rejection=False))
        rgb, covered, _ = render_textured(tm, K, held, W, H)
        psnr[k] = compare(rgb, real, covered)["psnr_db"]
        if k == 0:
            assert tm.stats["texture.blend_views_mean"] > 3.5
    # four views' independent noise averaged: about 10 log10(4) = 6 dB less noise power
    assert psnr[0] > psnr[1] + 3.0, psnr


def test_exposure_gains_level_a_darker_view(quad):
    V, F, gt = quad
    poses = [cam([0.8, -0.5, 3.0]), cam([-1.2, 0.4, 2.8]), cam([0.2, 1.5, 2.7])]
    views = [view(f"v{k}", gt, pose) for k, pose in enumerate(poses)]
    views[1].rgb = np.clip(views[1].rgb * 0.8, 0, 255).astype(np.uint8)  # a shorter exposure
    obs = visibility.observe_faces(V, F, views, mrf())
    g = atlas_mod.exposure_gains(obs.colour, obs.quality * obs.visible)
    ratio = g[1] / g[0]
    assert np.allclose(ratio, 1.25, rtol=0.03), g
    assert np.allclose(g[0], g[2], rtol=0.02)
    assert np.allclose(np.exp(np.log(g).mean(axis=0)), 1.0)  # the photos' level is kept


def test_fill_unseen_colours_grows_from_the_seen_neighbours():
    # a chain of faces 0-1-2-3-4 and a lone pair 5-6 no view sees
    pairs = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [5, 6]])
    seen = np.array([True, False, False, False, True, False, False])
    colour = np.zeros((7, 3))
    colour[4] = 90.0
    col, filled = atlas_mod.fill_unseen_colours(colour, seen, pairs)
    assert filled.tolist() == [False, True, True, True, False, False, False]
    assert col[1].tolist() == [0, 0, 0] and col[3].tolist() == [90, 90, 90]
    assert col[2].tolist() == [45, 45, 45]  # reached from both sides in the second ring


def test_faces_next_to_seen_ones_are_filled_and_stay_unseen(quad):
    V, F, gt = quad
    # a view close to the left part of the quad: the faces out of its image are not seen
    v = view("left", gt, cam([-0.6, 0.0, 1.2], (-0.6, 0.0, 0.0)))
    on = tx.texture_mrf(V, F, [v], mrf(empty_color=[255, 0, 255]))
    off = tx.texture_mrf(V, F, [v], mrf(empty_color=[255, 0, 255], fill_unseen=False))
    unseen = ~on.face_seen
    assert unseen.sum() > 20 and np.array_equal(on.face_seen, off.face_seen)
    assert on.stats["texture.faces_filled"] == unseen.sum()
    xy = on.corner_px[unseen].mean(axis=1)
    filled = visibility.bilinear(on.atlas, xy[:, 0], xy[:, 1])
    assert not np.any(np.all(np.rint(filled) == [255, 0, 255], axis=1))
    xy = off.corner_px[unseen].mean(axis=1)
    assert np.all(visibility.bilinear(off.atlas, xy[:, 0], xy[:, 1]) == [255, 0, 255])


def test_atlas_fits_the_max_size_by_scaling(quad):
    V, F, gt = quad
    views = [view("v", gt, cam([0.0, 0.0, 3.0]))]
    big = tx.texture_mrf(V, F, views, P)
    small = tx.texture_mrf(V, F, views, {**P, "atlas_max_size": 96})
    assert max(small.atlas.shape[:2]) <= 96 < max(big.atlas.shape[:2])
    assert small.stats["texture.atlas_scale"] < 1.0
    held = cam([0.1, 0.1, 3.1])
    rgb, cov, _ = render_textured(small, K, held, W, H)
    assert compare(rgb, photo(gt, held), cov)["psnr_db"] > 18.0  # blurred but in place


# ------------------------------------------------------------------------------------------
# Vertex colours
# ------------------------------------------------------------------------------------------


def test_vertex_colours_are_the_views_colours(quad):
    V, F, gt = quad
    views = [view("a", gt, cam([0.3, 0.0, 3.0])), view("b", gt, cam([-0.3, 0.2, 3.0]))]
    tv = tx.texture_vertex(V, F, views, vtx())
    tm = TexturedMesh(
        vertices=V, faces=F.astype(np.int32), mode="vertex", vertex_colors=tv.vertex_colors
    )
    # every vertex's colour is its texture colour (up to the photos' resampling)
    truth = visibility.bilinear(gt.atlas, *grid_quad(16)[2].reshape(-1, 2).T).reshape(-1, 3, 3)
    per_vertex = np.zeros((len(V), 3))
    per_vertex[F.reshape(-1)] = truth.reshape(-1, 3)
    assert np.median(np.abs(tv.vertex_colors - per_vertex)) < 12
    held = cam([0.0, 0.1, 3.1])
    rgb, cov, _ = render_textured(tm, K, held, W, H)
    m_vertex = compare(rgb, photo(gt, held), cov)["psnr_db"]
    tmrf = tx.texture_mrf(V, F, views, P)
    rgb, cov, _ = render_textured(tmrf, K, held, W, H)
    m_mrf = compare(rgb, photo(gt, held), cov)["psnr_db"]
    assert m_mrf > m_vertex + 3.0  # the vertex colours cannot hold the texture's detail


# ------------------------------------------------------------------------------------------
# Bad input
# ------------------------------------------------------------------------------------------


def test_empty_mesh_is_a_clear_error():
    with pytest.raises(InputError, match="mesh is empty"):
        tx.texture_mrf(np.zeros((0, 3)), np.zeros((0, 3), np.int32), [], mrf())
    with pytest.raises(InputError, match="mesh is empty"):
        tx.texture_vertex(np.zeros((3, 3)), np.zeros((0, 3), np.int32), [], vtx())


def test_no_usable_view_is_a_clear_error(quad):
    V, F, _ = quad
    with pytest.raises(InputError, match="no usable view"):
        tx.texture_mrf(V, F, [], mrf())


def test_missing_image_is_skipped_with_a_warning_naming_it(quad, caplog):
    V, F, gt = quad
    pose = cam([0.0, 0.0, 3.0])
    model = SparseModel(
        names=["good", "gone"],
        width=[W, W],
        height=[H, H],
        registered=np.ones(2, bool),
        K=np.stack([K, K]),
        dist=np.zeros((2, 4)),
        cam_from_world=np.stack([pose, pose]),
    )
    images = [
        ImageArtifact(name="good", source="x", ok=True, rgb=photo(gt, pose)),
        ImageArtifact(name="gone", source="/data/gone.jpg", ok=False, problem="file not found"),
    ]
    with caplog.at_level(logging.WARNING):
        views, notes = tx.views_from_images(images, model)
    assert [v.name for v in views] == ["good"]
    assert "gone" in caplog.text and "file not found" in caplog.text and "gone" in notes[0]


def test_bad_params_are_refused(quad):
    V, F, gt = quad
    views = [view("v", gt, cam([0.0, 0.0, 3.0]))]
    with pytest.raises(InputError, match="empty_color"):
        tx.texture_mrf(V, F, views, mrf(empty_color=[300, 0]))
    with pytest.raises(InputError, match="smoothness"):
        tx.texture_mrf(V, F, views, mrf(smoothness=-1.0))
    with pytest.raises(KeyError, match="smoothnes"):  # the schema knows its values
        mrf(smoothnes=1.0)


# ------------------------------------------------------------------------------------------
# Exports open in standard readers
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def textured_cube():
    """A unit cube (12 faces) seen from 3 corners, textured."""
    V = np.array(list(product([-0.5, 0.5], repeat=3)), np.float64)
    F = np.array(
        [
            [0, 2, 3], [0, 3, 1], [4, 5, 7], [4, 7, 6], [0, 1, 5], [0, 5, 4],
            [2, 6, 7], [2, 7, 3], [0, 4, 6], [0, 6, 2], [1, 3, 7], [1, 7, 5],
        ]
    )  # fmt: skip
    atlas = gt_texture(2)
    rng = np.random.default_rng(0)
    cp = rng.uniform(20, TEX - 20, (len(F), 1, 2)) + np.array([[0, 0], [40, 0], [0, 40]])
    gt = gt_mesh(V, F, cp.astype(np.float32), atlas)
    views = [
        view(f"c{k}", gt, cam(e))
        for k, e in enumerate([[2.0, 1.5, 1.8], [-1.8, -2.0, 1.5], [1.5, -1.7, -2.0]])
    ]
    return tx.texture_mrf(V, F, views, mrf())


def test_obj_mtl_png_written_and_loaded_by_pymeshlab(textured_cube, tmp_path):
    import pymeshlab

    tm = textured_cube
    files = exports.write_obj(tm, tmp_path)
    assert [f.name for f in files] == ["mesh.obj", "mesh.mtl", "mesh.png"]
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(tmp_path / "mesh.obj"))
    m = ms.current_mesh()
    assert m.face_number() == len(tm.faces)
    assert m.has_wedge_tex_coord() and m.texture_number() == 1
    # wedge texture coordinates: the atlas positions in the OBJ convention (v up)
    wt = m.wedge_tex_coord_matrix().reshape(-1, 3, 2)
    h, w = tm.atlas.shape[:2]
    expect = np.stack([(tm.corner_px[..., 0] + 0.5) / w, 1 - (tm.corner_px[..., 1] + 0.5) / h], -1)
    assert np.allclose(wt, expect, atol=1e-5)


def test_glb_loads_with_trimesh_with_its_texture(textured_cube, tmp_path):
    import trimesh

    tm = textured_cube
    path = exports.write_glb(tm, tmp_path / "mesh.glb")
    scene = trimesh.load(str(path))
    geoms = list(scene.geometry.values()) if hasattr(scene, "geometry") else [scene]
    assert len(geoms) == 1
    g = geoms[0]
    assert len(g.faces) == len(tm.faces)
    assert isinstance(g.visual, trimesh.visual.TextureVisuals)
    img = np.asarray(g.visual.material.baseColorTexture.convert("RGB"))
    assert img.shape == tm.atlas.shape and np.array_equal(img, tm.atlas)
    # the loaded uv (OBJ convention) point at the same atlas pixels as corner_px
    uv = np.asarray(g.visual.uv)
    h, w = img.shape[:2]
    xy = np.stack([uv[:, 0] * w - 0.5, (1 - uv[:, 1]) * h - 0.5], 1)[np.asarray(g.faces)]
    assert np.allclose(xy, tm.corner_px, atol=1e-3)


def test_vertex_ply_loads_with_open3d(quad, tmp_path):
    from tasks.core.o3d import import_open3d

    V, F, gt = quad
    tv = tx.texture_vertex(V, F, [view("v", gt, cam([0.0, 0.0, 3.0]))], vtx())
    path = exports.write_vertex_ply(tv, tmp_path / "mesh.ply")
    o3d = import_open3d()
    m = o3d.io.read_triangle_mesh(str(path))
    assert len(m.triangles) == len(F) and m.has_vertex_colors()
    col = np.rint(np.asarray(m.vertex_colors) * 255).astype(np.uint8)
    assert np.array_equal(col, tv.vertex_colors)


def test_each_option_reads_exactly_its_schema():
    """texture=mrf's task reads every value, texture=vertex's its seven (none is inert)."""
    for schema, fn in (
        (tx.MrfTextureConfig, tx.mrf_task),
        (tx.VertexTextureConfig, tx.vertex_task),
    ):
        values = {f.name for f in dataclasses.fields(schema)} - {"impl"}
        assert set(taskdef(fn).reads) == values and schema.__inert__ == ()
        assert taskdef(fn).name == "texture.mesh"
    assert taskdef(tx.metrics_task).reads == ()


# ------------------------------------------------------------------------------------------
# Planners
# ------------------------------------------------------------------------------------------


@task("test.node", version="1")
def _node(params):
    return None


def test_plans_texture_the_mesh_from_the_used_views_images():
    for plan, cfg, keys in (
        (tx.plan_mrf, mrf(), tx.MRF_KEYS),
        (tx.plan_vertex, vtx(), tx.VERTEX_KEYS),
    ):
        sel = ViewSelection(names=["a", "b", "c"], used=np.array([True, False, True]))

        class G(GraphBuilder):
            def value(self, node, sel=sel):
                return sel

        g = G(config={"texture": {"impl": "x:y", **cfg}})
        g._current_stage = "texture"

        def n(name, g=g):
            return g.task(_node, params={"id": name}, view=name)

        g._outputs = {
            "mesh": MeshOutput(mesh=n("mesh")),
            "sfm": SfmOutput(features={}, matches=n("m"), model=n("model"), metrics=n("s")),
            "views": ViewsOutput(selection=n("selection")),
            "ingest": IngestOutput(images={v: n(f"image {v}") for v in "abc"}, meta=n("meta")),
        }
        out = plan(cfg, g)
        assert isinstance(out, TextureOutput) and out.textured.name == "texture.mesh"
        images = g.stage("ingest").images
        assert out.textured.inputs["images"] == [images["a"], images["c"]]  # b is not used
        assert out.textured.inputs["mesh"] is g.stage("mesh").mesh
        assert set(out.textured.params) == set(keys)
        assert out.metrics.inputs == {"textured": out.textured}
