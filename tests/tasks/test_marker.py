"""Tests of the scale from a printed marker (tasks.analysis.marker, its use in
tasks.analysis.scale / measure) and of the built-in scene's marker (tasks.datasets.indoor):
detection on a rendered board, triangulation of known corners from known cameras, the scale
ratio and its uncertainty, the order of the scale sources.  End to end:
tests/test_e2e_marker.py."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from pipeline.graph import GraphBuilder
from pipeline.taskdef import defaults
from tasks.analysis import marker as M
from tasks.analysis import measure, scale
from tasks.core.artifacts import ImageArtifact, InputError, Metrics, SparseModel, TriangleMesh
from tasks.core.geometry import intrinsics, look_at
from tasks.core.outputs import DatasetOutput, IngestOutput, MeshOutput, SfmOutput
from tasks.datasets import indoor as S
from tasks.datasets.render import render_view
from tests.tasks.planning import run_node, stand_in


def P(**overrides) -> dict:
    """measure=default's values with the marker on and ``overrides``."""
    return defaults(measure.MeasureConfig, **{"marker": True, **overrides})


# ------------------------------------------------------------------ the built-in scene's board


@pytest.fixture(scope="module")
def marked():
    """The built-in scene with its default board, and the views that see it best."""
    params = S.resolve_params({"marker": True})
    board = S.build_table_marker(params)
    scene = S.build_indoor_scene(params, board)
    views = {i: render_view(scene, i, params).rgb for i in (0, 21)}
    return params, board, scene, views


def test_marker_off_is_the_scene_without_one():
    params = S.resolve_params({"n_views": 2, "texture_size": 64})
    assert not S.build_table_marker(params).present
    plain = S.build_indoor_scene(params)
    np.testing.assert_array_equal(S.build_indoor_scene(params, None).textures, plain.textures)
    # planned: the marker task exists (its values enter a key), the scene does not take it
    cfg = {"dataset": {"impl": "tasks.datasets.indoor:plan_indoor", **params}}
    g = GraphBuilder(config=cfg)
    assert g.stage("dataset").meta.inputs == {}
    cfg["dataset"]["marker"] = True
    g = GraphBuilder(config=cfg)
    meta = g.stage("dataset").meta
    assert meta.inputs["marker"].name == "dataset.marker"
    assert set(meta.inputs["marker"].reads) == {f"dataset.{k}" for k in S.MARKER_KEYS}


def test_board_is_painted_only_on_its_paper():
    params = S.resolve_params({"n_views": 2, "texture_size": 256, "marker": True})
    board = S.build_table_marker(params)
    with_board = S.build_indoor_scene(params, board).textures
    without = S.build_indoor_scene(params).textures
    t = S.MATERIALS.index("table_top")
    assert np.array_equal(np.delete(with_board, t, 0), np.delete(without, t, 0))
    changed = np.any(with_board[t] != without[t], axis=-1)
    rows, cols = np.nonzero(changed)
    x0, y0, x1, y1 = board.board["paper_m"]
    size, (tx, ty) = 256, S.TABLE_SIZE_M[:2]
    assert cols.min() >= math.floor((x0 + tx / 2) / tx * size)
    assert cols.max() < math.ceil((x1 + tx / 2) / tx * size)
    assert rows.min() >= math.floor((ty / 2 - y1) / ty * size)
    assert rows.max() < math.ceil((ty / 2 - y0) / ty * size)
    # the ground truth: 9 corners 50 mm apart on the table top, in the board's rows and columns
    assert board.board["dictionary"] == "DICT_4X4_50" and len(board.corner_ids) == 9
    c = board.corners_world
    assert np.allclose(c[:, 2], S.TABLE_TOP_Z_M)
    assert np.allclose(c[1] - c[0], [0.05, 0.0, 0.0]) and np.allclose(c[3] - c[0], [0, -0.05, 0])
    with pytest.raises(ValueError, match="table top"):
        S.build_table_marker({**params, "marker_center_m": [0.45, 0.0]})


def test_corners_are_found_where_the_board_lies_in_a_rendered_view(marked):
    params, board, scene, views = marked
    for i, rgb in views.items():
        det = M.detect_markers(
            ImageArtifact(name=scene.names[i], source="render", ok=True, rgb=rgb), P()
        )
        assert len(det.corner_ids) >= 7 and len(det.marker_ids) >= 7, (i, det.corner_ids)
        Pm = scene.K[i] @ scene.cam_from_world[i]
        h = np.c_[board.corners_world[det.corner_ids], np.ones(len(det.corner_ids))] @ Pm.T
        err = np.linalg.norm(h[:, :2] / h[:, 2:] - det.corner_uv, axis=1)
        assert np.median(err) < 0.15 and err.max() < 0.5, (i, err)
        # marker corners: less exact than the chessboard's saddle points, still sub-pixel
        k = np.flatnonzero(np.isin(board.marker_ids, det.marker_ids))
        assert len(k) == len(det.marker_ids)
    unusable = ImageArtifact(name="x", source="file", ok=False)
    assert not M.detect_markers(unusable, P()).ok


