"""Tests of tasks.dense.planesweep: the sweep on synthetic scenes, the filter, the wiring.

Fast tests build two- to four-view scenes of textured rectangles with a tiny numpy ray caster
(:func:`render_rects`) at 320x240; the end-to-end runs on the built-in scene (caching per
depth map, resume after a kill) are marked ``slow``.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.taskdef import defaults
from tasks.core.artifacts import DepthMap, InputError
from tasks.core.geometry import backproject_map, intrinsics, look_at
from tasks.core.image import colourise
from tasks.dense import planesweep as dp
from tests.tasks.planning import stand_in

W, H = 320, 240
K = intrinsics(262.5, 262.5, 159.5, 119.5)


# ------------------------------------------------------------------------------------------
# A tiny ray caster of textured rectangles (also used by benchmarks/densify_planesweep.py)
# ------------------------------------------------------------------------------------------


def noise_texture(seed: int = 0, size: int = 512) -> np.ndarray:
    """(size, size) float32 in [0, 1]: multi-octave value noise (unique fine detail)."""
    rng = np.random.default_rng(seed)
    tex = np.zeros((size, size), np.float32)
    for k, cells in enumerate((4, 16, 64, 256)):
        grid = rng.random((cells, cells), dtype=np.float32)
        tex += cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC) / (1 + 0.3 * k)
    tex -= tex.min()
    return tex / tex.max()


def _cast(K, pose, w, h, rects, ss):
    Ks = np.array(K, np.float64)
    Ks[:2, :2] *= ss
    Ks[:2, 2] = ss * (Ks[:2, 2] + 0.5) - 0.5
    u, v = np.meshgrid(np.arange(w * ss, dtype=np.float64), np.arange(h * ss, dtype=np.float64))
    rays_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(Ks).T  # z = 1
    R, t = pose[:, :3], pose[:, 3]
    centre = -R.T @ t
    d = rays_cam @ R  # world directions; the ray parameter is the z-depth
    best = np.full(u.shape, np.inf)
    val = np.zeros(u.shape, np.float32)
    for origin, a1, a2, L1, L2, tex in rects:
        origin, a1, a2 = (np.asarray(x, np.float64) for x in (origin, a1, a2))
        n = np.cross(a1, a2)
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = ((origin - centre) @ n) / (d @ n)
        X = centre + lam[..., None] * d
        s1, s2 = (X - origin) @ a1, (X - origin) @ a2
        hit = (lam > 0) & (s1 >= 0) & (s1 <= L1) & (s2 >= 0) & (s2 <= L2) & (lam < best)
        th, tw = tex.shape
        mx = (s1 / L1 * tw - 0.5).astype(np.float32)
        my = (s2 / L2 * th - 0.5).astype(np.float32)
        sample = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        best = np.where(hit, lam, best)
        val = np.where(hit, sample, val)
    return val, np.where(np.isfinite(best), best, np.nan).astype(np.float32)


def render_rects(K, pose, w, h, rects, ss: int = 2):
    """Grey (H, W, 3) uint8 image (``ss`` x supersampled) and (H, W) z-depth of rectangles.

    ``rects``: ``[(origin (3,), a1 (3,), a2 (3,), L1, L2, texture (h, w) float), ...]``: the
    rectangle ``origin + s1 a1 + s2 a2``, ``s1`` in [0, L1], ``s2`` in [0, L2], textured by
    stretching ``texture`` over it.  Depth is cast at the pixel centres.
    """
    img, _ = _cast(K, pose, w, h, rects, ss)
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    _, depth = _cast(K, pose, w, h, rects, 1)
    grey = np.clip(img * 255, 0, 255).astype(np.uint8)
    return np.repeat(grey[..., None], 3, -1), depth


def plane_rect(centre, normal_tilt_deg: float, size: float, seed: int):
    """A square of side ``size`` centred at ``centre``, tilted about the x axis."""
    a = np.radians(normal_tilt_deg)
    a1 = np.array([1.0, 0.0, 0.0])
    a2 = np.array([0.0, np.cos(a), np.sin(a)])
    origin = np.asarray(centre, np.float64) - 0.5 * size * (a1 + a2)
    return (origin, a1, a2, size, size, noise_texture(seed))


def cameras(offsets, z: float = -1.0):
    """Poses of cameras at (x, y, z) looking at the origin (image up = world -y)."""
    return [look_at([x, y, z], [0.0, 0.0, 0.0], up=(0.0, -1.0, 0.0)) for x, y in offsets]


def _sweep(rects, offsets, near=0.6, far=2.0, params=None):
    poses = cameras(offsets)
    views = [render_rects(K, P, W, H, rects) for P in poses]
    srcs = [(im, K, P) for (im, _), P in zip(views[1:], poses[1:])]
    depth, conf, normals = dp.compute_depth_map(
        views[0][0], K, poses[0], srcs, near, far, _p(**(params or {}))
    )
    return depth, conf, normals, views[0][1], poses


FAST = {"num_depths": 48}


def _p(**overrides) -> dict:
    """The stage's defaults with ``overrides``: what a run passes to the functions."""
    return defaults(dp.PlanesweepDensifyConfig, **overrides)


