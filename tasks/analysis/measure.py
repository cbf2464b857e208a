"""``measure=default``: the scene mesh split into objects, each closed and measured.

Reads
    * ``mesh``: the scene :class:`~tasks.core.artifacts.TriangleMesh` (model frame, faces CCW seen
      from outside), ``MeshOutput.mesh``; every measurement is taken on it, so a
      ``mesh.*`` change reruns ``measure``;
    * for the scale: the :class:`~tasks.core.artifacts.SparseModel` (``metric`` when the poses are
      known in metres), when ``depth_camera`` is configured its ``depth_camera.scale``
      :class:`~tasks.core.artifacts.Metrics` (``scale.model_to_m``, ``scale.spread``), and
      with ``marker: true`` the ``measure.marker`` :class:`~tasks.analysis.marker.MarkerScale`
      (a printed board found in the photos and triangulated with the SfM cameras: this
      stage's own tasks ``measure.marker_detect[<view>]`` and ``measure.marker``, see
      :mod:`tasks.analysis.marker`);
    * for matching with the ground truth: the ingest :class:`~tasks.core.artifacts.DatasetMeta`
      (``gt_objects``: name, ``dims_m``, ``area_m2``, ``volume_m3``, ``center_m``; world frame,
      metres, z up) and the SfM cameras: the similarity of the SfM camera centres to the true
      ones (:func:`tasks.core.evaluation.model_to_world_similarity`) places each object in the world
      frame to find its ground-truth object and the world axis of each of its dimensions; it
      never sets the scale of a reported number.

Writes
    * ``measure.objects``: :class:`~tasks.analysis.document.Measurements`; exports
      ``measurements.json`` (units, scale source, per object entries, see
      :func:`measure_mesh`; no times), ``measure/objects.png`` (top view
      of the segmented scene, coloured by object, labelled) and ``measure/<object>.ply`` (each
      object's closed mesh, model frame);
    * ``measure.metrics`` (with ground truth and a metric scale): :class:`Metrics`
      ``measure.<object>.<quantity>.rel_error`` for ``dim_x``, ``dim_y``, ``dim_z``, ``area``,
      ``volume`` (``|measured - true| / true``), ``measure.objects``, ``measure.matched``;
      the scale used: ``measure.scale_source.<kind>`` = 1 (kind: ``metric``, ``marker``,
      ``depth_camera``, ``known_distance``, ``known_object``), ``measure.metres_per_unit``,
      ``measure.scale_rel_uncertainty`` and, where the true scale is known (the SfM cameras
      against the true ones), ``measure.scale_rel_error``;
    * with ``marker: true``, ``measure.marker``'s ``marker.*`` metrics and
      ``measure/marker.json`` (:mod:`tasks.analysis.marker`).

The steps live in :mod:`tasks.analysis.planes` (segmentation), :mod:`~tasks.analysis.closing`,
:mod:`~tasks.analysis.dimensions`, :mod:`~tasks.analysis.scale`,
:mod:`~tasks.analysis.groundtruth` and :mod:`~tasks.analysis.document` (the result and its
files); this module holds the stage's values, its tasks and :func:`measure_mesh`.

Segmentation (hand-written numpy; RANSAC from open3d ``segment_plane``).  Plane candidates are
found by sequential RANSAC on the mesh vertices (inlier distance ``plane_dist_rel`` x the
mesh's bounding-box diagonal, refined by a least-squares fit; each candidate's inliers leave
the pool) while a candidate has at least ``min_plane_share`` of the vertices.  A plane's
"front" is the side its surface faces (the mean of its inliers' face normals: the mesh is
oriented outward, i.e. towards the cameras); its inliers are its connected patches of at
least a tenth of the largest.  A candidate is kept as
    * a *support* plane (a table top, a floor) when, with its inliers removed, some connected
      part of the mesh touches it from the front (mesh edges, or within 3 inlier distances),
      lies entirely in front of it, mostly within the plane's outline, has a top (3 % of its
      area facing away from the plane: a floor met by a wall's plane has none), and the
      plane's own free area (its inlier cells outside those parts' footprints) is at least
      ``support_area_ratio`` x their footprint: a table is much larger than what stands on it,
      while the top of a temple's platform is mostly covered by the colonnade standing on it;
    * a *bounding* plane (a wall, a floor under everything) when at least ``bounding_share`` of
      the other vertices lie in front of it;
    * otherwise it is a face of an object (the side of a box, the front of a temple) and its
      vertices stay with the objects.
With the kept planes' inliers removed, the connected components of the mesh (vertex
adjacency) with at least ``min_object_share`` of the vertices that rest on a kept plane from
its front, touch none from behind and do not lie under another kept plane's outline are the
objects (a table's sides and legs touch the top from behind or stand under it: structure,
not an object).  Without any kept plane, every large component is an object, measured in
the model frame's axes (a free-standing scan such as the temple).

Closing and measuring (hand-written numpy; open3d's Taubin filter).  The object's surface is
first smoothed by Taubin's lambda|mu filter over about ``smooth_length`` inlier distances
(``(length / median edge)^2`` iterations, so a coarse mesh is left alone): a rough surface
has more area than the smooth one it samples (measured: the sphere's area 2.9 % -> 2.2 % too
large on the pipeline's Poisson mesh), the filter hardly changes volumes.

The surface is cut at a height ``h_c`` above its support plane: ``base_cut`` x the plane's
inlier distance (above the fillet where the mesh blends into the table), lowered to stay
under the lowest other hole, raised to the highest vertex of the base loops (the bottom edge
of the surface where it was cut from the plane's band, jagged where the mesh was trimmed);
the small holes above it are closed first (see below), triangles crossing the cut are split,
and the cut's boundary loops are closed down to the plane: with ``base: taper`` (default)
the loop is continued to the plane by rings at 3/4, 1/2, 1/4 and 0 of ``h_c``, scaled about
its centroid so that the cross-section area follows the quadratic fitted to the areas of
slices at 1, 1.5, 2, 2.5 and 3 ``h_c`` (exact for a prism or a cylinder: vertical walls; for
a sphere or a cone: the surface keeps curving in), with ``vertical`` straight down, with
``flat`` capped at ``h_c`` (volume below it lost); then a fan from the loop's centroid caps
it on the plane. A boundary loop that runs from the cut into a hole reaching higher (a side
the cameras did not see) is closed by a vertical curtain from each of its vertices down to
the plane, capped the same way (exact for vertical walls). Holes whose perimeter is at most
``max_hole_rel`` x the object's diagonal are closed by a fan from their centroid. Why this
rather than re-meshing the object (a Poisson reconstruction of its points plus cap points):
the scene mesh is already the best surface we have, re-meshing smooths it a second time, and
the unseen underside (what Poisson would invent) is exactly what this closure makes explicit
and bounded. The closed mesh is then checked: every undirected edge in exactly two faces,
with opposite directions (closed, consistently oriented); only then is a volume reported, by
the divergence theorem ``V = sum v0 . (v1 x v2) / 6``. Otherwise (a shredded region the fans
cannot close) the volume is that of a watertight Poisson re-mesh (open3d, depth
``fallback_depth``) of samples of the partly closed surface, used only when that one is
closed and consistently oriented (``volume_method`` says so; its uncertainty includes the
difference to the open mesh's signed volume); failing that ``volume`` is null and
``volume_problem`` says why. Area: the sum of the closed mesh's triangle areas (the base
included, as for the solid). Dimensions in the object's own frame: up is the support plane's
normal, the in-plane axes are those of the minimum-area rectangle of the footprint (OpenCV
``minAreaRect`` of the vertices projected on the plane): ``length`` >= ``width``, ``height``
above the plane, each a robust extent of 200k area-weighted surface samples
(:func:`robust_extent`: a flat end at the median of the samples facing that way within
``face_angle_deg`` when they are ``face_share`` of the area, a curved end extrapolated from
the positions beyond which ``extent_trim`` and 4 x that of the area lie), so that a bulge of
the dense cloud (measured: 9 mm on the box's side, 8 mm on the cylinder's) or a Poisson lip
at an edge does not set the size; ``max_extents`` are the plain ones. Also the axis-aligned
extents of the closed mesh in the gravity-aligned scene frame (up, and the long side of the
support plane's own minimum rectangle: ``aabb_scene``) and in the model frame
(``aabb_model``; with known poses the dataset's frame).

Units: metres when the scale is known, in this order (:mod:`tasks.analysis.scale`): the model
is metric (known poses) or the mesh says ``units == "m"``; the printed marker (``marker``);
the depth camera's scale; ``known_distance`` (two model points, ``[x, y, z]`` or marker points
``marker:<id>`` / ``corner:<id>``, and their distance in metres); ``known_object`` (an
object's measured dimension and its size in metres).  The sources available but not used
are listed under ``scale.others`` (a check).  Otherwise the numbers are in "arbitrary units"
and ``how_to_fix`` says what to set.

Uncertainty (1 sigma, an estimate): surface noise ``sigma`` = robust spread of the support
plane's inliers about the plane; scale: ``scale.spread / sqrt(frames)`` of the depth camera,
the marker's bootstrap over views, the triangulation uncertainty of marker points named by
``known_distance``, 0 for metric poses and user references in model coordinates; closure:
the difference between the tapered and the vertical base (or between the Poisson re-mesh and
the open mesh).
Dimensions ``sqrt(2 sigma^2 + (u_s d)^2)``, area ``sqrt((2 u_s A)^2 + dA_base^2)``, volume
``sqrt((A sigma)^2 + (3 u_s V)^2 + dV_base^2)``.

Measured on ``+experiment=indoor`` (SfM in arbitrary units, 4 views held out, depth-camera
scale, ``fuse=hybrid``, ``mesh=poisson`` decimated to 150k faces as the preset sets; relative
errors against the ground truth; in brackets the areas on the undecimated 611k-face mesh
of the cloud with ``fuse.mvs_contradict_rel=0.003``):

    object     dim_x   dim_y   dim_z   area             volume
    box        0.01 %  0.03 %  0.00 %  0.86 % (1.30 %)  0.14 %
    cylinder   0.59 %  0.29 %  0.53 %  0.29 % (0.65 %)  0.01 %
    sphere     0.06 %  0.02 %  0.09 %  1.43 % (1.69 %)  0.63 %
    block      0.50 %  0.21 %  0.13 %  0.14 % (0.71 %)  0.20 %

(acceptance: dimensions 1 %, area and volume 2 %, the textureless block 3 %).  Before the two
fixes that got there the box's area was 2.05 % and the block's 3.55 % with no volume: the
block's area came from a fold along its top edges (MVS points 5-8 mm above the edge, now
dropped by ``fuse=hybrid`` where the depth camera sees through them), and its volume was
missing because one hole's boundary passed a vertex twice, so the fan over it put four faces
on one edge (:func:`boundary_loops` now splits such a walk into simple loops).  The remaining
area excess is surface roughness (the box's top: area / projected area 1.029) and the
sphere's unseen bottom; ``measure.smooth_length=3`` lowers box / block areas to 1.72 / 3.01 %
on the older mesh but is not needed now.  Not yet met: on ``+experiment=indoor_hybrid`` (all
24 views, no held-out views; 150k faces) the block's area is 4.6 % too large (x-facing ends
+7 % in projection: MVS points fattened around its vertical edges, one closed tube of
surface at a corner); box / cylinder / sphere there: area 0.48 / 0.47 / 0.27 %.

Measured on ``+experiment=indoor_marker`` (the built-in scene with a printed ChArUco board, no
depth camera: SfM in arbitrary units, ``fuse=depth``, Poisson decimated to 40k faces,
``measure.smooth_length=4``; the scale from the marker, 0.052 % off the true one):

    object     dim_x   dim_y   dim_z   area    volume
    box        0.04 %  0.10 %  0.09 %  0.61 %  0.53 %
    cylinder   0.59 %  0.41 %  0.46 %  0.70 %  0.48 %
    sphere     0.03 %  0.15 %  0.15 %  1.00 %  0.38 %

(the textureless block, which MVS alone does not reconstruct, is not measurable there.)

Shapes: vertices (V, 3) float64 model frame, faces (F, 3) int; heights are signed distances to
the support plane along its normal (model units).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from pipeline.artifacts import InputError, Metrics, Progress, export_metrics
from pipeline.graph import PlanError
from pipeline.taskdef import schema, task
from tasks.analysis.closing import close_object, poisson_fallback
from tasks.analysis.dimensions import measure_closed
from tasks.analysis.document import (
    Measurements,
    export_measurements,
    object_entry,
    planes_entries,
)
from tasks.analysis.groundtruth import gt_metrics, gt_transform, match_ground_truth
from tasks.analysis.marker import (
    DETECT_KEYS,
    MARKER_DEFAULTS,
    TRIANGULATE_KEYS,
    MarkerScale,
    detect_markers,
    export_marker,
    marker_scale,
)
from tasks.analysis.marker import check_params as check_marker_params
from tasks.analysis.meshops import (
    area_volume,
    min_area_rect,
    plane_frame,
    smoothing_iterations,
    submesh,
    taubin_smooth,
)
from tasks.analysis.planes import find_planes, segment, touching
from tasks.analysis.scale import HOW_TO_FIX, known_object_scale, scale_source
from tasks.core.artifacts import DatasetMeta, ImageArtifact, SparseModel, TriangleMesh
from tasks.core.outputs import MeasureOutput

log = logging.getLogger(__name__)

DEFAULT_PARAMS: dict = {
    # --- segmentation ---
    "max_planes": 6,  # RANSAC plane candidates tried at most
    "plane_dist_rel": 0.002,  # plane inlier distance, share of the mesh's bounding-box diagonal
    "plane_dist": None,  # or the inlier distance in model units (overrides plane_dist_rel)
    "min_plane_share": 0.04,  # a plane candidate needs this share of the mesh's vertices
    "ransac_iterations": 1000,
    "support_area_ratio": 1.0,  # support plane: free inlier area >= ratio x footprint on it
    "bounding_share": 0.95,  # bounding plane (floor, wall): this share of the rest in front
    "min_object_share": 0.002,  # smaller components (share of the vertices) are noise
    "seed": 0,  # RANSAC sampling
    # --- closing ---
    "base": "taper",  # taper | vertical | flat: how the cut base is closed down to the plane
    "base_cut": 4.0,  # lowest cut height above the support plane, in plane inlier distances
    "max_hole_rel": 2.5,  # other holes up to this perimeter (x object diagonal) are filled
    "smooth_length": 1.5,  # Taubin smoothing scale, in plane inlier distances (0: none)
    "fallback_depth": 0,  # still open: volume of a Poisson re-mesh at this depth (0: none, null)
    # --- dimensions ---
    "extent_trim": 0.005,  # curved ends: share of the surface area that may protrude
    "face_share": 0.02,  # flat ends: this share of the area facing the axis is a face ...
    "face_angle_deg": 10.0,  # ... within this angle; its median position is the end
    # --- scale (used when the model is not metric and no depth camera gives a scale) ---
    "known_distance": None,  # {a: [x, y, z] | marker:<id> | corner:<id>, b: ..., metres: d}
    "known_object": None,  # {name_or_index: "box" | 0, dimension: length|width|height, metres}
    # --- printed marker (tasks/analysis/marker.py; wins over the depth camera) ---
    **MARKER_DEFAULTS,
    # --- ground truth ---
    "match_max_rel": 0.5,  # a match is at most this x the true object's diagonal away
}
OBJECT_KEYS = tuple(DEFAULT_PARAMS)  # measure.objects reads every value

BASES = ("taper", "vertical", "flat")
# An object's base: its vertices joined to its support plane's inliers or within this many
# inlier distances of the plane
BASE_DISTS = 1.5


def check_params(p) -> None:
    """InputError for a measure value no measurement can be made with."""
    if p["base"] not in BASES:
        raise InputError(f"measure.base={p['base']!r}: use one of {', '.join(BASES)}")
    for key in ("plane_dist_rel", "min_plane_share", "base_cut", "min_object_share"):
        if not float(p[key]) > 0:
            raise InputError(f"measure.{key}={p[key]!r} must be > 0")
    if p["plane_dist"] is not None and not float(p["plane_dist"]) > 0:
        raise InputError(f"measure.plane_dist={p['plane_dist']!r} must be > 0 (model units)")
    if p["marker"]:
        check_marker_params(p)
    kd = p["known_distance"]
    if isinstance(kd, dict) and not p["marker"]:
        named = [kd.get(k) for k in ("a", "b") if isinstance(kd.get(k), str)]
        if named:
            raise InputError(
                f"measure.known_distance names the marker point(s) {', '.join(named)}: set "
                "measure.marker=true (and the board's measure.marker_* values) to find them"
            )


# ------------------------------------------------------------------------------------------
# The whole measurement
# ------------------------------------------------------------------------------------------


def _prepared(mesh: TriangleMesh):
    """``(V, F, doc)``: the mesh's used vertices and its non-degenerate faces (InputError for
    a mesh with nothing to measure), and the document's ``mesh`` (and ``notes``) entries."""
    V = np.asarray(mesh.vertices, np.float64).reshape(-1, 3)
    F = np.asarray(mesh.faces, np.int64).reshape(-1, 3)
    doc: dict = {"mesh": {"vertices": len(V), "faces": len(F), "method": mesh.method}}
    if len(F):  # vertices no face uses carry no surface
        used = np.unique(F)
        if len(used) < len(V):
            remap = np.full(len(V), -1, np.int64)
            remap[used] = np.arange(len(used))
            V, F = V[used], remap[F]
    if len(F) == 0 or len(V) < 4:
        raise InputError(
            f"measure: the mesh is empty ({len(V)} vertices, {len(F)} faces): nothing to "
            "measure; check the mesh and fuse stages (e.g. dense.points in metrics.json)"
        )
    if not np.isfinite(V).all():
        raise InputError("measure: the mesh has non-finite vertex coordinates")
    if F.min() < 0 or F.max() >= len(V):
        raise InputError(f"measure: face indices outside [0, {len(V)}): broken mesh")
    bad = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])
    if bad.any():
        F = F[~bad]
        doc.setdefault("notes", []).append(f"dropped {int(bad.sum())} degenerate faces")
    return V, F, doc


