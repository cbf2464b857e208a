"""depth_camera: filtering, similarity estimation, frame registration, scale on the indoor scene."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.artifacts import Metrics
from pipeline.taskdef import defaults
from tasks.core.artifacts import DepthMap, InputError, SparseModel
from tasks.core.depth import combine_scales, depth_normals, filter_depth
from tasks.core.geometry import intrinsics, invert_pose, project, transform
from tasks.dense import depth_camera as DC
from tests.tasks.planning import stand_in

W, H = 160, 120
K = intrinsics(120.0, 120.0, (W - 1) / 2, (H - 1) / 2)


def _p(**overrides) -> dict:
    """The stage's defaults with ``overrides``: what a run passes to the functions."""
    return defaults(DC.DepthCameraConfig, **overrides)


def _plane(z0=1.0, slope=0.2):
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    # plane z = z0 + slope * x  ->  z = z0 / (1 - slope (u - cx) / fx)
    return (z0 / (1 - slope * (u - K[0, 2]) / K[0, 0])).astype(np.float32)


def test_plane_is_kept_and_smoothed():
    rng = np.random.default_rng(0)
    truth = _plane()
    noisy = truth + rng.normal(0, 0.002, truth.shape).astype(np.float32)
    out = filter_depth(noisy, _p())
    inner = np.s_[3:-3, 3:-3]
    assert np.isfinite(out[inner]).mean() > 0.99
    err_in = np.nanstd(noisy[inner] - truth[inner])
    err_out = np.nanstd(out[inner] - truth[inner])
    assert err_out < 0.5 * err_in  # smoothing averages the noise
    assert abs(np.nanmean(out[inner] - truth[inner])) < 3e-4  # without bias


def test_range_limits():
    z = np.full((H, W), 1.0, np.float32)
    z[:, :20] = 0.1
    z[:, -20:] = 9.0
    out = filter_depth(z, _p(depth_min_m=0.3, depth_max_m=4.0))
    assert np.isnan(out[:, :20]).all() and np.isnan(out[:, -20:]).all()
    assert np.isfinite(out[5:-5, 25:-25]).all()


