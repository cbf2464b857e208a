"""Tests of tasks.fusion.hybrid: MVS holes filled by a depth camera, free space, stereo scale,
the source property in the PLY, planner errors (synthetic planes with known answers)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.taskdef import Params, defaults, taskdef
from tasks.core.artifacts import DepthMap, InputError, Metrics, PointCloud, SparseModel, StereoDepth
from tasks.core.geometry import backproject_map, camera_center, intrinsics, look_at
from tasks.fusion import depth as fuse
from tasks.fusion import hybrid as FH


def mvs_params(**overrides) -> Params:
    """fuse=depth's values of fuse.points (defaults with ``overrides``)."""
    values = defaults(fuse.DepthFuseConfig, **overrides)
    return Params({k: values[k] for k in fuse.FUSE_READS}, "test")


def hybrid_params(reads=FH.FUSION_READS, **overrides) -> Params:
    """fuse=hybrid's defaults with ``overrides``, only the values ``reads`` declares."""
    values = defaults(FH.HybridFuseConfig, **overrides)
    return Params({k: values[k] for k in reads}, "test")


def task_params(fn, **overrides) -> Params:
    """What the engine gives task ``fn``: its declared values (fuse=hybrid's defaults)."""
    return hybrid_params(taskdef(fn).reads, **overrides)


HOLE = 0.15  # MVS has nothing on the square |x|, |y| < HOLE of the plane z = 0


