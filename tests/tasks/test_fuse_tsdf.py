"""fuse=tsdf: TSDF of a synthetic sphere, grid store / restore, end-to-end runs and caching."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.taskdef import Params, defaults, taskdef
from tasks.core.artifacts import InputError
from tasks.core.geometry import intrinsics, look_at
from tasks.fusion import tsdf as F
from tasks.io.trajectory import write_log_trajectory
from tests.conftest import DATA, needs_data

W, H = 160, 120
K = intrinsics(140.0, 140.0, (W - 1) / 2, (H - 1) / 2)
R_SPHERE = 0.3
PARAMS = defaults(F.TsdfFuseConfig, voxel_size_m=0.01, block_count=200)


def task_params(fn, **overrides) -> Params:
    """What the engine gives task ``fn``: its declared values (``PARAMS`` with ``overrides``)."""
    values = {**PARAMS, **overrides}
    return Params({k: values[k] for k in taskdef(fn).reads}, taskdef(fn).name)


def _sphere_frames(n=8):
    """z-depth of a sphere (centre 0, radius 0.3 m) from n cameras 1 m away."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    frames = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        eye = np.array([np.cos(a), np.sin(a), 0.4 * np.sin(3 * a)])
        pose = look_at(eye, [0, 0, 0])
        R, c = pose[:, :3], eye
        d = d_cam @ R  # world directions with camera z = 1
        b = np.einsum("hwc,c->hw", d, c)
        aa = np.einsum("hwc,hwc->hw", d, d)
        disc = b**2 - aa * (c @ c - R_SPHERE**2)
        with np.errstate(invalid="ignore"):
            t = (-b - np.sqrt(disc)) / aa  # ray parameter = z-depth (rays have z = 1)
        z = np.where(disc > 0, t, np.nan).astype(np.float32)
        rgb = np.full((H, W, 3), 200, np.uint8)
        frames.append((z, K, pose, rgb))
    return frames


def _mesh(vbg, wt=1.0):
    m = vbg.extract_triangle_mesh(weight_threshold=wt)
    return m.vertex.positions.numpy(), m.triangle.indices.numpy()


def test_sphere_mesh_within_a_voxel():
    vbg = F.new_grid(0.01, 8, 200)  # small capacity: the hash map grows
    assert F.integrate_frames(vbg, _sphere_frames(), PARAMS) == 8
    V, Fc = _mesh(vbg)
    assert len(Fc) > 5000
    r = np.linalg.norm(V, axis=1)
    assert np.abs(r - R_SPHERE).max() < 0.01  # within one voxel of the truth
    assert np.abs(r - R_SPHERE).mean() < 0.002


def test_chunked_integration_equals_one_pass():
    frames = _sphere_frames()
    one = F.new_grid(0.01, 8, 200)
    F.integrate_frames(one, frames, PARAMS)
    first = F.new_grid(0.01, 8, 200)
    F.integrate_frames(first, frames[:3], PARAMS)
    state = F.grid_state(first, 0.01, 8)
    assert state.keys.shape[1] == 3 and state.tsdf.shape[1:] == (8, 8, 8, 1)
    second = F.restore_grid(state, 200)
    F.integrate_frames(second, frames[3:], PARAMS)
    Va, Fa = _mesh(one)
    Vb, Fb = _mesh(second)
    assert len(Fa) == len(Fb)
    np.testing.assert_allclose(np.sort(Va, axis=0), np.sort(Vb, axis=0), atol=1e-6)


