"""``measure=default``: the scene mesh split into objects, each closed and measured.

Reads
    * ``mesh``: the scene :class:`~tasks.artifacts.TriangleMesh` (model frame, faces CCW seen
      from outside), ``g.stage("mesh")["mesh"]``; every measurement is taken on it, so a
      ``mesh.*`` change reruns ``measure``;
    * for the scale: the :class:`~tasks.artifacts.SparseModel` (``metric`` when the poses are
      known in metres) and, when ``depth_camera`` is configured, its ``depth_camera.scale``
      :class:`~tasks.artifacts.Metrics` (``scale.model_to_m``, ``scale.spread``);
    * for matching with the ground truth: the ingest :class:`~tasks.artifacts.DatasetMeta`
      (``gt_objects``: name, ``dims_m``, ``area_m2``, ``volume_m3``, ``center_m``; world frame,
      metres, z up) and the SfM cameras: the similarity of the SfM camera centres to the true
      ones (:func:`tasks.evaluate.similarity_from_cameras`) places each object in the world
      frame to find its ground-truth object and the world axis of each of its dimensions; it
      never sets the scale of a reported number.

Writes
    * ``measure.objects``: :class:`Measurements`; exports ``measurements.json`` (units, scale
      source, per object entries, see :func:`measure_mesh`), ``measure/objects.png`` (top view
      of the segmented scene, coloured by object, labelled) and ``measure/<object>.ply`` (each
      object's closed mesh, model frame);
    * ``measure.metrics`` (with ground truth and a metric scale): :class:`Metrics`
      ``measure.<object>.<quantity>.rel_error`` for ``dim_x``, ``dim_y``, ``dim_z``, ``area``,
      ``volume`` (``|measured - true| / true``), ``measure.objects``, ``measure.matched``.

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

Units: metres when the scale is known, in this order: the model is metric (known poses) or
the mesh says ``units == "m"``; the depth camera's scale; ``known_distance`` (two model points
and their distance in metres); ``known_object`` (an object's measured dimension and its size
in metres).  Otherwise the numbers are in "arbitrary units" and ``how_to_fix`` says what to set.

Uncertainty (1 sigma, an estimate): surface noise ``sigma`` = robust spread of the support
plane's inliers about the plane; scale: ``scale.spread / sqrt(frames)`` of the depth camera,
0 for metric poses and user references; closure: the difference between the tapered and the
vertical base (or between the Poisson re-mesh and the open mesh).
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

Shapes: vertices (V, 3) float64 model frame, faces (F, 3) int; heights are signed distances to
the support plane along its normal (model units).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tasks._config import configured, schema, with_defaults
from tasks.artifacts import Artifact, DatasetMeta, InputError, Metrics, SparseModel, TriangleMesh

log = logging.getLogger(__name__)

Progress = Callable[[str], None] | None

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
    "known_distance": None,  # {a: [x, y, z], b: [x, y, z], metres: d}, model coordinates
    "known_object": None,  # {name_or_index: "box" | 0, dimension: length|width|height, metres}
    # --- ground truth ---
    "match_max_rel": 0.5,  # a match is at most this x the true object's diagonal away
}
OBJECT_KEYS = list(DEFAULT_PARAMS)[: list(DEFAULT_PARAMS).index("match_max_rel") + 1]

BASES = ("taper", "vertical", "flat")
DIMENSIONS = ("length", "width", "height")
HOW_TO_FIX = (
    "The reconstruction has no metric scale, so the numbers are in the model's arbitrary "
    "units. Give it one: known poses in metres (sfm=known_poses with dataset.poses_metric=true), "
    "a depth camera (depth_camera=default), or a reference: "
    "measure.known_distance='{a: [x, y, z], b: [x, y, z], metres: d}' (two points in model "
    "coordinates, e.g. picked in mesh.ply) or "
    "measure.known_object='{name_or_index: 0, dimension: length, metres: d}'."
)


def resolve_params(params: dict | None) -> dict:
    p = with_defaults(DEFAULT_PARAMS, params, "measure")
    if p["base"] not in BASES:
        raise InputError(f"measure.base={p['base']!r}: use one of {', '.join(BASES)}")
    for key in ("plane_dist_rel", "min_plane_share", "base_cut", "min_object_share"):
        if not float(p[key]) > 0:
            raise InputError(f"measure.{key}={p[key]!r} must be > 0")
    if p["plane_dist"] is not None and not float(p["plane_dist"]) > 0:
        raise InputError(f"measure.plane_dist={p['plane_dist']!r} must be > 0 (model units)")
    return p


# ------------------------------------------------------------------------------------------
# Mesh helpers
# ------------------------------------------------------------------------------------------


def face_normals_areas(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit face normals (F, 3) by the right-hand rule and face areas (F,)."""
    cr = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    a2 = np.linalg.norm(cr, axis=1)
    return cr / np.maximum(a2, 1e-300)[:, None], 0.5 * a2


def area_volume(V: np.ndarray, F: np.ndarray) -> tuple[float, float]:
    """Surface area (sum of triangle areas) and signed volume (divergence theorem)."""
    if len(F) == 0:
        return 0.0, 0.0
    v0, v1, v2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(v1 - v0, v2 - v0), axis=1).sum()
    vol = np.einsum("ij,ij->i", v0, np.cross(v1, v2)).sum() / 6.0
    return float(area), float(vol)


def volume_centroid(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Centroid of the solid a closed, outward-oriented mesh encloses."""
    o = V.mean(0)
    v0, v1, v2 = V[F[:, 0]] - o, V[F[:, 1]] - o, V[F[:, 2]] - o
    w = np.einsum("ij,ij->i", v0, np.cross(v1, v2)) / 6.0
    c = (v0 + v1 + v2) / 4.0
    return o + (w[:, None] * c).sum(0) / w.sum()


def _edge_keys(F: np.ndarray, nv: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Directed edges (3F, 2) of the faces and their undirected int64 keys."""
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]).astype(np.int64)
    lo, hi = np.minimum(e[:, 0], e[:, 1]), np.maximum(e[:, 0], e[:, 1])
    return e, lo * nv + hi, e[:, 0] * nv + e[:, 1]


def topology(F: np.ndarray, nv: int) -> dict:
    """Edge counts: ``boundary_edges``, ``nonmanifold_edges``, ``inconsistent_edges``."""
    if len(F) == 0:
        return {"boundary_edges": 0, "nonmanifold_edges": 0, "inconsistent_edges": 0}
    _, und, dire = _edge_keys(F, nv)
    _, counts = np.unique(und, return_counts=True)
    _, dcounts = np.unique(dire, return_counts=True)
    return {
        "boundary_edges": int((counts == 1).sum()),
        "nonmanifold_edges": int((counts > 2).sum()),
        "inconsistent_edges": int((dcounts > 1).sum()),
    }


def boundary_loops(F: np.ndarray, nv: int) -> list[np.ndarray]:
    """Boundary loops as vertex index arrays, in the direction the faces traverse them.

    A boundary edge is one that a single face uses; the loop follows that face's direction
    (a->b), so the face closing the hole must use b->a.  Non-manifold junctions are walked
    greedily; a walk that comes back to a vertex it already passed (a boundary pinched at
    one vertex, a figure eight) is split there into simple loops, so that each loop visits a
    vertex once (a fan over a loop that visits a vertex twice would put that vertex's spoke
    in four faces: a non-manifold edge); open chains (a broken boundary) are returned as they
    are.
    """
    if len(F) == 0:
        return []
    e, und, _ = _edge_keys(F, nv)
    _, inv, counts = np.unique(und, return_inverse=True, return_counts=True)
    b = e[counts[inv.reshape(-1)] == 1]
    nxt: dict[int, list[int]] = {}
    for a, c in b.tolist():
        nxt.setdefault(a, []).append(c)
    loops = []
    while nxt:
        start = next(iter(nxt))
        loop = [start]
        where = {start: 0}
        cur = start
        while True:
            outs = nxt.get(cur)
            if not outs:
                break
            nb = outs.pop()
            if not outs:
                del nxt[cur]
            if nb == start:
                break
            if nb in where:  # a pinch: the part since nb's last visit is a loop of its own
                k = where[nb]
                loops.append(np.asarray(loop[k:], np.int64))
                for x in loop[k + 1 :]:
                    del where[x]
                del loop[k + 1 :]
                cur = nb
                continue
            where[nb] = len(loop)
            loop.append(nb)
            cur = nb
        loops.append(np.asarray(loop, np.int64))
    return loops