def plane_map(pose, K, w, h, height=0.0, keep=None, name="v", method="test") -> DepthMap:
    """DepthMap of the world plane z = ``height`` seen by ``pose``; ``keep(X) -> bool`` masks."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    R = pose[:, :3]
    c = camera_center(pose)
    d = rays @ R
    lam = (height - c[2]) / d[..., 2]
    depth = np.where(lam > 0, lam, np.nan)
    if keep is not None:
        X = c + lam[..., None] * d
        depth = np.where(keep(X), depth, np.nan)
    n_cam = R @ np.array([0.0, 0.0, 1.0])
    n_cam = -n_cam if n_cam[2] > 0 else n_cam
    return DepthMap(
        name=name,
        depth_z_m=depth.astype(np.float32),
        confidence=np.isfinite(depth).astype(np.float32),
        normals_cam=np.broadcast_to(n_cam, (h, w, 3)).astype(np.float32),
        K=K,
        cam_from_world=pose,
        units="m",
        method=method,
    )


def poses(n=3):
    return [look_at([0.3 * k - 0.3, -0.1 * k, 1.0], [0.0, 0.0, 0.0]) for k in range(n)]


K_MVS = intrinsics(140.0, 140.0, 79.5, 59.5)  # 160 x 120
K_DC = intrinsics(70.0, 70.0, 39.5, 29.5)  # 80 x 60, same field of view


def outside_hole(X):
    return ~((np.abs(X[..., 0]) < HOLE) & (np.abs(X[..., 1]) < HOLE))


@pytest.fixture(scope="module")
def scene():
    ps = poses()
    mvs_maps = [
        plane_map(P, K_MVS, 160, 120, keep=outside_hole, name=f"v{k}") for k, P in enumerate(ps)
    ]
    mvs = fuse.fuse_depth_maps(mvs_maps, [None] * 3, mvs_params(min_views=2))
    mvs.names = [f"v{k}" for k in range(3)]
    dc_maps = [plane_map(P, K_DC, 80, 60, name=f"v{k}") for k, P in enumerate(ps)]
    return ps, mvs_maps, mvs, dc_maps


def test_depth_camera_fills_exactly_the_mvs_hole(scene):
    _, mvs_maps, mvs, dc_maps = scene
    red = np.zeros((60, 80, 3), np.uint8)
    red[..., 0] = 200
    cloud = FH.hybrid_fusion(
        mvs, mvs_maps, dc_maps, [red] * 3, [1, 1, 1], hybrid_params(), None, [0, 1, 2]
    )
    n_mvs = len(mvs.points_xyz)
    # the MVS cloud is kept as it is, first, with source 0
    np.testing.assert_array_equal(cloud.points_xyz[:n_mvs], mvs.points_xyz)
    assert (cloud.source[:n_mvs] == 0).all()
    aux = cloud.points_xyz[n_mvs:]
    assert (cloud.source[n_mvs:] == FH.SOURCE_DEPTH_CAMERA).all() and len(aux) > 150
    # only inside the hole, on the plane, with the frames' colour and visibility
    assert np.abs(aux[:, :2]).max() < HOLE, np.abs(aux[:, :2]).max()
    assert np.abs(aux[:, 2]).max() < 1e-4
    assert (cloud.colors[n_mvs:, 0] == 200).all()
    off = cloud.vis_offsets
    assert len(off) == len(cloud.points_xyz) + 1 and off[-1] == len(cloud.vis_views)
    assert set(cloud.vis_views[off[n_mvs] :].tolist()) <= {0, 1, 2}
    # and the whole hole is covered: every sample of the square is near a point
    from scipy.spatial import cKDTree

    g = np.linspace(-HOLE, HOLE, 31)
    samples = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    samples = np.hstack([samples, np.zeros((len(samples), 1))])
    d_all, _ = cKDTree(cloud.points_xyz).query(samples)
    d_mvs, _ = cKDTree(mvs.points_xyz).query(samples)
    assert d_all.max() < 0.025, d_all.max()  # the support radius: 1.5 voxels of 14 mm
    assert d_mvs.max() > 0.1  # MVS alone leaves the hole


def test_no_points_where_mvs_has_the_surface(scene):
    _, mvs_maps, _, dc_maps = scene
    full = [plane_map(dm.cam_from_world, K_MVS, 160, 120, name=dm.name) for dm in mvs_maps]
    mvs_full = fuse.fuse_depth_maps(full, [None] * 3, mvs_params(min_views=2))
    cloud = FH.hybrid_fusion(mvs_full, full, dc_maps, [None] * 3, [1, 1, 1], hybrid_params())
    assert len(cloud.points_xyz) == len(mvs_full.points_xyz)
    assert (cloud.source == 0).all()


def test_points_in_front_of_the_mvs_surface_are_dropped(scene):
    ps, _, _, _ = scene
    # MVS sees the whole plane z = 0; the auxiliary frames see a patch 0.2 above it (in the
    # free space the MVS cameras saw through): far from any MVS point, so only the
    # visibility test can remove it
    full = [plane_map(P, K_MVS, 160, 120, name=f"v{k}") for k, P in enumerate(ps)]
    mvs_full = fuse.fuse_depth_maps(full, [None] * 3, mvs_params(min_views=2))
    patch = [
        plane_map(P, K_DC, 80, 60, height=0.2, keep=lambda X: ~outside_hole(X), name=f"v{k}")
        for k, P in enumerate(ps)
    ]
    kept = FH.hybrid_fusion(
        mvs_full, full, patch, [None] * 3, [1, 1, 1], hybrid_params(free_space_min_views=99)
    )
    assert len(kept.points_xyz) > len(mvs_full.points_xyz) + 50  # without the test: added
    assert (kept.source[len(mvs_full.points_xyz) :] == 1).all()
    cloud = FH.hybrid_fusion(mvs_full, full, patch, [None] * 3, [1, 1, 1], hybrid_params())
    assert len(cloud.points_xyz) == len(mvs_full.points_xyz)
    viol = FH.free_space_violations(np.array([[0.0, 0.0, 0.2], [0.0, 0.0, -0.1]]), full, 0.02)
    assert viol.tolist() == [3, 0]  # in front of the plane in all three maps; behind: none


def _model_of(ps, names) -> SparseModel:
    """The MVS cameras of the ``scene`` fixture's three views, all registered."""
    n = len(names)
    return SparseModel(
        names=names,
        width=[160] * n,
        height=[120] * n,
        registered=np.ones(n, bool),
        K=np.stack([K_MVS] * n),
        dist=np.zeros((n, 4)),
        cam_from_world=np.stack(ps),
    )


