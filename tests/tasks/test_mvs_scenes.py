"""Generated training scenes for a learned MVS network (training_data=mvsnet): determinism in
(seed, index), variety, ground-truth conventions, no indoor texture, textureless objects, and
the plan (one task per scene, n_scenes in no key)."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from pipeline.graph import GraphBuilder
from pipeline.taskdef import Params
from tasks.core import geometry as geo
from tasks.core.artifacts import MvsTrainingScene
from tasks.core.image import SRGB_TO_LINEAR
from tasks.datasets import indoor
from tasks.datasets import mvs_scenes as M
from tasks.datasets.render import render_view

# small: 160 x 120 with the focal range scaled like the image (same fields of view), 3 views
SMALL = M.resolve_params(
    {
        "width": 160,
        "height": 120,
        "fx_range_px": [112.5, 150.0],
        "views_per_scene": 3,
        "texture_size": 64,
        "sphere_segments": 48,
        "cylinder_segments": 32,
    }
)


def _scene_params(index: int, **over) -> Params:
    """What the engine hands the scene task: its declared values and the index."""
    p = {**SMALL, **over}
    keep = M.BUILD_KEYS + M.RENDER_KEYS
    return Params({**{k: p[k] for k in keep}, "index": index}, "training_data.scene")


@pytest.fixture(scope="module")
def scene0() -> MvsTrainingScene:
    return M._scene_task(_scene_params(0))


def test_same_seed_and_index_give_the_same_scene_and_images(scene0):
    again = M._scene_task(_scene_params(0))
    for name in ("images", "depth_z_m", "K", "cam_from_world", "near_m", "far_m"):
        np.testing.assert_array_equal(getattr(again, name), getattr(scene0, name), err_msg=name)
    assert again.layout == scene0.layout
    a, b = M.build_training_scene(SMALL, 0), M.build_training_scene(SMALL, 0)
    for name in ("gt_vertices", "gt_faces", "face_material", "face_uv", "textures"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.lights == b.lights and a.gt_objects == b.gt_objects


def test_fields_shapes_and_conventions(scene0):
    V, H, W = 3, 120, 160
    assert scene0.names == ["view_00", "view_01", "view_02"]
    assert scene0.images.shape == (V, H, W, 3) and scene0.images.dtype == np.uint8
    assert scene0.depth_z_m.shape == (V, H, W) and scene0.depth_z_m.dtype == np.float32
    assert scene0.K.shape == (V, 3, 3) and scene0.K.dtype == np.float64
    assert scene0.cam_from_world.shape == (V, 4, 4) and scene0.cam_from_world.dtype == np.float64
    np.testing.assert_array_equal(scene0.cam_from_world[:, 3], np.tile([0, 0, 0, 1.0], (V, 1)))
    for R in scene0.cam_from_world[:, :3, :3]:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    K = scene0.K[0]
    assert K[0, 0] == K[1, 1] and 112.5 <= K[0, 0] <= 150.0
    assert (K[0, 2], K[1, 2]) == ((W - 1) / 2, (H - 1) / 2)
    assert scene0.near_m.shape == scene0.far_m.shape == (V,)
    assert scene0.seed == 0 and scene0.index == 0
    json.dumps(scene0.layout)  # plain JSON
    cam = scene0.layout["camera"]
    assert 0.7 <= cam["radius_m"] <= 1.6 and 0.3 <= cam["height_m"] <= 0.8
    assert all(8.0 <= g <= 20.0 for g in cam["gaps_deg"])
    centres = geo.camera_center(scene0.cam_from_world[:, :3])
    np.testing.assert_allclose(np.hypot(centres[:, 0], centres[:, 1]), cam["radius_m"])
    np.testing.assert_allclose(centres[:, 2], cam["height_m"])


def test_every_pixel_has_finite_depth_and_near_is_below_far(scene0):
    assert np.isfinite(scene0.depth_z_m).all()
    assert (scene0.depth_z_m > 0).all()
    assert (0 < scene0.near_m).all() and (scene0.near_m < scene0.far_m).all()
    for d, lo, hi in zip(scene0.depth_z_m, scene0.near_m, scene0.far_m, strict=True):
        assert np.mean(d < lo) == pytest.approx(0.01, abs=0.005)
        assert np.mean(d > hi) <= 0.002


def test_ground_truth_is_consistent_between_views(scene0):
    """View 0's pixels back-projected with their depth and projected into view 1 land where
    view 1's depth says the surface is: pins K, poses and z-depth together."""
    d0, d1 = scene0.depth_z_m[0], scene0.depth_z_m[1]
    K0, K1 = scene0.K[0], scene0.K[1]
    X = geo.backproject_map(d0, K0, scene0.cam_from_world[0, :3]).reshape(-1, 3)
    uv, z = geo.project(K1, scene0.cam_from_world[1, :3], X)
    H, W = d1.shape
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0)
    inside &= uv[:, 1] <= H - 1
    # inverse depth is linear in the image on a plane: interpolate it bilinearly
    inv = cv2.remap(
        (1.0 / d1).astype(np.float32),
        uv[inside, 0].astype(np.float32).reshape(1, -1),
        uv[inside, 1].astype(np.float32).reshape(1, -1),
        interpolation=cv2.INTER_LINEAR,
    ).reshape(-1)
    rel = np.abs(1.0 / inv - z[inside]) / z[inside]
    visible = rel < 0.05  # occluded in view 1 or across a depth edge: farther off
    assert inside.mean() > 0.5 and visible.mean() > 0.8
    assert np.median(rel[visible]) < 1e-3
    # a wrong convention (half a pixel off) is seen
    uv_off = uv[inside] + 0.5
    inv_off = cv2.remap(
        (1.0 / d1).astype(np.float32),
        uv_off[:, 0].astype(np.float32).reshape(1, -1),
        uv_off[:, 1].astype(np.float32).reshape(1, -1),
        interpolation=cv2.INTER_LINEAR,
    ).reshape(-1)
    rel_off = np.abs(1.0 / inv_off - z[inside]) / z[inside]
    assert np.median(rel_off[visible]) > 3 * np.median(rel[visible])


