"""The mesh's metrics (``mesh.metrics``): size, topology, area and, with a ground-truth mesh
(the built-in scene), accuracy / completeness / F-score of samples of its surface."""

from __future__ import annotations

import numpy as np

from tasks.core import evaluation as ev
from tasks.core.artifacts import DatasetMeta, SparseModel, TriangleMesh
from tasks.core.mesh_topology import topology
from tasks.surface.meshops import surface_area


def mesh_metrics(
    mesh: TriangleMesh,
    model: SparseModel | None = None,
    meta: DatasetMeta | None = None,
    params=None,
    seed: int = 0,
) -> dict:
    """``mesh.*`` metrics (flat names; :mod:`tasks.surface.mesh`).

    ``params``: the values of :data:`tasks.surface.mesh.EVAL_KEYS`, read only when there is
    a ground-truth mesh to score against (``meta`` and ``model`` given).
    """
    p = params
    V = np.asarray(mesh.vertices, np.float64)
    F = np.asarray(mesh.faces, np.int64)
    topo = topology(F, len(V))
    out: dict = {
        "mesh.faces": int(len(F)),
        "mesh.vertices": int(len(V)),
        "mesh.watertight": int(topo["watertight"]),
        "mesh.boundary_edges": topo["boundary_edges"],
        "mesh.non_manifold_edges": topo["non_manifold_edges"],
        "mesh.inconsistent_edges": topo["inconsistent_edges"],
        "mesh.components": topo["components"],
        "mesh.area": surface_area(V, F),
    }
    if mesh.units == "m":
        out["mesh.area_m2"] = out["mesh.area"]
    if meta is None or model is None or len(F) == 0:
        return out
    has_gt = len(np.asarray(meta.gt_vertices)) > 0 and len(np.asarray(meta.gt_faces)) > 0
    poses_ok = meta.poses_known and len(meta.cam_from_world) == len(model.names)
    if not has_gt or not poses_ok:
        return out
    s, R, t = ev.model_to_world_similarity(model, meta)
    Vg = ev.apply_similarity(V, s, R, t)
    out["mesh.area_m2"] = surface_area(Vg, F)
    samples, _, _ = ev.sample_surface(Vg, F, float(p["eval_sample_m"]), seed)
    m = ev.score_against_ground_truth(
        samples,
        meta,
        ev.registered_cameras(model, meta),
        p,
        seed=seed,
    )
    for k, v in m.items():
        key = {"points": "samples", "points_in_roi": "samples_in_roi"}.get(k, k)
        out[f"mesh.{key}"] = v
    out["mesh.scale_to_gt"] = float(s)
    return out