def test_chunk_and_surface_tasks(tmp_path):
    class Frame:
        def __init__(self, i, z, pose):
            self.name, self.depth_z_m, self.K, self.cam_from_world = f"f{i}", z, K, pose

    class Image:
        ok, rgb = True, np.full((H * 2, W * 2, 3), 90, np.uint8)  # resized to the depth grid

    frames = [Frame(i, z, pose) for i, (z, _, pose, _) in enumerate(_sphere_frames())]
    chunk = task_params(F.chunk_task, chunk_frames=4)
    s0 = F.chunk_task(chunk, frames[:4], [Image()] * 4)
    s1 = F.chunk_task(chunk, frames[4:], [Image()] * 4, prev=s0)
    assert s1.frames == [f"f{i}" for i in range(8)]
    with pytest.raises(InputError, match="chunk_frames=3"):
        F.chunk_task(task_params(F.chunk_task, chunk_frames=3), frames[:4], [Image()] * 4)
    surf = F.surface_task(task_params(F.surface_task), s1)
    assert len(surf.faces) > 5000 and surf.units == "m"
    assert np.abs(np.linalg.norm(surf.points, axis=1) - R_SPHERE).max() < 0.01
    assert abs(int(np.median(surf.vertex_colors[:, 0])) - 90) <= 2
    out = F.export_surface(surf, tmp_path)
    assert (tmp_path / out["tsdf_mesh"]).stat().st_size > 0
    from tasks.core.o3d import import_open3d

    mesh = import_open3d().io.read_triangle_mesh(str(tmp_path / "tsdf_mesh.ply"))
    assert len(mesh.triangles) == len(surf.faces)


def test_a_tsdf_without_surface_stops_the_run():
    empty = F.grid_state(F.new_grid(0.01, 8, 200), 0.01, 8)
    empty.frames = ["f0", "f1"]
    with pytest.raises(
        InputError,
        match=r"^fuse\.tsdf: the TSDF fused into 0 points: none of the 2 depth frames put any "
        r"depth into the grid",
    ):
        F.surface_task(task_params(F.surface_task), empty)
    vbg = F.new_grid(0.01, 8, 200)
    F.integrate_frames(vbg, _sphere_frames(), PARAMS)  # a voxel is seen by 8 frames at most
    seen = F.grid_state(vbg, 0.01, 8)
    seen.frames = [f"f{i}" for i in range(8)]
    with pytest.raises(
        InputError,
        match=r"blocks the 8 frames touched hold no surface with fuse\.weight_threshold=9",
    ):
        F.surface_task(task_params(F.surface_task, weight_threshold=9.0), seen)
    assert len(F.surface_task(task_params(F.surface_task), seen).points) > 0


def _section(module, stage: str, option: str, **overrides) -> dict:
    """A stage's config section as a run composes it: ``impl`` and its schema's defaults."""
    schema = module.CONFIGS[(stage, option)]
    impl = next(f.default for f in dataclasses.fields(schema) if f.name == "impl")
    return {"impl": impl, **defaults(schema, **overrides)}


def _rgbd_config(path, cache, **dataset):
    from tasks.datasets import rgbd as D
    from tasks.sparse import ingest as I

    return {
        "dataset": _section(D, "dataset", "rgbd", path=str(path), **dataset),
        "ingest": _section(I, "ingest", "default", max_size=None, min_images=1),
        "fuse": _section(F, "fuse", "tsdf", chunk_frames=2),
        "cache": {"root": str(cache)},
        "cluster": {"kind": "threads", "workers": 2},
    }


@pytest.mark.slow
@needs_data("redwood_rgbd5")
def test_redwood_tsdf_and_append_caching(tmp_path):
    from pipeline.app import run
    from tests.conftest import statuses

    cache = tmp_path / "cache"
    man = run(_rgbd_config(DATA / "redwood_rgbd5", cache, limit=3), tmp_path / "r3")
    st = statuses(man)
    assert st["fuse.tsdf_chunk[0]"] == "computed" and st["fuse.tsdf_chunk[1]"] == "computed"
    man = run(_rgbd_config(DATA / "redwood_rgbd5", cache), tmp_path / "r5")
    st = statuses(man)
    # frames 0-2 are read and filtered once; chunk 0 (frames 0, 1) is reused
    assert st["dataset.depth[00000]"] == "cached" and st["fuse.tsdf_filter[00002]"] == "cached"
    assert st["fuse.tsdf_chunk[0]"] == "cached"
    assert st["fuse.tsdf_chunk[1]"] == "computed" and st["fuse.tsdf_chunk[2]"] == "computed"
    from tasks.core.o3d import import_open3d

    mesh = import_open3d().io.read_triangle_mesh(str(tmp_path / "r5" / "tsdf_mesh.ply"))
    assert len(mesh.triangles) > 50000
    assert (tmp_path / "r5" / "tsdf_points.ply").stat().st_size > 0


