"""The built-in indoor scene: geometry, cameras, stereo, depth camera, ground truth, texture."""

from __future__ import annotations

import dataclasses
import json
import math

import cv2
import numpy as np
import pytest

from pipeline.graph import GraphBuilder
from pipeline.taskdef import Params
from tasks.core import geometry as g
from tasks.core.o3d import import_open3d
from tasks.datasets import indoor as S
from tasks.datasets import render as R

SMALL = S.resolve_params(
    {"n_views": 2, "width": 160, "height": 120, "fx": 131.25, "fy": 131.25, "texture_size": 64}
)
PARAMS = S.resolve_params()  # the defaults, as a run passes them


@pytest.fixture(scope="module")
def scene():
    return S.build_indoor_scene(S.resolve_params({"n_views": 3}))


@pytest.fixture(scope="module")
def view0(scene):
    return S.render_view(scene, 0, PARAMS)


@pytest.fixture(scope="module")
def raycaster(scene):
    o3d = import_open3d()
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(
        o3d.core.Tensor(scene.gt_vertices.astype(np.float32)),
        o3d.core.Tensor(scene.gt_faces.astype(np.uint32)),
    )
    return o3d, rs


def _gt_depth(raycaster, K, pose, width, height):
    """(H, W) z-depth and (H, W) |cos| between ray and face normal, by ray casting."""
    o3d, rs = raycaster
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        intrinsic_matrix=o3d.core.Tensor(g.k_to_colmap(K)),
        extrinsic_matrix=o3d.core.Tensor(np.vstack([pose, [0, 0, 0, 1]])),
        width_px=width,
        height_px=height,
    )
    ans = rs.cast_rays(rays)
    d = rays.numpy()[..., 3:]
    cos = np.abs((d * ans["primitive_normals"].numpy()).sum(-1)) / np.linalg.norm(d, axis=-1)
    return ans["t_hit"].numpy(), cos


def _valid_pixels(depth, step=1):
    uv = g.pixel_grid(depth.shape[1], depth.shape[0])[::step, ::step].reshape(-1, 2)
    z = depth[::step, ::step].reshape(-1).astype(np.float64)
    ok = np.isfinite(z)
    return uv[ok], z[ok]


# ----------------------------------------------------------------------------- depth


def test_view_shapes_and_types(scene, view0):
    assert view0.name == "view_000"
    assert view0.rgb.shape == (480, 640, 3) and view0.rgb.dtype == np.uint8
    assert view0.rgb_right.shape == (480, 640, 3) and view0.rgb_right.dtype == np.uint8
    assert view0.depth_z_m.shape == (480, 640) and view0.depth_z_m.dtype == np.float32
    assert view0.depth_camera_mm.shape == (240, 320) and view0.depth_camera_mm.dtype == np.uint16
    assert view0.object_id.shape == (480, 640) and view0.object_id.dtype == np.int16
    assert set(np.unique(view0.object_id)) == {-1, 0, 1, 2, 3}  # all objects in view
    assert np.isfinite(view0.depth_z_m).all()  # closed room: every ray hits
    np.testing.assert_array_equal(view0.cam_from_world, scene.cam_from_world[0])


def test_depth_is_z_depth_on_the_mesh(scene, view0, raycaster):
    o3d, rs = raycaster
    K, pose = scene.K[0], scene.cam_from_world[0]
    uv, z = _valid_pixels(view0.depth_z_m, step=3)
    pts = g.backproject(K, pose, uv, z)
    dist = rs.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    assert dist.max() < 3e-4, dist.max()
    # the same numbers read as ray length would leave the points off the mesh
    rays = np.hstack([uv, np.ones((len(uv), 1))]) @ np.linalg.inv(K).T
    wrong = g.backproject(K, pose, uv, z / np.linalg.norm(rays, axis=1))
    assert rs.compute_distance(o3d.core.Tensor(wrong.astype(np.float32))).numpy().max() > 0.01
    # floor pixels are at z = 0, table-top pixels at the table height
    under_table = (np.abs(pts[:, 0]) < 0.55) & (np.abs(pts[:, 1]) < 0.4)
    floor = (pts[:, 2] < 0.05) & (np.abs(pts[:, :2]).max(1) < 2.45) & ~under_table
    room = view0.object_id[::3, ::3].reshape(-1) == -1
    top = room & (np.abs(pts[:, 2] - scene.table_top_z_m) < 0.01)
    top &= (np.abs(pts[:, 0]) < 0.45) & (np.abs(pts[:, 1]) < 0.3)
    assert floor.sum() > 1000 and top.sum() > 1000
    assert np.abs(pts[floor, 2]).max() < 2e-4
    assert np.abs(pts[top, 2] - 0.75).max() < 2e-4


