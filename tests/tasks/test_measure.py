"""Tests of the measure stage (tasks.analysis.measure and its modules): segmentation, closing,
measuring and units on synthetic meshes with known answers; end-to-end runs on the built-in
scene (slow)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from pipeline.graph import GraphBuilder
from pipeline.taskdef import defaults, taskdef
from tasks.analysis import closing, document, groundtruth, measure, meshops
from tasks.core.artifacts import DatasetMeta, InputError, Metrics, TriangleMesh
from tasks.core.outputs import (
    DatasetOutput,
    DepthCameraOutput,
    IngestOutput,
    MeasureOutput,
    MeshOutput,
    SfmOutput,
)
from tests.tasks.planning import stand_in


def P(**overrides) -> dict:
    """measure=default's values with ``overrides`` (what a run passes the task)."""
    return defaults(measure.MeasureConfig, **overrides)


# ------------------------------------------------------------------------ synthetic meshes


def _grid(nu: int, nv: int):
    """Faces (CCW in (u, v)) of an nu x nv vertex grid, vertex index i * nv + j."""
    i, j = np.meshgrid(np.arange(nu - 1), np.arange(nv - 1), indexing="ij")
    a = (i * nv + j).ravel()
    b, c, d = a + nv, a + nv + 1, a + 1
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def plane_mesh(half: float = 0.5, n: int = 61, z: float = 0.0):
    """The square [-half, half]^2 at height z, normal +z."""
    u = np.linspace(-half, half, n)
    X, Y = np.meshgrid(u, u, indexing="ij")
    V = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)
    return V, _grid(n, n)