# ------------------------------------------------------------------------------------------
# Geometry
# ------------------------------------------------------------------------------------------


def test_plane_homography_and_per_pixel_warp_agree():
    poses = cameras([(0.0, 0.0), (0.3, 0.1)])
    rng = np.random.default_rng(1)
    src = cv2.GaussianBlur(rng.random((H, W), dtype=np.float32), (0, 0), 2.0)
    pair = dp._Pair(K, poses[0], K, poses[1], src)
    a, va = pair.warp_plane(1.3, (W, H))
    b, vb = pair.warp_field(np.full((H, W), 1.3, np.float32))
    both = va & vb
    assert both.mean() > 0.5
    assert np.abs(a - b)[both].max() < 2e-3
    # the homography maps a ref pixel to where its 3D point on z = 1.3 projects
    from tasks.core.geometry import backproject, project

    X = backproject(K, poses[0], np.array([[100.0, 80.0]]), np.array([1.3]))
    uv, _ = project(K, poses[1], X)
    h = pair.homography(1.3) @ np.array([100.0, 80.0, 1.0])
    assert np.allclose(h[:2] / h[2], uv[0], atol=1e-6)


def test_inverse_depth_hypotheses_and_bad_ranges():
    rho = dp.inverse_depth_hypotheses(0.5, 2.0, 5)
    assert np.allclose(rho, [2.0, 1.625, 1.25, 0.875, 0.5])
    for near, far in ((1.0, 1.0), (2.0, 1.0), (0.0, 1.0), (np.nan, 1.0)):
        with pytest.raises(InputError, match="depth range"):
            dp.inverse_depth_hypotheses(near, far, 8)


def test_best_k_is_the_mean_of_the_lowest():
    rng = np.random.default_rng(0)
    costs = rng.random((5, 7, 9)).astype(np.float32)
    for k in (1, 2, 3, 5):
        agg = dp._BestK(k)
        for c in costs:
            agg.add(c)
        ref = np.sort(costs, axis=0)[:k].mean(axis=0)
        assert np.allclose(agg.mean(), ref, atol=1e-6)