def test_flying_pixels_at_step_edge_removed_step_kept():
    z = np.full((H, W), 1.0, np.float32)
    z[:, W // 2 :] = 2.0
    z[:, W // 2] = 1.5  # mixed pixels between foreground and background
    z[:, W // 2 + 1] = 1.8
    out = filter_depth(z, _p())
    assert np.isnan(out[:, W // 2]).all() and np.isnan(out[:, W // 2 + 1]).all()
    left, right = out[5:-5, 5 : W // 2 - 2], out[5:-5, W // 2 + 3 : -5]
    np.testing.assert_allclose(left, 1.0, atol=1e-6)  # the step is not blurred
    np.testing.assert_allclose(right, 2.0, atol=1e-6)
    # isolated speckle is removed
    z2 = np.full((H, W), np.nan, np.float32)
    z2[50, 50] = 1.0
    assert np.isnan(filter_depth(z2, _p())).all()


def test_normals_of_a_plane_face_the_camera():
    n = depth_normals(_plane(1.0, 0.0), K)
    inner = n[10:-10, 10:-10].reshape(-1, 3)
    np.testing.assert_allclose(inner, np.broadcast_to([0.0, 0.0, -1.0], inner.shape), atol=1e-6)


def _similarity(seed=1):
    rng = np.random.default_rng(seed)
    s = 0.37
    R = Rotation.from_rotvec(rng.normal(0, 0.6, 3)).as_matrix()
    t = rng.normal(0, 2, 3)
    return s, R, t


def test_ransac_similarity_recovers_known_transform():
    rng = np.random.default_rng(0)
    s, R, t = _similarity()
    src = rng.uniform([-1, -1, 1], [1, 1, 3], (300, 3))
    dst = s * src @ R.T + t
    dst += rng.normal(0, 0.002 * s, dst.shape)  # 2 mm noise in source units
    out = rng.random(300) < 0.3
    dst[out] += rng.normal(0, 0.5, (out.sum(), 3))  # 30 % gross outliers
    s2, R2, t2, inl = DC.ransac_similarity(src, dst, 0.01, 300, 0)
    assert s2 == pytest.approx(s, rel=2e-3)
    assert np.degrees(np.arccos(np.clip((np.trace(R2.T @ R) - 1) / 2, -1, 1))) < 0.2
    np.testing.assert_allclose(t2, t, atol=0.01)
    assert inl[~out].mean() > 0.95 and inl[out].mean() < 0.05


def test_combine_scales_is_robust():
    scales = [1.0, 1.001, 0.999, 1.0005, 1.5, 0.2]
    s, spread = combine_scales(scales, [100, 100, 100, 100, 100, 100], 0.01)
    assert s == pytest.approx(1.0, abs=2e-3)
    assert spread < 0.01


def _scene_frame(seed=0):
    """A depth frame of a box corner (3 planes) and a matching SfM model in other units."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    # world planes x = 0.4, y = 0.3, z = 2.0 seen from the origin: the nearest hit
    with np.errstate(divide="ignore"):
        ts = np.stack([0.4 / rays[..., 0], 0.3 / rays[..., 1], 2.0 / rays[..., 2]], -1)
    ts[ts <= 0] = np.inf
    z = ts.min(-1).astype(np.float32)  # rays have z = 1: t is z-depth
    z_noisy = z + rng.normal(0, 0.001, z.shape).astype(np.float32)
    pose_true = np.hstack([np.eye(3), np.zeros((3, 1))])  # depth camera at the world origin
    s, R, t = _similarity(seed + 3)
    # model frame: X_model = s R X_world + t; colour camera = depth camera
    Xw = (rays * z[..., None])[::7, ::7].reshape(-1, 3)
    Xm = s * Xw @ R.T + t
    cam_model = np.hstack([R.T, (-R.T @ t)[:, None]])  # cam_from_world in model units
    uv, _ = project(K, cam_model, Xm)
    P = len(Xm)
    model = SparseModel(
        names=["f0"],
        width=[W],
        height=[H],
        registered=np.array([True]),
        K=K[None],
        cam_from_world=cam_model[None],
        points_xyz=Xm,
        obs_view=np.zeros(P, np.int32),
        obs_point=np.arange(P, dtype=np.int32),
        obs_uv=uv + rng.normal(0, 0.3, uv.shape),
    )
    frame = DC.filter_task(_p(bilateral_radius=0), _Frame(z_noisy, pose_true))
    return frame, model, (s, R, t)


class _Frame:
    def __init__(self, z, pose):
        self.name = "f0"
        self.depth_z_m = z
        self.K = K
        self.cam_from_world = pose


def test_register_frame_recovers_scale_and_pose():
    frame, model, (s, R, t) = _scene_frame()
    reg = DC.register_frame(frame, model, _p())
    assert reg.ok and reg.mode == "sfm"
    assert reg.scale == pytest.approx(s, rel=3e-3)
    np.testing.assert_allclose(reg.R, R, atol=3e-3)
    scale = Metrics(values={"scale.model_to_m": 1.0 / reg.scale})
    dm = DC.frame_task({}, frame, reg, scale)
    assert dm.units == "model"
    # the model-frame map re-projects the model points onto their own depth
    Xm = model.points_xyz
    uv, zc = project(dm.K, dm.cam_from_world, Xm)
    np.testing.assert_allclose(zc, transform(model.cam_from_world[0], Xm)[:, 2], rtol=5e-3)


def test_register_known_pose_and_missing_pose():
    frame, _, _ = _scene_frame()
    reg = DC.register_frame(frame, None, _p())
    assert reg.ok and reg.mode == "known" and reg.scale == 1.0
    frame.cam_from_world = np.full((3, 4), np.nan)
    with pytest.raises(InputError, match="f0 has no pose"):
        DC.register_frame(frame, None, _p())
    np.testing.assert_allclose(invert_pose(invert_pose(np.eye(3, 4))), np.eye(3, 4))


def test_unregistered_view_is_reported_not_fatal():
    frame, model, _ = _scene_frame()
    model.registered[:] = False
    reg = DC.register_frame(frame, model, _p())
    assert not reg.ok and "not in the SfM model" in reg.problem
    dm = DC.frame_task({}, frame, reg, Metrics(values={"scale.model_to_m": 1.0}))
    assert dm.depth_z_m.size == 0


def test_bad_registration_option():
    with pytest.raises(InputError, match="registration"):
        DC.check_registration("magic")
    frame, model, _ = _scene_frame()
    with pytest.raises(InputError, match="registration='magic'"):
        DC.register_frame(frame, model, _p(registration="magic"))
    assert isinstance(DepthMap(name="x"), DepthMap)


# Stand-in upstream stages for planning tests (the tasks are declared, never run).


_fake_frame = stand_in("test.frame")


_fake_meta = stand_in("test.meta")


def _fake_dataset(g, ground_truth: bool):
    from tasks.core.outputs import DatasetOutput, ViewInput

    frames = g.map(_fake_frame, {f"frame_{i:05d}": {"params": {"i": i}} for i in range(3)})
    views = {n: ViewInput(name=n) for n in frames}
    if ground_truth:  # the built-in scene: its renders are the depth frames
        return DatasetOutput(
            meta=g.task(_fake_meta), views=views, ground_truth=True, renders=frames
        )
    return DatasetOutput(meta=g.task(_fake_meta), views=views, depth_frames=frames)


def plan_fake_rgbd(cfg: dict, g):
    return _fake_dataset(g, ground_truth=False)


def plan_fake_scene(cfg: dict, g):
    return _fake_dataset(g, ground_truth=True)


def plan_fake_ingest(cfg: dict, g):
    from tasks.core.outputs import IngestOutput

    return IngestOutput(images={}, meta=g.stage("dataset").meta)


def _plan(dataset: str = "plan_fake_rgbd", **values):
    from pipeline.graph import GraphBuilder

    here = "tests.tasks.test_depth_camera"
    g = GraphBuilder(
        config={
            "dataset": {"impl": f"{here}:{dataset}"},
            "ingest": {"impl": f"{here}:plan_fake_ingest"},
            "depth_camera": {"impl": "tasks.dense.depth_camera:plan_depth_camera", **_p(**values)},
        }
    )
    return g.stage("depth_camera")


def _keys(nodes: dict) -> list:
    return [n.key for n in nodes.values()]


def test_planner_without_sfm_keeps_frames_independent():
    out = _plan()
    names = ["frame_00000", "frame_00001", "frame_00002"]
    assert list(out.filtered) == list(out.registrations) == list(out.frames) == names
    assert out.filtered["frame_00001"].label == "depth_camera.filter[frame_00001]"
    assert out.metric and out.metrics is None  # no ground truth: no evaluation
    # without SfM the frames' own poses are the model frame: no frame reads the scale task
    assert all("scale" not in n.inputs for n in out.frames.values())
    assert out.scale.inputs["registrations"] == list(out.registrations.values())
    # a registration value leaves the filtered frames cached; a filter value does not
    reg = _plan(ransac_rel=0.05)
    assert _keys(reg.filtered) == _keys(out.filtered)
    assert all(a != b for a, b in zip(_keys(reg.registrations), _keys(out.registrations)))
    assert reg.scale.key != out.scale.key
    flt = _plan(depth_max_m=3.0)
    assert all(a != b for a, b in zip(_keys(flt.filtered), _keys(out.filtered)))
    assert _plan(scale_huber=0.02).scale.key != out.scale.key


def test_planner_evaluates_against_ground_truth_only():
    out = _plan("plan_fake_scene")
    assert out.metrics is not None and out.metrics.params["tau_m"] == _p()["tau_m"]
    other = _plan("plan_fake_scene", tau_m=0.01)
    assert _keys(other.frames) == _keys(out.frames) and other.scale.key == out.scale.key
    assert other.metrics.key != out.metrics.key


def test_planner_refuses_bad_registration():
    with pytest.raises(InputError, match="registration='magic'"):
        _plan(registration="magic")
    with pytest.raises(InputError, match="needs an sfm stage"):
        _plan(registration="sfm")


@pytest.mark.slow
def test_indoor_scale_from_depth_camera(tmp_path, tmp_path_factory):
    """sfm=colmap (arbitrary units) on the built-in scene: the depth camera gives the scale.

    Then TSDF fusion of the registered frames (model units) scored against the GT mesh.  On
    the cache the end-to-end modules share: the SfM (and the depth camera's tasks) of the
    README's job are this run's.
    """
    import json

    from tests.conftest import cli, shared_cache

    run_dir = tmp_path / "run"
    cli(
        "+experiment=indoor_dense",
        "~views",
        "~densify",
        "depth_camera=default",
        "fuse=tsdf",
        "fuse.voxel_size_m=0.005",
        f"hydra.run.dir={run_dir}",
        f"cache.root={shared_cache(tmp_path_factory)}",
    )
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["scale.frames"] >= 10
    assert m["scale.rel_error"] <= 0.01
    assert m["depth_camera.fscore"] > 0.8
    for obj in ("box", "cylinder", "sphere", "block"):
        assert m[f"depth_camera.{obj}.completeness"] > 0.7
    assert m["tsdf.fscore"] > 0.85 and m["tsdf.accuracy_median_m"] < 0.003
    assert (run_dir / "tsdf_mesh.ply").stat().st_size > 0