def test_a_different_index_gives_a_different_scene(scene0):
    other = M.build_training_scene(SMALL, 1)
    lay = other.build_params["layout"]
    assert lay["objects"] != scene0.layout["objects"]
    assert lay["camera"] != scene0.layout["camera"]
    ref = M.build_training_scene(SMALL, 0)
    assert not np.array_equal(other.textures[0], ref.textures[0])
    assert M.build_training_scene({**SMALL, "seed": 1}, 0).gt_objects != ref.gt_objects


@pytest.mark.parametrize("index", range(6))
def test_objects_fit_the_disc_without_overlapping(index):
    lay = M.build_training_scene(SMALL, index).build_params["layout"]
    objs = lay["objects"]
    assert 3 <= len(objs) <= 8
    disc = SMALL["placement_radius_m"]
    for i, a in enumerate(objs):
        assert a["shape"] in ("box", "cylinder", "sphere")
        ext = a["size_m"] if a["shape"] == "box" else [2 * a["size_m"][0]]
        assert all(0.0 < e <= 0.40 for e in ext)
        assert math.hypot(*a["center_m"][:2]) + a["footprint_radius_m"] <= disc + 1e-9
        for b in objs[i + 1 :]:
            gap = math.hypot(
                a["center_m"][0] - b["center_m"][0], a["center_m"][1] - b["center_m"][1]
            )
            assert gap >= a["footprint_radius_m"] + b["footprint_radius_m"]
    # cameras outside the disc, inside the room
    assert lay["camera"]["radius_m"] > disc
    assert min(lay["room"]["half_size_m"]) > lay["camera"]["radius_m"]


def test_no_training_texture_is_an_indoor_texture():
    size = 64
    ours = np.concatenate([M.build_training_scene(SMALL, i).textures for i in range(8)])
    for seed in (0, 1):
        theirs = indoor._make_textures(size, seed=seed)
        same = [
            (i, j) for i, a in enumerate(ours) for j, b in enumerate(theirs) if np.array_equal(a, b)
        ]
        assert not same, f"training textures equal indoor textures (seed {seed}): {same}"


