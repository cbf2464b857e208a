"""The measure stage's scale: metres per model unit and where it comes from (a metric
reconstruction, the depth camera, a known distance or a known object's size), or what to set
when there is none."""

from __future__ import annotations

import math

import numpy as np

from pipeline.artifacts import InputError, Metrics
from tasks.analysis.dimensions import DIMENSIONS
from tasks.core.artifacts import SparseModel, TriangleMesh

HOW_TO_FIX = (
    "The reconstruction has no metric scale, so the numbers are in the model's arbitrary "
    "units. Give it one: known poses in metres (sfm=known_poses with dataset.poses_metric=true), "
    "a depth camera (depth_camera=default), or a reference: "
    "measure.known_distance='{a: [x, y, z], b: [x, y, z], metres: d}' (two points in model "
    "coordinates, e.g. picked in mesh.ply) or "
    "measure.known_object='{name_or_index: 0, dimension: length, metres: d}'."
)


def _metric(metres_per_unit: float, source: str, rel_uncertainty: float = 0.0) -> dict:
    return {
        "metres_per_unit": metres_per_unit,
        "rel_uncertainty": rel_uncertainty,
        "source": source,
        "metric": True,
    }


def scale_source(
    mesh: TriangleMesh,
    model: SparseModel | None,
    depth_scale: Metrics | None,
    p,
) -> dict:
    """``{"metres_per_unit", "rel_uncertainty", "source", "metric"}`` (None when unknown).

    In this order: a metric model or mesh, the depth camera's scale, ``known_distance``
    (``p``: the measure values); ``known_object`` comes later (:func:`known_object_scale`),
    once the objects are measured.
    """
    if mesh.units == "m" or (model is not None and model.metric):
        return _metric(1.0, "metric reconstruction (known poses in metres)")
    if depth_scale is not None and "scale.model_to_m" in depth_scale.values:
        v = depth_scale.values
        frames = max(int(v.get("scale.frames", 1)), 1)
        return _metric(
            float(v["scale.model_to_m"]),
            f"depth camera ({frames} registered frames)",
            float(v.get("scale.spread", 0.0)) / math.sqrt(frames),
        )
    kd = p["known_distance"]
    if kd is not None:
        try:
            a = np.asarray(kd["a"], np.float64).reshape(3)
            b = np.asarray(kd["b"], np.float64).reshape(3)
            metres = float(kd["metres"])
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(
                f"measure.known_distance={kd!r}: expected {{a: [x, y, z], b: [x, y, z], "
                f"metres: d}} ({exc})"
            ) from None
        units = float(np.linalg.norm(a - b))
        if not (units > 0 and metres > 0):
            raise InputError(f"measure.known_distance={kd!r}: points coincide or metres <= 0")
        return _metric(metres / units, f"known distance: {metres:g} m between two model points")
    return {"metres_per_unit": None, "rel_uncertainty": None, "source": None, "metric": False}


def known_object_scale(ko: dict, objects: list[dict], measured: list[dict]) -> dict:
    """The scale from ``measure.known_object`` (``{name_or_index, dimension, metres}``): an
    object of ``objects`` (named, largest first; ``name`` and maybe ``gt_name``) by name or
    rank, and its measured dimension (``measured[rank][dimension]``, model units)."""
    try:
        key, dim, metres = ko["name_or_index"], ko["dimension"], float(ko["metres"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(
            f"measure.known_object={ko!r}: expected {{name_or_index, dimension, metres}} ({exc})"
        ) from None
    if dim not in DIMENSIONS:
        raise InputError(f"measure.known_object.dimension={dim!r}: use {DIMENSIONS}")
    hit = [
        r
        for r, o in enumerate(objects)
        if key in (o["name"], o.get("gt_name")) or (isinstance(key, int) and key == r)
    ]
    if not hit:
        raise InputError(
            f"measure.known_object: no object {key!r}; objects: "
            f"{[o.get('gt_name', o['name']) for o in objects]}"
        )
    units = measured[hit[0]][dim]
    if not (units > 0 and metres > 0):
        raise InputError(f"measure.known_object={ko!r}: zero size or metres <= 0")
    return _metric(metres / units, f"known object: {key} {dim} = {metres:g} m")