def components(F: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Connected-component label per vertex over the edges of ``F`` among ``keep`` vertices.

    Returns (V,) int labels, -1 where not kept; labels ordered by decreasing size.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    nv = len(keep)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    e = e[keep[e[:, 0]] & keep[e[:, 1]]]
    A = coo_matrix((np.ones(len(e), np.int8), (e[:, 0], e[:, 1])), shape=(nv, nv))
    _, lab = connected_components(A, directed=False)
    lab = np.where(keep, lab, -1)
    ids, counts = np.unique(lab[keep], return_counts=True)
    order = ids[np.argsort(-counts, kind="stable")]
    remap = np.full(lab.max() + 2 if len(lab) else 1, -1, np.int64)
    remap[order] = np.arange(len(order))
    return np.where(keep, remap[np.maximum(lab, 0)], -1)


def submesh(V: np.ndarray, F: np.ndarray, vmask: np.ndarray):
    """Faces with all three vertices in ``vmask``, reindexed: ``(V', F', old index of V')``."""
    fsel = vmask[F].all(1)
    Fs = F[fsel]
    used = np.unique(Fs)
    remap = np.full(len(V), -1, np.int64)
    remap[used] = np.arange(len(used))
    return V[used], remap[Fs], used


def cut_above(V: np.ndarray, F: np.ndarray, h: np.ndarray, level: float):
    """The part of the mesh with height ``h >= level``; triangles crossing it are split.

    Returns ``(V', F', h')``; new vertices lie on the cut (h' == level), shared by the two
    triangles of each cut edge so the mesh stays connected, and the faces keep their
    orientation.
    """
    h = np.asarray(h, np.float64)
    span = max(float(np.ptp(h)) if len(h) else 1.0, 1e-12)
    near = np.abs(h - level) < 1e-9 * span
    if near.any():  # nothing exactly on the cut: no zero-length pieces
        level = level - 2e-9 * span
    above = h >= level
    na = above[F].sum(1)
    keep = F[na == 3]
    cross = F[(na == 1) | (na == 2)]
    if len(cross) == 0:
        Vn, Fn, used = submesh(V, keep, above) if len(keep) else (V[:0], keep, None)
        return (Vn, Fn, h[used]) if used is not None else (Vn, Fn, h[:0])
    ab = above[cross]
    # rotate each crossing triangle so that its odd vertex (alone on its side) comes first
    odd = np.where(ab.sum(1) == 1, np.argmax(ab, 1), np.argmin(ab, 1))
    idx = (odd[:, None] + np.arange(3)[None, :]) % 3
    tri = np.take_along_axis(cross, idx, 1)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    nv = len(V)
    ekeys = np.concatenate(
        [np.minimum(a, b) * nv + np.maximum(a, b), np.minimum(c, a) * nv + np.maximum(c, a)]
    ).astype(np.int64)
    uk, inv = np.unique(ekeys, return_inverse=True)
    i, j = uk // nv, uk % nv
    t = (level - h[i]) / (h[j] - h[i])
    P = V[i] + t[:, None] * (V[j] - V[i])
    new = nv + inv.reshape(-1)
    pab, pca = new[: len(a)], new[len(a) :]
    a_up = above[a]
    t1 = np.stack([a, pab, pca], 1)[a_up]
    q = ~a_up
    t2 = np.stack([pab, b, c], 1)[q]
    t3 = np.stack([pab, c, pca], 1)[q]
    Vall = np.concatenate([V, P])
    hall = np.concatenate([h, np.full(len(P), level)])
    Fall = np.concatenate([keep, t1, t2, t3]).astype(np.int64)
    vmask = np.concatenate([above, np.ones(len(P), bool)])
    Vn, Fn, used = submesh(Vall, Fall, vmask)
    return Vn, Fn, hall[used]


def smoothing_iterations(V: np.ndarray, F: np.ndarray, length: float, cap: int = 50) -> int:
    """Taubin iterations that smooth over about ``length``: (length / median edge)^2.

    Diffusion spreads over sqrt(iterations) edges, so a fine mesh gets more iterations than
    a coarse one and a coarse mesh (edges longer than ``length``) is left as it is.
    """
    if length <= 0 or len(F) == 0:
        return 0
    e = np.linalg.norm(V[F[:, 1]] - V[F[:, 0]], axis=1)
    edge = float(np.median(e))
    if not edge > 0:
        return 0
    return int(min(cap, round((length / edge) ** 2)))


def taubin_smooth(V: np.ndarray, F: np.ndarray, iterations: int) -> np.ndarray:
    """Taubin's lambda|mu smoothing (open3d ``filter_smooth_taubin``, lambda 0.5, mu -0.53).

    Removes high-frequency roughness (which inflates the area) without the shrinkage of
    Laplacian smoothing.
    """
    from tasks._o3d import import_open3d

    o3d = import_open3d()
    m = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F.astype(np.int32))
    )
    m = m.filter_smooth_taubin(number_of_iterations=int(iterations))
    return np.asarray(m.vertices, np.float64)


def _plane_frame(n: np.ndarray, x_hint: np.ndarray | None = None) -> np.ndarray:
    """(3, 3) rows e_x, e_y, e_z with e_z = n (unit) and e_x along ``x_hint`` in the plane."""
    n = n / np.linalg.norm(n)
    if x_hint is None:
        x_hint = np.eye(3)[int(np.argmin(np.abs(n)))]
    ex = x_hint - (x_hint @ n) * n
    if np.linalg.norm(ex) < 1e-9:
        ex = np.eye(3)[int(np.argmin(np.abs(n)))] - n * n[int(np.argmin(np.abs(n)))]
    ex /= np.linalg.norm(ex)
    return np.stack([ex, np.cross(n, ex), n])