def _support_axes(V: np.ndarray, planes: list[dict]) -> dict:
    """``{plane index: long axis}`` of the kept planes: the long side of the minimum-area
    rectangle of their inliers (the scene's in-plane x axis)."""
    axes = {}
    for k, pl in enumerate(planes):
        if pl["kind"] in ("support", "bounding"):
            fr = plane_frame(pl["normal"])
            xy = V[pl["inliers"]] @ fr[:2].T
            _, _, ax2 = min_area_rect(xy)
            axes[k] = ax2[0] * fr[0] + ax2[1] * fr[1]
    return axes


def _measure_object(V, F, m, info: dict, planes: list[dict], p, base_dist: float, axes: dict):
    """Smooth, close and measure one object (vertex mask ``m``): ``(closed, meas, alt,
    sigma)``, ``alt`` the area and volume of the other closure (or the open mesh) that the
    uncertainty compares with, ``sigma`` the surface noise (model units)."""
    Vo, Fo, used = submesh(V, F, m)
    sp = info["support"]
    dist = planes[sp]["dist"] if sp is not None else base_dist
    iterations = smoothing_iterations(Vo, Fo, float(p["smooth_length"]) * dist)
    if iterations > 0:
        Vo = taubin_smooth(Vo, Fo, iterations)
    ends = (float(p["extent_trim"]), float(p["face_share"]), float(p["face_angle_deg"]))
    if sp is None:
        closed = close_object(Vo, Fo, None, 0.0, 0.0, p)
        meas = measure_closed(closed["vertices"], closed["faces"], None, 0.0, None, *ends)
        return closed, meas, {}, min((pl["sigma"] for pl in planes), default=0.0)
    pl = planes[sp]
    sd = V @ pl["normal"] + pl["d"]
    at_base = touching(F, m, pl["inliers"]) | (m & (np.abs(sd) <= BASE_DISTS * pl["dist"]))
    at_base = at_base[used]
    closed = close_object(Vo, Fo, pl["normal"], pl["d"], pl["dist"], p, None, at_base)
    meas = measure_closed(
        closed["vertices"], closed["faces"], pl["normal"], pl["d"], axes[sp], *ends
    )
    alt = {}
    if meas["volume"] is None and p["fallback_depth"] > 0:
        alt = poisson_fallback(closed, meas, int(p["fallback_depth"]))
    elif p["base"] == "taper" and meas["volume"] is not None:
        vert = close_object(Vo, Fo, pl["normal"], pl["d"], pl["dist"], p, "vertical", at_base)
        alt["area"], alt["volume"] = area_volume(vert["vertices"], vert["faces"])
    return closed, meas, alt, pl["sigma"]