def test_held_out_views_give_no_auxiliary_points(scene):
    """Only the frames of views in ``selection.used`` are fused: a held-out view's depth
    camera frame must not put its geometry into the cloud (it is evaluated against it)."""
    from tasks.core.artifacts import ViewSelection

    ps, mvs_maps, mvs, dc_maps = scene
    names = [f"v{k}" for k in range(3)]
    model = _model_of(ps, names)

    def run(used, held):
        sel = ViewSelection(names=names, used=np.array(used), held_out=np.array(held))
        return FH.hybrid_task(
            task_params(FH.hybrid_task), mvs, mvs_maps, [], model, sel, frames=dc_maps
        )

    n_mvs = len(mvs.points_xyz)
    every = run([True] * 3, [False] * 3)
    assert len(every.points_xyz) > n_mvs + 150  # three frames agree: the hole is filled
    # v1 and v2 held out: one frame is left, and one frame alone is not consistent
    one = run([True, False, False], [False, True, True])
    assert len(one.points_xyz) == n_mvs
    # v2 held out: the points come from v0 and v1 only
    two = run([True, True, False], [False, False, True])
    assert len(two.points_xyz) > n_mvs + 150
    off = two.vis_offsets
    assert set(two.vis_views[off[n_mvs] :].tolist()) <= {0, 1}
    kept, dropped = FH.used_view_maps(dc_maps, ViewSelection(names=names))
    assert len(kept) == 3 and dropped == 0  # no subset given: every view is in use
    sel = ViewSelection(names=names, used=np.array([True, True, False]))
    kept, dropped = FH.used_view_maps(dc_maps + [plane_map(ps[0], K_DC, 8, 6, name="x")], sel)
    assert [m.name for m in kept] == ["v0", "v1"] and dropped == 2  # v2 and a stranger


def test_a_hybrid_cloud_of_no_points_stops_the_run(scene):
    """No MVS point and one depth-camera frame (alone it is not consistent): fuse.hybrid
    fails with the reason instead of handing an empty cloud on."""
    from tasks.core.artifacts import ViewSelection

    ps, mvs_maps, _, dc_maps = scene
    names = [f"v{k}" for k in range(3)]
    model = _model_of(ps, names)
    empty = PointCloud(points_xyz=np.zeros((0, 3), np.float32), names=names, units="m")
    with pytest.raises(
        InputError,
        match=r"^fuse\.hybrid: the fused cloud has 0 points: the MVS cloud is empty, and none "
        r"of the 1 depth-camera / stereo maps in use gave a consistent point "
        r"\(fuse\.aux_min_views=2 must agree",
    ):
        FH.hybrid_task(
            task_params(FH.hybrid_task),
            empty,
            mvs_maps,
            [],
            model,
            ViewSelection(names=names),
            frames=dc_maps[:1],
        )


def test_mvs_points_the_depth_camera_sees_through_are_dropped(scene):
    """A spurious MVS patch 0.05 above the plane (a lip) goes when the depth-camera frames
    see the plane behind it; the MVS points on the plane stay."""
    ps, mvs_maps, _, dc_maps = scene
    full = [plane_map(P, K_MVS, 160, 120, name=f"v{k}") for k, P in enumerate(ps)]
    plane = fuse.fuse_depth_maps(full, [None] * 3, mvs_params(min_views=2))
    plane.names = [f"v{k}" for k in range(3)]
    g = np.linspace(-0.1, 0.1, 21)
    lip = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    lip = np.hstack([lip, np.full((len(lip), 1), 0.05)]).astype(np.float32)
    n0 = len(plane.points_xyz)
    off = np.asarray(plane.vis_offsets, np.int64)
    mvs = PointCloud(
        points_xyz=np.concatenate([plane.points_xyz, lip]),
        normals=np.concatenate([plane.normals, np.tile([[0, 0, 1.0]], (len(lip), 1))]),
        colors=np.zeros((n0 + len(lip), 3), np.uint8),
        score=np.ones(n0 + len(lip), np.float32),
        vis_offsets=np.concatenate([off, off[-1] + 2 * np.arange(1, len(lip) + 1)]),
        vis_views=np.concatenate([plane.vis_views, np.tile([0, 1], len(lip))]).astype(np.int32),
        names=list(plane.names),
        units="m",
    )
    bad = FH.contradicted_by_depth_camera(np.asarray(mvs.points_xyz, float), dc_maps, 0.003, 2)
    assert bad[n0:].all() and not bad[:n0].any()
    cloud = FH.hybrid_fusion(mvs, full, dc_maps, [None] * 3, [1, 1, 1], hybrid_params())
    assert np.abs(cloud.points_xyz[:, 2]).max() < 1e-3  # the lip is gone, the plane is kept
    assert (cloud.source == 0).sum() == n0
    # visibility lists follow the kept points
    assert len(cloud.vis_offsets) == len(cloud.points_xyz) + 1
    assert cloud.vis_offsets[-1] == len(cloud.vis_views)
    np.testing.assert_array_equal(cloud.vis_views[: off[-1]], plane.vis_views)
    off_mode = FH.hybrid_fusion(
        mvs, full, dc_maps, [None] * 3, [1, 1, 1], hybrid_params(mvs_contradict_min_views=0)
    )
    assert (off_mode.points_xyz[:, 2] > 0.04).sum() == len(lip)  # off: MVS kept as it is