def _signed_area(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def min_area_rect(xy: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Minimum-area rectangle of 2-D points: ``(long side, short side, unit long axis (2,))``."""
    import cv2

    c = xy.mean(0)
    (_, _), (w, h), ang = cv2.minAreaRect(np.ascontiguousarray(xy - c, np.float32))
    t = np.radians(ang)
    ax = np.array([np.cos(t), np.sin(t)])
    if w >= h:
        return float(w), float(h), ax
    return float(h), float(w), np.array([-ax[1], ax[0]])


# ------------------------------------------------------------------------------------------
# Segmentation
# ------------------------------------------------------------------------------------------


def _fit_plane(P: np.ndarray) -> tuple[np.ndarray, float]:
    c = P.mean(0)
    _, _, vt = np.linalg.svd(P - c, full_matrices=False)
    n = vt[2]
    return n, -float(n @ c)


def _footprint_cells(xy: np.ndarray, lo: np.ndarray, cell: float, shape) -> np.ndarray:
    ij = np.floor((xy - lo) / cell).astype(np.int64)
    ok = (ij >= 0).all(1) & (ij[:, 0] < shape[0]) & (ij[:, 1] < shape[1])
    m = np.zeros(shape, bool)
    m[ij[ok, 0], ij[ok, 1]] = True
    return m


def _hull_mask(xy: np.ndarray, lo: np.ndarray, cell: float, shape) -> np.ndarray:
    import cv2

    m = np.zeros(shape, np.uint8)
    ij = np.floor((xy - lo) / cell).astype(np.int32)
    if len(ij) >= 3:
        hull = cv2.convexHull(ij[:, ::-1].reshape(-1, 1, 2))  # cv2 points are (col, row)
        cv2.fillConvexPoly(m, hull, 1)
    return m.astype(bool)


def _in_mask(xy: np.ndarray, lo: np.ndarray, cell: float, mask: np.ndarray) -> np.ndarray:
    """Per 2-D point: True when it falls in a True cell of ``mask`` (outside: False)."""
    ij = np.floor((xy - lo) / cell).astype(np.int64)
    ok = (ij >= 0).all(1) & (ij[:, 0] < mask.shape[0]) & (ij[:, 1] < mask.shape[1])
    out = np.zeros(len(ij), bool)
    out[ok] = mask[ij[ok, 0], ij[ok, 1]]
    return out


def _touching(F: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per vertex of set ``a``: True when a mesh edge joins it to a vertex of set ``b``."""
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    hit = (a[e[:, 0]] & b[e[:, 1]]) | (a[e[:, 1]] & b[e[:, 0]])
    out = np.zeros(len(a), bool)
    out[e[hit].ravel()] = True
    return out & a


def _rests_on(F, m, sd, inliers, dist) -> int:
    """How a part ``m`` meets a plane: its edges to the inliers, or 1 when it merely ends
    within ``3 dist`` of the plane (meshes that are not connected there: BPA, trimmed)."""
    t = int(_touching(F, m, inliers).sum())
    if t:
        return t
    near = np.abs(sd[m]) <= 3.0 * dist
    return int(near.sum() > 0)


def find_planes(V: np.ndarray, F: np.ndarray, p: dict, progress: Progress = None) -> list[dict]:
    """Sequential RANSAC plane candidates, each classified as support, bounding or rejected.

    Returns a list of dicts: ``normal`` (unit, towards the side the surface faces), ``d``
    (plane ``n . x + d = 0``), ``inliers`` (bool (V,)), ``sigma`` (robust inlier spread),
    ``kind`` ("support" | "bounding" | "object face"), ``front_share``, ``free_area``,
    ``footprint_area``.
    """
    from tasks._o3d import import_open3d

    o3d = import_open3d()
    nvert = len(V)
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    dist = float(p["plane_dist"]) if p["plane_dist"] is not None else p["plane_dist_rel"] * diag
    fn, fa = face_normals_areas(V, F)
    vn = np.zeros_like(V)
    for k in range(3):
        np.add.at(vn, F[:, k], fn * fa[:, None])
    min_inliers = max(3, int(p["min_plane_share"] * nvert))
    o3d.utility.random.seed(int(p["seed"]))
    pool = np.ones(nvert, bool)
    min_obj = max(10, int(p["min_object_share"] * nvert))
    planes = []
    for _ in range(int(p["max_planes"])):
        if pool.sum() < min_inliers:
            break
        idx = np.flatnonzero(pool)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(V[idx]))
        _, inl = pc.segment_plane(dist, 3, int(p["ransac_iterations"]))
        inl = idx[np.asarray(inl, np.int64)]
        if len(inl) < min_inliers:
            break
        n, d = _fit_plane(V[inl])
        sd = V @ n + d
        band = pool & (np.abs(sd) <= dist)
        n, d = _fit_plane(V[band])
        sd = V @ n + d
        inliers = np.abs(sd) <= dist
        # the plane is its connected patches of some size, not every coplanar scrap
        ilab = components(F, inliers)
        if ilab.max() >= 0:
            sizes = np.bincount(ilab[inliers])
            inliers &= np.isin(ilab, np.flatnonzero(sizes >= 0.1 * sizes.max()))
        if vn[inliers].sum(0) @ n < 0:
            n, d, sd = -n, -d, -sd
        pool &= ~inliers
        if inliers.sum() < min_inliers:
            continue
        res = sd[inliers]
        sigma = 1.4826 * float(np.median(np.abs(res - np.median(res))))
        rest = ~inliers
        front = float((sd[rest] > 0).mean()) if rest.any() else 1.0
        # parts of the mesh standing on the plane (only this plane removed)
        lab = components(F, rest)
        touch = _touching(F, rest, inliers) | (rest & (np.abs(sd) <= 3.0 * dist))
        frame = _plane_frame(n)
        xy = V @ frame[:2].T
        lo = xy[inliers].min(0)
        cell = 2.0 * dist
        ext = xy[inliers].max(0) - lo
        shape = (int(ext[0] / cell) + 2, int(ext[1] / cell) + 2)
        on_plane = []
        foot = np.zeros(shape, bool)
        if shape[0] * shape[1] < 5e7:
            hull = _hull_mask(xy[inliers], lo, cell, shape)
            for c in np.unique(lab[touch]):
                m = lab == c
                if m.sum() < min_obj:
                    continue
                below = (sd[m] < -dist).mean()
                # what stands on a plane is above it and within its outline (not a sheet
                # that merely meets it, like a floor meeting a box's side)
                within = _in_mask(xy[m], lo, cell, hull).mean() >= 0.5
                # ... and has a top (a floor met by a wall's plane is all edge-on to it)
                fm = m[F].all(1)
                up_area = fa[fm][fn[fm] @ n > 0.5].sum()
                has_top = up_area >= 0.03 * max(fa[fm].sum(), 1e-300)
                if np.median(sd[m]) > 0 and below <= 0.01 and within and has_top:
                    on_plane.append(int(c))
                    foot |= _hull_mask(xy[m], lo, cell, shape)
            occ = _footprint_cells(xy[inliers], lo, cell, shape)
            free = float((occ & ~foot).sum()) * cell**2
            footprint = float(foot.sum()) * cell**2
        else:
            free = footprint = float("nan")
        support = bool(on_plane) and free >= float(p["support_area_ratio"]) * footprint
        bounding = front >= float(p["bounding_share"])
        kind = "support" if support else "bounding" if bounding else "object face"
        planes.append(
            {
                "normal": n,
                "d": float(d),
                "inliers": inliers,
                "sigma": sigma,
                "dist": dist,
                "kind": kind,
                "front_share": front,
                "free_area": free,
                "footprint_area": footprint,
                "n_inliers": int(inliers.sum()),
                "n_standing": len(on_plane),
            }
        )
        log.info(
            "measure: plane %d: %d inliers (%.1f %%), %s (front %.2f, free %.3g, footprint %.3g)",
            len(planes) - 1,
            int(inliers.sum()),
            100.0 * inliers.mean(),
            kind,
            front,
            free,
            footprint,
        )
        if progress is not None:
            progress(f"plane {len(planes)}: {kind}")
    return planes


def _under_a_plane(V, m, planes, kept, support) -> bool:
    """True when most of the part ``m`` lies behind a kept plane, under its inliers (a leg)."""
    for k in kept:
        if k == support:
            continue
        pl = planes[k]
        sd = V[m] @ pl["normal"] + pl["d"]
        if np.median(sd) >= 0:
            continue
        frame = _plane_frame(pl["normal"])
        xy_in = V[pl["inliers"]] @ frame[:2].T
        cell = 4.0 * pl["dist"]
        lo = xy_in.min(0)
        ext = xy_in.max(0) - lo
        shape = (int(ext[0] / cell) + 2, int(ext[1] / cell) + 2)
        if shape[0] * shape[1] > 5e7:
            continue
        occ = _hull_mask(xy_in, lo, cell, shape)
        if _in_mask(V[m] @ frame[:2].T, lo, cell, occ).mean() >= 0.5:
            return True
    return False


def segment(V: np.ndarray, F: np.ndarray, planes: list[dict], p: dict) -> tuple[np.ndarray, list]:
    """Objects: vertex labels (V,) (-1 none) and per object ``{"support": plane index | None}``.

    ``planes`` as returned by :func:`find_planes`; only "support" and "bounding" planes are
    removed from the mesh.
    """
    kept = [k for k, pl in enumerate(planes) if pl["kind"] in ("support", "bounding")]
    removed = np.zeros(len(V), bool)
    for k in kept:
        removed |= planes[k]["inliers"]
    lab = components(F, ~removed)
    min_obj = max(10, int(p["min_object_share"] * len(V)))
    labels = np.full(len(V), -1, np.int64)
    objects = []
    ids = np.unique(lab[lab >= 0])
    for c in ids:
        m = lab == c
        if m.sum() < min_obj:
            continue
        info = {"support": None, "n_vertices": int(m.sum())}
        if kept:
            best, best_touch, behind = None, 0, False
            for k in kept:
                pl = planes[k]
                sd_all = V @ pl["normal"] + pl["d"]
                t = _rests_on(F, m, sd_all, pl["inliers"], pl["dist"])
                if not t:
                    continue
                if np.median(sd_all[m]) <= 0:
                    behind = True
                    continue
                if t > best_touch:  # a support or a bounding plane (a floor) carries it
                    best, best_touch = k, t
            if best is None or behind or _under_a_plane(V, m, planes, kept, best):
                continue  # structure (under a table) or floating: not an object on a plane
            info["support"] = best
        labels[m] = len(objects)
        objects.append(info)
    return labels, objects


# ------------------------------------------------------------------------------------------
# Closing one object
# ------------------------------------------------------------------------------------------


def _cross_section_area(V, F, h, level, frame) -> float:
    Vc, Fc, hc = cut_above(V, F, h, level)
    if len(Fc) == 0:
        return 0.0
    total = 0.0
    for loop in boundary_loops(Fc, len(Vc)):
        if len(loop) >= 3 and np.all(np.abs(hc[loop] - level) < 1e-6 * (1 + abs(level))):
            total += _signed_area(Vc[loop] @ frame[:2].T)
    return abs(total)


def _fan(loop: np.ndarray, centre_index: int) -> np.ndarray:
    """Faces closing ``loop`` (traversed a->b by the existing faces) with a centre vertex."""
    a, b = loop, np.roll(loop, -1)
    return np.stack([b, a, np.full(len(loop), centre_index)], 1)


def _fill_holes(V, F, loops, max_perimeter):
    """Fan-fill ``loops`` of perimeter <= ``max_perimeter`` from their centroids."""
    extra_v, extra_f, left = [], [], []
    nxt = len(V)
    for lp in loops:
        P = V[lp]
        per = float(np.linalg.norm(P - np.roll(P, -1, 0), axis=1).sum())
        if len(lp) >= 3 and per <= max_perimeter:
            extra_v.append(P.mean(0)[None])
            extra_f.append(_fan(lp, nxt))
            nxt += 1
        else:
            left.append(per)
    if extra_v:
        V = np.concatenate([V, *extra_v])
        F = np.concatenate([F, *extra_f]).astype(np.int64)
    return V, F, len(extra_v), left


def close_object(
    V: np.ndarray,
    F: np.ndarray,
    n: np.ndarray | None,
    d: float,
    dist: float,
    p: dict,
    base: str | None = None,
    at_base: np.ndarray | None = None,
) -> dict:
    """Close the small holes, cut the surface above its support plane, close the base.

    ``V`` (V, 3), ``F`` (F, 3): the object's open surface; ``n``, ``d``: its support plane
    (``n . x + d = 0``, n towards the object), or ``n`` None for a free-standing object (then
    only holes are closed); ``at_base`` (V,) bool: vertices that met the plane (edges to its
    inliers, or within 1.5 inlier distances), default: below ``base_cut`` inlier distances.
    Returns ``{"vertices", "faces", "cut_height", "taper",
    "holes_filled", "holes_left", "notes"}``.
    """
    base = base or p["base"]
    notes: list[str] = []
    taper = 1.0
    h_c = 0.0
    diag = float(np.linalg.norm(V.max(0) - V.min(0))) if len(V) else 0.0
    max_per = float(p["max_hole_rel"]) * diag
    loops = boundary_loops(F, len(V))
    if n is None:
        V, F, filled, left = _fill_holes(V, F, loops, max_per)
        return {
            "vertices": V,
            "faces": F,
            "cut_height": 0.0,
            "taper": 1.0,
            "holes_filled": filled,
            "holes_left": left,
            "notes": notes,
        }
    frame = _plane_frame(n)
    h = V @ n + d
    height = float(h.max())
    h0 = float(p["base_cut"]) * dist
    if at_base is None:
        at_base = h < h0
    holes, h_base, h_hole = [], 0.0, np.inf
    for loop in loops:
        hl = h[loop]
        if at_base[loop].any():  # the base: where the surface was cut from the plane's band
            h_base = max(h_base, float(hl.max()))
        else:
            holes.append(loop)
            h_hole = min(h_hole, float(hl.min()))
    # above the base's highest vertex; below a hole that would otherwise merge with the cut
    h_c = max(h_base, min(h0, h_hole - 0.01 * dist))
    h_c = min(h_c, 0.5 * height)
    # holes above the base first, so that the slices below cross a closed surface
    V, F, filled, left = _fill_holes(V, F, holes, max_per)
    h = V @ n + d
    Vc, Fc, hc = cut_above(V, F, h, h_c)
    on_cut = np.abs(hc - h_c) < 1e-6 * (1.0 + abs(h_c))
    base_loops, curtains = [], []
    for lp in boundary_loops(Fc, len(Vc)):
        if on_cut[lp].all():
            base_loops.append(lp)
        elif on_cut[lp].sum() >= 2 and len(lp) >= 3:
            P = Vc[lp]
            if np.linalg.norm(P - np.roll(P, -1, 0), axis=1).sum() <= max_per:
                curtains.append(lp)  # the cut runs into a hole that reaches higher
    # ring heights of the closure (fractions of h_c) and their scale about the centroid
    fracs = np.array([0.0]) if base != "taper" else np.array([0.75, 0.5, 0.25, 0.0])
    scales = np.ones(len(fracs))
    if base == "taper" and base_loops:
        hs = h_c * np.array([1.0, 1.5, 2.0, 2.5, 3.0])
        hs = hs[hs <= max(0.6 * height, 1.01 * h_c)]
        areas = np.array([_cross_section_area(V, F, h, x, frame) for x in hs])
        ok = areas > 0
        if ok[0] and ok.sum() >= 3:
            # cross-section area quadratic in height (exact for a sphere, a cone, a prism)
            coef = np.polyfit(hs[ok] / h_c, areas[ok] / areas[0], 2)
            scales = np.sqrt(np.clip(np.polyval(coef, fracs), 0.0, 2.25))
        else:
            notes.append("taper: no clean cross-sections above the cut; closed vertically")
        taper = float(scales[-1])
    newV, newF = [Vc], [Fc]
    nxt = len(Vc)
    for lp in base_loops:
        P = Vc[lp]
        c = P.mean(0)
        if base == "flat":
            newV.append(c[None])
            newF.append(_fan(lp, nxt))
            nxt += 1
            continue
        c0 = c - (c @ n + d) * n  # centroid on the plane
        Pb = P - (P @ n + d)[:, None] * n  # straight down
        upper = lp
        for frac, k in zip(fracs, scales):
            ring = c0 + k * (Pb - c0) + (frac * h_c) * n
            bi = nxt + np.arange(len(lp))
            a, b = upper, np.roll(upper, -1)
            ab, bb = bi, np.roll(bi, -1)
            newV.append(ring)
            newF.append(np.stack([b, a, ab], 1))
            newF.append(np.stack([b, ab, bb], 1))
            nxt += len(lp)
            upper = bi
        newV.append(c0[None])
        newF.append(_fan(upper, nxt))
        nxt += 1
    for lp in curtains:
        # a vertical curtain from every vertex of the loop down to the plane, then a cap:
        # exact where the walls around the hole are vertical (a box's side)
        P = Vc[lp]
        c0 = P.mean(0)
        c0 = c0 - (c0 @ n + d) * n
        bi = nxt + np.arange(len(lp))
        a, b = lp, np.roll(lp, -1)
        ab, bb = bi, np.roll(bi, -1)
        newV.append(P - (P @ n + d)[:, None] * n)
        newF.append(np.stack([b, a, ab], 1))
        newF.append(np.stack([b, ab, bb], 1))
        nxt += len(lp)
        newV.append(c0[None])
        newF.append(_fan(bi, nxt))
        nxt += 1
    if curtains:
        notes.append(f"{len(curtains)} hole(s) running into the base closed by vertical curtains")
    V, F = np.concatenate(newV), np.concatenate(newF).astype(np.int64)
    if not base_loops and not curtains:
        notes.append("no base loop at the cut: the surface does not reach the plane")
    # what is left open (holes crossing the cut, large holes): small ones by a fan again
    V, F, more, left = _fill_holes(V, F, boundary_loops(F, len(V)), max_per)
    return {
        "vertices": V,
        "faces": F,
        "cut_height": h_c,
        "taper": taper,
        "holes_filled": filled + more,
        "holes_left": left,
        "notes": notes,
    }


def surface_samples(V: np.ndarray, F: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) points uniformly distributed over the mesh's area (seeded)."""
    _, fa = face_normals_areas(V, F)
    rng = np.random.default_rng(seed)
    f = rng.choice(len(F), size=n, p=fa / fa.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w0, w1, w2 = 1 - s, s * (1 - r2), s * r2
    T = V[F[f]]
    return w0[:, None] * T[:, 0] + w1[:, None] * T[:, 1] + w2[:, None] * T[:, 2], f


def robust_extent(
    s: np.ndarray, sn: np.ndarray, trim: float, face_share: float, face_cos: float
) -> tuple[float, float]:
    """``(low, high)`` of positions ``s`` (samples, (n,)) along an axis, face-aware.

    ``sn``: the samples' normal component along the axis.  At each end, when at least
    ``face_share`` of the samples face that way within the angle of ``face_cos`` and lie within
    10 % of the extent from the end (a flat face across the axis: a box's side, a cylinder's
    top), the median position of those samples is the end; otherwise (a curved end: a sphere,
    a cylinder's side) the end is extrapolated from the positions ``x1``, ``x2`` beyond which
    ``trim`` and ``4 trim`` of the area lie:
    near a smooth convex end the area beyond a position grows linearly with the depth (a
    sphere: exactly), so ``end = x1 + (x1 - x2) / 3``, while the outermost ``trim`` of the
    area (a spike, a small bulge) does not count.
    """
    ends = []
    for sign, q in ((-1.0, trim), (1.0, 1.0 - trim)):
        face = sign * sn >= face_cos
        q2 = 4.0 * trim if sign < 0 else 1.0 - 4.0 * trim
        x1, x2 = np.quantile(s, [q, q2])
        x = float(x1 + (x1 - x2) / 3.0)
        if face.mean() >= face_share:
            # only the outermost face counts: samples of that side near the end (within 10 %
            # of the extent), not a lower step of the same orientation
            band = 0.10 * float(np.ptp(s))
            outer = face & (sign * (s - x) > -band)
            if outer.mean() >= face_share:
                x = float(np.median(s[outer]))
        ends.append(x)
    return ends[0], ends[1]


def poisson_fallback(closed: dict, meas: dict, depth: int) -> dict:
    """Volume of a watertight Poisson re-mesh (open3d) of an object whose closure stayed open.

    Points and normals are area-weighted samples of the partly closed mesh; the re-mesh is
    used only when it is closed and consistently oriented.  Sets ``meas["volume"]`` and
    ``meas["volume_method"]`` and returns ``{"area", "volume"}`` of the open mesh (its signed
    divergence volume) for the spread between the two.
    """
    from tasks._o3d import import_open3d

    o3d = import_open3d()
    V, F = closed["vertices"], closed["faces"]
    area, vol_open = area_volume(V, F)
    S, fi = surface_samples(V, F, 100_000, seed=1)
    N = face_normals_areas(V, F)[0][fi]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(S))
    pc.normals = o3d.utility.Vector3dVector(N)
    # scale 2: room around the samples, so that the surface over a hole closes inside the grid
    mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=depth, scale=2.0)
    Vp = np.asarray(mesh.vertices, np.float64)
    Fp = np.asarray(mesh.triangles, np.int64)
    topo = topology(Fp, len(Vp))
    _, vol = area_volume(Vp, Fp)
    if topo["boundary_edges"] or topo["nonmanifold_edges"] or topo["inconsistent_edges"]:
        meas["volume_problem"] += "; the Poisson re-mesh is not closed either"
        return {}
    if not vol > 0:
        return {}
    meas["volume"] = vol
    meas["volume_method"] = f"Poisson re-mesh (depth {depth}): {meas['volume_problem']}"
    meas["volume_problem"] = None
    return {"area": area, "volume": vol_open}