@pytest.mark.slow
@needs_data("livingroom1_micro")
def test_livingroom_tsdf(tmp_path):
    from pipeline.app import run

    cfg = _rgbd_config(
        DATA / "livingroom1_micro",
        tmp_path / "cache",
        fx=525,
        fy=525,
        cx=319.5,
        cy=239.5,
        stride=4,
    )
    cfg["fuse"]["chunk_frames"] = 20
    man = run(cfg, tmp_path / "run")
    assert man["exports"]["tsdf_mesh"] == "tsdf_mesh.ply"
    from tasks.core.o3d import import_open3d

    mesh = import_open3d().io.read_triangle_mesh(str(tmp_path / "run" / "tsdf_mesh.ply"))
    assert len(mesh.triangles) > 100000


def test_pipeline_on_synthetic_rgbd_sequence(tmp_path):
    """dataset=rgbd + depth_camera (known poses) + fuse=tsdf through the engine; appending."""
    import json

    import cv2

    from pipeline.app import run
    from tasks.dense import depth_camera as DC
    from tests.conftest import statuses

    seq = tmp_path / "seq"
    (seq / "color").mkdir(parents=True)
    (seq / "depth").mkdir()
    frames = _sphere_frames(6)
    for i, (z, _, _, rgb) in enumerate(frames):
        cv2.imwrite(str(seq / "color" / f"{i:05d}.png"), rgb)
        mm = np.where(np.isfinite(z), np.round(z * 1000), 0).astype(np.uint16)
        cv2.imwrite(str(seq / "depth" / f"{i:05d}.png"), mm)
    k = [K[0, 0], 0, 0, 0, K[1, 1], 0, K[0, 2], K[1, 2], 1]
    (seq / "camera.json").write_text(json.dumps({"width": W, "height": H, "intrinsic_matrix": k}))
    write_log_trajectory(seq / "trajectory.log", np.array([f[2] for f in frames]))
    cfg = _rgbd_config(seq, tmp_path / "cache", limit=4)
    cfg["depth_camera"] = _section(DC, "depth_camera", "default")
    cfg["fuse"]["voxel_size_m"] = 0.01
    man = run(cfg, tmp_path / "run4")
    assert statuses(man)["depth_camera.scale"] == "computed"
    cfg["dataset"]["limit"] = None
    man = run(cfg, tmp_path / "run6")
    st = statuses(man)
    assert st["depth_camera.frame[00003]"] == "cached" and st["fuse.tsdf_chunk[1]"] == "cached"
    assert st["fuse.tsdf_chunk[2]"] == "computed"
    from tasks.core.o3d import import_open3d

    mesh = import_open3d().io.read_triangle_mesh(str(tmp_path / "run6" / "tsdf_mesh.ply"))
    r = np.linalg.norm(np.asarray(mesh.vertices), axis=1)
    assert len(mesh.triangles) > 3000 and np.abs(r - R_SPHERE).max() < 0.012
    m = json.loads((tmp_path / "run6" / "metrics.json").read_text())
    assert m["scale.model_to_m"] == 1.0 and m["scale.frames"] == 6


# ------------------------------------------------------------------------------------------
# The planner on fake upstream stages (tests/tasks/test_fuse.py)
# ------------------------------------------------------------------------------------------


def _tsdf_graph(values=None, **kw):
    from tests.tasks.test_fuse import by_label, fake_config, graph

    values = defaults(F.TsdfFuseConfig, chunk_frames=3) if values is None else values
    g = graph(fake_config("tasks.fusion.tsdf:plan_tsdf", values, **kw))
    return g, by_label(g)