def test_projection_of_box_top_centre(scene, view0):
    box = next(o for o in scene.gt_objects if o["name"] == "box")
    top = np.array([[box["center_m"][0], box["center_m"][1], 0.75 + 0.15]])
    K, pose = scene.K[0], scene.cam_from_world[0]
    uv, z = g.project(K, pose, top)
    u, v = np.round(uv[0]).astype(int)
    assert 0 <= u < 640 and 0 <= v < 480 and z[0] > 0
    assert view0.object_id[v, u] == box["index"]
    d = float(view0.depth_z_m[v, u])
    assert abs(d - z[0]) < 5e-3  # at most half a pixel away on the tilted top face
    p = g.backproject(K, pose, np.array([[u, v]], float), np.array([d]))[0]
    assert abs(p[2] - 0.90) < 2e-4
    assert np.linalg.norm(p[:2] - top[0, :2]) < 3e-3


def test_gt_object_ids_match_depth(scene, view0):
    K, pose = scene.K[0], scene.cam_from_world[0]
    for obj in scene.gt_objects:
        mask = view0.object_id == obj["index"]
        vv, uu = np.nonzero(mask)
        pts = g.backproject(K, pose, np.stack([uu, vv], 1).astype(float), view0.depth_z_m[mask])
        lo = np.array(obj["center_m"]) - np.array(obj["dims_m"]) / 2 - 1e-3
        hi = np.array(obj["center_m"]) + np.array(obj["dims_m"]) / 2 + 1e-3
        assert ((pts >= lo) & (pts <= hi)).all(), obj["name"]


# ----------------------------------------------------------------------------- stereo