def measure_closed(
    V: np.ndarray,
    F: np.ndarray,
    n: np.ndarray | None,
    d: float,
    x_hint=None,
    trim: float = 0.005,
    face_share: float = 0.02,
    face_angle_deg: float = 10.0,
    n_samples: int = 200_000,
):
    """Area, volume (or the problem), centroid and dimensions of one closed object mesh.

    Dimensions are robust extents (:func:`robust_extent` of area-weighted surface samples):
    a flat end (a box's face) is placed at the median of the samples facing that way, a
    curved end extrapolated from its outer area, so a spike, a Poisson lip at a sharp edge or
    a small bulge of the dense cloud do not set the size.  ``max_extents`` are the plain
    extents of the closed mesh's vertices.
    """
    topo = topology(F, len(V))
    area, vol = area_volume(V, F)
    problem = None
    if topo["boundary_edges"]:
        problem = f"open mesh: {topo['boundary_edges']} boundary edges left after closing"
    elif topo["nonmanifold_edges"]:
        problem = f"non-manifold mesh: {topo['nonmanifold_edges']} edges in more than 2 faces"
    elif topo["inconsistent_edges"]:
        problem = f"inconsistently oriented: {topo['inconsistent_edges']} edges used twice alike"
    elif not vol > 0:
        problem = f"non-positive enclosed volume {vol:.3g}: faces oriented inward"
    if problem is None:
        centroid = volume_centroid(V, F)
    else:
        _, fa = face_normals_areas(V, F)
        centroid = ((V[F].mean(1)) * fa[:, None]).sum(0) / max(fa.sum(), 1e-300)
    if n is None:
        frame = np.eye(3)
        h = V[:, 2]
        max_height = float(np.ptp(h))
        bottom = float(h.min())
    else:
        frame = _plane_frame(n, x_hint)
        h = V @ n + d
        max_height = float(h.max())
        bottom = 0.0
    xy = V @ frame[:2].T
    _, _, ax2 = min_area_rect(xy)
    axis_long = ax2[0] * frame[0] + ax2[1] * frame[1]
    axis_short = np.cross(frame[2], axis_long)
    # robust extents: area-weighted surface samples, trim share cut at each end
    S, fi = surface_samples(V, F, n_samples)
    Ns = face_normals_areas(V, F)[0][fi]
    fs, fc = face_share, math.cos(math.radians(face_angle_deg))
    el = robust_extent(S @ axis_long, Ns @ axis_long, trim, fs, fc)
    ew = robust_extent(S @ axis_short, Ns @ axis_short, trim, fs, fc)
    length, width = float(el[1] - el[0]), float(ew[1] - ew[0])
    up = frame[2]
    hz = robust_extent(S @ up, Ns @ up, trim, fs, fc)
    height = hz[1] - (hz[0] if n is None else -d)
    if width > length:
        length, width = width, length
        axis_long, axis_short = axis_short, -axis_long
    scene = V @ frame.T
    return {
        "topology": topo,
        "area": area,
        "volume": vol if problem is None else None,
        "volume_problem": problem,
        "centroid": centroid,
        "length": length,
        "width": width,
        "height": height,
        "max_extents": [float(np.ptp(V @ axis_long)), float(np.ptp(V @ axis_short)), max_height],
        "bottom": bottom,
        "axis_long": axis_long,
        "axis_short": axis_short,
        "up": frame[2],
        "aabb_scene": np.ptp(scene, 0),
        "aabb_model": np.ptp(V, 0),
        "bbox_center_model": 0.5 * (V.min(0) + V.max(0)),
    }


