"""Tests of tasks.fusion.depth: fusion of synthetic depth maps, PLY export, metrics, the planner;
e2e runs (slow)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.taskdef import Params, defaults, task
from tasks.core.artifacts import DatasetMeta, DepthMap, InputError, PointCloud, SparseModel
from tasks.core.geometry import camera_center, intrinsics, look_at
from tasks.fusion import depth as fuse
from tests.tasks.planning import other_value


def params_of(reads=fuse.FUSE_READS, **overrides) -> Params:
    """fuse=depth's defaults with ``overrides``, only the values ``reads`` declares (as a task
    gets them: reading anything else fails)."""
    values = defaults(fuse.DepthFuseConfig, **overrides)
    return Params({k: values[k] for k in reads}, "test")


W, H = 160, 120
K = intrinsics(140.0, 140.0, 79.5, 59.5)
TEMPLE_BOX = (
    np.array([-0.023121, -0.038009, -0.091940]),
    np.array([0.078626, 0.121636, -0.017395]),
)


def plane_depth(pose: np.ndarray, height: float = 0.0):
    """Z-depth (H, W) and camera-frame normals (H, W, 3) of the world plane z = height."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    R = pose[:, :3]
    c = camera_center(pose)
    d = rays @ R  # world directions of unit-z rays
    lam = (height - c[2]) / d[..., 2]
    depth = np.where(lam > 0, lam, np.nan).astype(np.float32)
    n_cam = R @ np.array([0.0, 0.0, 1.0])
    n_cam = -n_cam if n_cam[2] > 0 else n_cam
    normals = np.broadcast_to(n_cam, (H, W, 3)).astype(np.float32)
    return depth, normals


def views_of_plane(n: int = 3):
    poses = [look_at([0.3 * k - 0.3, -0.1 * k, 1.0], [0.0, 0.0, 0.0]) for k in range(n)]
    maps, colours = [], []
    for k, P in enumerate(poses):
        depth, normals = plane_depth(P)
        maps.append(
            DepthMap(
                name=f"v{k}",
                depth_z_m=depth,
                confidence=np.ones((H, W), np.float32),
                normals_cam=normals,
                K=K,
                cam_from_world=P,
                units="m",
            )
        )
        colours.append(np.full((H, W, 3), 40 * (k + 1), np.uint8))
    return maps, colours, poses


def test_fused_points_lie_on_the_plane_with_normals_and_colours():
    maps, colours, _ = views_of_plane()
    cloud = fuse.fuse_depth_maps(maps, colours, params_of(min_views=2))
    assert isinstance(cloud, PointCloud) and len(cloud.points_xyz) > 1000
    assert np.abs(cloud.points_xyz[:, 2]).max() < 1e-5
    assert np.allclose(cloud.normals[:, 2], 1.0, atol=1e-4)  # world +z, towards the cameras
    assert cloud.colors.min() >= 40 and cloud.colors.max() <= 120
    assert np.all(cloud.score >= 2) and cloud.units == "m"
    # visibility lists are well formed and name depth-map indices
    off = cloud.vis_offsets
    assert off[0] == 0 and off[-1] == len(cloud.vis_views) and np.all(np.diff(off) >= 1)
    assert set(np.unique(cloud.vis_views)) <= {0, 1, 2}
    # a voxel holds one point: spacing about the voxel (one pixel footprint)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(cloud.points_xyz).query(cloud.points_xyz, k=2)
    assert np.median(d[:, 1]) > 0.5 * np.median(maps[0].depth_z_m) / K[0, 0]


def test_min_views_drops_what_only_one_map_sees():
    maps, colours, _ = views_of_plane(2)
    lonely = maps[0].depth_z_m.copy()
    maps[1].depth_z_m[:] = np.nan  # the second map sees nothing
    assert len(fuse.fuse_depth_maps(maps, colours, params_of(min_views=2)).points_xyz) == 0
    one = fuse.fuse_depth_maps(maps, colours, params_of(min_views=1))
    assert len(one.points_xyz) > 0.5 * np.isfinite(lonely).sum() / 4
    # a map that disagrees by 5 % is no support
    maps, colours, _ = views_of_plane(2)
    maps[1].depth_z_m *= 1.05
    assert len(fuse.fuse_depth_maps(maps, colours, params_of(min_views=2)).points_xyz) == 0


def _world_points(depth: np.ndarray, pose: np.ndarray) -> np.ndarray:
    from tasks.core.geometry import backproject_map

    return backproject_map(np.asarray(depth, np.float64), K, pose)