def _stereo_error(view, K, baseline, z_right):
    depth = view.depth_z_m
    h, w = depth.shape
    grid = g.pixel_grid(w, h)
    ur = (grid[..., 0] - K[0, 0] * baseline / depth).astype(np.float32)
    vr = grid[..., 1].astype(np.float32)
    # visible in the right view: its own depth at both neighbouring columns agrees
    c0 = np.clip(np.floor(ur).astype(int), 0, w - 1)
    c1 = np.clip(c0 + 1, 0, w - 1)
    rows = np.arange(h)[:, None]
    ok = (ur >= 1) & (ur <= w - 2)
    ok &= np.abs(z_right[rows, c0] - depth) < 5e-3
    ok &= np.abs(z_right[rows, c1] - depth) < 5e-3
    left = cv2.cvtColor(view.rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    right = cv2.cvtColor(view.rgb_right, cv2.COLOR_RGB2GRAY).astype(np.float32)
    warped = cv2.remap(right, ur, vr, cv2.INTER_LINEAR)
    return float(np.abs(warped - left)[ok].mean()), int(ok.sum())


def test_the_partner_alone_is_the_views_partner_and_a_view_without_it_is_the_same_view(
    scene, view0
):
    from tasks.datasets.render import render_partner

    np.testing.assert_array_equal(render_partner(scene, 0, PARAMS), view0.rgb_right)
    alone = S.render_view(scene, 0, PARAMS, partner=False)
    assert alone.rgb_right.shape == (0, 0, 3)
    np.testing.assert_array_equal(alone.rgb, view0.rgb)
    np.testing.assert_array_equal(alone.cam_from_world_right, view0.cam_from_world_right)


def test_stereo_partner_is_rectified_with_the_baseline(scene, view0, raycaster):
    K, pose = scene.K[0], scene.cam_from_world[0]
    pr = view0.cam_from_world_right
    np.testing.assert_allclose(pr[:, :3], pose[:, :3])
    centre_shift = g.camera_center(pr) - g.camera_center(pose)
    np.testing.assert_allclose(centre_shift, 0.10 * pose[0, :3], atol=1e-12)
    z_right, _ = _gt_depth(raycaster, K, pr, 640, 480)
    err, n = _stereo_error(view0, K, 0.10, z_right)
    err_wrong, _ = _stereo_error(view0, K, 0.09, z_right)
    assert n > 150_000
    assert err < 3.0, err
    assert err_wrong > 2 * err, (err, err_wrong)


# ----------------------------------------------------------------------------- depth camera


def test_depth_camera_model(scene, view0, raycaster):
    Kd = scene.K_depth
    assert (scene.depth_width, scene.depth_height) == (320, 240)
    np.testing.assert_allclose(Kd, g.intrinsics(262.5, 262.5, 159.5, 119.5))
    z_gt, cos = _gt_depth(raycaster, Kd, scene.cam_from_world[0], 320, 240)
    mm = view0.depth_camera_mm
    present = mm > 0
    z = mm.astype(np.float64) / 1000.0
    # unit: millimetres
    assert abs(np.median(z[present] / z_gt[present]) - 1.0) < 1e-3
    sigma = 0.0005 + 0.0015 * z_gt**2
    res = z - z_gt
    assert (np.abs(res[present]) < 5 * sigma[present] + 0.0006).all()
    # noise grows with depth, about as modelled
    near = present & (z_gt < 1.4)
    far = present & (z_gt > 2.8)
    assert near.sum() > 2000 and far.sum() > 2000
    std_near, std_far = res[near].std(), res[far].std()
    assert std_far > 2.5 * std_near, (std_near, std_far)
    assert 0.7 < std_far / np.sqrt(np.mean(sigma[far] ** 2 + 1 / 12e6)) < 1.3
    # holes at grazing angles, random dropouts elsewhere
    grazing = cos < math.cos(math.radians(75.0))
    assert grazing.sum() > 20
    assert not present[grazing].any()
    regular = ~grazing & (z_gt > 0.2) & (z_gt < 6.0)
    dropout = 1.0 - present[regular].mean()
    assert 0.008 < dropout < 0.025, dropout


# ----------------------------------------------------------------------------- ground truth


def test_ground_truth_numbers(scene):
    objs = {o["name"]: o for o in scene.gt_objects}
    assert list(objs) == ["box", "cylinder", "sphere", "block"]
    assert objs["box"]["dims_m"] == [0.30, 0.20, 0.15]
    assert objs["block"]["dims_m"] == [0.12, 0.10, 0.08]
    assert objs["cylinder"]["dims_m"] == [0.12, 0.12, 0.20]
    assert objs["sphere"]["dims_m"] == [0.16, 0.16, 0.16]
    assert [o["textureless"] for o in objs.values()] == [False, False, False, True]
    r = 0.08
    assert objs["sphere"]["volume_m3"] == pytest.approx(4 / 3 * math.pi * r**3, rel=1e-12)
    assert objs["sphere"]["area_m2"] == pytest.approx(4 * math.pi * r**2, rel=1e-12)
    assert objs["cylinder"]["volume_m3"] == pytest.approx(math.pi * 0.06**2 * 0.2, rel=1e-12)
    assert objs["box"]["volume_m3"] == pytest.approx(0.3 * 0.2 * 0.15, rel=1e-12)
    boxes = []
    for obj in scene.gt_objects:
        faces = scene.gt_faces[scene.gt_face_object == obj["index"]]
        area, volume = S.mesh_area_volume(scene.gt_vertices, faces)
        assert area == pytest.approx(obj["mesh_area_m2"], rel=1e-12)
        assert volume == pytest.approx(obj["mesh_volume_m3"], rel=1e-12)
        assert volume == pytest.approx(obj["volume_m3"], rel=2e-3), obj["name"]
        assert area == pytest.approx(obj["area_m2"], rel=2e-3), obj["name"]
        v = scene.gt_vertices[np.unique(faces)]
        np.testing.assert_allclose(v.max(0) - v.min(0), obj["dims_m"], atol=1e-12)
        assert v[:, 2].min() == pytest.approx(0.75, abs=1e-12)  # standing on the table top
        np.testing.assert_allclose((v.max(0) + v.min(0)) / 2, obj["center_m"], atol=1e-12)
        boxes.append((v.min(0), v.max(0)))
    for i in range(len(boxes)):  # no two objects' bounding boxes overlap
        for j in range(i + 1, len(boxes)):
            assert np.any((boxes[i][1] < boxes[j][0]) | (boxes[j][1] < boxes[i][0]))
    assert scene.scene_extent_m == pytest.approx(math.sqrt(1.0**2 + 0.7**2 + 0.95**2))


def test_dataset_meta(scene):
    n = 3
    assert scene.names == ["view_000", "view_001", "view_002"]
    assert scene.width == [640] * n and scene.height == [480] * n
    assert scene.camera_group == ["default"] * n
    assert scene.poses_known and scene.metric and scene.calibration_fixed
    assert scene.source == "built-in indoor scene"
    np.testing.assert_allclose(scene.K, np.repeat(g.intrinsics(525, 525, 319.5, 239.5)[None], n, 0))
    assert scene.cam_from_world.shape == (n, 3, 4)
    for pose in scene.cam_from_world:
        R = pose[:, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        c = g.camera_center(pose)
        assert 0.95 < np.hypot(c[0], c[1]) < 1.05 and 1.15 < c[2] < 1.35
        # looks at the table centre, image up = world up
        uv, z = g.project(scene.K[0], pose, np.array([[0, 0, 0.80], [0, 0, 1.0]]))
        np.testing.assert_allclose(uv[0], [319.5, 239.5], atol=1e-6)
        assert uv[1, 1] < uv[0, 1]
    assert scene.gt_faces.dtype == np.int32 and scene.gt_face_object.dtype == np.int16
    assert scene.textures.dtype == np.uint8 and scene.textures.shape[1:] == (1024, 1024, 3)
    # artifact rule: numpy arrays or plain JSON data only
    for f in dataclasses.fields(scene):
        value = getattr(scene, f.name)
        if not isinstance(value, np.ndarray):
            assert json.loads(json.dumps(value)) == value, f.name


def test_ply_export_and_json(scene, tmp_path):
    o3d = import_open3d()
    path = S.write_gt_mesh_ply(scene, tmp_path / "gt.ply")
    mesh = o3d.io.read_triangle_mesh(str(path))
    np.testing.assert_allclose(np.asarray(mesh.vertices), scene.gt_vertices, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(mesh.triangles), scene.gt_faces)
    doc = json.loads(json.dumps(S.gt_objects_json(scene)))
    assert [o["name"] for o in doc["objects"]] == ["box", "cylinder", "sphere", "block"]
    assert doc["scene_extent_m"] == scene.scene_extent_m


# ----------------------------------------------------------------------------- params, seeds


def test_determinism_and_seed():
    a = S.build_indoor_scene(SMALL)
    b = S.build_indoor_scene(SMALL)
    c = S.build_indoor_scene({**SMALL, "seed": 1})
    np.testing.assert_array_equal(a.textures, b.textures)
    va, vb, vc = (S.render_view(s, 1, PARAMS) for s in (a, b, c))
    for f in ("rgb", "rgb_right", "depth_z_m", "depth_camera_mm", "object_id"):
        np.testing.assert_array_equal(getattr(va, f), getattr(vb, f))
    np.testing.assert_array_equal(va.depth_z_m, vc.depth_z_m)  # same geometry
    assert (va.depth_camera_mm != vc.depth_camera_mm).mean() > 0.3  # different noise
    assert not np.array_equal(va.rgb, vc.rgb)  # different texture noise
    v0 = S.render_view(a, 0, PARAMS)
    assert (v0.depth_camera_mm != va.depth_camera_mm).any()  # per-view noise


def test_bad_params():
    with pytest.raises(ValueError, match="n_veiws"):
        S.resolve_params({"n_veiws": 3})
    with pytest.raises(ValueError, match="texture_size=100"):
        S.resolve_params({"texture_size": 100})
    small = S.build_indoor_scene(SMALL)
    with pytest.raises(ValueError, match="index=2"):
        S.render_view(small, 2, PARAMS)
    with pytest.raises(ValueError, match="supersample=0"):
        S.render_view(small, 0, {**PARAMS, "supersample": 0})
    # nothing is filled in: a value missing from the params is an error, not its default
    with pytest.raises(KeyError, match="lod_bias"):
        S.render_view(small, 0, {k: v for k, v in PARAMS.items() if k != "lod_bias"})
    with pytest.raises(KeyError, match="n_views"):
        S.build_indoor_scene({k: v for k, v in SMALL.items() if k != "n_views"})


def test_build_and_render_keys_split_the_values():
    assert list(S.BUILD_KEYS) + list(S.MARKER_KEYS) + list(R.RENDER_KEYS) == list(S.DEFAULT_PARAMS)
    assert R.RENDER_KEYS == S.RENDER_KEYS


def test_plan_declares_one_scene_and_one_render_per_view():
    def plan(**dataset):
        cfg = {"dataset": {"impl": "tasks.datasets.indoor:plan_indoor", **PARAMS, **dataset}}
        g = GraphBuilder(config=cfg)
        return g, g.stage("dataset")

    g, out = plan(n_views=3)
    assert out.ground_truth and list(out.views) == ["view_000", "view_001", "view_002"]
    assert all(v.render is out.renders[n] and v.path is None for n, v in out.views.items())
    assert [n.label for n in out.renders.values()] == [
        f"dataset.render[view_00{i}]" for i in range(3)
    ]
    assert [n.view for n in out.renders.values()] == list(out.views)
    assert set(out.meta.reads) == {f"dataset.{k}" for k in S.BUILD_KEYS}
    assert out.renders["view_001"].params["index"] == 1
    # a render value re-renders the views, the scene stays; a build value changes both
    _, shadows = plan(n_views=3, shadows=False)
    assert shadows.meta.key == out.meta.key
    assert all(shadows.renders[n].key != out.renders[n].key for n in out.views)
    # the tasks, run as the engine does (only their declared values), give the plain functions'
    # results
    _, small = plan(**{k: SMALL[k] for k in S.BUILD_KEYS})
    built = small.meta.fn(Params(small.meta.params, "dataset.scene"))
    node = small.renders["view_001"]
    rendered = node.fn(Params(node.params, node.label), scene=built)
    direct = S.render_view(built, 1, PARAMS)  # with its partner
    np.testing.assert_array_equal(rendered.rgb, direct.rgb)
    assert rendered.rgb_right.size == 0  # the partner is stereo's task, below
    np.testing.assert_array_equal(built.textures, S.build_indoor_scene(SMALL).textures)
    # without stereo no partner is planned; with it, one per view, beside the same renders
    assert not out.stereo_partners and not any("render_right" in lb for lb in g.labels)
    cfg = {"dataset": {"impl": "tasks.datasets.indoor:plan_indoor", **PARAMS, "n_views": 3}}
    with_stereo = GraphBuilder(config={**cfg, "stereo": {"impl": "x:y"}}).stage("dataset")
    assert [n.label for n in with_stereo.stereo_partners.values()] == [
        f"dataset.render_right[view_00{i}]" for i in range(3)
    ]
    assert [n.key for n in with_stereo.renders.values()] == [n.key for n in out.renders.values()]
    # the partner task of the small scene, run as the engine does
    g_small = GraphBuilder(
        config={
            "dataset": {
                "impl": "tasks.datasets.indoor:plan_indoor",
                **PARAMS,
                **{k: SMALL[k] for k in S.BUILD_KEYS},
            },
            "stereo": {"impl": "x:y"},
        }
    )
    right = g_small.stage("dataset").stereo_partners["view_001"]
    assert right.inputs["scene"].key == small.meta.key and right.key != node.key
    partner = right.fn(Params(right.params, right.label), scene=built)
    np.testing.assert_array_equal(partner.rgb, direct.rgb_right)
    _, seed = plan(n_views=3, seed=5)
    assert (
        seed.meta.key != out.meta.key
        and seed.renders["view_000"].key != out.renders["view_000"].key
    )


# ----------------------------------------------------------------------------- texture


def test_sift_features_and_textureless_block(scene, view0):
    gray = cv2.cvtColor(view0.rgb, cv2.COLOR_RGB2GRAY)
    keypoints = cv2.SIFT_create().detect(gray, None)
    assert len(keypoints) > 1500, len(keypoints)
    f = gray.astype(np.float32)
    local_std = np.sqrt(np.maximum(cv2.blur(f * f, (5, 5)) - cv2.blur(f, (5, 5)) ** 2, 0))
    kernel = np.ones((7, 7), np.uint8)
    block = cv2.erode((view0.object_id == 3).astype(np.uint8), kernel) > 0
    box = cv2.erode((view0.object_id == 0).astype(np.uint8), kernel) > 0
    assert block.sum() > 300 and box.sum() > 300
    assert np.median(local_std[block]) < 1.0, np.median(local_std[block])
    assert np.median(local_std[box]) > 5.0, np.median(local_std[box])