def test_consistency_needs_two_auxiliary_maps(scene):
    _, mvs_maps, mvs, dc_maps = scene
    one = FH.hybrid_fusion(mvs, mvs_maps, dc_maps[:1], [None], [1], hybrid_params())
    assert len(one.points_xyz) == len(mvs.points_xyz)
    alone = FH.hybrid_fusion(
        mvs, mvs_maps, dc_maps[:1], [None], [1], hybrid_params(aux_min_views=1)
    )
    assert len(alone.points_xyz) > len(mvs.points_xyz) + 50


def test_stereo_maps_scaled_into_the_model_and_tagged(scene):
    ps, mvs_maps, mvs, _ = scene
    s_true = 3.7  # model units per metre
    stereo = []
    for k, P in enumerate(ps):
        dm = plane_map(P, K_MVS, 160, 120, name=f"v{k}")
        z_m = dm.depth_z_m / np.float32(s_true)
        stereo.append(
            StereoDepth(
                name=f"v{k}",
                disparity_px=np.where(np.isfinite(z_m), 1.0, np.nan).astype(np.float32),
                depth_z_m=z_m,
                confidence=np.ones((120, 160), np.float32),
                K=K_MVS,
                cam_from_world=np.full((3, 4), np.nan),
                baseline_m=0.1,
                filled=np.zeros((120, 160), bool),
            )
        )
    s, spread, n = FH.estimate_stereo_scale(stereo, mvs_maps)
    assert s == pytest.approx(s_true, rel=1e-5) and n == 3 and spread < 1e-6
    model = SparseModel(
        names=[f"v{k}" for k in range(3)],
        width=[160] * 3,
        height=[120] * 3,
        registered=np.ones(3, bool),
        K=np.stack([K_MVS] * 3),
        cam_from_world=np.stack(ps),
    )
    m = FH.stereo_scale_task(task_params(FH.stereo_scale_task), stereo, model, mvs_maps).values
    assert m["dense.stereo.scale_source"] == 2
    assert m["dense.stereo.model_per_m"] == pytest.approx(s_true, rel=1e-5)
    dc_scale = Metrics(values={"scale.model_to_m": 0.25})
    m = FH.stereo_scale_task(
        task_params(FH.stereo_scale_task), stereo, model, mvs_maps, dc_scale
    ).values
    assert m["dense.stereo.scale_source"] == 1 and m["dense.stereo.model_per_m"] == 4.0
    # into the model frame: on the plane again
    aux = [FH.stereo_to_model(sd, P, s_true, 0.3, "model") for sd, P in zip(stereo, ps)]
    full0 = plane_map(ps[0], K_MVS, 160, 120).depth_z_m
    np.testing.assert_allclose(aux[0].depth_z_m, full0, rtol=1e-5)
    cloud = FH.hybrid_fusion(
        mvs, mvs_maps, aux, [None] * 3, [2, 2, 2], hybrid_params(), None, [0, 1, 2]
    )
    n_mvs = len(mvs.points_xyz)
    assert len(cloud.points_xyz) > n_mvs + 150
    assert (cloud.source[n_mvs:] == FH.SOURCE_STEREO).all()
    assert np.abs(cloud.points_xyz[n_mvs:, 2]).max() < 1e-4
    shares = FH.source_shares(cloud)
    assert shares["dense.source.stereo_points"] == len(cloud.points_xyz) - n_mvs
    assert shares["dense.source.mvs"] + shares["dense.source.stereo"] == pytest.approx(1.0)
    # a low-confidence stereo pixel is not used
    low = FH.stereo_to_model(stereo[0], ps[0], s_true, 2.0, "model")
    assert not np.isfinite(low.depth_z_m).any()
    with pytest.raises(InputError, match="cannot scale the stereo depths"):
        FH.estimate_stereo_scale(stereo, [])