def test_min_share_drops_what_floats_in_the_free_space_of_the_maps_that_see_it():
    """Two of five maps share an error (a patch 0.1 above the plane, as neighbouring views of
    an array can); the three others see the plane through it.  min_views=2 keeps the patch;
    min_share=0.5 drops it (2 of the 5 maps that see it agree).  A part of the plane that two
    maps see and an occluder hides from the other three stays: a map that sees a nearer
    surface there says nothing about the point."""
    maps, colours, _ = views_of_plane(5)
    for dm in maps[:2]:  # the shared error: the plane z = 0.1 over |x|, |y| < 0.05
        up, _ = plane_depth(dm.cam_from_world, height=0.1)
        X = _world_points(up, dm.cam_from_world)
        patch = (np.abs(X[..., 0]) < 0.05) & (np.abs(X[..., 1]) < 0.05)
        dm.depth_z_m[patch] = up[patch]
    for dm in maps[2:]:  # an occluder, half way to the camera, over 0.1 < x < 0.2
        X = _world_points(dm.depth_z_m, dm.cam_from_world)
        hidden = (X[..., 0] > 0.1) & (X[..., 0] < 0.2) & (np.abs(X[..., 1]) < 0.05)
        dm.depth_z_m[hidden] *= 0.5

    def parts(cloud):
        P = cloud.points_xyz
        floating = (np.abs(P[:, 2] - 0.1) < 1e-3) & (np.abs(P[:, 0]) < 0.04)
        behind = (np.abs(P[:, 2]) < 1e-3) & (P[:, 0] > 0.11) & (P[:, 0] < 0.19)
        behind &= np.abs(P[:, 1]) < 0.04
        return int(floating.sum()), int(behind.sum())

    floating, behind = parts(fuse.fuse_depth_maps(maps, colours, params_of(min_views=2)))
    assert floating > 100 and behind > 100
    shared, occluded = parts(
        fuse.fuse_depth_maps(maps, colours, params_of(min_views=2, min_share=0.5))
    )
    assert shared == 0
    assert occluded > 0.9 * behind
    with pytest.raises(InputError, match="min_share"):
        fuse.fuse_depth_maps(maps, colours, params_of(min_share=1.5))


def test_roi_and_voxel_size():
    maps, colours, _ = views_of_plane()
    roi = (
        np.hstack([np.eye(3), np.zeros((3, 1))]),
        np.array([-0.1, -0.1, -1]),
        np.array([0.1, 0.1, 1]),
    )
    cloud = fuse.fuse_depth_maps(maps, colours, params_of(), roi=roi)
    assert len(cloud.points_xyz) > 100
    assert np.all(np.abs(cloud.points_xyz[:, :2]) <= 0.1 + 1e-6)
    coarse = fuse.fuse_depth_maps(maps, colours, params_of(voxel_size=0.02), roi=roi)
    assert len(coarse.points_xyz) <= 11 * 11 * 2
    with pytest.raises(InputError):
        fuse.fuse_depth_maps([], [], params_of())


def test_voxel_merge_known_answer_and_independent_of_how_points_arrive():
    """Two points in one voxel and one alone: means, normalised normal sum, mean colour, max
    score, visibility; the same cloud when the points come view by view with a compaction
    after every call (``max_rows=1``) as in one call."""
    X = np.array([[0.01, 0.01, 0.01], [0.03, 0.02, 0.01], [0.25, 0.01, 0.01]])
    N = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    C = np.array([[10, 20, 30], [30, 40, 50], [200, 200, 200]], np.uint8)
    S = np.array([2.0, 3.0, 5.0], np.float32)
    V = np.array([4, 1, 1])
    pts, nrm, col, score, offsets, vis = fuse.voxel_merge(X, N, C, S, V, 0.1)
    np.testing.assert_allclose(pts, [[0.02, 0.015, 0.01], [0.25, 0.01, 0.01]], atol=1e-7)
    np.testing.assert_allclose(nrm[0], [0.0, 2**-0.5, 2**-0.5], atol=1e-7)
    np.testing.assert_array_equal(col, [[20, 30, 40], [200, 200, 200]])
    np.testing.assert_array_equal(score, [3.0, 5.0])
    np.testing.assert_array_equal(offsets, [0, 2, 3])
    np.testing.assert_array_equal(vis, [1, 4, 1])  # views of each voxel, in order

    rng = np.random.default_rng(3)
    P = rng.uniform(-1, 1, (5000, 3))
    Nr = rng.normal(size=(5000, 3))
    Cr = rng.integers(0, 256, (5000, 3), dtype=np.uint8)
    Sr = rng.integers(2, 9, 5000).astype(np.float32)
    Vr = rng.integers(0, 7, 5000)
    whole = fuse.voxel_merge(P, Nr, Cr, Sr, Vr, 0.2)
    merge = fuse.VoxelMerge(P.min(axis=0), P.max(axis=0), 0.2, max_rows=1)
    for v in range(7):
        s = Vr == v
        merge.add(P[s], Nr[s], Cr[s], Sr[s], v)
    parts = merge.result()
    assert len(whole[0]) == len(parts[0]) > 100
    for a, b in zip(whole, parts):
        np.testing.assert_allclose(a, b, atol=1e-6)