def test_textureless_objects_are_uniform():
    p = {**SMALL, "textureless_fraction": 1.0}
    scene = M.build_training_scene(p, 2)
    objs = scene.gt_objects
    assert objs and all(o["textureless"] for o in objs)
    for o in objs:  # the texture itself: one colour, not grey
        tex = scene.textures[o["material"]]
        assert (tex == tex[0, 0]).all() and len(set(tex[0, 0].tolist())) > 1
    # rendered: a Lambertian surface under white light keeps its albedo's chromaticity
    rp = M.check_render_params(p)
    seen = 0
    for i in range(len(scene.names)):
        rv = render_view(scene, i, rp, partner=False)
        for o in objs:
            px = SRGB_TO_LINEAR[rv.rgb[rv.object_id == o["index"]]].astype(np.float64)
            px = px[(px.sum(1) > 0.05) & (px.max(1) < 0.99)]  # not dark, not clipped
            if len(px) < 20:
                continue
            chroma = px / px.sum(1, keepdims=True)
            assert chroma.std(0).max() < 0.01, (i, o["name"], chroma.std(0))
            seen += 1
    assert seen


def test_a_textured_object_is_not_uniform():
    p = {**SMALL, "textureless_fraction": 0.0}
    scene = M.build_training_scene(p, 2)
    assert not any(o["textureless"] for o in scene.gt_objects)
    for o in scene.gt_objects:
        assert scene.textures[o["material"]].std() > 2.0


def _plan(**over):
    cfg = {**M.resolve_params(over), "impl": "tasks.datasets.mvs_scenes:plan_mvs_scenes"}
    g = GraphBuilder(config={"training_data": cfg})
    return g.stage("training_data")


def test_one_task_per_scene_and_n_scenes_enters_no_key():
    a, b = _plan(n_scenes=3), _plan(n_scenes=12)
    assert list(a.scenes) == ["scene_0000", "scene_0001", "scene_0002"]
    assert list(b.scenes)[-1] == "scene_0011"
    for name, node in a.scenes.items():
        assert b.scenes[name].key == node.key
        assert node.params["index"] == int(name.split("_")[1])
        assert "n_scenes" not in node.params
        assert node.view == name
    assert len({n.key for n in b.scenes.values()}) == 12
    # the contact sheet: the first 8 scenes at most
    assert [n.key for n in a.preview.inputs["scenes"]] == [n.key for n in a.scenes.values()]
    assert len(b.preview.inputs["scenes"]) == 8
    assert _plan(n_scenes=9).preview.key == b.preview.key
    # a build value changes every scene's key
    c = _plan(n_scenes=3, seed=5)
    assert all(c.scenes[n].key != a.scenes[n].key for n in a.scenes)


def test_planner_refuses_bad_values():
    from pipeline.artifacts import InputError

    with pytest.raises(InputError, match="n_scenes"):
        _plan(n_scenes=0)
    with pytest.raises(InputError, match="texture_size"):
        _plan(texture_size=100)
    with pytest.raises(InputError, match="placement_radius_m"):
        _plan(placement_radius_m=0.8)


def test_preview_sheet(scene0, tmp_path):
    art = M._preview_task(Params({}, "training_data.preview"), scenes=[scene0, scene0, scene0])
    tw, th = M.PREVIEW_TILE
    assert art.rgb.shape == (2 * th, 4 * tw, 3)
    out = M.export_preview(art, tmp_path)
    assert out == {"training_data_preview": "training_data/preview.png"}
    img = cv2.imread(str(tmp_path / "training_data" / "preview.png"))
    assert img.shape == art.rgb.shape


# ----------------------------------------------------------------------------- dataset=generated


