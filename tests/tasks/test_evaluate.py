"""Tests of tasks.core.evaluation: alignment, sampling, distances, visibility, scores."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tasks.core import evaluation as ev
from tasks.core.geometry import compose, intrinsics, look_at

SQUARE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float64)
SQUARE_F = np.array([[0, 1, 2], [0, 2, 3]], np.int32)


def square(offset=(0.0, 0.0, 0.0), size=1.0):
    return SQUARE_V * size + np.asarray(offset), SQUARE_F.copy()


def merge(*meshes):
    vs, fs, n = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return np.vstack(vs), np.vstack(fs)


def test_similarity_from_cameras_recovers_scale_rotation_translation():
    rng = np.random.default_rng(0)
    poses = np.stack([look_at(rng.normal(size=3) * 3, [0, 0, 0]) for _ in range(6)])
    R, _ = cv2.Rodrigues(np.array([0.1, -0.4, 0.3]))
    s, t = 0.3, np.array([1.0, 2.0, -0.5])
    # model frame: x_model = (R^T (x - t)) / s
    model = []
    for P in poses:
        Rc, tc = P[:, :3], P[:, 3]
        c = -Rc.T @ tc
        cm = R.T @ (c - t) / s
        Rm = Rc @ R
        model.append(compose(Rm, -Rm @ cm))
    model = np.stack(model)
    model[2] = np.nan  # an unregistered view is ignored
    s2, R2, t2 = ev.similarity_from_cameras(model, poses)
    assert s2 == pytest.approx(s) and np.allclose(R2, R) and np.allclose(t2, t)
    pts = np.array([[0.1, 0.2, 0.3]])
    assert np.allclose(ev.apply_similarity(pts, s2, R2, t2), s * pts @ R.T + t)
    with pytest.raises(ValueError, match="need 3"):
        ev.similarity_from_cameras(model[:2], poses[:2])


def test_model_to_world_similarity_matches_views_by_name():
    from tasks.core.artifacts import DatasetMeta, SparseModel

    rng = np.random.default_rng(3)
    poses = np.stack([look_at(rng.normal(size=3) * 3, [0, 0, 0]) for _ in range(6)])
    R, _ = cv2.Rodrigues(np.array([-0.2, 0.5, 0.1]))
    s, t = 2.5, np.array([0.3, -1.0, 0.2])
    model_poses = []
    for P in poses:  # x_model = R^T (x - t) / s
        c = -P[:, :3].T @ P[:, 3]
        Rm = P[:, :3] @ R
        model_poses.append(compose(Rm, -Rm @ (R.T @ (c - t) / s)))
    names = [f"v{i}" for i in range(6)]
    registered = np.array([1, 1, 0, 1, 1, 1], bool)
    model = SparseModel(
        names=names,
        width=[10] * 6,
        height=[10] * 6,
        registered=registered,
        K=np.repeat(np.eye(3)[None], 6, 0),
        cam_from_world=np.stack(model_poses),
    )
    order = [4, 0, 5, 2, 1]  # the dataset lists the views in another order, v3 unknown
    meta = DatasetMeta(
        names=[names[i] for i in order],
        width=[10] * 5,
        height=[10] * 5,
        camera_group=["default"] * 5,
        cam_from_world=poses[order],
        poses_known=True,
    )
    s2, R2, t2 = ev.model_to_world_similarity(model, meta)
    assert s2 == pytest.approx(s) and np.allclose(R2, R) and np.allclose(t2, t)
    # the same numbers as the similarity of the views both know (registered, v0 v1 v4 v5)
    both = [0, 1, 4, 5]
    ref = ev.similarity_from_cameras(np.stack(model_poses)[both], poses[both])
    assert s2 == ref[0] and np.array_equal(R2, ref[1]) and np.array_equal(t2, ref[2])
    model.registered = np.array([1, 0, 0, 1, 0, 1], bool)  # v0 and v5 only: too few
    with pytest.raises(ValueError, match="need 3"):
        ev.model_to_world_similarity(model, meta)


def test_sample_surface_is_uniform_on_the_mesh():
    v, f = square(size=2.0)
    pts, face, nrm = ev.sample_surface(v, f, 0.02, seed=1)
    assert len(pts) == pytest.approx(4.0 / 0.02**2, rel=0.01)
    assert np.allclose(pts[:, 2], 0) and pts[:, :2].min() >= 0 and pts[:, :2].max() <= 2
    assert np.allclose(nrm, [0, 0, 1])
    # equal areas: each triangle gets about half
    assert abs(np.mean(face == 0) - 0.5) < 0.02
    hist, _ = np.histogram(pts[:, 0], bins=4, range=(0, 2))
    assert hist.min() > 0.9 * hist.max()


def test_mesh_and_nearest_distances():
    v, f = square()
    pts = np.array([[0.5, 0.5, 0.01], [0.2, 0.7, -0.003], [2.0, 0.5, 0.0]])
    d, face = ev.mesh_distances(pts, v, f)
    assert np.allclose(d, [0.01, 0.003, 1.0], atol=1e-6)
    assert set(face.tolist()) <= {0, 1}
    q = ev.nearest_distances(np.array([[0.0, 0.0, 0.0]]), np.array([[3.0, 4.0, 0.0], [0, 0, 1]]))
    assert q[0] == pytest.approx(1.0)
    assert np.isinf(ev.nearest_distances(np.zeros((1, 3)), np.zeros((0, 3)))).all()


def test_visibility_respects_occlusion_frustum_and_angle():
    floor = square((-1.0, -1.0, 0.0), 2.0)
    roof = square((-0.25, -0.25, 0.5), 0.5)  # hides the floor's centre from above
    v, f = merge(floor, roof)
    K = intrinsics(300.0, 300.0, 199.5, 149.5)
    cams = [(K, look_at([0.0, 0.01, 3.0], [0, 0, 0]), 400, 300)]
    pts = np.array([[0.0, 0.0, 0.0], [0.8, 0.0, 0.0], [0.0, 0.0, 0.5]])
    nrm = np.array([[0, 0, 1.0]] * 3)
    vis = ev.visible_samples(pts, nrm, v, f, cams, max_angle_deg=80, min_views=1)
    assert vis.tolist() == [False, True, True]
    assert not ev.visible_samples(pts, nrm, v, f, cams, min_views=2).any()
    grazing = [(K, look_at([3.0, 0.0, 0.05], [0, 0, 0]), 400, 300)]
    assert not ev.visible_samples(pts[1:2], nrm[1:2], v, f, grazing, 80, 1).any()


def test_scores():
    assert ev.fscore(1.0, 1.0) == 1.0 and ev.fscore(0.0, 0.0) == 0.0
    assert ev.fscore(0.5, 1.0) == pytest.approx(2 / 3)
    r = ev.accuracy_completeness(np.array([0.001, 0.002, 0.01]), np.array([0.0, 0.004]), 0.005)
    assert r["precision"] == pytest.approx(2 / 3) and r["completeness"] == 1.0
    assert r["accuracy_median"] == pytest.approx(0.002)
    assert np.isnan(ev.accuracy_completeness(np.zeros(0), np.zeros(3), 0.005)["fscore"])
    d = np.full((4, 5), 2.0)
    gt = np.full((4, 5), 2.0)
    d[0, 0] = 2.01  # 0.5 %
    d[0, 1] = 2.2  # 10 %
    d[1, 1] = np.nan
    e = ev.depth_errors(d, gt)
    assert e["pixels"] == 19 and e["within_5pct"] == pytest.approx(18 / 19)
    assert e["within_1pct"] == pytest.approx(18 / 19)
    assert e["absrel"] == pytest.approx((0.005 + 0.1) / 19)


def test_cloud_metrics_per_object_textured_and_roi():
    # object 0: a textured square at z = 0; object 1: a textureless one at z = 0.5;
    # a third square far away crosses no roi face and is not evaluated
    a = square((0.0, 0.0, 0.0))
    b = square((0.0, 0.0, 0.5))
    c = square((5.0, 5.0, 0.0))
    v, f = merge(a, b, c)
    face_object = np.array([0, 0, 1, 1, -1, -1], np.int16)
    K = intrinsics(400.0, 400.0, 199.5, 199.5)
    # cameras below and above would see different faces: look from the side, 45 deg up
    cams = [(K, look_at([0.5 + x, -2.0, 2.5], [0.5, 0.5, 0.25]), 400, 400) for x in (-0.5, 0.5)]
    roi = (np.array([-0.1, -0.1, -0.1]), np.array([1.1, 1.1, 0.6]))
    # the cloud: samples of object 0 (exact) and of object 1 shifted by 1 cm
    pa, _, _ = ev.sample_surface(*a, 0.002, seed=3)
    pb, _, _ = ev.sample_surface(*b, 0.005, seed=4)
    pb[:, 2] += 0.01
    outside = np.array([[5.5, 5.5, 0.0]])
    cloud = np.vstack([pa, pb, outside])
    m = ev.cloud_metrics(
        cloud,
        v,
        f,
        face_object,
        ["plate", "lid"],
        cams,
        tau=0.005,
        roi=roi,
        spacing=0.01,
        textureless=["lid"],
    )
    assert m["points"] == len(cloud) and m["points_in_roi"] == len(cloud) - 1
    assert m["plate.precision"] == 1.0 and m["plate.completeness"] > 0.99
    assert m["lid.precision"] == 0.0 and m["lid.completeness"] == 0.0
    assert m["textured.fscore"] > 0.99 and m["textured.accuracy_median_m"] < 1e-6
    # part of the plate is under the lid and unseen: the reference surface is what is seen
    assert 0 < m["gt_samples"] < 2 / 0.01**2
    assert m["fscore"] == pytest.approx(ev.fscore(m["precision"], m["completeness"]), abs=1e-12)
