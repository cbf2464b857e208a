"""Tests of ``densify=pmvs`` (tasks/dense/pmvs.py).

Fast tests use tiny synthetic inputs with known answers: three pinhole cameras looking at a
textured plane rendered with numpy (ray-plane intersection, bilinear texture look-up), so the
true depth and normal of every pixel are known.  End-to-end runs on the built-in scene are
marked ``slow``.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.taskdef import defaults
from tasks.core.artifacts import InputError, PointCloud
from tasks.core.geometry import camera_center, intrinsics, look_at
from tasks.dense import pmvs as pm
from tasks.sparse.ingest import IngestConfig
from tests.tasks.planning import stand_in

W, H = 96, 72
K = intrinsics(90.0, 90.0, (W - 1) / 2, (H - 1) / 2)


def _texture(seed=0, size=256):
    rng = np.random.default_rng(seed)
    import cv2

    t = rng.random((size, size)).astype(np.float32)
    t = cv2.GaussianBlur(t, (0, 0), 1.5)
    t = (t - t.min()) / (t.max() - t.min())
    return t


def _render(pose, plane_point, plane_normal, tex, tex_scale=0.012):
    """Grey image of the plane n.(X - X0) = 0 textured with ``tex`` (tex_scale m per texel)."""
    import cv2

    n = np.asarray(plane_normal, float)
    n /= np.linalg.norm(n)
    e1 = np.cross(n, [0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    rays_c = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    R = pose[:, :3]
    C = camera_center(pose)
    rays_w = rays_c @ R  # R^T r
    lam = ((np.asarray(plane_point) - C) @ n) / (rays_w @ n)
    X = C + rays_w * lam[..., None]
    a = (X - plane_point) @ e1 / tex_scale + tex.shape[1] / 2
    b = (X - plane_point) @ e2 / tex_scale + tex.shape[0] / 2
    return cv2.remap(tex, a.astype(np.float32), b.astype(np.float32), cv2.INTER_LINEAR)


def _scene(normal=(0.0, 0.0, -1.0), depth=1.0):
    """Reference at the origin looking +z; sources shifted sideways; plane at z = depth."""
    tex = _texture()
    X0 = np.array([0.0, 0.0, depth])
    poses = [
        look_at([0.0, 0.0, 0.0], X0, up=(0, -1, 0)),
        look_at([0.12, 0.0, 0.0], X0, up=(0, -1, 0)),
        look_at([-0.10, 0.05, 0.0], X0, up=(0, -1, 0)),
        look_at([0.02, -0.12, 0.0], X0, up=(0, -1, 0)),
    ]
    views = [
        pm.View(_render(P, X0, normal, tex), K, P, index=i, name=f"v{i}")
        for i, P in enumerate(poses)
    ]
    return views, X0, np.asarray(normal, float) / np.linalg.norm(normal)


def _params(**kw):
    """The stage's defaults with ``kw``: what a run passes to the functions."""
    return defaults(pm.PmvsDensifyConfig, **kw)


def test_ncc_identical_is_one_and_invariant_to_gain_offset():
    a = np.random.default_rng(0).random((10, 25))
    assert np.allclose(pm.ncc(a, a), 1.0)
    assert np.allclose(pm.ncc(a, 3 * a + 2), 1.0)
    assert np.allclose(pm.ncc(a, -a), -1.0)


def test_sample_matches_pixel_centres():
    img = np.arange(20, dtype=np.float32).reshape(4, 5)
    u = np.array([[0.0, 1.0, 1.5]])
    v = np.array([[0.0, 2.0, 2.0]])
    assert np.allclose(pm.sample(img, u, v), [[0.0, 11.0, 11.5]])


def test_true_patch_scores_one_and_optimisation_recovers_depth_and_normal():
    normal = np.array([0.3, -0.2, -1.0])
    views, X0, n_true = _scene(normal, depth=1.0)
    ref, srcs = views[0], views[1:]
    p = _params(patch_size=7)
    sc = pm.PatchScorer(ref, srcs, p)
    u0 = np.array([[40.0, 30.0], [55.0, 40.0], [48.0, 36.0]])
    rays = sc.rays(u0)
    d_true = (n_true @ X0) / (rays @ n_true)  # ray meets the plane (ref frame == world)
    ref_norm, _ = sc.ref_samples(u0)
    s, vis = sc.evaluate(u0, d_true[:, None], np.repeat(n_true[None, None], 3, 0), ref_norm)
    assert vis.all() and s.min() > 0.97
    # start 5 % (half a pixel of disparity) too far and fronto-parallel
    d0 = d_true * 1.05
    n0 = -rays / np.linalg.norm(rays, axis=1, keepdims=True)
    res = pm.make_patches(sc, u0, d0, n0, 12, p)
    assert len(res["idx"]) == 3
    assert np.allclose(res["d"], d_true[res["idx"]], rtol=1e-2)  # 0.1 px of disparity
    ang = np.degrees(np.arccos(np.clip(res["n"] @ n_true, -1, 1)))
    assert ang.max() < 8.0
    assert res["score"].min() > 0.9