# ------------------------------------------------------------------------------------------
# Scale and ground truth
# ------------------------------------------------------------------------------------------


def scale_source(
    mesh: TriangleMesh,
    model: SparseModel | None,
    depth_scale: Metrics | None,
    p: dict,
) -> dict:
    """``{"metres_per_unit", "rel_uncertainty", "source", "metric"}`` (None when unknown)."""
    if mesh.units == "m" or (model is not None and model.metric):
        return {
            "metres_per_unit": 1.0,
            "rel_uncertainty": 0.0,
            "source": "metric reconstruction (known poses in metres)",
            "metric": True,
        }
    if depth_scale is not None and "scale.model_to_m" in depth_scale.values:
        v = depth_scale.values
        frames = max(int(v.get("scale.frames", 1)), 1)
        return {
            "metres_per_unit": float(v["scale.model_to_m"]),
            "rel_uncertainty": float(v.get("scale.spread", 0.0)) / math.sqrt(frames),
            "source": f"depth camera ({frames} registered frames)",
            "metric": True,
        }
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
        return {
            "metres_per_unit": metres / units,
            "rel_uncertainty": 0.0,
            "source": f"known distance: {metres:g} m between two model points",
            "metric": True,
        }
    return {"metres_per_unit": None, "rel_uncertainty": None, "source": None, "metric": False}