def _named(results: list) -> list[dict]:
    """The objects named by size, largest first: ``name`` and the private ``_i`` (index into
    ``results``), ``_bbox_center_model``, ``_axis_long`` for the ground-truth matching."""
    order = sorted(range(len(results)), key=lambda i: -results[i][2]["area"])
    return [
        {
            "name": f"object_{rank}",
            "_i": i,
            "_bbox_center_model": results[i][2]["bbox_center_model"],
            "_axis_long": results[i][2]["axis_long"],
        }
        for rank, i in enumerate(order)
    ]


def _picture(V, planes, labels, objects: list[dict], results: list, axes: dict):
    """``(plot_xy, plot_label)`` of the top view: at most about 200k vertices in the frame of
    the main support plane (its long side along x), labelled by object rank, -1 kept planes
    (and object faces' planes not), -2 the rest."""
    main = results[objects[0]["_i"]][0]["support"] if objects else None
    if main is None:
        main = next(iter(axes), None)
    fr = plane_frame(planes[main]["normal"], axes[main]) if main is not None else np.eye(3)
    plot_label = np.full(len(V), -2, np.int16)
    for pl in planes:
        if pl["kind"] != "object face":
            plot_label[pl["inliers"]] = -1
    for rank, o in enumerate(objects):
        plot_label[labels == o["_i"]] = rank
    step = max(1, len(V) // 200_000)
    return (V[::step] @ fr[:2].T).astype(np.float32), plot_label[::step]


def measure_mesh(
    mesh: TriangleMesh,
    params,
    model: SparseModel | None = None,
    meta: DatasetMeta | None = None,
    depth_scale: Metrics | None = None,
    progress: Progress = None,
    marker: MarkerScale | None = None,
) -> Measurements:
    """Segment ``mesh`` into objects and measure each (see the module docstring).

    ``params``: the measure values (:data:`OBJECT_KEYS`); ``marker``: the triangulated
    marker (``measure.marker``) or None.  The document: ``units`` ("m" or "arbitrary units"),
    ``metric``, ``scale`` (source, kind, metres per model unit, relative uncertainty, the
    other sources available as ``others``), ``marker`` (with a marker: board, metres per
    unit, views and corners, or the problem), ``how_to_fix`` (without a scale), ``planes``
    (kind, normal, inliers, noise), ``objects``: per object ``name``, ``gt_name`` (when
    matched), ``support_plane``, ``dimensions`` (``length``, ``width``, ``height``),
    ``aabb_scene`` / ``aabb_model`` extents, ``area``, ``volume`` (null with
    ``volume_problem`` when the closed mesh is not a valid solid), ``centroid`` (model
    frame, model units), ``uncertainty`` (same units), ``closing`` (cut height, taper,
    holes), and ``problems`` / ``notes`` for the scene as a whole.  No times: the result of
    the same mesh is the same document.
    """
    t0 = time.perf_counter()
    p = params
    check_params(p)
    V, F, doc = _prepared(mesh)
    planes = find_planes(V, F, p, progress)
    labels, objs = segment(V, F, planes, p)
    problems: list[str] = []
    if not objs:
        if planes:
            problems.append(
                f"no object found: {len(planes)} plane(s) and nothing standing on a support "
                "plane (a single plane, or objects smaller than measure.min_object_share)"
            )
        else:
            problems.append("no object found: the mesh has no component large enough")
        log.warning("measure: %s", problems[-1])

    scale = scale_source(mesh, model, depth_scale, p, marker)
    axes = _support_axes(V, planes)
    base_dist = (
        float(p["plane_dist"])
        if p["plane_dist"] is not None
        else float(p["plane_dist_rel"]) * float(np.linalg.norm(V.max(0) - V.min(0)))
    )
    results = []
    for k, info in enumerate(objs):
        measured = _measure_object(V, F, labels == k, info, planes, p, base_dist, axes)
        results.append((info, *measured))
        if progress is not None:
            progress(f"object {k + 1}/{len(objs)}")

    objects = _named(results)
    sim = gt_transform(meta, model)
    if sim is not None and objects:
        match_ground_truth(objects, meta.gt_objects, sim, float(p["match_max_rel"]))
    # known object as the scale source (after naming, before converting)
    if not scale["metric"] and p["known_object"] is not None:
        measured = [results[o["_i"]][2] for o in objects]
        scale = {**known_object_scale(p["known_object"], objects, measured), "others": []}
    s = scale["metres_per_unit"] if scale["metric"] else 1.0
    us = scale["rel_uncertainty"] or 0.0

    units = "m" if scale["metric"] else "arbitrary units"
    doc.update(
        {
            "units": units,
            "metric": bool(scale["metric"]),
            "scale": {
                "source": scale["source"],
                "kind": scale["kind"],
                "metres_per_model_unit": scale["metres_per_unit"],
                "rel_uncertainty": scale["rel_uncertainty"],
                "others": scale["others"],
            },
            "frames": "centroid_model and axes_model: model frame (model units); "
            "dimensions, aabb, area, volume, uncertainty: in 'units'",
            "planes": planes_entries(planes, s),
            "objects": [
                object_entry(o, *results[o["_i"]], s=s, us=us, base=p["base"]) for o in objects
            ],
            "problems": problems,
        }
    )
    if marker is not None:
        doc["marker"] = {
            "board": dict(marker.board),
            "metres_per_model_unit": marker.values.get("marker.metres_per_unit"),
            "rel_uncertainty": marker.values.get("marker.rel_uncertainty"),
            "markers_seen": marker.values.get("marker.markers_seen"),
            "views_used": marker.values.get("marker.views_used"),
            "corners": marker.values.get("marker.points"),
            "problem": marker.problem or None,
        }
    if sim is not None and meta is not None and meta.metric and scale["metric"]:
        doc["_true_metres_per_unit"] = float(sim[0])  # for measure.scale_rel_error
    if not scale["metric"]:
        doc["how_to_fix"] = HOW_TO_FIX
        log.warning("measure: no metric scale; numbers are in arbitrary units. %s", HOW_TO_FIX)

    plot_xy, plot_label = _picture(V, planes, labels, objects, results, axes)
    closed = [results[o["_i"]][1] for o in objects]
    log.info(
        "measure: %d planes, %d objects in %.1f s (%s)",
        len(planes),
        len(objects),
        time.perf_counter() - t0,
        units,
    )
    return Measurements(
        document=doc,
        plot_xy=plot_xy,
        plot_label=plot_label,
        obj_vertices=np.concatenate([c["vertices"] for c in closed])
        if closed
        else np.zeros((0, 3)),
        obj_faces=(
            np.concatenate([c["faces"] for c in closed]) if closed else np.zeros((0, 3))
        ).astype(np.int32),
        obj_v_offsets=np.asarray(np.cumsum([0] + [len(c["vertices"]) for c in closed]), np.int64),
        obj_f_offsets=np.asarray(np.cumsum([0] + [len(c["faces"]) for c in closed]), np.int64),
    )


# ------------------------------------------------------------------------------------------
# Tasks and planner
# ------------------------------------------------------------------------------------------

VERSION = {"objects": "8", "metrics": "2", "marker_detect": "1", "marker": "1"}

MeasureConfig = schema("MeasureConfig", "tasks.analysis.measure:plan_default", DEFAULT_PARAMS)
CONFIGS = {("measure", "default"): MeasureConfig}


@task("measure.objects", version=VERSION["objects"], reads=OBJECT_KEYS)
def objects_task(
    params,
    mesh: TriangleMesh,
    meta: DatasetMeta | None = None,
    model: SparseModel | None = None,
    scale: Metrics | None = None,
    marker: MarkerScale | None = None,
    progress=None,
) -> Measurements:
    """:func:`measure_mesh` of the scene mesh."""
    return measure_mesh(mesh, params, model, meta, scale, progress, marker)


@task("measure.marker_detect", version=VERSION["marker_detect"], reads=DETECT_KEYS)
def marker_detect_task(params, image: ImageArtifact):
    """The printed marker's corners in one photo (:func:`~tasks.analysis.marker.detect_markers`)."""
    return detect_markers(image, params)


@task("measure.marker", version=VERSION["marker"], reads=TRIANGULATE_KEYS)
def marker_task(
    params, detections: list, model: SparseModel, meta: DatasetMeta | None = None
) -> MarkerScale:
    """The marker triangulated with the SfM cameras, and its scale
    (:func:`~tasks.analysis.marker.marker_scale`)."""
    return marker_scale(detections, model, params, meta)


def scale_metrics(doc: dict) -> dict:
    """``measure.scale_source.<kind>``, ``measure.metres_per_unit``,
    ``measure.scale_rel_uncertainty`` and ``measure.scale_rel_error`` of a document."""
    sc = doc.get("scale") or {}
    if not doc.get("metric") or sc.get("metres_per_model_unit") is None:
        return {}
    out = {
        f"measure.scale_source.{sc.get('kind')}": 1,
        "measure.metres_per_unit": float(sc["metres_per_model_unit"]),
        "measure.scale_rel_uncertainty": float(sc.get("rel_uncertainty") or 0.0),
    }
    true = doc.get("_true_metres_per_unit")
    if true:
        out["measure.scale_rel_error"] = abs(out["measure.metres_per_unit"] / true - 1.0)
    return out


@task("measure.metrics", version=VERSION["metrics"])
def metrics_task(params, measurements: Measurements, meta: DatasetMeta) -> Metrics:
    """``measure.*.rel_error`` against the ground-truth objects, and the scale used."""
    return Metrics(
        values={**gt_metrics(measurements, meta), **scale_metrics(measurements.document)}
    )


def plan_default(cfg: dict, g) -> MeasureOutput:
    """``measure.objects`` on the scene mesh, then ``measure.metrics`` where there is GT."""
    check_params(cfg)
    if not g.configured("mesh"):
        raise PlanError("measure needs a mesh: set mesh=<option> (e.g. mesh=poisson)")
    inputs = {"mesh": g.stage("mesh").mesh, "meta": g.stage("ingest").meta}
    if g.configured("sfm"):
        inputs["model"] = g.stage("sfm").model
    if g.configured("depth_camera"):
        inputs["scale"] = g.stage("depth_camera").scale
    if cfg["marker"]:
        if not g.configured("sfm"):
            raise PlanError(
                "measure.marker=true triangulates the marker with the SfM cameras: configure "
                "sfm (e.g. sfm=colmap)"
            )
        images = g.stage("ingest").images
        detections = g.map(
            marker_detect_task,
            {
                name: {"inputs": {"image": im}, "describes": f"marker in {name}"}
                for name, im in images.items()
            },
        )
        inputs["marker"] = g.task(
            marker_task,
            inputs={
                "detections": list(detections.values()),
                "model": inputs["model"],
                "meta": inputs["meta"],
            },
            exports=export_marker,
            describes=f"the marker in {len(detections)} photos",
        )
    objects = g.task(
        objects_task,
        inputs=inputs,
        exports=export_measurements,
        describes="the scene mesh",
    )
    metrics = None
    if g.stage("dataset").ground_truth:  # built-in scene: ground-truth objects
        metrics = g.task(
            metrics_task,
            inputs={"measurements": objects, "meta": inputs["meta"]},
            exports=export_metrics,
            describes="measured objects vs the ground-truth objects",
        )
    return MeasureOutput(measurements=objects, metrics=metrics)