def test_textureless_patch_is_rejected():
    views, X0, n_true = _scene()
    flat = [pm.View(np.full((H, W), 0.5, np.float32), v.K, v.pose, v.index) for v in views]
    sc = pm.PatchScorer(flat[0], flat[1:], _params())
    res = pm.make_patches(
        sc, np.array([[48.0, 36.0]]), np.array([1.0]), -n_true[None], 4, _params()
    )
    assert len(res["idx"]) == 0


def test_expansion_fills_plane_from_one_seed():
    views, X0, n_true = _scene((0.2, 0.1, -1.0), depth=1.0)
    ref, srcs = views[0], views[1:]
    p = _params(cell_size=2, rounds=2)
    res = pm.densify_view(ref, srcs, X0[None], p)
    cells = (W // 2) * (H // 2)
    assert res["stats"]["patches"] > 0.5 * cells  # the borders are not seen by all sources
    # every patch on the plane
    dist = np.abs((res["xyz"] - X0) @ n_true)
    assert np.percentile(dist, 95) < 1e-2  # 0.1 px of disparity at 1 m
    ang = np.degrees(np.arccos(np.clip(res["normals"] @ n_true, -1, 1)))
    assert np.median(ang) < 10.0  # 5x5 samples in a 96x72 image: normals are weakly seen


def test_roi_drops_patches_outside():
    views, X0, n_true = _scene()
    roi = (
        np.hstack([np.eye(3), np.zeros((3, 1))]),
        np.array([-1.0, -1.0, 0.0]),
        np.array([0.0, 1.0, 2.0]),
    )
    res = pm.densify_view(views[0], views[1:], X0[None] + [[-0.01, 0, 0]], _params(rounds=1), roi)
    assert res["stats"]["patches"] > 100
    assert res["xyz"][:, 0].max() <= 1e-9


class _Model:
    def __init__(self, views):
        self.names = [v.name for v in views]
        self.K = np.stack([v.K for v in views])
        self.cam_from_world = np.stack([v.pose for v in views])
        self.width = [W] * len(views)
        self.height = [H] * len(views)
        self.metric = True


def _cloud(xyz, normals, ref, srcs):
    P = len(xyz)
    vis = np.tile(np.concatenate([[ref], srcs]), P)
    return PointCloud(
        points_xyz=np.asarray(xyz, np.float32),
        normals=np.asarray(normals, np.float32),
        colors=np.zeros((P, 3), np.uint8),
        score=np.full(P, 0.9, np.float32),
        source=np.zeros(P, np.int8),
        vis_offsets=np.arange(0, (P + 1) * (1 + len(srcs)), 1 + len(srcs)),
        vis_views=vis.astype(np.int32),
    )


def test_global_filter_removes_injected_outliers():
    views, X0, n_true = _scene()
    res = pm.densify_view(views[0], views[1:], X0[None], _params(rounds=1))
    good = _cloud(res["xyz"], res["normals"], 0, [1, 2, 3])
    # a floating outlier 10 cm in front of the plane, seen (claimed) by all views, and an
    # isolated one off the plane
    out_xyz = np.array([[0.0, 0.0, 0.9], [0.01, 0.02, 0.95]])
    bad = _cloud(out_xyz, np.tile([[0.0, 0.0, -1.0]], (2, 1)), 0, [1, 2, 3])
    merged = pm.merge_and_filter([good, bad], _Model(views), _params())
    z = merged.points_xyz[:, 2]
    assert np.all(np.abs(z - 1.0) < 0.03)  # both outliers gone (0.3 px of disparity)
    assert len(merged.points_xyz) > 0.9 * len(res["xyz"])
    off = merged.vis_offsets
    assert off[-1] == len(merged.vis_views) and np.all(np.diff(off) >= 1)


def test_per_view_filter_removes_outlier_cell():
    views, X0, n_true = _scene()
    ref, srcs = views[0], views[1:]
    p = _params()
    sc = pm.PatchScorer(ref, srcs, p)
    grid = pm._Grid(ref, len(srcs), 2)
    u = np.stack(np.meshgrid(np.arange(20, 40, 2.0) + 0.5, np.arange(20, 40, 2.0) + 0.5), -1)
    u = u.reshape(-1, 2)
    d = np.ones(len(u))
    d[45] = 0.8  # one patch off the plane
    nrm = np.tile([[0.0, 0.0, -1.0]], (len(u), 1))
    grid.add(u, d, nrm, np.ones(len(u), np.float32), np.ones((len(u), 3), bool))
    removed = pm.neighbourhood_filter(grid, sc, p)
    assert removed == 1 and not grid.alive[45]


def test_bad_params_raise():
    with pytest.raises(InputError):
        pm.check_params(_params(patch_size=4))
    with pytest.raises(InputError):
        pm.densify_view(*_scene()[0][:1], [], np.zeros((0, 3)), _params(cell_size=0))
    with pytest.raises(KeyError):
        _params(nonsense=1)


def test_patches_ply_has_normals_colours_and_quality(tmp_path):
    from tasks.io.ply import read_ply

    cloud = _cloud(np.array([[0.0, 0.1, 1.0], [0.2, 0.0, 1.1]]), [[0, 0, -1.0]] * 2, 0, [1])
    cloud.colors[:] = [[10, 20, 30], [40, 50, 60]]
    cloud.score[:] = [0.5, 0.75]
    assert pm.export_patches(cloud, tmp_path) == {"patches_ply": "patches.ply"}
    ply = read_ply(tmp_path / "patches.ply")
    np.testing.assert_array_equal(ply["vertices"], cloud.points_xyz.astype(np.float64))
    np.testing.assert_array_equal(ply["normals"], cloud.normals.astype(np.float64))
    np.testing.assert_array_equal(ply["colors"], cloud.colors)
    assert ply["extra"]["quality"].dtype == np.float32
    np.testing.assert_array_equal(ply["extra"]["quality"], cloud.score)


# ------------------------------------------------------------------------------------------
# Planning (stand-in upstream stages: the tasks are declared, never run)
# ------------------------------------------------------------------------------------------


_fake = stand_in("test.node")


def plan_fake_ingest(cfg: dict, g):
    from tasks.core.outputs import IngestOutput

    from .test_densify_planesweep import VIEWS

    images = g.map(_fake, {v: {"params": {"image": v}} for v in VIEWS})
    return IngestOutput(images=images, meta=g.task(_fake, label="test.meta"))


def plan_fake_sfm(cfg: dict, g):
    from tasks.core.outputs import SfmOutput

    ing = g.stage("ingest")
    features = {v: g.task(_fake, params={"features": v}, label=f"f[{v}]") for v in ing.images}
    model = g.task(_fake, inputs={"images": list(ing.images.values())}, label="test.model")
    matches = g.task(_fake, inputs={"features": list(features.values())}, label="test.matches")
    return SfmOutput(features=features, matches=matches, model=model, metrics=model)


def _plan(store_root, views: bool = True, **values):
    from pipeline.graph import GraphBuilder
    from pipeline.store import Store

    here = "tests.tasks.test_densify_pmvs"
    config = {
        "ingest": {"impl": f"{here}:plan_fake_ingest"},
        "sfm": {"impl": f"{here}:plan_fake_sfm"},
        "densify": {"impl": "tasks.dense.pmvs:plan_pmvs", **_params(**values)},
    }
    if views:
        config["views"] = {"impl": "tests.tasks.test_densify_planesweep:plan_fake_views"}
    return GraphBuilder(config=config, store=Store(store_root)).stage("densify")


def test_planner_declares_patches_per_view_then_the_global_filter(tmp_path):
    out = _plan(tmp_path, min_views=2)
    assert list(out.patches) == ["v0", "v1"]  # v2 has no source view, v3 is not used
    p0 = out.patches["v0"]
    assert p0.label == "densify.patches[v0]" and p0.params["sources"] == ["v1", "v2"]
    assert [n.label for n in p0.inputs["features"]] == ["f[v0]", "f[v1]", "f[v2]"]
    assert "roi_from_model" in p0.params and "visibility_filter" not in p0.params
    assert out.cloud.label == "densify.pmvs" and out.cloud.exports is pm.export_patches
    assert out.cloud.inputs["patches"] == list(out.patches.values())
    assert "patch_size" not in out.cloud.params and "depth_tolerance" in out.cloud.params
    assert out.metrics.inputs["cloud"] is out.cloud
    # at most num_sources source views per reference view: fewer inputs, other keys
    one = _plan(tmp_path, min_views=2, num_sources=1)
    assert one.patches["v0"].params["sources"] == ["v1"]
    assert one.patches["v0"].key != p0.key
    # a global-filter value leaves the per-view patches cached
    glob = _plan(tmp_path, min_views=2, depth_tolerance=0.02)
    assert [n.key for n in glob.patches.values()] == [n.key for n in out.patches.values()]
    assert glob.cloud.key != out.cloud.key
    # min_views=3 needs 2 source views: only v0 has them, and 2 views are needed
    with pytest.raises(InputError, match="1 view"):
        _plan(tmp_path, min_views=3)
    with pytest.raises(InputError, match="patch_size"):
        _plan(tmp_path, patch_size=4)


def test_planner_selects_views_itself_without_a_views_stage(tmp_path):
    from pipeline.graph import PlanIncomplete

    with pytest.raises(PlanIncomplete) as exc:  # a dry run: the selection is not computed
        _plan(tmp_path, views=False)
    node = exc.value.node
    assert node.label == "densify.views" and node.fn is pm._views_task and node.params == {}
    assert [n.label for n in node.inputs.values()] == ["test.model", "test.meta"]


# ------------------------------------------------------------------------------------------
# End to end (slow): the built-in scene through the pipeline, and the command line
# ------------------------------------------------------------------------------------------


def _indoor_config(cache: str) -> dict:
    """The built-in scene at 320x240 (24 views, for SfM); densify uses 6 consecutive views."""
    import tasks.datasets.indoor
    import tasks.sparse.sfm
    import tasks.sparse.views

    sfm = dict(tasks.sparse.sfm.DEFAULT_PARAMS)
    scene = {
        **tasks.datasets.indoor.DEFAULT_PARAMS,
        "width": 320,
        "height": 240,
        "fx": 262.5,
        "fy": 262.5,
    }
    views = {**tasks.sparse.views.DEFAULT_PARAMS, "subset": [f"view_{i:03d}" for i in range(6)]}
    return {
        "dataset": {"impl": "tasks.datasets.indoor:plan_indoor", **scene},
        "ingest": {
            "impl": "tasks.sparse.ingest:plan_ingest",
            **defaults(IngestConfig, min_images=3),
        },
        "sfm": {"impl": "tasks.sparse.sfm:plan_known_poses", **sfm},
        "views": {"impl": "tasks.sparse.views:plan_views", **views},
        "densify": {"impl": "tasks.dense.pmvs:plan_pmvs", **pm.DEFAULT_PARAMS},
        "cache": {"root": cache},
        "cluster": {"kind": "threads", "workers": 2},
    }


@pytest.mark.slow
def test_indoor_end_to_end(tmp_path):
    """Known poses, 6 reference views: the cloud lies on the GT surface (median < 2 mm)."""
    from pipeline.app import run
    from pipeline.store import Store
    from tasks.core.o3d import import_open3d

    cfg = _indoor_config(str(tmp_path / "cache"))
    man = run(cfg, tmp_path / "run")
    names = {t["name"] for t in man["tasks"]}
    assert "densify.pmvs" in names and "densify.patches[view_000]" in names
    assert (tmp_path / "run" / "patches.ply").stat().st_size > 1000
    key = next(t["key"] for t in man["tasks"] if t["name"] == "densify.pmvs")
    cloud = Store(cfg["cache"]["root"]).read(key)
    meta_key = next(t["key"] for t in man["tasks"] if t["task"] == "dataset.scene")
    meta = Store(cfg["cache"]["root"]).read(meta_key)
    pts = np.asarray(cloud.points_xyz, np.float64)
    assert len(pts) > 10000
    lo, hi = np.asarray(meta.roi_min), np.asarray(meta.roi_max)
    assert np.all((pts >= lo - 1e-6) & (pts <= hi + 1e-6))
    o3d = import_open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        np.asarray(meta.gt_vertices, np.float32), np.asarray(meta.gt_faces, np.uint32)
    )
    dist = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    assert np.median(dist) < 2e-3
    assert np.mean(dist < 5e-3) > 0.9
    off = np.asarray(cloud.vis_offsets)
    assert off[-1] == len(cloud.vis_views) and np.all(np.diff(off) >= 2)  # ref + >= 1 source


@pytest.mark.slow
def test_cli_composes_pmvs(tmp_path):
    """The YAML composes against the schema (a dry run plans the stage)."""
    from tests.conftest import cli

    proc = cli(
        "+experiment=indoor_dense",
        "sfm=known_poses",
        "densify=pmvs",
        "dataset.n_views=4",
        "densify.cell_size=3",
        "--cfg",
        "job",
    )
    assert "tasks.dense.pmvs:plan_pmvs" in proc.stdout and "cell_size: 3" in proc.stdout