def _gt_transform(meta: DatasetMeta | None, model: SparseModel | None):
    """Model frame -> ground-truth world frame similarity ``(s, R, t)`` or None."""
    if meta is None or not meta.gt_objects:
        return None
    if model is None:
        return (1.0, np.eye(3), np.zeros(3)) if meta.metric else None
    if model.metric:
        return 1.0, np.eye(3), np.zeros(3)
    if not meta.poses_known:
        return None
    from tasks.evaluate import similarity_from_cameras

    by_name = {nm: i for i, nm in enumerate(meta.names)}
    ref = np.full((len(model.names), 3, 4), np.nan)
    for i, nm in enumerate(model.names):
        if nm in by_name:
            ref[i] = meta.cam_from_world[by_name[nm]]
    cams = np.where(np.asarray(model.registered)[:, None, None], model.cam_from_world, np.nan)
    try:
        return similarity_from_cameras(cams, ref)
    except ValueError as exc:
        log.warning("measure: no ground-truth matching: %s", exc)
        return None


def match_ground_truth(objects: list[dict], gt: list[dict], sim, max_rel: float) -> None:
    """Set ``gt_name`` and ``gt_axes`` (world axis of length / width) on matched objects."""
    s, R, t = sim
    cands = []
    for i, o in enumerate(objects):
        c = s * R @ np.asarray(o["_bbox_center_model"]) + t
        for j, g in enumerate(gt):
            dist = float(np.linalg.norm(c - np.asarray(g["center_m"])))
            if dist <= max_rel * float(np.linalg.norm(g["dims_m"])):
                cands.append((dist, i, j))
    used_i, used_j = set(), set()
    for dist, i, j in sorted(cands):
        if i in used_i or j in used_j:
            continue
        used_i.add(i)
        used_j.add(j)
        o = objects[i]
        o["gt_name"] = gt[j]["name"]
        o["gt_distance_m"] = dist
        world_long = R @ np.asarray(o["_axis_long"])
        # world axis (0: x, 1: y) closest to the object's long side
        ax = int(np.argmax(np.abs(world_long[:2])))
        o["_gt_axes"] = {"length": ax, "width": 1 - ax, "height": 2}


# ------------------------------------------------------------------------------------------
# The whole measurement
# ------------------------------------------------------------------------------------------


@dataclass
class Measurements(Artifact):
    """``measure.objects``: the JSON document of measurements.json and the segmentation.

    ``document``: see :func:`measure_mesh`.  For the picture: ``plot_xy`` (P, 2) vertices in
    the scene frame (model units), ``plot_label`` (P,) object index, -1 planes / structure,
    -2 not kept.  The closed meshes: ``obj_vertices`` (sum V, 3) model frame, ``obj_faces``
    (sum F, 3) indices local to each object, ``obj_v_offsets`` / ``obj_f_offsets`` (K + 1,).
    """

    document: dict = field(default_factory=dict)
    plot_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    plot_label: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int16))
    obj_vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    obj_faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int32))
    obj_v_offsets: np.ndarray = field(default_factory=lambda: np.zeros(1, np.int64))
    obj_f_offsets: np.ndarray = field(default_factory=lambda: np.zeros(1, np.int64))


def _rounded(x, nd=6):
    if x is None:
        return None
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_rounded(v, nd) for v in np.asarray(x).tolist()]
    v = float(x)
    return float(f"{v:.{nd}g}") if math.isfinite(v) else None


