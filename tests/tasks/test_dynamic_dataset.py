"""The built-in dynamic scene: object motions, camera path, renders of the moved scene, the
shared texture state, bad values, the plan."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from pipeline.artifacts import InputError
from pipeline.graph import GraphBuilder
from pipeline.store import Store
from pipeline.taskdef import Params
from tasks.core import geometry as g
from tasks.datasets import dynamic as D
from tasks.datasets import indoor, render

N = 5  # frames of the small sequence
SMALL = D.resolve_params({"width": 160, "height": 120, "texture_size": 64, "n_frames": N})
BOX, CYLINDER, SPHERE, BLOCK = 0, 1, 2, 3


@pytest.fixture(scope="module")
def scene():
    return indoor.build_indoor_scene(D.scene_params(SMALL))


@pytest.fixture(scope="module")
def dyn(scene):
    return D.build_dynamic_scene(SMALL, scene)


@pytest.fixture(scope="module")
def views(scene, dyn):
    return [D.render_frame(scene, dyn, i, SMALL) for i in range(N)]


def _parts(dyn):
    fo, faces = dyn.gt_face_object, dyn.gt_faces
    return {k: np.unique(faces[fo == k]) for k in range(-1, len(dyn.gt_objects))}


def _apply(T, X):
    return X @ T[:3, :3].T + T[:3, 3]


# ----------------------------------------------------------------------------- motion


def test_static_part_stays_and_moving_objects_follow_object_pose(dyn):
    parts = _parts(dyn)
    v0 = np.asarray(dyn.gt_vertices)
    np.testing.assert_array_equal(D.frame_vertices(dyn, 0), v0)  # frame 0: the indoor mesh
    for t in range(1, N):
        vt = D.frame_vertices(dyn, t)
        np.testing.assert_array_equal(vt[parts[-1]], v0[parts[-1]])  # room and table
        np.testing.assert_array_equal(vt[parts[BLOCK]], v0[parts[BLOCK]])  # the block stays
        for k in (BOX, CYLINDER, SPHERE):
            T = D.object_pose(dyn, k, t)
            np.testing.assert_allclose(vt[parts[k]], _apply(T, v0[parts[k]]), rtol=0, atol=1e-12)
            assert np.abs(vt[parts[k]] - v0[parts[k]]).max() > 1e-3  # it moved
    np.testing.assert_array_equal(D.object_pose(dyn, SPHERE, 0), np.eye(4))


def test_the_box_slides_at_its_speed(dyn):
    v, deg, fps = SMALL["slide_speed_mps"], SMALL["slide_dir_deg"], SMALL["fps"]
    d = np.array([math.cos(math.radians(deg)), math.sin(math.radians(deg)), 0.0])
    start = np.asarray(dyn.gt_objects[BOX]["center_m"])
    box = _parts(dyn)[BOX]
    for t in range(N):
        T = D.object_pose(dyn, BOX, t)
        np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-15)  # no rotation
        expected = start + v * t / fps * d
        np.testing.assert_allclose(_apply(T, start[None])[0], expected, atol=1e-12)
        np.testing.assert_allclose(dyn.gt_objects[BOX]["centers_m"][t], expected, atol=1e-12)
        moved = D.frame_vertices(dyn, t)[box]
        np.testing.assert_allclose((moved.min(0) + moved.max(0)) / 2, expected, atol=1e-12)
        assert moved[:, 2].min() == pytest.approx(indoor.TABLE_TOP_Z_M, abs=1e-12)  # on the top


@pytest.mark.parametrize("direction", [0.0, -30.0])
def test_the_sphere_rolls_without_slipping(direction):
    p = D.resolve_params({"roll_dir_deg": direction, "n_frames": N})
    m = D.object_motions(p)[SPHERE]
    r, v, fps = 0.08, p["roll_speed_mps"], p["fps"]
    d = np.array([math.cos(math.radians(direction)), math.sin(math.radians(direction)), 0.0])
    c0 = np.asarray(m["center_m"])
    assert c0[2] == pytest.approx(indoor.TABLE_TOP_Z_M + r)
    for t in range(1, N):
        T = D.object_pose(p, SPHERE, t)
        dist = v * t / fps
        np.testing.assert_allclose(_apply(T, c0[None])[0], c0 + dist * d, atol=1e-12)
        # the angle is the distance over the radius, about the horizontal axis z x d
        assert g.rotation_angle_deg(T[:3, :3]) == pytest.approx(math.degrees(dist / r), abs=1e-9)
        axis = np.cross([0.0, 0.0, 1.0], d)
        np.testing.assert_allclose(T[:3, :3] @ axis, axis, atol=1e-12)
        # the contact point (the material point under the centre now) has zero velocity; the
        # top moves at twice the centre's speed
        h = 1e-4
        for height, speed in ((-r, 0.0), (r, 2 * v)):
            now = _apply(T, c0[None])[0] + [0.0, 0.0, height]
            X = _apply(np.linalg.inv(T), now[None])  # the material point, frame 0
            a = _apply(D.object_pose(p, SPHERE, t - h * fps), X)[0]
            b = _apply(D.object_pose(p, SPHERE, t + h * fps), X)[0]
            np.testing.assert_allclose((b - a) / (2 * h), speed * d, atol=1e-6)


def test_the_cylinder_turns_about_its_axis(dyn):
    m = dyn.gt_objects[CYLINDER]
    axis_pts = np.array([[*m["center_m"][:2], z] for z in (0.75, 0.95)])
    rate = SMALL["turn_rate_dps"]
    for t in range(1, N):
        T = D.object_pose(dyn, CYLINDER, t)
        np.testing.assert_allclose(_apply(T, axis_pts), axis_pts, atol=1e-12)
        assert g.rotation_angle_deg(T[:3, :3]) == pytest.approx(rate * t / SMALL["fps"])
        np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1.0], [0, 0, 1.0], atol=1e-12)


def test_motion_is_constant_velocity_and_the_same_from_params(dyn):
    """Constant velocity of the centre and constant rotation about it, for every object; a
    constant world-frame twist for the box and the cylinder, not for the rolling sphere."""
    for k in range(4):
        c0 = np.asarray(dyn.gt_objects[k]["center_m"])
        step = D.object_pose(dyn, k, 1)
        for t in range(1, N - 1):
            a, b = D.object_pose(dyn, k, t), D.object_pose(dyn, k, t + 1)
            np.testing.assert_allclose(b[:3, :3] @ a[:3, :3].T, step[:3, :3], atol=1e-12)
            np.testing.assert_allclose(
                _apply(b, c0[None]) - _apply(a, c0[None]), _apply(step, c0[None]) - c0, atol=1e-12
            )
            rel = b @ np.linalg.inv(a)
            if k == SPHERE:  # its rotation axis moves with it
                assert np.abs(rel[:3, 3] - step[:3, 3]).max() > 1e-3
            else:
                np.testing.assert_allclose(rel, step, atol=1e-12)
            np.testing.assert_allclose(D.object_pose(SMALL, k, t), a)
    # fractional frames are times in between
    half = D.object_pose(dyn, BOX, 0.5)
    np.testing.assert_allclose(half[:3, 3], D.object_pose(dyn, BOX, 1)[:3, 3] / 2, atol=1e-15)
    with pytest.raises(ValueError, match="object_index=4"):
        D.object_pose(dyn, 4, 0)


def test_objects_say_how_they_move(dyn):
    objs = dyn.gt_objects
    assert [o["name"] for o in objs] == ["box", "cylinder", "sphere", "block"]
    assert [o["motion"] for o in objs] == ["slide", "turn", "roll", "static"]
    assert [o["moving"] for o in objs] == [True, True, True, False]
    assert dyn.moving_objects == [BOX, CYLINDER, SPHERE]
    assert objs[BOX]["velocity_mps"] == pytest.approx([-SMALL["slide_speed_mps"], 0.0, 0.0])
    assert objs[SPHERE]["angular_velocity_rad_s"] == pytest.approx([0.0, 0.15 / 0.08, 0.0])
    assert len(objs[SPHERE]["centers_m"]) == N
    json.dumps(objs)  # plain data
    # a speed of 0 makes an object static
    still = D.object_motions({**SMALL, "turn_rate_dps": 0.0, "slide_speed_mps": 0.0})
    assert [m["moving"] for m in still] == [False, False, True, False]
    assert still[CYLINDER]["motion"] == "static"


# ----------------------------------------------------------------------------- cameras


def test_the_camera_moves_at_constant_speed(dyn):
    poses = np.asarray(dyn.cam_from_world)
    assert poses.shape == (N, 3, 4) and dyn.K.shape == (N, 3, 3)
    centres = g.camera_center(poses)
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    np.testing.assert_allclose(steps, steps[0], rtol=0, atol=1e-9)
    assert steps[0] == pytest.approx(dyn.camera_path["step_m"], abs=1e-12)
    assert 0.01 <= steps[0] <= 0.03  # 1.5 cm per frame at the defaults
    np.testing.assert_allclose(np.linalg.norm(centres[:, :2], axis=1), SMALL["camera_radius_m"])
    turns = []
    for i in range(N):
        R = poses[i, :, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
        if i:
            turns.append(g.rotation_angle_deg(R @ poses[i - 1, :, :3].T))
    np.testing.assert_allclose(turns, dyn.camera_path["turn_deg_per_frame"], atol=1e-9)
    assert 0.5 <= turns[0] <= 1.5
    # the field of view of the indoor scene at any size
    np.testing.assert_allclose(dyn.K[0], g.intrinsics(131.25, 131.25, 79.5, 59.5))
    assert dyn.names == [f"frame_{i:03d}" for i in range(N)]
    np.testing.assert_allclose(dyn.frame_times_s, np.arange(N) / SMALL["fps"])
    assert dyn.poses_known and dyn.metric and dyn.calibration_fixed
    assert dyn.source == "built-in dynamic scene"
    assert (dyn.depth_width, dyn.depth_height) == (80, 60)


# ----------------------------------------------------------------------------- renders


def test_a_render_is_the_render_of_the_moved_scene(scene, dyn, views):
    fs = D.frame_scene(scene, dyn, 3)
    fo = np.asarray(scene.gt_face_object)
    for k in (BOX, CYLINDER, SPHERE):
        R = D.object_pose(dyn, k, 3)[:3, :3]
        np.testing.assert_allclose(
            fs.face_normals[fo == k], scene.face_normals[fo == k] @ R.T, atol=1e-6
        )
    np.testing.assert_array_equal(fs.face_normals[fo < 0], scene.face_normals[fo < 0])
    np.testing.assert_array_equal(fs.gt_vertices, D.frame_vertices(dyn, 3))
    np.testing.assert_array_equal(fs.textures, scene.textures)
    direct = render.render_view(fs, 3, SMALL, partner=False)
    for name in ("rgb", "depth_z_m", "depth_camera_mm", "object_id", "K", "cam_from_world"):
        np.testing.assert_array_equal(getattr(views[3], name), getattr(direct, name))
    assert views[3].name == "frame_003" and views[3].rgb.shape == (120, 160, 3)
    assert views[3].rgb_right.size == 0
    assert not np.array_equal(views[2].rgb, views[3].rgb)


def test_the_texture_state_is_shared_and_renders_stay_bit_identical(scene, dyn):
    fields = ("rgb", "depth_z_m", "depth_camera_mm", "object_id")
    render._RENDERERS.clear()
    render._TEXTURES.clear()
    alone = D.render_frame(scene, dyn, 2, SMALL)  # its own atlas, built from the textures
    render._RENDERERS.clear()
    render._TEXTURES.clear()
    D.render_frame(scene, dyn, 1, SMALL)
    shared = D.render_frame(scene, dyn, 2, SMALL)  # frame 1's atlas
    assert len(render._TEXTURES) == 1 and len(render._RENDERERS) == 2
    (_, r1), (_, r2) = render._RENDERERS
    assert r1.textures is r2.textures and r1.rs is not r2.rs
    for name in fields:
        np.testing.assert_array_equal(getattr(alone, name), getattr(shared, name))
    # and a renderer that owns its atlas gives the same pixels as one that shares it
    fs = D.frame_scene(scene, dyn, 2)
    own = render._Renderer(fs)
    assert own.textures is not r2.textures
    np.testing.assert_array_equal(own.atlas, r2.atlas)
    K, pose = dyn.K[2], dyn.cam_from_world[2]
    np.testing.assert_array_equal(
        own.render_rgb(K, pose, 160, 120, 2, True, 0.0),
        r2.render_rgb(K, pose, 160, 120, 2, True, 0.0),
    )


def test_moving_objects_pixels_move(views):
    for k, min_px in ((BOX, 3.0), (SPHERE, 5.0)):
        first, last = (np.argwhere(v.object_id == k).mean(0) for v in (views[0], views[-1]))
        assert np.linalg.norm(last - first) > min_px, k
    for v in views:  # every moving object is in view in every frame
        assert all((v.object_id == k).sum() > 100 for k in (BOX, CYLINDER, SPHERE))


def _lift(view, mask):
    vs, us = np.nonzero(mask)
    uv = np.stack([us, vs], 1).astype(np.float64)
    return g.backproject(view.K, view.cam_from_world, uv, view.depth_z_m[mask])


def _surface_at(view, X, k):
    """Where the rays of ``view`` through the projections of world points ``X`` meet the
    surface of object ``k`` (-1: the room), by bilinear interpolation of inverse depth (exact
    on planes) between 4 pixels all of ``k``: (valid (N,), surface points (N, 3), z (N,))."""
    uv, z = g.project(view.K, view.cam_from_world, X)
    H, W = view.depth_z_m.shape
    u0, v0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (z > 0) & (u0 >= 0) & (v0 >= 0) & (u0 < W - 1) & (v0 < H - 1)
    u0, v0 = np.where(ok, u0, 0), np.where(ok, v0, 0)
    fu, fv = uv[:, 0] - u0, uv[:, 1] - v0
    inv = np.zeros(len(X))
    for du, dv, w in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)), (0, 1, (1 - fu) * fv)):
        ok &= view.object_id[v0 + dv, u0 + du] == k
        inv += w / view.depth_z_m[v0 + dv, u0 + du]
    ok &= view.object_id[v0 + 1, u0 + 1] == k
    inv += fu * fv / view.depth_z_m[v0 + 1, u0 + 1]
    zs = 1.0 / inv
    return ok, g.backproject(view.K, view.cam_from_world, uv, np.where(ok, zs, 1.0)), z


def _colour_at(view, X):
    """(N, 3) float32 bilinear colour of ``view`` where world points ``X`` project."""
    uv, _ = g.project(view.K, view.cam_from_world, X)
    mx, my = (uv[:, i].astype(np.float32).reshape(-1, 1) for i in (0, 1))
    return cv2.remap(view.rgb.astype(np.float32), mx, my, cv2.INTER_LINEAR).reshape(-1, 3)


def test_a_moving_objects_depth_and_colour_move_with_it(dyn, views):
    for k in dyn.moving_objects:
        for t in range(N - 1):
            a, b = views[t], views[t + 1]
            mask = cv2.erode((a.object_id == k).astype(np.uint8), np.ones((3, 3))) > 0
            X = _lift(a, mask)
            rel = D.object_pose(dyn, k, t + 1) @ np.linalg.inv(D.object_pose(dyn, k, t))
            moved = _apply(rel, X)
            ok, surf, _ = _surface_at(b, moved, k)
            assert ok.mean() > 0.85, (k, t, ok.mean())  # the rest: occluded, or on the rim
            err = np.linalg.norm(surf[ok] - moved[ok], axis=1)
            assert np.median(err) < 5e-4 and np.percentile(err, 95) < 3e-3, (k, t)
            if k == SPHERE:  # held still, the sphere's points miss its surface
                ok_s, surf_s, _ = _surface_at(b, X, k)
                still = np.linalg.norm(surf_s[ok_s] - X[ok_s], axis=1)
                assert ok_s.mean() < 0.85 or np.median(still) > 3e-3
            # the texture moves with the object too (the box slides in its faces' planes and
            # the cylinder turns in its own outline: depth alone would not see it); shading
            # changes a little as the normals turn
            inner = cv2.erode((a.object_id == k).astype(np.uint8), np.ones((5, 5))) > 0
            X = _lift(a, inner)
            c0 = a.rgb[inner].astype(np.float32)
            e_moved = np.abs(_colour_at(b, _apply(rel, X)) - c0).mean()
            e_still = np.abs(_colour_at(b, X) - c0).mean()
            assert e_moved < 8.0 and e_moved < 0.5 * e_still, (k, t, e_moved, e_still)


def test_the_static_background_stays(views):
    for t in range(N - 1):
        a, b = views[t], views[t + 1]
        mask = cv2.erode((a.object_id == -1).astype(np.uint8), np.ones((3, 3))) > 0
        X = _lift(a, mask)
        ok, surf, _ = _surface_at(b, X, -1)
        assert ok.mean() > 0.9
        err = np.linalg.norm(surf[ok] - X[ok], axis=1)
        assert np.median(err) < 1e-4 and np.percentile(err, 95) < 1e-3, t


# ----------------------------------------------------------------------------- values


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"n_frames": 2}, "n_frames=2"),
        ({"fps": 0.0}, "fps=0.0"),
        ({"slide_speed_mps": 1.0}, r"box \(slide, dataset.slide_speed_mps=1.0.*leaves the"),
        ({"roll_speed_mps": -0.1}, "roll_speed_mps=-0.1"),
        ({"roll_dir_deg": 90.0}, r"cylinder .*sphere .*roll_dir_deg=90.0.*collide"),
        ({"n_frames": 40}, "leaves the .* table top"),
        ({"camera_radius_m": 0.4}, "camera_radius_m=0.4"),
        ({"width": 4}, "width=4"),
    ],
)
def test_bad_values_are_refused_by_name(change, message):
    with pytest.raises(ValueError, match=message) as info:
        D.resolve_params(change)
    assert isinstance(info.value, InputError)  # the engine reports it as the user's to fix
    with pytest.raises(ValueError, match="unknown dynamic-scene params"):
        D.resolve_params({"n_frame": 3})


def test_the_default_sequence_is_valid():
    p = D.resolve_params()
    assert (p["n_frames"], p["width"], p["height"]) == (14, 640, 480)
    # each single value changed as the config-key test changes it stays valid
    for key in D.DYNAMIC_KEYS:
        v = p[key]
        D.check_params({**p, key: v + 1 if isinstance(v, int) else (v * 1.25 if v else 0.01)})


# ----------------------------------------------------------------------------- plan


def test_plan_one_scene_one_sequence_one_render_per_frame(scene, dyn, tmp_path):
    cfg = {"dataset": {"impl": "tasks.datasets.dynamic:plan_dynamic", **SMALL}}
    out = GraphBuilder(config=cfg).stage("dataset")
    names = [f"frame_{i:03d}" for i in range(N)]
    assert out.ground_truth and list(out.views) == names and list(out.renders) == names
    assert [n.label for n in out.renders.values()] == [f"dataset.render[{n}]" for n in names]
    assert all(v.render is out.renders[n] for n, v in out.views.items())
    assert out.meta.label == "dataset.dynamic" and not out.stereo_partners
    assert set(out.meta.reads) == {f"dataset.{k}" for k in D.DYNAMIC_KEYS}
    # the scene task is the indoor scene's, with the same key for the same values
    sc_node = out.meta.inputs["scene"]
    icfg = {
        "dataset": {
            "impl": "tasks.datasets.indoor:plan_indoor",
            **indoor.resolve_params({k: SMALL[k] for k in D.SCENE_KEYS}),
        }
    }
    assert GraphBuilder(config=icfg).stage("dataset").meta.key == sc_node.key
    # the tasks, run as the engine does (only their declared values), give the functions'
    built = sc_node.fn(Params(sc_node.params, sc_node.label))
    np.testing.assert_array_equal(built.gt_vertices, scene.gt_vertices)
    meta = out.meta.fn(Params(out.meta.params, out.meta.label), scene=built)
    np.testing.assert_array_equal(meta.cam_from_world, dyn.cam_from_world)
    assert meta.gt_objects == dyn.gt_objects
    node = out.renders["frame_004"]
    view = node.fn(Params(node.params, node.label), scene=built, dynamic=meta)
    np.testing.assert_array_equal(view.rgb, D.render_frame(scene, dyn, 4, SMALL).rgb)
    # a render value re-renders, the sequence stays; a motion value changes both
    slow = GraphBuilder(config={"dataset": {**cfg["dataset"], "slide_speed_mps": 0.05}}).stage(
        "dataset"
    )
    assert slow.meta.key != out.meta.key and sc_node.key == slow.meta.inputs["scene"].key
    assert all(slow.renders[n].key != out.renders[n].key for n in names)
    # a bad value fails while planning
    with pytest.raises(ValueError, match="n_frames=2"):
        GraphBuilder(config={"dataset": {**cfg["dataset"], "n_frames": 2}}).stage("dataset")
    # stored and read back, it is the same sequence
    store = Store(tmp_path / "cache")
    store.write(out.meta.key, meta)
    back = store.read(out.meta.key)
    assert isinstance(back, D.DynamicScene) and back.gt_objects == dyn.gt_objects
    np.testing.assert_array_equal(D.frame_vertices(back, 3), D.frame_vertices(dyn, 3))
    with pytest.raises(TypeError, match="DynamicScene"):
        D.object_pose(scene, SPHERE, 1)
    # the export
    assert D.export_dynamic(dyn, tmp_path) == {"ground_truth_dynamic": "ground_truth/dynamic.json"}
    doc = json.loads((tmp_path / "ground_truth" / "dynamic.json").read_text())
    assert list(doc["frames"]) == names
    np.testing.assert_allclose(
        doc["frames"]["frame_002"]["world_from_object"]["sphere"], D.object_pose(dyn, SPHERE, 2)
    )