def test_ply_has_the_source_property(tmp_path):
    cloud = PointCloud(
        points_xyz=np.array([[0, 0, 0], [1, 2, 3]], np.float32),
        normals=np.array([[0, 0, 1], [0, 1, 0]], np.float32),
        colors=np.array([[255, 0, 0], [0, 0, 255]], np.uint8),
        source=np.array([0, 2], np.int8),
    )
    FH.write_cloud_ply_with_source(cloud, tmp_path / "dense.ply")
    raw = (tmp_path / "dense.ply").read_bytes()
    head, body = raw.split(b"end_header\n", 1)
    assert b"element vertex 2" in head and b"property uchar source" in head
    dt = [(c, "<f4") for c in ("x", "y", "z", "nx", "ny", "nz")]
    dt += [(c, "u1") for c in ("red", "green", "blue", "source")]
    data = np.frombuffer(body, dtype=dt)
    assert data["source"].tolist() == [0, 2] and data["z"].tolist() == [0.0, 3.0]
    assert data["blue"].tolist() == [0, 255]


class _G:
    def __init__(self, config):
        self.config = config

    def configured(self, stage):
        section = self.config.get(stage)
        return isinstance(section, dict) and bool(section.get("impl"))

    def stage(self, name):  # pragma: no cover - the planner must fail before any stage
        raise AssertionError(f"stage {name} planned")


def test_planner_needs_an_auxiliary_source():
    from pipeline.graph import PlanError

    def cfg(**overrides):
        return defaults(FH.HybridFuseConfig, **overrides)

    with pytest.raises(PlanError, match="neither is in use: add depth_camera=default"):
        FH.plan_hybrid(cfg(), _G({"fuse": {"impl": "tasks.fusion.hybrid:plan_hybrid"}}))
    on = {"depth_camera": {"impl": "tasks.dense.depth_camera:plan_depth_camera"}}
    with pytest.raises(PlanError, match="neither is in use"):
        FH.plan_hybrid(cfg(use_depth_camera="false"), _G(on))
    with pytest.raises(PlanError, match="use_stereo=true but no stereo stage.*stereo=sgbm"):
        FH.plan_hybrid(cfg(use_stereo=True), _G(on))
    with pytest.raises(InputError, match="use_stereo='maybe'"):
        FH.plan_hybrid(cfg(use_stereo="maybe"), _G(on))


def _stereo_of(dm: DepthMap, model_per_m: float = 1.0) -> StereoDepth:
    h, w = dm.depth_z_m.shape
    return StereoDepth(
        name=dm.name,
        disparity_px=np.ones((h, w), np.float32),
        depth_z_m=dm.depth_z_m / np.float32(model_per_m),
        confidence=np.ones((h, w), np.float32),
        K=dm.K,
        cam_from_world=np.full((3, 4), np.nan),
        baseline_m=0.1,
        filled=np.zeros((h, w), bool),
    )


def test_stereo_stride_keeps_the_geometry_and_depth_camera_comes_first(scene):
    ps, mvs_maps, mvs, dc_maps = scene
    full = plane_map(ps[1], K_MVS, 160, 120, name="v1")
    half = FH.stereo_to_model(_stereo_of(full), ps[1], 1.0, 0.0, "m", stride=2)
    assert half.depth_z_m.shape == (60, 80)
    np.testing.assert_allclose(half.depth_z_m, full.depth_z_m[::2, ::2])
    pts = backproject_map(half.depth_z_m, half.K, half.cam_from_world)
    assert np.nanmax(np.abs(pts[..., 2])) < 1e-5  # still on the plane z = 0
    stereo = [
        FH.stereo_to_model(_stereo_of(plane_map(P, K_MVS, 160, 120)), P, 1.0, 0.0, "m", 2)
        for P in ps
    ]
    maps, src = dc_maps + stereo, [1, 1, 1, 2, 2, 2]
    both = FH.hybrid_fusion(
        mvs, mvs_maps, maps, [None] * 6, src, hybrid_params(), None, [0, 1, 2] * 2
    )
    n_mvs = len(mvs.points_xyz)
    assert len(both.points_xyz) > n_mvs + 150
    assert (both.source[n_mvs:] == FH.SOURCE_DEPTH_CAMERA).all()  # all voxels have a frame
    only_st = FH.hybrid_fusion(mvs, mvs_maps, stereo, [None] * 3, [2, 2, 2], hybrid_params())
    assert (only_st.source[n_mvs:] == FH.SOURCE_STEREO).all() and len(only_st.source) > n_mvs
    # stereo 1.5 % behind the depth camera (no agreement, separate voxels, but within the
    # support radius of its points): without the priority both fill the hole
    behind = [
        FH.stereo_to_model(_stereo_of(plane_map(P, K_MVS, 160, 120)), P, 1.0, 0.0, "m", 2)
        for P in ps
    ]
    for dm in behind:
        dm.depth_z_m = dm.depth_z_m * np.float32(1.015)
    plain = FH.hybrid_fusion(
        mvs,
        mvs_maps,
        dc_maps + behind,
        [None] * 6,
        src,
        hybrid_params(prefer_depth_camera=False),
    )
    st = plain.points_xyz[plain.source == FH.SOURCE_STEREO]
    assert len(st) > 100 and np.abs(st[:, :2]).max() < HOLE + 0.02
    mixed = FH.hybrid_fusion(mvs, mvs_maps, dc_maps + behind, [None] * 6, src, hybrid_params())
    assert (mixed.source == FH.SOURCE_STEREO).sum() < 0.1 * len(st)
    assert (mixed.source == FH.SOURCE_DEPTH_CAMERA).sum() > 150