def measure_mesh(
    mesh: TriangleMesh,
    params: dict | None = None,
    model: SparseModel | None = None,
    meta: DatasetMeta | None = None,
    depth_scale: Metrics | None = None,
    progress: Progress = None,
) -> Measurements:
    """Segment ``mesh`` into objects and measure each (see the module docstring).

    The document: ``units`` ("m" or "arbitrary units"), ``metric``, ``scale`` (source,
    metres per model unit, relative uncertainty), ``how_to_fix`` (without a scale),
    ``planes`` (kind, normal, inliers, noise), ``objects``: per object ``name``, ``gt_name``
    (when matched), ``support_plane``, ``dimensions`` (``length``, ``width``, ``height``),
    ``aabb_scene`` / ``aabb_model`` extents, ``area``, ``volume`` (null with
    ``volume_problem`` when the closed mesh is not a valid solid), ``centroid`` (model frame,
    model units), ``uncertainty`` (same units), ``closing`` (cut height, taper, holes), and
    ``problems`` / ``notes`` for the scene as a whole.
    """
    t0 = time.perf_counter()
    p = resolve_params(params)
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

    planes = find_planes(V, F, p, progress)
    labels, objs = segment(V, F, planes, p)
    problems: list[str] = []
    if not objs:
        if any(pl["kind"] == "support" for pl in planes) or planes:
            problems.append(
                f"no object found: {len(planes)} plane(s) and nothing standing on a support "
                "plane (a single plane, or objects smaller than measure.min_object_share)"
            )
        else:
            problems.append("no object found: the mesh has no component large enough")
        log.warning("measure: %s", problems[-1])

    scale = scale_source(mesh, model, depth_scale, p)
    support_frames = {}
    for k, pl in enumerate(planes):
        if pl["kind"] in ("support", "bounding"):
            fr = _plane_frame(pl["normal"])
            xy = V[pl["inliers"]] @ fr[:2].T
            _, _, ax2 = min_area_rect(xy)
            support_frames[k] = ax2[0] * fr[0] + ax2[1] * fr[1]

    results, meshes = [], []
    base_dist = (
        float(p["plane_dist"])
        if p["plane_dist"] is not None
        else float(p["plane_dist_rel"]) * float(np.linalg.norm(V.max(0) - V.min(0)))
    )
    for k, info in enumerate(objs):
        m = labels == k
        Vo, Fo, used = submesh(V, F, m)
        dist = planes[info["support"]]["dist"] if info["support"] is not None else base_dist
        iterations = smoothing_iterations(Vo, Fo, float(p["smooth_length"]) * dist)
        if iterations > 0:
            Vo = taubin_smooth(Vo, Fo, iterations)
        sp = info["support"]
        if sp is not None:
            pl = planes[sp]
            sd = V @ pl["normal"] + pl["d"]
            at_base = _touching(F, m, pl["inliers"]) | (m & (np.abs(sd) <= 1.5 * pl["dist"]))
            at_base = at_base[used]
            closed = close_object(Vo, Fo, pl["normal"], pl["d"], pl["dist"], p, None, at_base)
            meas = measure_closed(
                closed["vertices"],
                closed["faces"],
                pl["normal"],
                pl["d"],
                support_frames[sp],
                float(p["extent_trim"]),
                float(p["face_share"]),
                float(p["face_angle_deg"]),
            )
            alt = {}
            if meas["volume"] is None and p["fallback_depth"] > 0:
                alt = poisson_fallback(closed, meas, int(p["fallback_depth"]))
            elif p["base"] == "taper" and meas["volume"] is not None:
                vert = close_object(
                    Vo, Fo, pl["normal"], pl["d"], pl["dist"], p, "vertical", at_base
                )
                alt["area"], alt["volume"] = area_volume(vert["vertices"], vert["faces"])
            sigma = pl["sigma"]
        else:
            closed = close_object(Vo, Fo, None, 0.0, 0.0, p)
            meas = measure_closed(
                closed["vertices"],
                closed["faces"],
                None,
                0.0,
                None,
                float(p["extent_trim"]),
                float(p["face_share"]),
                float(p["face_angle_deg"]),
            )
            alt = {}
            sigma = min((pl["sigma"] for pl in planes), default=0.0)
        meshes.append((closed["vertices"], closed["faces"]))
        results.append((info, closed, meas, alt, sigma))
        if progress is not None:
            progress(f"object {k + 1}/{len(objs)}")

    # order and name: largest first
    order = sorted(range(len(results)), key=lambda i: -results[i][2]["area"])
    objects = []
    for rank, i in enumerate(order):
        info, closed, meas, alt, sigma = results[i]
        objects.append(
            {
                "name": f"object_{rank}",
                "_i": i,
                "_bbox_center_model": meas["bbox_center_model"],
                "_axis_long": meas["axis_long"],
            }
        )
    sim = _gt_transform(meta, model)
    if sim is not None and objects:
        match_ground_truth(objects, meta.gt_objects, sim, float(p["match_max_rel"]))

    # known object as the scale source (after naming, before converting)
    ko = p["known_object"]
    if not scale["metric"] and ko is not None:
        try:
            key, dim, metres = ko["name_or_index"], ko["dimension"], float(ko["metres"])
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(
                f"measure.known_object={ko!r}: expected {{name_or_index, dimension, metres}} "
                f"({exc})"
            ) from None
        if dim not in DIMENSIONS:
            raise InputError(f"measure.known_object.dimension={dim!r}: use {DIMENSIONS}")
        hit = [
            o
            for r, o in enumerate(objects)
            if key in (o["name"], o.get("gt_name")) or (isinstance(key, int) and key == r)
        ]
        if not hit:
            raise InputError(
                f"measure.known_object: no object {key!r}; objects: "
                f"{[o.get('gt_name', o['name']) for o in objects]}"
            )
        units = results[hit[0]["_i"]][2][dim]
        if not (units > 0 and metres > 0):
            raise InputError(f"measure.known_object={ko!r}: zero size or metres <= 0")
        scale = {
            "metres_per_unit": metres / units,
            "rel_uncertainty": 0.0,
            "source": f"known object: {key} {dim} = {metres:g} m",
            "metric": True,
        }
    s = scale["metres_per_unit"] if scale["metric"] else 1.0
    us = scale["rel_uncertainty"] or 0.0

    out_objects = []
    for o in objects:
        info, closed, meas, alt, sigma = results[o["_i"]]
        dims = {k: meas[k] * s for k in DIMENSIONS}
        sig = sigma * s
        u_dim = {k: math.hypot(math.sqrt(2.0) * sig, us * v) for k, v in dims.items()}
        area = meas["area"] * s**2
        vol = meas["volume"] * s**3 if meas["volume"] is not None else None
        d_area = abs(alt["area"] - meas["area"]) * s**2 if alt else 0.0
        u_area = math.hypot(2 * us * area, d_area)
        u_vol = None
        if vol is not None:
            d_vol = abs(alt["volume"] - meas["volume"]) * s**3 if alt else 0.0
            u_vol = math.sqrt((area * sig) ** 2 + (3 * us * vol) ** 2 + d_vol**2)
        entry = {
            "name": o["name"],
            **({"gt_name": o["gt_name"]} if "gt_name" in o else {}),
            "support_plane": info["support"],
            "vertices": int(info["n_vertices"]),
            "dimensions": {k: _rounded(v) for k, v in dims.items()},
            "max_extents": _rounded(np.asarray(meas["max_extents"]) * s),
            "axes_model": {
                "length": _rounded(meas["axis_long"]),
                "width": _rounded(meas["axis_short"]),
                "height": _rounded(meas["up"]),
            },
            "aabb_scene": _rounded(np.asarray(meas["aabb_scene"]) * s),
            "aabb_model": _rounded(np.asarray(meas["aabb_model"]) * s),
            "area": _rounded(area),
            "volume": _rounded(vol),
            "volume_problem": meas["volume_problem"],
            "volume_method": meas.get("volume_method", "divergence theorem on the closed mesh"),
            "centroid_model": _rounded(meas["centroid"]),
            "uncertainty": {
                **{k: _rounded(v) for k, v in u_dim.items()},
                "area": _rounded(u_area),
                "volume": _rounded(u_vol),
            },
            "closing": {
                "base": p["base"] if info["support"] is not None else None,
                "cut_height": _rounded(closed["cut_height"] * s),
                "taper": _rounded(closed["taper"]),
                "holes_filled": closed["holes_filled"],
                "holes_left_perimeters": [_rounded(x * s) for x in closed["holes_left"]],
                "topology": meas["topology"],
                "notes": closed["notes"],
            },
        }
        if "_gt_axes" in o:
            entry["_gt_axes"] = o["_gt_axes"]
        out_objects.append(entry)

    units = "m" if scale["metric"] else "arbitrary units"
    doc.update(
        {
            "units": units,
            "metric": bool(scale["metric"]),
            "scale": {
                "source": scale["source"],
                "metres_per_model_unit": scale["metres_per_unit"],
                "rel_uncertainty": scale["rel_uncertainty"],
            },
            "frames": "centroid_model and axes_model: model frame (model units); "
            "dimensions, aabb, area, volume, uncertainty: in 'units'",
            "planes": [
                {
                    "index": k,
                    "kind": pl["kind"],
                    "normal_model": _rounded(pl["normal"]),
                    "offset_model": _rounded(pl["d"]),
                    "inliers": pl["n_inliers"],
                    "noise": _rounded(pl["sigma"] * s),
                    "front_share": _rounded(pl["front_share"], 3),
                    "objects_standing": pl["n_standing"],
                }
                for k, pl in enumerate(planes)
            ],
            "objects": out_objects,
            "problems": problems,
            "seconds": round(time.perf_counter() - t0, 2),
        }
    )
    if not scale["metric"]:
        doc["how_to_fix"] = HOW_TO_FIX
        log.warning("measure: no metric scale; numbers are in arbitrary units. %s", HOW_TO_FIX)

    # picture and meshes
    main = results[objects[0]["_i"]][0]["support"] if objects else None
    if main is None:
        main = next(iter(support_frames), None)
    if main is not None:
        fr = _plane_frame(planes[main]["normal"], support_frames[main])
    else:
        fr = np.eye(3)
    plot_label = np.full(len(V), -2, np.int16)
    for pl in planes:
        if pl["kind"] != "object face":
            plot_label[pl["inliers"]] = -1
    rank_of = {o["_i"]: r for r, o in enumerate(objects)}
    for k in range(len(objs)):
        plot_label[labels == k] = rank_of[k]
    step = max(1, len(V) // 200_000)
    vo = np.cumsum([0] + [len(v) for v, _ in (meshes[o["_i"]] for o in objects)])
    fo = np.cumsum([0] + [len(f) for _, f in (meshes[o["_i"]] for o in objects)])
    allv = [meshes[o["_i"]][0] for o in objects]
    allf = [meshes[o["_i"]][1] for o in objects]
    log.info(
        "measure: %d planes, %d objects in %.1f s (%s)",
        len(planes),
        len(objects),
        time.perf_counter() - t0,
        units,
    )
    return Measurements(
        document=doc,
        plot_xy=(V[::step] @ fr[:2].T).astype(np.float32),
        plot_label=plot_label[::step],
        obj_vertices=np.concatenate(allv) if allv else np.zeros((0, 3)),
        obj_faces=(np.concatenate(allf) if allf else np.zeros((0, 3))).astype(np.int32),
        obj_v_offsets=np.asarray(vo, np.int64),
        obj_f_offsets=np.asarray(fo, np.int64),
    )


def gt_metrics(meas: Measurements, meta: DatasetMeta) -> dict:
    """``measure.<object>.<quantity>.rel_error`` against ``meta.gt_objects`` (metric only)."""
    doc = meas.document
    out = {"measure.objects": len(doc.get("objects", []))}
    if not doc.get("metric"):
        return out  # arbitrary units: no metric claim, nothing to compare
    gt = {g["name"]: g for g in meta.gt_objects}
    matched = 0
    for o in doc.get("objects", []):
        g = gt.get(o.get("gt_name"))
        if g is None or "_gt_axes" not in o:
            continue
        matched += 1
        name = g["name"]
        for dim, axis in o["_gt_axes"].items():
            true = float(g["dims_m"][axis])
            out[f"measure.{name}.dim_{'xyz'[axis]}.rel_error"] = abs(
                o["dimensions"][dim] / true - 1
            )
        out[f"measure.{name}.area.rel_error"] = abs(o["area"] / float(g["area_m2"]) - 1)
        if o["volume"] is not None:
            out[f"measure.{name}.volume.rel_error"] = abs(o["volume"] / g["volume_m3"] - 1)
    out["measure.matched"] = matched
    return out


# ------------------------------------------------------------------------------------------
# Exports
# ------------------------------------------------------------------------------------------


def _public(doc: dict) -> dict:
    def clean(x):
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items() if not str(k).startswith("_")}
        if isinstance(x, list):
            return [clean(v) for v in x]
        return x

    return clean(doc)