def open_box(lo, hi, n: int = 16):
    """A box without its bottom face (as a reconstruction sees it), outward faces."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    parts = []
    t = np.linspace(0.0, 1.0, n)
    A, B = np.meshgrid(t, t, indexing="ij")
    A, B = A.ravel(), B.ravel()
    F = _grid(n, n)
    d = hi - lo
    # (origin, u axis, v axis) with u x v pointing outward
    faces = [
        (lo + [0, 0, d[2]], [d[0], 0, 0], [0, d[1], 0]),  # top, +z
        (lo, [0, d[1], 0], [0, 0, d[2]]) and (lo, [0, 0, d[2]], [0, d[1], 0]),  # -x
        (lo + [d[0], 0, 0], [0, d[1], 0], [0, 0, d[2]]),  # +x
        (lo, [d[0], 0, 0], [0, 0, d[2]]),  # -y
        (lo + [0, d[1], 0], [0, 0, d[2]], [d[0], 0, 0]),  # +y
    ]
    for o, u, v in faces:
        P = np.asarray(o) + A[:, None] * np.asarray(u) + B[:, None] * np.asarray(v)
        parts.append((P, F))
    return _merge(parts)


def open_cylinder(cx, cy, r, h, seg: int = 96, rows: int = 24):
    """A cylinder standing on z = 0 without its bottom disc, top capped, outward faces."""
    ang = np.linspace(0, 2 * np.pi, seg, endpoint=False)
    zs = np.linspace(0.0, h, rows)
    V = np.array([[cx + r * np.cos(a), cy + r * np.sin(a), z] for z in zs for a in ang])
    F = []
    for k in range(rows - 1):
        for s in range(seg):
            a, b = k * seg + s, k * seg + (s + 1) % seg
            c, d = b + seg, a + seg
            F += [[a, b, c], [a, c, d]]
    top = len(V)
    V = np.vstack([V, [cx, cy, h]])
    for s in range(seg):
        a, b = (rows - 1) * seg + s, (rows - 1) * seg + (s + 1) % seg
        F.append([a, b, top])
    return V, np.asarray(F)


def _merge(parts):
    Vs, Fs, off = [], [], 0
    for V, F in parts:
        Vs.append(V)
        Fs.append(np.asarray(F) + off)
        off += len(V)
    V, F = np.vstack(Vs), np.vstack(Fs)
    # weld duplicate vertices (shared box edges) so the surface is one piece
    key = np.round(V / 1e-9).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    F = inv.reshape(-1)[F]
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
    return V[first], F


def scene(scale: float = 1.0, units: str = "model"):
    """A 1 m plane with a 0.30 x 0.20 x 0.15 box and a cylinder r 0.06 h 0.20 standing on it."""
    mesh = _merge(
        [
            plane_mesh(),
            open_box([-0.35, -0.10, 0.0], [-0.05, 0.10, 0.15]),
            open_cylinder(0.2, 0.1, 0.06, 0.20),
        ]
    )
    return TriangleMesh(
        vertices=mesh[0] * scale, faces=mesh[1].astype(np.int32), units=units, method="test"
    )


BOX = {"dims": (0.30, 0.20, 0.15), "area": 0.27, "volume": 0.009}
CYL_AREA = 2 * np.pi * 0.06 * 0.2 + 2 * np.pi * 0.06**2
CYL_VOL = np.pi * 0.06**2 * 0.2


def _by_size(doc):
    return sorted(doc["objects"], key=lambda o: -o["area"])


# -------------------------------------------------------------------------------- tests


def test_cut_above_splits_faces_and_keeps_orientation():
    V, F = open_box([0, 0, 0], [1, 1, 1], n=3)
    Vc, Fc, hc = meshops.cut_above(V, F, V[:, 2], 0.25)
    assert hc.min() >= 0.25 - 1e-6
    a, _ = meshops.area_volume(Vc, Fc)
    assert a == pytest.approx(1.0 + 4 * 0.75, rel=1e-9)  # top + four sides above the cut
    topo = meshops.closure_topology(Fc, len(Vc))
    assert topo["inconsistent_edges"] == 0 and topo["nonmanifold_edges"] == 0
    loops = meshops.boundary_loops(Fc, len(Vc))
    assert len(loops) == 1 and np.allclose(Vc[loops[0], 2], 0.25)


def test_pinched_boundary_is_split_into_simple_loops_and_filled_manifold():
    # two squares of a surface meeting at one corner (vertex 0): the boundary passes vertex 0
    # twice; one fan over that walk would give the spoke to vertex 0 four faces
    V = np.array(
        [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [-1, 0, 0], [-1, -1, 0], [0, -1, 0]],
        float,
    )
    quads = [[0, 1, 2, 3], [0, 4, 5, 6]]
    for shift in range(4):  # every start of the walk, the pinch vertex's included
        F = np.array([[q[0], q[1], q[2]] for q in quads] + [[q[0], q[2], q[3]] for q in quads])
        F = np.roll(F, shift, axis=0)
        loops = meshops.boundary_loops(F, len(V))
        assert sorted(len(lp) for lp in loops) == [4, 4]
        assert all(len(set(lp.tolist())) == len(lp) for lp in loops)
        Vf, Ff, filled, left = closing.fill_holes(V, F, loops, 10.0)
        assert filled == 2 and not left
        topo = meshops.closure_topology(Ff, len(Vf))
        assert topo["nonmanifold_edges"] == 0 and topo["inconsistent_edges"] == 0


def test_box_and_cylinder_on_a_plane_are_found_and_measured():
    res = measure.measure_mesh(scene(), P())
    doc = res.document
    kinds = [p["kind"] for p in doc["planes"]]
    assert kinds.count("support") == 1, doc["planes"]
    assert len(doc["objects"]) == 2, [o["dimensions"] for o in doc["objects"]]
    box, cyl = _by_size(doc)
    d = box["dimensions"]
    assert d["length"] == pytest.approx(0.30, rel=0.005)
    assert d["width"] == pytest.approx(0.20, rel=0.005)
    assert d["height"] == pytest.approx(0.15, rel=0.005)
    assert box["area"] == pytest.approx(BOX["area"], rel=0.01)
    assert box["volume"] == pytest.approx(BOX["volume"], rel=0.01)
    assert box["volume_problem"] is None
    assert box["closing"]["topology"]["boundary_edges"] == 0
    c = cyl["dimensions"]
    assert c["length"] == pytest.approx(0.12, rel=0.01)
    assert c["width"] == pytest.approx(0.12, rel=0.01)
    assert c["height"] == pytest.approx(0.20, rel=0.005)
    # a 96-gon: area and volume 0.07 % below the circle's
    assert cyl["area"] == pytest.approx(CYL_AREA, rel=0.01)
    assert cyl["volume"] == pytest.approx(CYL_VOL, rel=0.01)
    # centroid of the solid box, model frame
    assert np.allclose(box["centroid_model"], [-0.2, 0.0, 0.075], atol=2e-3)
    # no scale source: arbitrary units, no metric claim
    assert doc["units"] == "arbitrary units" and doc["metric"] is False
    assert "known_distance" in doc["how_to_fix"]


def test_base_modes_bound_the_volume():
    flat = measure.measure_mesh(scene(), P(base="flat")).document
    vert = measure.measure_mesh(scene(), P(base="vertical")).document
    vf, vv = _by_size(flat)[0]["volume"], _by_size(vert)[0]["volume"]
    assert vv == pytest.approx(BOX["volume"], rel=0.01)
    assert vf < vv * 0.97  # the flat cap loses the slab under the cut


def test_known_distance_and_known_object_give_metres():
    mesh = scene(scale=3.0)  # model units: 3 per metre
    doc = measure.measure_mesh(
        mesh, P(known_distance={"a": [0, 0, 0], "b": [3, 0, 0], "metres": 1.0})
    ).document
    assert doc["units"] == "m" and doc["metric"] is True
    assert "known distance" in doc["scale"]["source"]
    box = _by_size(doc)[0]
    assert box["dimensions"]["length"] == pytest.approx(0.30, rel=0.005)
    assert box["volume"] == pytest.approx(0.009, rel=0.01)
    doc = measure.measure_mesh(
        mesh, P(known_object={"name_or_index": 0, "dimension": "height", "metres": 0.15})
    ).document
    box = _by_size(doc)[0]
    assert doc["units"] == "m"
    assert box["dimensions"]["height"] == pytest.approx(0.15, rel=1e-6)
    assert box["dimensions"]["length"] == pytest.approx(0.30, rel=0.01)
    with pytest.raises(InputError, match="known_object"):
        measure.measure_mesh(
            mesh, P(known_object={"name_or_index": "teapot", "dimension": "height", "metres": 1})
        )


def test_depth_camera_scale_and_metric_mesh():
    mesh = scene(scale=2.0)
    s = Metrics(values={"scale.model_to_m": 0.5, "scale.spread": 0.001, "scale.frames": 4})
    doc = measure.measure_mesh(mesh, P(), depth_scale=s).document
    assert doc["units"] == "m" and "depth camera" in doc["scale"]["source"]
    box = _by_size(doc)[0]
    assert box["dimensions"]["width"] == pytest.approx(0.20, rel=0.005)
    assert box["uncertainty"]["volume"] > 0
    doc = measure.measure_mesh(scene(units="m"), P()).document
    assert doc["units"] == "m" and doc["scale"]["metres_per_model_unit"] == 1.0


def test_ground_truth_metrics_match_objects():
    gt = [
        {
            "name": "box",
            "dims_m": [0.30, 0.20, 0.15],
            "area_m2": 0.27,
            "volume_m3": 0.009,
            "center_m": [-0.2, 0.0, 0.075],
        },
        {
            "name": "cylinder",
            "dims_m": [0.12, 0.12, 0.20],
            "area_m2": CYL_AREA,
            "volume_m3": CYL_VOL,
            "center_m": [0.2, 0.1, 0.1],
        },
    ]
    meta = DatasetMeta(names=[], width=[], height=[], camera_group=[], metric=True, gt_objects=gt)
    res = measure.measure_mesh(scene(units="m"), P(), meta=meta)
    names = sorted(o.get("gt_name") for o in res.document["objects"])
    assert names == ["box", "cylinder"]
    m = groundtruth.gt_metrics(res, meta)
    assert m["measure.matched"] == 2
    for q in ("dim_x", "dim_y", "dim_z", "area", "volume"):
        assert m[f"measure.box.{q}.rel_error"] < 0.01, (q, m)
    # arbitrary units: no metric claim, no errors
    res = measure.measure_mesh(
        scene(),
        P(),
        meta=DatasetMeta(
            names=[], width=[], height=[], camera_group=[], metric=False, gt_objects=gt
        ),
    )
    assert not any(k.endswith("rel_error") for k in groundtruth.gt_metrics(res, meta))


def test_empty_mesh_is_a_clear_input_error():
    with pytest.raises(InputError, match="empty"):
        measure.measure_mesh(TriangleMesh(), P())


def test_a_single_plane_gives_no_object_and_a_message(tmp_path):
    V, F = plane_mesh()
    res = measure.measure_mesh(TriangleMesh(vertices=V, faces=F.astype(np.int32)), P())
    doc = res.document
    assert doc["objects"] == [] and "no object" in doc["problems"][0]
    out = document.export_measurements(res, tmp_path)
    assert json.loads((tmp_path / out["measurements"]).read_text())["objects"] == []
    assert (tmp_path / "measure" / "objects.png").stat().st_size > 1000


def test_open_object_has_no_volume_but_a_reason():
    V, F = open_box([-0.15, -0.1, 0.0], [0.15, 0.1, 0.15])
    top = (V[F][:, :, 2] > 0.149).all(1)  # drop the top face: a big hole
    Vp, Fp = plane_mesh()
    mesh = _merge([(Vp, Fp), (V, F[~top])])
    doc = measure.measure_mesh(
        TriangleMesh(vertices=mesh[0], faces=mesh[1].astype(np.int32)), P(max_hole_rel=0.1)
    ).document
    (box,) = doc["objects"]
    assert box["volume"] is None and "open mesh" in box["volume_problem"]
    assert box["area"] > 0
    # a Poisson re-mesh closes it, but balloons over the open top: a volume with a wide
    # uncertainty (the difference to the open mesh's signed volume)
    doc = measure.measure_mesh(
        TriangleMesh(vertices=mesh[0], faces=mesh[1].astype(np.int32)),
        P(max_hole_rel=0.1, fallback_depth=7),
    ).document
    (box,) = doc["objects"]
    assert box["volume_method"].startswith("Poisson re-mesh") and box["volume"] > 0.009
    assert box["uncertainty"]["volume"] >= box["volume"] - 0.009
    # allowed to fill a hole that large, the volume is back
    doc = measure.measure_mesh(
        TriangleMesh(vertices=mesh[0], faces=mesh[1].astype(np.int32)), P(max_hole_rel=3.0)
    ).document
    assert doc["objects"][0]["volume"] == pytest.approx(0.009, rel=0.01)


def test_free_standing_closed_object_without_plane():
    V, F = open_box([0, 0, 0], [0.3, 0.2, 0.1])  # no plane: its open bottom is a hole
    mesh = TriangleMesh(vertices=V, faces=F.astype(np.int32))
    doc = measure.measure_mesh(mesh, P(max_hole_rel=0.5)).document
    assert doc["objects"][0]["volume"] is None  # perimeter 1.0 > 0.5 x diagonal 0.37
    doc = measure.measure_mesh(mesh, P(max_hole_rel=3.0)).document
    (o,) = doc["objects"]
    assert o["support_plane"] is None
    assert o["volume"] == pytest.approx(0.3 * 0.2 * 0.1, rel=1e-6)
    assert sorted(o["aabb_model"]) == pytest.approx([0.1, 0.2, 0.3], rel=1e-6)


def test_bad_params_fail_clearly():
    with pytest.raises(InputError, match="measure.base"):
        measure.check_params(P(base="round"))
    with pytest.raises(InputError, match="measure.base"):
        measure.measure_mesh(scene(), P(base="round"))
    with pytest.raises(KeyError, match="colour"):  # the schema knows its values
        P(colour=1)
    with pytest.raises(InputError, match="known_distance"):
        measure.measure_mesh(scene(), P(known_distance={"a": [0, 0, 0]}))


def test_uncertainty_and_json_are_plain():
    res = measure.measure_mesh(scene(), P())
    text = json.dumps(document.public(res.document), allow_nan=False)
    assert "_gt_axes" not in text
    for o in res.document["objects"]:
        assert all(v is None or (math.isfinite(v) and v >= 0) for v in o["uncertainty"].values())


def test_the_document_holds_no_time_and_the_task_reads_every_value():
    """Same mesh, same document (no wall-clock time in the cached result); measure.objects
    declares every value of the schema, measure.metrics none."""
    a = measure.measure_mesh(scene(), P()).document
    b = measure.measure_mesh(scene(), P()).document
    assert "seconds" not in a and json.dumps(a, default=str) == json.dumps(b, default=str)
    values = {f.name for f in dataclasses.fields(measure.MeasureConfig)} - {"impl"}
    assert set(taskdef(measure.objects_task).reads) == values
    assert taskdef(measure.metrics_task).reads == () and measure.MeasureConfig.__inert__ == ()


# End to end on the built-in scene: tests/test_e2e_full.py


_node = stand_in("test.node")


def test_plan_measures_the_mesh_and_scores_it_on_built_in_scenes():
    for ground_truth in (True, False):
        cfg = P()
        config = {"measure": {"impl": "x:y", **cfg}}
        config.update({s: {"impl": "x:y"} for s in ("mesh", "sfm", "depth_camera")})
        g = GraphBuilder(config=config)
        g._current_stage = "measure"

        def n(name, g=g):
            return g.task(_node, params={"id": name}, view=name)

        dc = DepthCameraOutput(
            filtered={}, registrations={}, scale=n("scale"), frames={}, metric=False
        )
        g._outputs = {
            "mesh": MeshOutput(mesh=n("mesh")),
            "sfm": SfmOutput(features={}, matches=n("m"), model=n("model"), metrics=n("s")),
            "depth_camera": dc,
            "ingest": IngestOutput(images={}, meta=n("meta")),
            "dataset": DatasetOutput(meta=n("dataset"), views={}, ground_truth=ground_truth),
        }
        out = measure.plan_default(cfg, g)
        assert isinstance(out, MeasureOutput) and out.measurements.name == "measure.objects"
        assert out.measurements.inputs == {
            "mesh": g.stage("mesh").mesh,
            "meta": g.stage("ingest").meta,
            "model": g.stage("sfm").model,
            "scale": dc.scale,
        }
        assert set(out.measurements.params) == set(measure.OBJECT_KEYS)
        if ground_truth:
            assert out.metrics.inputs["measurements"] is out.measurements
        else:
            assert out.metrics is None
    with pytest.raises(InputError, match="measure.base"):
        measure.plan_default(P(base="round"), g)