def test_normals_of_an_inverse_depth_plane():
    # plane n . X = d in the camera frame -> 1 / z is affine in (u, v); recover n
    n = np.array([0.2, -0.5, -1.0])
    n /= np.linalg.norm(n)
    d = -1.2
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    z = d / (rays @ n)
    rho = 1.0 / z
    gu = np.gradient(rho, axis=1)
    gv = np.gradient(rho, axis=0)
    normals = dp.normals_from_inverse_depth(K, rho, gu, gv)
    assert np.allclose(normals[H // 2, W // 2], n, atol=1e-3)


# ------------------------------------------------------------------------------------------
# Depth maps of synthetic scenes
# ------------------------------------------------------------------------------------------


def test_fronto_parallel_plane_is_recovered():
    rects = [plane_rect([0.0, 0.0, 0.0], 0.0, 1.4, seed=0)]
    depth, conf, normals, gt, _ = _sweep(rects, [(0, 0), (-0.2, 0), (0.2, 0)], params=FAST)
    ok = np.isfinite(depth) & np.isfinite(gt)
    assert ok.mean() > 0.85  # the image borders that the sources do not see
    err = np.abs(depth - gt)[ok]
    assert np.median(err) < 0.5e-3  # 0.5 mm at 1 m (a pixel disparity is about 19 mm)
    assert np.mean(err < 5e-3) > 0.97
    assert np.median(conf[ok]) > 0.5
    assert np.median(normals[ok][:, 2]) < -0.99  # facing the camera


def test_slanted_plane_depth_and_normals():
    rects = [plane_rect([0.0, 0.0, 0.0], 45.0, 1.6, seed=1)]
    offsets = [(0, 0), (-0.25, 0), (0.25, 0), (0, 0.2)]
    depth, _, normals, gt, _ = _sweep(rects, offsets, params=FAST)
    ok = np.isfinite(depth) & np.isfinite(gt)
    assert ok.mean() > 0.6
    err = np.abs(depth - gt)[ok]
    assert np.median(err) < 1.5e-3
    true_n = np.array([0.0, np.sin(np.radians(45.0)), -np.cos(np.radians(45.0))])
    cosang = normals[ok] @ true_n
    assert np.median(cosang) > np.cos(np.radians(8.0))


def test_refinement_improves_a_slanted_plane():
    rects = [plane_rect([0.0, 0.0, 0.0], 55.0, 1.8, seed=2)]
    offsets = [(0, 0), (-0.25, 0), (0.25, 0)]
    errs = {}
    for iters in (0, 4):
        depth, _, _, gt, _ = _sweep(rects, offsets, params={**FAST, "refine_iterations": iters})
        ok = np.isfinite(depth) & np.isfinite(gt)
        errs[iters] = np.median(np.abs(depth - gt)[ok])
    assert errs[4] < 0.8 * errs[0], errs


def test_occluder_in_front_of_a_background():
    background = plane_rect([0.0, 0.0, 0.3], 0.0, 2.0, seed=3)
    occluder = plane_rect([0.0, 0.0, -0.2], 0.0, 0.25, seed=4)  # 0.8 m from the reference
    offsets = [(0, 0), (-0.2, 0), (0.2, 0), (0, -0.2), (0, 0.2)]
    depth, _, _, gt, _ = _sweep([occluder, background], offsets, params=FAST)
    ok = np.isfinite(depth) & np.isfinite(gt)
    rel = np.abs(depth - gt)[ok] / gt[ok]
    assert np.mean(rel < 0.01) > 0.9
    near = ok & (gt < 1.0)
    far = ok & (gt > 1.1)
    assert near.sum() > 1000 and far.sum() > 10000
    assert np.median(np.abs(depth - gt)[near]) < 1e-3
    assert np.median(np.abs(depth - gt)[far]) < 2e-3


def test_textureless_pixels_and_roi_are_unknown():
    flat = (np.array([-1.0, -1.0, 0.0]), [1, 0, 0], [0, 1, 0], 2.0, 2.0, np.full((8, 8), 0.5))
    depth, conf, _, _, _ = _sweep([flat], [(0, 0), (0.2, 0)], params=FAST)
    assert np.isnan(depth).mean() > 0.99 and np.all(conf[np.isnan(depth)] == 0)
    rects = [plane_rect([0.0, 0.0, 0.0], 0.0, 1.4, seed=0)]
    poses = cameras([(0, 0), (0.2, 0)])
    views = [render_rects(K, P, W, H, rects) for P in poses]
    roi = (np.hstack([np.eye(3), np.zeros((3, 1))]), np.array([-0.1, -1, -1]), np.array([1, 1, 1]))
    depth, _, _ = dp.compute_depth_map(
        views[0][0], K, poses[0], [(views[1][0], K, poses[1])], 0.6, 2.0, _p(**FAST), roi=roi
    )
    X = backproject_map(depth, K, poses[0])
    ok = np.isfinite(depth)
    assert ok.mean() > 0.3
    assert X[ok][:, 0].min() >= -0.1 - 1e-6


# ------------------------------------------------------------------------------------------
# Geometric consistency filter
# ------------------------------------------------------------------------------------------


def _depth_map(name, depth, pose):
    return DepthMap(
        name=name,
        depth_z_m=depth.astype(np.float32),
        confidence=np.isfinite(depth).astype(np.float32),
        K=K,
        cam_from_world=pose,
        units="m",
    )


def test_consistency_filter_keeps_agreeing_depths_only():
    rects = [plane_rect([0.0, 0.0, 0.0], 20.0, 1.6, seed=5)]
    poses = cameras([(0, 0), (-0.2, 0), (0.2, 0)])
    gts = [render_rects(K, P, W, H, rects, ss=1)[1] for P in poses]
    ref = gts[0].copy()
    ref[50:90, 100:160] *= 1.05  # wrong by 5 %
    maps = [_depth_map(f"v{k}", d, P) for k, (d, P) in enumerate(zip([ref, *gts[1:]], poses))]
    p = _p(min_consistent=2, average_consistent=False)
    out = dp.consistency_filter(maps[0], maps[1:], p)
    assert np.isnan(out.depth_z_m[55:85, 105:155]).all()
    inner = out.depth_z_m[120:200, 100:220]
    assert np.isfinite(inner).mean() > 0.95
    assert np.allclose(inner[np.isfinite(inner)], gts[0][120:200, 100:220][np.isfinite(inner)])
    # one view only: needs min_consistent=1
    assert np.isnan(dp.consistency_filter(maps[0], maps[1:2], p).depth_z_m).all()
    one = dp.consistency_filter(maps[0], maps[1:2], _p(min_consistent=1))
    assert np.isfinite(one.depth_z_m).mean() > 0.3
    assert out.method.endswith("+filter") and out.units == "m"


def test_colourise_marks_unknown_black():
    img = colourise(np.array([[np.nan, 1.0], [2.0, 3.0]]))
    assert img.shape == (2, 2, 3) and img.dtype == np.uint8
    assert (img[0, 0] == 0).all() and img[1, 1].any()


# ------------------------------------------------------------------------------------------
# Planning: which tasks, their data and the values in their keys (stand-in upstream stages)
# ------------------------------------------------------------------------------------------


_fake_image = stand_in("test.image")


_fake_model = stand_in("test.model")


_fake_select = stand_in("test.select")


VIEWS = ["v0", "v1", "v2", "v3"]
ROI = np.hstack([2.0 * np.eye(3), np.ones((3, 1))])


def selection():
    """v0 and v1 see each other, v2 has no source view (skipped), v3 is not used."""
    from tasks.core.artifacts import ViewSelection

    return ViewSelection(
        names=VIEWS,
        used=np.array([True, True, True, False]),
        sources=np.array([[1, 2], [0, -1], [-1, -1], [0, 1]], np.int32),
        scores=np.ones((4, 2)),
        depth_min_m=np.array([0.5, 0.6, 0.5, 0.5]),
        depth_max_m=np.array([2.0, 2.5, 2.0, 2.0]),
        roi_from_model=ROI,
        roi_min=[-1.0, -1.0, -1.0],
        roi_max=[1.0, 1.0, 1.0],
    )


def plan_fake_ingest(cfg: dict, g):
    from tasks.core.outputs import IngestOutput

    images = g.map(_fake_image, {v: {"params": {"v": v}} for v in VIEWS})
    return IngestOutput(images=images, meta=g.task(_fake_model, label="test.meta"))


def plan_fake_sfm(cfg: dict, g):
    from tasks.core.outputs import SfmOutput

    ing = g.stage("ingest")
    model = g.task(_fake_model, inputs={"images": list(ing.images.values())})
    return SfmOutput(features={}, matches=model, model=model, metrics=model)


def plan_fake_views(cfg: dict, g):
    from tasks.core.outputs import ViewsOutput

    node = g.task(_fake_select, inputs={"model": g.stage("sfm").model})
    if not g.store.exists(node.key):
        g.store.write(node.key, selection())
    return ViewsOutput(selection=node)


def _plan(store_root, **values):
    from pipeline.graph import GraphBuilder
    from pipeline.store import Store

    here = "tests.tasks.test_densify_planesweep"
    g = GraphBuilder(
        config={
            "ingest": {"impl": f"{here}:plan_fake_ingest"},
            "sfm": {"impl": f"{here}:plan_fake_sfm"},
            "views": {"impl": f"{here}:plan_fake_views"},
            "densify": {"impl": "tasks.dense.planesweep:plan_planesweep", **_p(**values)},
        },
        store=Store(store_root),
    )
    return g.stage("densify")


def _keys(nodes: dict) -> list:
    return [n.key for n in nodes.values()]


def test_planner_declares_one_depth_and_one_filter_task_per_view(tmp_path):
    out = _plan(tmp_path, export_views=1)
    assert list(out.raw_depth_maps) == list(out.depth_maps) == ["v0", "v1"]  # v2: no source
    d0 = out.raw_depth_maps["v0"]
    assert d0.label == "densify.depth[v0]" and d0.view == "v0"
    assert d0.params["sources"] == ["v1", "v2"]
    assert (d0.params["depth_min"], d0.params["depth_max"]) == (0.5, 2.0)
    assert np.allclose(d0.params["roi_from_model"], ROI) and d0.params["roi_max"] == [1.0] * 3
    filter_keys = {"min_consistent", "max_reproj_px", "max_rel_depth", "min_confidence"}
    assert not (filter_keys | {"average_consistent", "export_views"}) & set(d0.params)
    assert {"num_depths", "window", "min_ncc"} <= set(d0.params)
    f0, f1 = out.depth_maps["v0"], out.depth_maps["v1"]
    assert set(f0.params) == filter_keys | {"average_consistent"}
    assert f0.inputs["neighbours"] == [out.raw_depth_maps["v1"]]  # v2 has no depth map
    assert f1.inputs["neighbours"] == [d0]
    assert f0.exports is dp.export_depth_images and f1.exports is None  # export_views=1


def test_planner_values_change_the_keys_of_the_tasks_that_read_them(tmp_path):
    out = _plan(tmp_path)
    inert = _plan(tmp_path, export_views=0)  # pictures only: no result changes
    assert _keys(inert.raw_depth_maps) == _keys(out.raw_depth_maps)
    assert _keys(inert.depth_maps) == _keys(out.depth_maps)
    filt = _plan(tmp_path, min_consistent=2)
    assert _keys(filt.raw_depth_maps) == _keys(out.raw_depth_maps)
    assert all(a != b for a, b in zip(_keys(filt.depth_maps), _keys(out.depth_maps)))
    sweep = _plan(tmp_path, num_depths=32)
    assert all(a != b for a, b in zip(_keys(sweep.raw_depth_maps), _keys(out.raw_depth_maps)))


# ------------------------------------------------------------------------------------------
# End to end: per-view caching and resume (built-in scene, small)
# ------------------------------------------------------------------------------------------

UPSTREAM = [
    "+experiment=indoor_dense",
    "dataset.n_views=12",
    "dataset.width=320",
    "dataset.height=240",
    "dataset.fx=262.5",
    "dataset.fy=262.5",
    "sfm=known_poses",
]
SMALL = [
    *UPSTREAM,
    "views=default",
    "densify=planesweep",
    "fuse=depth",
    "views.num_sources=2",
    "densify.num_depths=32",
    "densify.refine_iterations=2",
]


def _depth_statuses(run_dir):
    from tests.conftest import manifest, statuses

    st = statuses(manifest(run_dir))
    return {k: v for k, v in st.items() if k.startswith("densify.depth[")}


@pytest.mark.slow
def test_excluding_a_view_recomputes_only_the_changed_depth_maps(tmp_path):
    from tests.conftest import cli, manifest, metrics, statuses

    cache = tmp_path / "cache"
    common = [*SMALL, f"cache.root={cache}"]
    cli(*common, f"hydra.run.dir={tmp_path / 'all'}")
    first = _depth_statuses(tmp_path / "all")
    assert len(first) == 12 and set(first.values()) == {"computed"}
    assert (tmp_path / "all" / "dense.ply").is_file()
    assert (tmp_path / "all" / "depth").is_dir()
    m = metrics(tmp_path / "all")
    assert m["dense.points"] > 1000
    cli(*common, f"hydra.run.dir={tmp_path / 'again'}")
    assert set(statuses(manifest(tmp_path / "again")).values()) == {"cached"}
    # the sources each view had with all six views
    from pipeline.store import Store

    man = manifest(tmp_path / "all")
    keys = {t["name"]: t["key"] for t in man["tasks"]}
    sel = Store(str(cache)).read(keys["views.select"])
    src = {sel.names[i]: {sel.names[j] for j in sel.sources[i] if j >= 0} for i in range(12)}
    drop = "view_003"
    subset = "[" + ",".join(n for n in sel.names if n != drop) + "]"
    cli(*common, f"views.subset={subset}", f"hydra.run.dir={tmp_path / 'subset'}")
    after = _depth_statuses(tmp_path / "subset")
    assert drop not in {k[len("densify.depth[") : -1] for k in after}
    for label, status in after.items():
        name = label[len("densify.depth[") : -1]
        expected = "computed" if drop in src[name] else "cached"
        assert status == expected, (name, status, src[name])
    assert "computed" in after.values() and "cached" in after.values()


@pytest.mark.slow
def test_rerun_after_a_kill_computes_only_the_missing_depth_maps(tmp_path):
    from tests.conftest import cli, kill_after

    cache = tmp_path / "cache"
    common = [*SMALL, f"cache.root={cache}", "cluster.workers=1"]
    # first fill the cache up to the depth maps' inputs (SfM), so the kill lands in densify
    cli(*UPSTREAM, "~views", "~densify", "~fuse", f"cache.root={cache}",
        f"hydra.run.dir={tmp_path / 'warm'}")  # fmt: skip
    done = kill_after(
        *common, f"hydra.run.dir={tmp_path / 'killed'}", marker="done densify.depth[", count=2
    )
    assert done == 2
    cli(*common, f"hydra.run.dir={tmp_path / 'resumed'}")
    st = _depth_statuses(tmp_path / "resumed")
    n_cached = sum(v == "cached" for v in st.values())
    assert len(st) == 12 and n_cached == 2, st