def test_pycolmap_fusion_on_the_same_maps():
    maps, colours, _ = views_of_plane()
    cloud = fuse.fuse_with_colmap(maps, colours, params_of(min_views=2))
    assert len(cloud.points_xyz) > 500
    assert np.abs(cloud.points_xyz[:, 2]).max() < 2e-3


def test_ply_has_normals_and_colours(tmp_path):
    from tasks.core.o3d import import_open3d

    maps, colours, _ = views_of_plane()
    cloud = fuse.fuse_depth_maps(maps, colours, params_of())
    path = tmp_path / "dense.ply"
    fuse.write_cloud_ply(cloud, path)
    head = path.read_bytes()[:400].decode("ascii", "replace")
    assert "binary_little_endian" in head and "property float nx" in head
    o3d = import_open3d()
    pc = o3d.io.read_point_cloud(str(path))
    assert len(pc.points) == len(cloud.points_xyz) and pc.has_normals() and pc.has_colors()
    assert np.allclose(np.asarray(pc.points), cloud.points_xyz, atol=1e-6)
    assert np.allclose(np.asarray(pc.colors) * 255, cloud.colors, atol=0.6)


def _model_of(maps, cam_from_world) -> SparseModel:
    """A SparseModel of ``maps``' views (W x H, intrinsics K), all registered."""
    n = len(maps)
    return SparseModel(
        names=[m.name for m in maps],
        width=[W] * n,
        height=[H] * n,
        registered=np.ones(n, bool),
        K=np.repeat(K[None], n, 0),
        dist=np.zeros((n, 4)),
        cam_from_world=np.asarray(cam_from_world),
    )


def test_a_fusion_of_no_points_stops_the_run():
    """fuse.points of maps that give no point fails with the reason, not an empty cloud that
    the mesh stage would trip over."""
    from tasks.core.artifacts import ViewSelection

    maps, _, poses = views_of_plane()
    model = _model_of(maps, np.stack(poses))
    selection = ViewSelection(names=model.names)
    assert len(fuse.points_task(params_of(), maps, [], model, selection).points_xyz) > 1000
    with pytest.raises(
        InputError,
        match=r"^fuse\.points: the depth maps fused into 0 points: no pixel of the 3 of 3 depth "
        r"maps that hold depth is agreed on by fuse\.min_views=4 maps within "
        r"fuse\.max_rel_depth=0\.01",
    ):
        fuse.points_task(params_of(min_views=4), maps, [], model, selection)  # 3 maps: never 4
    for dm in maps:
        dm.depth_z_m = np.full_like(dm.depth_z_m, np.nan)
    with pytest.raises(InputError, match=r"0 points: none of the 3 depth maps holds any depth"):
        fuse.points_task(params_of(), maps, [], model, selection)