# End to end on the built-in scene: tests/test_e2e_full.py


# ------------------------------------------------------------------------------------------
# The planner on fake upstream stages (tests/tasks/test_fuse.py): keys shared with fuse=depth
# ------------------------------------------------------------------------------------------


def _hybrid_graph(values=None, **stages):
    from tests.tasks.test_fuse import by_label, fake_config, graph

    values = defaults(FH.HybridFuseConfig) if values is None else values
    g = graph(fake_config("tasks.fusion.hybrid:plan_hybrid", values, **stages))
    return g, by_label(g)


def test_plan_hybrid_shares_the_mvs_tasks_of_fuse_depth():
    from tasks.core.outputs import FuseOutput
    from tests.tasks.test_fuse import by_label, fake_config, graph

    g, nodes = _hybrid_graph(depth_camera=True)
    out = g.stage("fuse")
    assert isinstance(out, FuseOutput) and out.cloud.name == "fuse.hybrid"
    dg = by_label(
        graph(fake_config("tasks.fusion.depth:plan_depth", defaults(fuse.DepthFuseConfig)))
    )
    # the MVS cloud and its metrics are fuse=depth's tasks: the same keys
    assert out.mvs_cloud.key == dg["fuse.points"].key
    assert nodes["dense.metrics[mvs_only]"].key == dg["dense.metrics"].key
    hyb = out.cloud
    assert hyb.inputs["mvs"] is out.mvs_cloud
    assert [n.label for n in hyb.inputs["frames"]] == [f"dc_frame[{v}]" for v in "abcd"]
    assert [n.label for n in hyb.inputs["images"]] == [f"image[{v}]" for v in "abcd"]
    assert [n.label for n in hyb.inputs["depth_maps"]] == [f"depth_map[{v}]" for v in "abc"]
    assert "stereo" not in hyb.inputs and "fuse.stereo_scale" not in nodes
    assert set(hyb.params) == set(FH.HYBRID_READS)
    assert out.metrics.inputs["mvs_metrics"].label == "dense.metrics[mvs_only]"
    assert set(out.metrics.params) == set(FH.METRICS_READS)
    # stereo beside the depth camera: scaled by the depth camera's scale
    g, nodes = _hybrid_graph(depth_camera=True, stereo=True)
    scale = nodes["fuse.stereo_scale"]
    assert scale.inputs["scale"].label == "dc_scale"
    assert [n.label for n in scale.inputs["stereo"]] == [f"stereo_depth[{v}]" for v in "bcd"]
    assert nodes["fuse.hybrid"].inputs["stereo_scale"] is scale
    # stereo alone: the scale from the MVS depth; no MVS-only metrics when not asked for
    values = defaults(FH.HybridFuseConfig, compare_mvs=False)
    g, nodes = _hybrid_graph(values, stereo=True)
    assert "scale" not in nodes["fuse.stereo_scale"].inputs
    assert "frames" not in nodes["fuse.hybrid"].inputs
    assert "dense.metrics[mvs_only]" not in nodes
    assert "mvs_metrics" not in g.stage("fuse").metrics.inputs


def test_plan_hybrid_declares_every_value():
    from tests.tasks.test_fuse import check_declared_values, fake_config

    declared = check_declared_values(
        FH.HybridFuseConfig,
        lambda values: fake_config(
            "tasks.fusion.hybrid:plan_hybrid", values, depth_camera=True, stereo=True
        ),
    )
    assert all(declared.values()), declared
    assert declared["use_depth_camera"] == {"fuse.hybrid", "fuse.stereo_scale"}
    assert declared["compare_mvs"] == {"dense.metrics"}