# ------------------------------------------------------------------ synthetic cameras


def _cameras(n: int = 6, radius: float = 1.0, height: float = 0.6, spread_deg: float = 120.0):
    """``n`` cameras on an arc around the origin looking at it: (n, 3, 4) and K (640 x 480)."""
    az = np.radians(np.linspace(-spread_deg / 2, spread_deg / 2, n))
    poses = np.stack(
        [look_at((radius * math.cos(a), radius * math.sin(a), height), (0, 0, 0)) for a in az]
    )
    return poses, intrinsics(525.0, 525.0, 319.5, 239.5)


def _board_points(p) -> tuple[list[str], np.ndarray]:
    """The board's chessboard corners (metres, centred, z = 0) and names."""
    _, board, _ = M.make_board(p)
    c = np.asarray(board.getChessboardCorners(), np.float64)
    c -= c.mean(0)
    return [f"corner:{i}" for i in range(len(c))], c


def _detections(points_world, names, poses, K, dist=None, noise_px=0.0, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for v, pose in enumerate(poses):
        rvec, _ = cv2.Rodrigues(pose[:, :3])
        uv, _ = cv2.projectPoints(points_world, rvec, pose[:, 3], K, dist)
        uv = uv.reshape(-1, 2) + rng.normal(0.0, noise_px, (len(names), 2))
        ids = np.array([int(n.split(":")[1]) for n in names], np.int32)
        out.append(
            M.MarkerDetections(name=f"v{v}", width=640, height=480, corner_ids=ids, corner_uv=uv)
        )
    return out


def _model(poses, K, dist=None, metric=False) -> SparseModel:
    n = len(poses)
    return SparseModel(
        names=[f"v{v}" for v in range(n)],
        width=[640] * n,
        height=[480] * n,
        registered=np.ones(n, bool),
        K=np.repeat(K[None], n, 0),
        dist=np.zeros((n, 4)) if dist is None else np.repeat(np.asarray(dist)[None], n, 0),
        cam_from_world=poses,
        metric=metric,
    )


def test_triangulation_of_known_corners_from_known_cameras():
    poses, K = _cameras()
    rng = np.random.default_rng(1)
    X = rng.uniform(-0.15, 0.15, (20, 3))
    dist = np.array([-0.08, 0.02, 0.001, -0.0005])  # k1, k2, p1, p2: undistorted first
    xn, point, cams, focal = [], [], [], []
    for pose in poses:
        rvec, _ = cv2.Rodrigues(pose[:, :3])
        uv, _ = cv2.projectPoints(X, rvec, pose[:, 3], K, dist)
        xn.append(M.normalised(uv.reshape(-1, 2), K, dist))
        point.append(np.arange(len(X)))
        cams.append(np.repeat(pose[None], len(X), 0))
        focal.append(np.full(len(X), 525.0))
    Xt, res, normal = M.triangulate(
        np.concatenate(xn), np.concatenate(point), np.concatenate(cams), np.concatenate(focal), 20
    )
    assert np.abs(Xt - X).max() < 1e-9 and res.max() < 1e-6
    assert normal.shape == (20, 3, 3) and np.all(np.linalg.eigvalsh(normal) > 0)
    # one view only: not triangulated
    Xt, _, _ = M.triangulate(xn[0], point[0], cams[0], focal[0], 20)
    assert np.isnan(Xt).all()


def test_scale_is_the_board_size_over_the_triangulated_size():
    p = P()
    names, corners = _board_points(p)
    poses, K = _cameras()
    s_model = 2.5  # model units per metre: metres per unit = 0.4
    dets = _detections(corners, names, poses, K)
    model_poses = poses.copy()
    model_poses[:, :, 3] *= s_model  # the same cameras in a frame 2.5 x larger
    res = M.marker_scale(dets, _model(model_poses, K), p)
    v = res.values
    assert v["marker.metres_per_unit"] == pytest.approx(0.4, rel=1e-9)
    assert v["marker.points"] == 9 and v["marker.distances"] == 36 and v["marker.views_used"] == 6
    assert v["marker.rel_uncertainty"] < 1e-9 and v["marker.reprojection_error_px"] < 1e-6
    # noise of 0.2 px: the estimate stays within its uncertainty, which says about 0.1 %
    errs, rels = [], []
    for seed in range(5):
        dets = _detections(corners, names, poses, K, noise_px=0.2, seed=seed)
        v = M.marker_scale(dets, _model(model_poses, K), p).values
        errs.append(v["marker.metres_per_unit"] / 0.4 - 1)
        rels.append(v["marker.rel_uncertainty"])
    assert 2e-4 < np.mean(rels) < 5e-3, rels
    assert np.sqrt(np.mean(np.square(errs))) < 3 * np.mean(rels), (errs, rels)
    # ground truth: the true metres per model unit from the cameras (here a metric model: 1)
    v = M.marker_scale(_detections(corners, names, poses, K), _model(poses, K, metric=True), p)
    assert v.values["marker.scale_rel_error"] < 1e-9


def test_outliers_and_unregistered_views_are_left_out():
    p = P()
    names, corners = _board_points(p)
    poses, K = _cameras()
    dets = _detections(corners, names, poses, K)
    dets[2].corner_uv[4] += (25.0, -10.0)  # a wrong detection
    model = _model(poses, K)
    model.registered[5] = False
    res = M.marker_scale(dets, model, p)
    assert res.values["marker.metres_per_unit"] == pytest.approx(1.0, rel=1e-9)
    assert res.values["marker.views_used"] == 5 and res.values["marker.views_detected"] == 5
    assert [v["used"] for v in res.per_view] == [True] * 5 + [False]
    # nothing seen: a problem, no scale, no failure
    empty = [M.MarkerDetections(name=f"v{v}") for v in range(6)]
    res = M.marker_scale(empty, model, p)
    assert "marker.metres_per_unit" not in res.values and "not found" in res.problem


def test_separate_markers_give_their_side_or_only_positions():
    p = P(marker_square_m=0.0, marker_length_m=0.08)
    poses, K = _cameras()
    quad = np.array([[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]], np.float64) * 0.04
    world = np.concatenate([quad + (-0.1, 0, 0), quad + (0.12, 0.02, 0)])
    dets = []
    for v, pose in enumerate(poses):
        rvec, _ = cv2.Rodrigues(pose[:, :3])
        uv, _ = cv2.projectPoints(world, rvec, pose[:, 3], K, None)
        dets.append(
            M.MarkerDetections(
                name=f"v{v}", marker_ids=np.array([3, 7], np.int32), marker_uv=uv.reshape(2, 4, 2)
            )
        )
    res = M.marker_scale(dets, _model(poses, K), p)
    assert res.values["marker.distances"] == 12
    assert res.values["marker.metres_per_unit"] == pytest.approx(1.0, rel=1e-9)
    centre, sigma = res.named_point("marker:7")
    assert np.allclose(centre, (0.12, 0.02, 0.0)) and sigma >= 0
    unknown = M.marker_scale(dets, _model(poses, K), P(marker_square_m=0.0, marker_length_m=0.0))
    assert "marker.metres_per_unit" not in unknown.values and "not known" in unknown.problem
    with pytest.raises(InputError, match="marker:5"):
        unknown.named_point("marker:5")


# ------------------------------------------------------------------ scale sources


def _marker_scale(metres_per_unit=0.5, rel=0.001) -> M.MarkerScale:
    return M.MarkerScale(
        values={
            "marker.metres_per_unit": metres_per_unit,
            "marker.rel_uncertainty": rel,
            "marker.points": 9,
            "marker.distances": 36,
            "marker.views_used": 8,
        },
        board={"kind": "charuco", "dictionary": "DICT_4X4_50"},
        point_names=["marker:3:0", "marker:3:1", "marker:3:2", "marker:3:3", "corner:0"],
        points_model=np.array([[0, 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0], [5, 1, 0]], float),
        point_sigma=np.full(5, 0.01),
    )


def test_the_marker_comes_after_a_metric_reconstruction_and_before_the_depth_camera():
    mesh = TriangleMesh()
    depth = Metrics(values={"scale.model_to_m": 0.49, "scale.spread": 0.01, "scale.frames": 4})
    p = P()
    out = scale.scale_source(mesh, None, depth, p, _marker_scale())
    assert out["kind"] == "marker" and out["metres_per_unit"] == 0.5
    assert out["rel_uncertainty"] == 0.001 and "DICT_4X4_50" in out["source"]
    assert [o["kind"] for o in out["others"]] == ["depth_camera"]
    metric = scale.scale_source(TriangleMesh(units="m"), None, depth, p, _marker_scale())
    assert metric["kind"] == "metric" and metric["metres_per_unit"] == 1.0
    assert [o["kind"] for o in metric["others"]] == ["marker", "depth_camera"]
    without = M.MarkerScale(values={"marker.markers_seen": 0}, problem="not found")
    assert scale.scale_source(mesh, None, depth, p, without)["kind"] == "depth_camera"
    assert scale.scale_source(mesh, None, None, P(marker=False))["metric"] is False


def test_known_distance_between_two_marker_points():
    kd = {"a": "marker:3", "b": "corner:0", "metres": 0.8}
    with pytest.raises(InputError, match="no marker was triangulated"):
        scale.scale_source(TriangleMesh(), None, None, P(known_distance=kd), None)
    m = M.MarkerScale(**{**_marker_scale().__dict__, "values": {}})  # no size: positions only
    out = scale.scale_source(TriangleMesh(), None, None, P(known_distance=kd), m)
    assert out["kind"] == "known_distance" and out["metres_per_unit"] == pytest.approx(0.2)
    assert "marker:3 and corner:0" in out["source"] and 0 < out["rel_uncertainty"] < 0.01
    with pytest.raises(InputError, match="marker:9"):
        scale.known_distance_scale({"a": "marker:9", "b": "corner:0", "metres": 1}, m)
    with pytest.raises(InputError, match=r"measure.marker=true"):
        measure.check_params(P(marker=False, known_distance=kd))


# ------------------------------------------------------------------ the measure stage's plan

_node = stand_in("test.marker_node")


def test_plan_adds_one_detection_per_photo_and_the_marker_to_the_measurement(marked):
    _, board, scene, views = marked

    def plan(cfg):
        config = {"measure": {"impl": "x:y", **cfg}}
        config.update({s: {"impl": "x:y"} for s in ("mesh", "sfm")})
        g = GraphBuilder(config=config)
        g._current_stage = "measure"

        def n(name):
            return g.task(_node, params={"id": name}, view=name)

        images = {scene.names[i]: n(f"im{i}") for i in views}
        g._outputs = {
            "mesh": MeshOutput(mesh=n("mesh")),
            "sfm": SfmOutput(features={}, matches=n("m"), model=n("model"), metrics=n("s")),
            "ingest": IngestOutput(images=images, meta=n("meta")),
            "dataset": DatasetOutput(meta=n("dataset"), views={}, ground_truth=True),
        }
        return g, measure.plan_default(cfg, g)

    g, off = plan(P(marker=False))
    assert "marker" not in off.measurements.inputs
    assert not any(node.name.startswith("measure.marker") for node in g.nodes.values())
    g, on = plan(P())
    mk = on.measurements.inputs["marker"]
    assert mk.name == "measure.marker" and mk.inputs["model"] is g.stage("sfm").model
    dets = mk.inputs["detections"]
    assert [d.label for d in dets] == [f"measure.marker_detect[{scene.names[i]}]" for i in views]
    assert set(dets[0].reads) == {f"measure.{k}" for k in M.DETECT_KEYS}
    assert set(mk.reads) == {f"measure.{k}" for k in M.TRIANGULATE_KEYS}
    assert on.measurements.key != off.measurements.key
    with pytest.raises(InputError, match="marker_length_m"):
        plan(P(marker_length_m=0.06))
    # the planned tasks, run as the engine runs them (only their declared values): the two
    # views with the true cameras give the true scale
    found = [
        run_node(d, image=ImageArtifact(name=scene.names[i], source="render", ok=True, rgb=rgb))
        for d, (i, rgb) in zip(dets, views.items())
    ]
    n = len(scene.names)
    model = SparseModel(
        names=scene.names,
        width=scene.width,
        height=scene.height,
        registered=np.isin(np.arange(n), list(views)),
        K=scene.K,
        dist=np.zeros((n, 4)),
        cam_from_world=scene.cam_from_world,
        metric=True,
    )
    res = run_node(mk, detections=found, model=model, meta=None)
    assert res.values["marker.views_used"] == 2 and res.values["marker.points"] >= 7
    assert res.values["marker.scale_rel_error"] < 0.003, res.values


def test_measurements_in_metres_from_the_marker():
    """A box on a plane in model units (2 per metre) and a marker saying 0.5 m per unit."""
    from tests.tasks.test_measure import scene

    doc = measure.measure_mesh(scene(scale=2.0), P(), marker=_marker_scale(0.5)).document
    assert doc["units"] == "m" and doc["scale"]["kind"] == "marker"
    assert doc["marker"]["board"]["dictionary"] == "DICT_4X4_50"
    box = max(doc["objects"], key=lambda o: o["volume"] or 0)
    assert box["dimensions"]["length"] == pytest.approx(0.30, rel=0.005)
    mets = measure.scale_metrics(doc)
    assert mets["measure.scale_source.marker"] == 1 and mets["measure.metres_per_unit"] == 0.5
