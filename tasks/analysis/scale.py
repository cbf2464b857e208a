"""The measure stage's scale: metres per model unit and where it comes from (a metric
reconstruction, a printed marker, the depth camera, a known distance or a known object's
size), or what to set when there is none.

Order (the first source available is used; the others are listed in the document as checks):
the reconstruction is metric (known poses in metres, or the mesh says ``units == "m"``); the
marker (:mod:`tasks.analysis.marker`, when ``measure.marker`` is on and it gave a scale); the
depth camera's scale; ``measure.known_distance``; ``measure.known_object``.  The marker comes
after a metric reconstruction (known metric poses are exact by definition; the marker is then a
check, ``marker.scale_rel_error``) and before the depth camera (asked for by the user for this
purpose, and on the built-in scene the tighter of the two).
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.artifacts import InputError, Metrics
from tasks.analysis.dimensions import DIMENSIONS
from tasks.core.artifacts import SparseModel, TriangleMesh

HOW_TO_FIX = (
    "The reconstruction has no metric scale, so the numbers are in the model's arbitrary "
    "units. Give it one: known poses in metres (sfm=known_poses with dataset.poses_metric=true), "
    "a depth camera (depth_camera=default), a printed ChArUco board in the photos "
    "(measure.marker=true with its measure.marker_* values), or a reference: "
    "measure.known_distance='{a: [x, y, z], b: [x, y, z], metres: d}' (two points in model "
    "coordinates, e.g. picked in mesh.ply, or marker ids: a: marker:3, b: marker:7) or "
    "measure.known_object='{name_or_index: 0, dimension: length, metres: d}'."
)


def _metric(metres_per_unit: float, source: str, rel_uncertainty: float = 0.0, kind=None) -> dict:
    return {
        "metres_per_unit": metres_per_unit,
        "rel_uncertainty": rel_uncertainty,
        "source": source,
        "kind": kind,
        "metric": True,
    }


def _named_point(spec, marker, which: str, kd) -> tuple[np.ndarray, float]:
    """``(xyz, sigma)`` of ``known_distance[which]``: ``[x, y, z]`` (model coordinates, sigma
    0) or a marker point name (``marker:<id>``, ``marker:<id>:<k>``, ``corner:<id>``)."""
    if isinstance(spec, str):
        if not spec.startswith(("marker:", "corner:")):
            raise InputError(
                f"measure.known_distance.{which}={spec!r}: expected [x, y, z] or a marker "
                "point (marker:<id>, corner:<id>)"
            )
        if marker is None:
            raise InputError(
                f"measure.known_distance.{which}={spec!r} names a marker point, but no marker "
                "was triangulated: set measure.marker=true and the board's measure.marker_* "
                "values"
            )
        return marker.named_point(spec)
    try:
        return np.asarray(spec, np.float64).reshape(3), 0.0
    except (TypeError, ValueError) as exc:
        raise InputError(
            f"measure.known_distance={kd!r}: expected {{a: [x, y, z] or marker:<id>, "
            f"b: ..., metres: d}} ({exc})"
        ) from None


def known_distance_scale(kd, marker=None) -> dict:
    """The scale from ``measure.known_distance`` (``{a, b, metres}``; ``a`` and ``b``: model
    coordinates or marker point names, :func:`_named_point`)."""
    try:
        a_spec, b_spec, metres = kd["a"], kd["b"], float(kd["metres"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(
            f"measure.known_distance={kd!r}: expected {{a: [x, y, z], b: [x, y, z], "
            f"metres: d}} ({exc})"
        ) from None
    a, sa = _named_point(a_spec, marker, "a", kd)
    b, sb = _named_point(b_spec, marker, "b", kd)
    units = float(np.linalg.norm(a - b))
    if not (units > 0 and metres > 0):
        raise InputError(f"measure.known_distance={kd!r}: points coincide or metres <= 0")
    names = [x for x in (a_spec, b_spec) if isinstance(x, str)]
    between = " and ".join(names) if len(names) == 2 else "two model points"
    return _metric(
        metres / units,
        f"known distance: {metres:g} m between {between}",
        math.hypot(sa, sb) / units,
        "known_distance",
    )


def marker_candidate(marker) -> dict | None:
    """The marker's scale (:class:`~tasks.analysis.marker.MarkerScale`), None without one."""
    if marker is None or "marker.metres_per_unit" not in marker.values:
        return None
    v = marker.values
    return _metric(
        float(v["marker.metres_per_unit"]),
        f"marker: {marker.board.get('dictionary')} {marker.board.get('kind')}, "
        f"{int(v.get('marker.distances', 0))} known distances between "
        f"{int(v.get('marker.points', 0))} corners in {int(v.get('marker.views_used', 0))} "
        "views",
        float(v.get("marker.rel_uncertainty", 0.0)),
        "marker",
    )


def scale_source(
    mesh: TriangleMesh,
    model: SparseModel | None,
    depth_scale: Metrics | None,
    p,
    marker=None,
) -> dict:
    """``{"metres_per_unit", "rel_uncertainty", "source", "kind", "metric", "others"}``
    (None when unknown).

    In the module docstring's order: a metric model or mesh, the marker's scale (``marker``:
    a :class:`~tasks.analysis.marker.MarkerScale`), the depth camera's scale,
    ``known_distance`` (``p``: the measure values); ``known_object`` comes later
    (:func:`known_object_scale`), once the objects are measured.  ``others``: the sources
    available but not used (kind, source, metres per unit, relative uncertainty).
    """
    cands = []
    if mesh.units == "m" or (model is not None and model.metric):
        cands.append(_metric(1.0, "metric reconstruction (known poses in metres)", kind="metric"))
    mk = marker_candidate(marker)
    if mk is not None:
        cands.append(mk)
    if depth_scale is not None and "scale.model_to_m" in depth_scale.values:
        v = depth_scale.values
        frames = max(int(v.get("scale.frames", 1)), 1)
        cands.append(
            _metric(
                float(v["scale.model_to_m"]),
                f"depth camera ({frames} registered frames)",
                float(v.get("scale.spread", 0.0)) / math.sqrt(frames),
                "depth_camera",
            )
        )
    kd = p["known_distance"]
    if kd is not None:
        cands.append(known_distance_scale(kd, marker))
    if not cands:
        return {
            "metres_per_unit": None,
            "rel_uncertainty": None,
            "source": None,
            "kind": None,
            "metric": False,
            "others": [],
        }
    out = dict(cands[0])
    out["others"] = [
        {k: c[k] for k in ("kind", "source", "metres_per_unit", "rel_uncertainty")}
        for c in cands[1:]
    ]
    return out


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
    return _metric(metres / units, f"known object: {key} {dim} = {metres:g} m", kind="known_object")