def test_generated_dataset_plans_an_unseen_scene_with_known_poses_and_ground_truth(tmp_path):
    from pipeline.artifacts import InputError
    from tasks.datasets import generated as G
    from tests.tasks.planning import run_node

    over = {k: SMALL[k] for k in ("width", "height", "fx_range_px", "views_per_scene")}
    over |= {"texture_size": 32, "sphere_segments": 32, "cylinder_segments": 16, "n_views": 6}
    cfg = {**G.resolve_params(over), "impl": "tasks.datasets.generated:plan_generated"}
    assert cfg["scene_index"] == 100000 and G.resolve_params()["n_views"] == 12
    ds = GraphBuilder(config={"dataset": cfg}).stage("dataset")
    names = [f"view_{i:03d}" for i in range(6)]
    assert list(ds.views) == names and list(ds.renders) == names and ds.ground_truth
    assert not ds.stereo_partners  # no stereo stage configured
    scene = run_node(ds.meta)
    assert scene.poses_known and scene.metric and scene.calibration_fixed
    assert scene.names == names and scene.width == [160] * 6 and scene.height == [120] * 6
    assert scene.K.shape == (6, 3, 3) and scene.cam_from_world.shape == (6, 3, 4)

    # the first views_per_scene cameras are the training scene's; the arc goes on the same
    # way, every gap in the training range, the same radius and height, looking at the target
    train = M.build_training_scene({**SMALL, **over}, 100000)
    np.testing.assert_array_equal(scene.cam_from_world[:3], train.cam_from_world)
    np.testing.assert_array_equal(scene.K[0], train.K[0])
    cam = scene.build_params["layout"]["camera"]
    steps = np.diff(cam["azimuth_deg"])
    assert np.all(np.sign(steps) == np.sign(steps[0]))
    assert np.all((np.abs(steps) >= 8.0) & (np.abs(steps) <= 20.0))
    R, t = scene.cam_from_world[:, :, :3], scene.cam_from_world[:, :, 3]
    centres = -np.einsum("nji,nj->ni", R, t)
    np.testing.assert_allclose(np.hypot(centres[:, 0], centres[:, 1]), cam["radius_m"])
    np.testing.assert_allclose(centres[:, 2], cam["height_m"])
    for i in range(6):
        uv, _ = geo.project(scene.K[i], scene.cam_from_world[i], np.asarray([cam["target_m"]]))
        np.testing.assert_allclose(uv[0], [79.5, 59.5], atol=1e-6)
    # the room, objects and textures do not depend on n_views
    more = G.build_generated_scene({**cfg, "n_views": 8})
    np.testing.assert_array_equal(more.gt_vertices, scene.gt_vertices)
    np.testing.assert_array_equal(more.textures, scene.textures)
    np.testing.assert_array_equal(more.cam_from_world[:6], scene.cam_from_world)

    # ground truth: named objects with their textureless flags, the roi around them
    objs = scene.gt_objects
    assert [o["name"] for o in objs] == [f"{o['shape']}_{k}" for k, o in enumerate(objs)]
    assert [o["textureless"] for o in objs] == [o["textureless"] for o in train.gt_objects]
    fo = np.asarray(scene.gt_face_object)
    obj_v = scene.gt_vertices[np.unique(scene.gt_faces[fo >= 0])]
    lo, hi = np.asarray(scene.roi_min), np.asarray(scene.roi_max)
    assert np.all(obj_v >= lo) and np.all(obj_v <= hi) and lo[2] < 0.0 < hi[2]
    assert scene.scene_extent_m == pytest.approx(float(np.linalg.norm(hi - lo)))
    room_faces = scene.gt_faces[fo < 0]  # no ground or wall face lies inside: the objects
    corners = scene.gt_vertices[room_faces]  # are the dense metrics' reference surface
    assert not np.any(np.all((corners >= lo) & (corners <= hi), axis=(1, 2)))

    # a render: ground-truth depth everywhere, the simulated depth camera at depth_scale
    rv = run_node(ds.renders["view_002"], scene=scene)
    assert rv.rgb.shape == (120, 160, 3) and np.isfinite(rv.depth_z_m).all()
    assert rv.depth_z_m.min() > 0.1
    assert (scene.depth_width, scene.depth_height) == (80, 60)

    out = G.export_ground_truth(scene, tmp_path)
    assert (tmp_path / out["ground_truth_mesh"]).stat().st_size > 0
    doc = json.loads((tmp_path / out["ground_truth"]).read_text())
    assert [o["name"] for o in doc["objects"]] == [o["name"] for o in objs]
    assert list(doc["cameras"]) == names

    with pytest.raises(InputError, match="dataset.texture_size"):
        GraphBuilder(config={"dataset": {**cfg, "texture_size": 100}}).stage("dataset")
    with pytest.raises(InputError, match="dataset.n_views"):
        GraphBuilder(config={"dataset": {**cfg, "n_views": 1}}).stage("dataset")