def write_ply(path: Path, V: np.ndarray, F: np.ndarray) -> None:
    """Binary little-endian PLY: float x y z, faces as uchar count + int indices."""
    V = np.asarray(V, "<f4").reshape(-1, 3)
    F = np.asarray(F, "<i4").reshape(-1, 3)
    header = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {len(V)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        f"element face {len(F)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    faces = np.empty(len(F), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    faces["n"] = 3
    faces["i"] = F
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(V.tobytes())
        f.write(faces.tobytes())


def draw_objects(meas: Measurements, path: Path) -> None:
    """Top view of the segmented scene (matplotlib): grey planes, coloured labelled objects."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    doc = meas.document
    xy, lab = np.asarray(meas.plot_xy, np.float64), np.asarray(meas.plot_label)
    s = doc.get("scale", {}).get("metres_per_model_unit") if doc.get("metric") else None
    xy = xy * (s or 1.0)
    fig, ax = plt.subplots(figsize=(9, 7), dpi=110)
    for value, colour, size in ((-2, "#dddddd", 0.3), (-1, "#9a9a9a", 0.3)):
        sel = lab == value
        ax.scatter(xy[sel, 0], xy[sel, 1], s=size, c=colour, linewidths=0, rasterized=True)
    cmap = plt.get_cmap("tab10")
    units = doc.get("units", "")
    short = "m" if units == "m" else "u"
    for k, o in enumerate(doc.get("objects", [])):
        sel = lab == k
        if not sel.any():
            continue
        ax.scatter(xy[sel, 0], xy[sel, 1], s=0.6, color=cmap(k % 10), linewidths=0, rasterized=True)
        c = xy[sel].mean(0)
        dims = o["dimensions"]
        text = (
            o.get("gt_name", o["name"])
            + "\n"
            + " x ".join(f"{dims[d]:.3g}" for d in DIMENSIONS)
            + f" {short}"
        )
        if o.get("volume") is not None:
            text += f"\nV {o['volume']:.3g} {short}³"
        ax.annotate(
            text,
            c,
            ha="center",
            va="center",
            fontsize=8,
            bbox={"boxstyle": "round", "fc": "white", "alpha": 0.8},
        )
    ax.set_aspect("equal")
    ax.set_title(
        f"measure: {len(doc.get('objects', []))} objects, units: {units}"
        + (f" ({doc['scale']['source']})" if doc.get("metric") else "")
        + "\ntop view along the support plane's normal (grey: planes, light: other)",
        fontsize=9,
    )
    ax.set_xlabel(f"scene x ({'m' if units == 'm' else 'model units'})")
    ax.set_ylabel(f"scene y ({'m' if units == 'm' else 'model units'})")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def export_measurements(meas: Measurements, run_dir: Path) -> dict:
    run_dir = Path(run_dir)
    doc = _public(meas.document)
    tmp = run_dir / "measurements.json.tmp"
    tmp.write_text(json.dumps(doc, indent=2, allow_nan=False))
    tmp.replace(run_dir / "measurements.json")
    out = {"measurements": "measurements.json"}
    draw_objects(meas, run_dir / "measure" / "objects.png")
    out["measure_picture"] = "measure/objects.png"
    vo, fo = np.asarray(meas.obj_v_offsets), np.asarray(meas.obj_f_offsets)
    for k, o in enumerate(doc.get("objects", [])):
        name = o.get("gt_name", o["name"])
        write_ply(
            run_dir / "measure" / f"{name}.ply",
            meas.obj_vertices[vo[k] : vo[k + 1]],
            meas.obj_faces[fo[k] : fo[k + 1]],
        )
    return out


def export_metrics(metrics: Metrics, run_dir: Path) -> dict:
    return {}  # merged into metrics.json by the engine


# ------------------------------------------------------------------------------------------
# Stage wiring
# ------------------------------------------------------------------------------------------

VERSION = {"objects": "7", "metrics": "1"}

MeasureConfig = schema("MeasureConfig", "tasks.measure:plan_default", DEFAULT_PARAMS)
CONFIGS = {("measure", "default"): MeasureConfig}


def _objects_task(
    params: dict,
    mesh: TriangleMesh,
    meta: DatasetMeta | None = None,
    model: SparseModel | None = None,
    scale: Metrics | None = None,
    progress=None,
) -> Measurements:
    return measure_mesh(mesh, params, model, meta, scale, progress)


def _metrics_task(params: dict, measurements: Measurements, meta: DatasetMeta) -> Metrics:
    return Metrics(values=gt_metrics(measurements, meta))


def plan_default(cfg: dict, g) -> dict:
    """``measure.objects`` on the scene mesh, then ``measure.metrics`` where there is GT."""
    p = resolve_params({k: v for k, v in cfg.items() if k in DEFAULT_PARAMS})
    mesh = g.stage("mesh")
    if "mesh" not in mesh:
        from pipeline.graph import PlanError

        raise PlanError("measure needs a mesh: set mesh=<option> (e.g. mesh=poisson)")
    inputs = {"mesh": mesh["mesh"], "meta": g.stage("ingest")["meta"]}
    if configured(g, "sfm"):
        inputs["model"] = g.stage("sfm")["model"]
    if configured(g, "depth_camera"):
        inputs["scale"] = g.stage("depth_camera")["scale"]
    objects = g.task(
        _objects_task,
        name="measure.objects",
        version=VERSION["objects"],
        params={k: p[k] for k in OBJECT_KEYS},
        inputs=inputs,
        exports=export_measurements,
        describes="the scene mesh",
    )
    out = {"measurements": objects}
    if g.stage("dataset").get("renders"):  # built-in scene: ground-truth objects
        out["metrics"] = g.task(
            _metrics_task,
            name="measure.metrics",
            version=VERSION["metrics"],
            inputs={"measurements": objects, "meta": inputs["meta"]},
            exports=export_metrics,
            describes="measured objects vs the ground-truth objects",
        )
    return out