def test_dense_metrics_in_metres_after_alignment():
    """A model frame at scale 0.5 of the ground truth: distances come out in metres."""
    maps, colours, poses = views_of_plane()
    s = 0.5  # model = 0.5 * ground truth
    model_poses = np.stack([np.hstack([P[:, :3], s * P[:, 3:]]) for P in poses])
    for dm, P in zip(maps, model_poses):
        dm.depth_z_m = dm.depth_z_m * s
        dm.cam_from_world = P
        dm.units = "model"
    cloud = fuse.fuse_depth_maps(maps, colours, params_of())
    n = len(poses)
    model = _model_of(maps, model_poses)
    verts = np.array([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]], np.float64)
    faces = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    meta = DatasetMeta(
        names=model.names,
        width=[W] * n,
        height=[H] * n,
        camera_group=["default"] * n,
        K=np.repeat(K[None], n, 0),
        cam_from_world=np.stack(poses),
        poses_known=True,
        metric=True,
        gt_vertices=verts,
        gt_faces=faces,
        gt_face_object=np.array([0, 0], np.int16),
        gt_objects=[{"name": "floor", "textureless": False}],
        roi_min=[-0.3, -0.3, -0.1],
        roi_max=[0.3, 0.3, 0.1],
    )
    gt_depths = {dm.name: dm.depth_z_m / s for dm in maps}
    m = fuse.dense_metrics(
        cloud, model, meta, maps, gt_depths, params_of(fuse.EVAL_READS, tau_m=0.01)
    )
    assert m["dense.scale_to_gt"] == pytest.approx(2.0)
    assert m["dense.accuracy_median_m"] < 1e-5
    assert m["dense.depth_absrel"] < 1e-5 and m["dense.depth_within_1pct"] == 1.0
    assert m["dense.floor.completeness"] > 0.9 and m["dense.textured.fscore"] > 0.9
    assert m["dense.points"] == len(cloud.points_xyz) and m["dense.tau_m"] == 0.01


# ------------------------------------------------------------------------------------------
# Planners: fake upstream stages (typed outputs of placeholder tasks; nothing runs)
# ------------------------------------------------------------------------------------------

VIEWS = ["a", "b", "c", "d"]


@task("fake.node", version="1")
def _fake(params):  # pragma: no cover - planned, never run
    raise AssertionError("fake tasks are not run")


def _nodes(g, what: str, views=VIEWS) -> dict:
    return {
        v: g.task(_fake, params={"what": what, "view": v}, view=v, label=f"{what}[{v}]")
        for v in views
    }


def _one(g, what: str):
    return g.task(_fake, params={"what": what}, label=what)


def plan_fake_dataset(cfg, g):
    from tasks.core.outputs import DatasetOutput, ViewInput

    gt = cfg["ground_truth"]
    renders = _nodes(g, "render") if gt else {}
    frames = _nodes(g, "depth_frame") if cfg["depth_frames"] else {}
    return DatasetOutput(
        meta=_one(g, "dataset_meta"),
        views={v: ViewInput(name=v, render=renders.get(v)) for v in VIEWS},
        ground_truth=gt,
        renders=renders,
        depth_frames=frames,
    )


def plan_fake_ingest(cfg, g):
    from tasks.core.outputs import IngestOutput

    g.stage("dataset")
    return IngestOutput(images=_nodes(g, "image"), meta=_one(g, "meta"))


def plan_fake_sfm(cfg, g):
    from tasks.core.outputs import SfmOutput

    g.stage("ingest")
    return SfmOutput(
        features={},
        matches=_one(g, "matches"),
        model=_one(g, "model"),
        metrics=_one(g, "sfm_metrics"),
    )


def plan_fake_densify(cfg, g):
    from tasks.core.outputs import DensifyOutput

    g.stage("sfm")
    maps = _nodes(g, "depth_map", VIEWS[:3]) if cfg["depth_maps"] else {}
    return DensifyOutput(selection=_one(g, "selection"), depth_maps=maps)


def plan_fake_depth_camera(cfg, g):
    from tasks.core.outputs import DepthCameraOutput

    return DepthCameraOutput(
        filtered=_nodes(g, "dc_filtered"),
        registrations=_nodes(g, "dc_register"),
        scale=_one(g, "dc_scale"),
        frames=_nodes(g, "dc_frame"),
        metric=not g.configured("sfm"),
    )


def plan_fake_stereo(cfg, g):
    from tasks.core.outputs import StereoOutput

    return StereoOutput(depths=_nodes(g, "stereo_depth", VIEWS[1:]), metrics=_one(g, "st_m"))


def fake_config(fuse_impl: str, fuse_values: dict, *, gt=True, depth_frames=False, **stages):
    here = "tests.tasks.test_fuse"
    cfg = {
        "dataset": {
            "impl": f"{here}:plan_fake_dataset",
            "ground_truth": gt,
            "depth_frames": depth_frames,
        },
        "ingest": {"impl": f"{here}:plan_fake_ingest"},
        "sfm": {"impl": f"{here}:plan_fake_sfm"},
        "densify": {"impl": f"{here}:plan_fake_densify", "depth_maps": True},
        "fuse": {"impl": fuse_impl, **fuse_values},
    }
    for stage, on in stages.items():
        if on is None:
            cfg.pop(stage, None)
        elif on:
            cfg[stage] = {"impl": f"{here}:plan_fake_{stage}"}
    return cfg