def test_plan_tsdf_filters_the_datasets_frames_itself():
    from tasks.core.outputs import FuseOutput

    g, nodes = _tsdf_graph(densify=None)
    out = g.stage("fuse")
    assert isinstance(out, FuseOutput) and out.cloud is None
    for v in "abcd":  # the built-in scene's renders, filtered by fuse=tsdf's own task
        node = nodes[f"fuse.tsdf_filter[{v}]"]
        assert node.inputs["frame"].label == f"render[{v}]" and node.view == v
        assert set(node.params) == set(F.FILTER_READS)
    assert nodes["fuse.tsdf_filter[a]"].params["filter_depth_max_m"] == 4.0
    c0, c1 = out.chunks
    assert [n.label for n in c0.inputs["frames"]] == [f"fuse.tsdf_filter[{v}]" for v in "abc"]
    assert [n.label for n in c0.inputs["images"]] == [f"image[{v}]" for v in "abc"]
    assert [n.label for n in c1.inputs["images"]] == ["image[d]"] and c1.inputs["prev"] is c0
    assert "scale" not in c0.inputs and out.surface.inputs["state"] is c1
    assert set(c0.params) == set(F.CHUNK_READS)
    assert set(out.metrics.inputs) == {"surface", "meta"}  # metric frames: no model
    # an RGB-D folder (no ground truth): its depth frames, no metrics
    g, nodes = _tsdf_graph(gt=False, depth_frames=True, densify=None)
    assert nodes["fuse.tsdf_filter[b]"].inputs["frame"].label == "depth_frame[b]"
    assert g.stage("fuse").metrics is None


def test_the_filter_is_the_depth_cameras_by_default():
    """fuse=tsdf filters like depth_camera=default (same values), with or without the filter."""
    from tasks.core.depth import FILTER_DEFAULTS, FILTER_KEYS, filter_depth
    from tasks.dense import depth_camera as DC

    dc = defaults(DC.CONFIGS[("depth_camera", "default")])
    assert {k: dc[k] for k in FILTER_KEYS} == FILTER_DEFAULTS
    assert {k: PARAMS[f"filter_{k}"] for k in FILTER_KEYS} == FILTER_DEFAULTS

    z, _, pose, _ = _sphere_frames(1)[0]

    class Render:  # the built-in scene's depth camera: uint16 mm, 0 missing
        name, K_depth, cam_from_world = "v", K, pose

    Render.depth_camera_mm = np.where(np.isfinite(z), np.round(z * 1000), 0).astype(np.uint16)
    raw = Render.depth_camera_mm.astype(np.float32) / 1000.0
    raw[Render.depth_camera_mm == 0] = np.nan
    dm = F.filter_task(task_params(F.filter_task), Render())
    np.testing.assert_array_equal(dm.depth_z_m, filter_depth(raw, FILTER_DEFAULTS))
    assert dm.name == "v" and dm.units == "m" and dm.normals_cam.shape == z.shape + (3,)
    unfiltered = F.filter_task(task_params(F.filter_task, filter=False), Render())
    np.testing.assert_array_equal(unfiltered.depth_z_m, raw)


def test_plan_tsdf_with_a_depth_camera_stage():
    g, nodes = _tsdf_graph(depth_camera=True, densify=None)
    out = g.stage("fuse")
    assert not any(label.startswith("fuse.tsdf_filter") for label in nodes)
    c0 = out.chunks[0]
    assert [n.label for n in c0.inputs["frames"]] == [f"dc_frame[{v}]" for v in "abc"]
    assert (
        c0.inputs["scale"].label == "dc_scale" and out.surface.inputs["scale"].label == "dc_scale"
    )
    assert out.metrics.inputs["model"].label == "model"
    # without SfM the depth camera's frames are metric: no scale, so no chunk depends on all
    g, nodes = _tsdf_graph(depth_camera=True, densify=None, sfm=None)
    assert "scale" not in g.stage("fuse").chunks[0].inputs
    assert "model" not in g.stage("fuse").metrics.inputs


def test_plan_tsdf_errors_and_declared_values():
    from tests.tasks.test_fuse import check_declared_values, fake_config

    with pytest.raises(InputError, match="chunk_frames=0"):
        _tsdf_graph(defaults(F.TsdfFuseConfig, chunk_frames=0), densify=None)
    with pytest.raises(InputError, match="no depth frames"):
        _tsdf_graph(gt=False, densify=None)
    declared = check_declared_values(
        F.TsdfFuseConfig,
        lambda values: fake_config("tasks.fusion.tsdf:plan_tsdf", values, densify=None),
    )
    assert all(declared.values()), declared