def graph(cfg):
    from pipeline.graph import build_graph

    return build_graph(cfg)


def by_label(g) -> dict:
    return {n.label: n for n in g.nodes.values()}


OTHER_VALUES = {
    "method": "colmap",
    "use_depth_camera": "true",
    "use_stereo": "true",
    "voxel_size": 0.0123,
}


def check_declared_values(schema_cls, make_config) -> dict:
    """Every value of ``schema_cls`` is declared by a task of the graph ``make_config(values)``
    plans, or inert; changing a value changes exactly the keys of the tasks that declare it
    and of the tasks downstream of them.  Returns {value: labels of the declaring tasks}."""
    base_values = defaults(schema_cls)
    g0 = graph(make_config(base_values))
    declared = {}
    for key, value in base_values.items():
        g1 = graph(make_config({**base_values, key: other_value(key, value, OTHER_VALUES)}))
        old = set(g0.nodes)
        changed = {n.label for k, n in g1.nodes.items() if k not in old}
        readers = {n.label for n in g1.nodes.values() if f"fuse.{key}" in n.reads}
        declared[key] = readers
        if key in schema_cls.__inert__:
            assert not changed and not readers, (key, changed)
            continue
        # a changed task declares the value or has a changed input
        for k, n in g1.nodes.items():
            if k in old:
                continue
            ups = {u.label for u in n.upstream()}
            assert n.label in readers or ups & changed, (key, n.label)
        # and every declaring task changed (the value is in its key)
        assert readers <= changed, (key, readers - changed)
    return declared


def test_plan_depth_reads_typed_outputs_and_declares_every_value():
    from tasks.core.outputs import FuseOutput

    g = graph(fake_config("tasks.fusion.depth:plan_depth", defaults(fuse.DepthFuseConfig)))
    out = g.stage("fuse")
    assert isinstance(out, FuseOutput) and out.mvs_cloud is None and out.surface is None
    pts, met = out.cloud, out.metrics
    assert pts.name == "fuse.points" and met.name == "dense.metrics"
    assert [n.label for n in pts.inputs["depth_maps"]] == [f"depth_map[{v}]" for v in "abc"]
    assert [n.label for n in pts.inputs["images"]] == [f"image[{v}]" for v in "abc"]
    assert pts.inputs["selection"].label == "selection" and pts.inputs["model"].label == "model"
    assert set(pts.params) == set(fuse.FUSE_READS) and set(met.params) == set(fuse.EVAL_READS)
    assert [n.label for n in met.inputs["renders"]] == [f"render[{v}]" for v in "abc"]
    assert met.inputs["meta"].label == "meta" and met.inputs["cloud"] is pts
    # a dataset without ground truth: no renders to score depth against
    g = graph(
        fake_config("tasks.fusion.depth:plan_depth", defaults(fuse.DepthFuseConfig), gt=False)
    )
    assert "renders" not in g.stage("fuse").metrics.inputs
    declared = check_declared_values(
        fuse.DepthFuseConfig,
        lambda values: fake_config("tasks.fusion.depth:plan_depth", values),
    )
    assert all(declared.values()), declared


def test_plan_depth_needs_depth_maps():
    from pipeline.graph import PlanError

    cfg = fake_config("tasks.fusion.depth:plan_depth", defaults(fuse.DepthFuseConfig))
    cfg["densify"]["depth_maps"] = False
    with pytest.raises(PlanError, match="fuse=depth fuses MVS depth maps.*densify=planesweep"):
        graph(cfg)


# ------------------------------------------------------------------------------------------
# End to end (slow): acceptance numbers on the built-in scene and on the temple
# ------------------------------------------------------------------------------------------

DENSE = ["views=default", "densify=planesweep", "fuse=depth"]


# The indoor scene's dense figures (sfm=colmap, 4 views held out): tests/test_e2e_full.py.


def _temple_cloud(run_dir):
    from pipeline.store import Store
    from tests.conftest import manifest

    man = manifest(run_dir)
    key = next(t["key"] for t in man["tasks"] if t["name"] == "fuse.points")
    return Store(man["config"]["cache"]["root"]).read(key).points_xyz.astype(np.float64)


# Without the region of interest (a 200 s run): benchmarks/temple_roi.py prints the points in
# the box with and without it; the suite checks the roi run (tests/test_e2e_temple.py).
