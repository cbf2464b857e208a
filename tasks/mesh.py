"""Mesh stage (``mesh=poisson | delaunay | bpa``): a triangle surface from the dense result.

Reads
    * ``poisson`` and ``bpa``: the fused :class:`~tasks.artifacts.PointCloud` (model frame,
      normals, colours, visibility): ``fuse``'s ``cloud`` or, with no ``fuse`` configured,
      ``densify=pmvs``'s ``cloud``;
    * ``delaunay``: per-view :class:`~tasks.artifacts.DepthMap` (model frame z-depth):
      ``densify``'s filtered ``depth_maps`` (``densify=planesweep``) or, with ``source:
      depth_camera`` (or ``auto`` without depth maps), ``depth_camera``'s model-frame
      ``frames``; the ingest :class:`~tasks.artifacts.ImageArtifact` colours;
    * the :class:`~tasks.artifacts.SparseModel` (camera centres for normal orientation, K and
      poses for colours and pictures), the :class:`~tasks.artifacts.ViewSelection` (region of
      interest, :func:`tasks.views.roi_of`), and for the metrics the ingest
      :class:`~tasks.artifacts.DatasetMeta` (ground-truth mesh of the built-in scene).

Writes
    * ``mesh.<option>``: a :class:`~tasks.artifacts.TriangleMesh` in the model frame (units of
      the input: ``"m"`` when the reconstruction is metric), faces counter-clockwise seen from
      outside, vertex normals and colours; export ``mesh.ply`` (binary PLY);
    * ``mesh.metrics``: :class:`~tasks.artifacts.Metrics` ``mesh.*``: faces, vertices, seconds,
      topology (watertight, boundary / non-manifold edges, components), area, and with a
      ground-truth mesh accuracy / precision / completeness / F-score at ``tau_m`` of samples of
      the mesh surface (overall, per object, textured objects), as ``dense.*`` of ``fuse``;
    * ``mesh.views``: :class:`MeshViews`, pictures of the mesh (ray cast, Lambert shading of the
      vertex colours, light at the camera) from ``render_views`` SfM cameras; export
      ``mesh_views/<view>.png``.

Methods
    * ``poisson``: screened Poisson reconstruction (Kazhdan and Hoppe 2013; library: open3d's
      ``create_from_point_cloud_poisson``, single-threaded by default) of the oriented cloud.
      Normals are oriented towards the cameras that saw each point (hand-written: the sign of
      the sum over the point's visibility list of ``n . (c_view - x) / |c_view - x|``; points
      without visibility use the cameras that they project into; missing normals are first
      estimated by open3d from ``normal_knn`` neighbours).  Poisson closes every surface, so it
      is trimmed (hand-written): vertices farther than ``max_dist_spacing`` point spacings
      from the nearest input point go (``trim_spacing``: ``global`` the cloud's median
      nearest-neighbour distance; ``local`` the larger of that and the nearest point's own
      spacing, :func:`local_spacing`, so a tighter margin can be used on dense MVS regions
      without cutting the sparser depth-camera ones), and vertices below the ``density_quantile``
      quantile of Poisson's density (the octree depth of its samples) go; then only faces
      inside the region of interest stay.  Vertex colours: inverse-distance mean of the
      ``color_knn`` nearest points.
    * ``delaunay`` (hand-written; scipy's Delaunay): per view, the depth-map pixels on a grid of
      ``stride_px`` are triangulated in the image (2D Delaunay) and lifted by their depth;
      triangles longer than ``max_edge_strides`` grid steps in the image, with a relative
      depth jump above ``max_depth_jump`` or seen at more than ``max_angle_deg`` go.  Merged
      (the camera-array method of METHODS.md) by ownership: a triangle is kept only by the view
      that samples its surface most finely (footprint ``z / f / cos(angle)``), among the views
      whose depth map agrees with it (``agree_rel_depth``), so overlapping views do not stack
      layers.  Vertex colours from the view's image.  A fast preview: the views' patches are
      not welded.
    * ``bpa``: ball pivoting (Bernardini et al. 1999; open3d
      ``create_from_point_cloud_ball_pivoting``) with radii ``radii`` in median point spacings,
      on the oriented cloud thinned by a voxel grid to at most ``max_points`` points.
    * Cleaning (every option, pymeshlab filters on in-memory arrays, never files): duplicate
      vertices and faces, zero-area faces, non-manifold edges and vertices, connected components
      smaller than ``min_component_share`` of the mesh's bounding-box diagonal, holes of up to
      ``close_holes_max_edges`` boundary edges, optional quadric decimation to
      ``target_faces``; then (numpy) faces are wound coherently per component
      (:func:`orient_coherently`) and each component is turned to face the cameras (the
      oriented input normals; for Delaunay the signed volume).
      pymeshlab without ``libOpenGL.so.0`` silently loses nine plugins: :func:`check_pymeshlab`
      fails clearly instead, at planning and in the task.

Measured on ``+experiment=indoor`` (694k fused points; one thread on a shared, loaded 2-core
machine; F-score at 5 mm of mesh-surface samples against the ground truth in the roi; the
fused cloud itself scores F 0.911):

    option            faces   build s   F      precision  completeness  box / cyl / sphere / block F
    poisson depth 7    35k      4.2    0.890   0.986      0.811         0.998 0.996 0.971 0.444
    poisson depth 8   148k     10.4    0.913   0.980      0.854         0.996 0.999 0.997 0.555
    poisson depth 9   607k     24.5    0.916   0.974      0.864         0.996 0.998 0.996 0.635
    poisson depth 10  2.1M     92.7    0.916   0.972      0.866         0.995 0.998 0.995 0.608
    delaunay           70k     10.0    0.906   0.975      0.845         0.977 0.978 0.961 0.470
    bpa               358k     23.1    0.901   0.975      0.838         0.981 0.980 0.980 0.467

Trimming on ``+experiment=indoor`` (4 views held out, hybrid cloud of 626k points made with
``fuse.mvs_contradict_rel=0.003``, depth 9;
held-out PSNR of ``texture=mrf`` over the covered pixels; measurement: ``measure=default``
relative area errors, the rest within 1 %):

    trimming            faces  F      held-out PSNR / coverage  box / cyl / sphere / block area
    global 6 (default)  611k   0.955  29.13 dB / 0.393          1.30 / 0.65 / 1.69 / 0.71 %
    global 3            536k   0.944  29.56 dB / 0.367          1.27 / 4.03 / 25.0 / 51.7 %
    local 4             611k   0.958  29.44 dB / 0.395          1.30 / 1.13 / 2.42 / 0.26 %
    local 3             593k   0.958  29.70 dB / 0.390          1.32 / 3.23 / 1.69 / 0.68 %

(global 3 cuts holes into the sparser depth-camera surface of the block and into the sphere;
the local margins keep them but move the cylinder's or the sphere's area past 2 %, so the
default stays global 6; ``texture=vertex`` on the default mesh: 28.54 dB).

Decimation (``target_faces``, pymeshlab quadric edge collapse) on the same cloud, default
trimming: ``+experiment=indoor`` sets ``mesh.target_faces=150000`` (with today's default
cloud, ``mvs_contradict_rel=0.0015``: F 0.955, areas 0.86 / 0.29 / 1.43 / 0.14 %, PSNR
29.10 / 26.96 dB):

    faces         F      box / cyl / sphere / block area  PSNR mrf / vertex  (coverage 0.393)
    611k (none)   0.955  1.30 / 0.65 / 1.69 / 0.71 %      29.13 / 28.54 dB
    150k          0.955  1.03 / 0.49 / 1.45 / 0.48 %      29.03 / 26.98 dB
    150k, local 3 0.958  1.07 / 3.26 / 1.46 / 1.14 %      29.67 / 27.27 dB (coverage 0.391)

The quadric collapse keeps the geometry (F-score, dimensions within 0.7 %) and removes part of
the noise-scale roughness that inflates the measured areas; at 611k faces the vertices are
about 1.3 pixels apart in the held-out views (median edge 3.0 mm, pixel footprint ~2.3 mm at
1.2 m, f = 525 px), so vertex colours already resolve nearly what the images do and the
texture adds only 0.6 dB; at 150k (edges 5.6 mm) the atlas carries the detail (+2.05 dB).
Local trimming at 3 spacings takes more of Poisson's extrapolated rims (+0.6 dB held-out
PSNR, F 0.958) but changes the cylinder's open side that the measure closure fills from the
base (area 3.26 %), so it is not the default.

(depth 9 is the default; ``mesh=delaunay mesh.source=depth_camera`` with
``depth_camera=default``: 22k faces, 6.8 s, F 0.935, block 0.968).  The textureless block is
where the fused cloud has holes (its completeness 0.44).
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tasks._config import configured, schema, with_defaults
from tasks.artifacts import (
    Artifact,
    DatasetMeta,
    DepthMap,
    InputError,
    Metrics,
    PointCloud,
    SparseModel,
    TriangleMesh,
    ViewSelection,
)
from tasks.geometry import camera_center

log = logging.getLogger(__name__)

Progress = Callable[[str], None] | None

# --- parameters shared by every option ----------------------------------------------------
CLEAN_PARAMS: dict = {
    "remove_duplicates": True,  # duplicate vertices / faces, zero-area faces (pymeshlab)
    "repair_non_manifold": True,  # remove faces on non-manifold edges, split such vertices
    "min_component_share": 0.02,  # drop components with a bbox diagonal below this share of
    # the whole mesh's diagonal (0: keep all)
    "close_holes_max_edges": 30,  # close holes with at most this many boundary edges (0: off)
    "target_faces": 0,  # quadric decimation to at most this many faces (0: off)
    "crop_roi": True,  # keep only faces inside the region of interest (when there is one)
    "roi_margin": 0.02,  # ... grown by this share of its size on every side
}
EVAL_PARAMS: dict = {
    "render_views": 3,  # pictures of the mesh from this many SfM cameras (0: none)
    "render_width": 320,  # their width in pixels (height keeps the camera's aspect)
    "tau_m": 0.005,  # distance threshold of precision / completeness / F-score (metres)
    "eval_sample_m": 0.0015,  # spacing of the samples of the mesh surface (metres)
    "eval_spacing_m": 0.0025,  # spacing of the ground-truth surface samples (metres)
    "eval_max_angle_deg": 80.0,  # a ground-truth sample counts as seen within this angle ...
    "eval_min_views": 2,  # ... by at least this many views (the reconstructable surface)
}

POISSON_PARAMS: dict = {
    "depth": 9,  # octree depth of the Poisson solve (grid of at most 2^depth cells a side)
    "scale": 1.1,  # reconstruction cube / bounding cube of the points
    "samples_per_node": 1.5,  # minimum points per octree leaf (more: smoother, less detail)
    "point_weight": 4.0,  # screening weight of the interpolation term (0: plain Poisson)
    "linear_fit": True,  # iso-vertices by linear interpolation (sharper flat faces)
    "threads": 1,  # solver threads (-1: all cores)
    "orient_normals": "auto",  # auto | visibility | keep: orient normals towards the cameras
    # that saw each point (auto: when the cloud has cameras to use)
    "normal_knn": 20,  # neighbours for normals the cloud lacks (open3d estimate_normals)
    "max_dist_spacing": 6.0,  # trim vertices farther than this many point spacings from
    # the nearest input point (None or 0: off) ...
    "trim_spacing": "global",  # ... global: the cloud's median spacing | local: the larger of
    # that and the nearest point's own spacing (median nearest-neighbour distance of its
    # trim_knn nearest points: sparser depth-camera regions keep a wider margin)
    "trim_knn": 8,
    "density_quantile": 0.0,  # trim vertices below this quantile of Poisson's density (0: off)
    "color_knn": 4,  # vertex colour: inverse-distance mean of this many nearest points
    **CLEAN_PARAMS,
    **EVAL_PARAMS,
}

DELAUNAY_PARAMS: dict = {
    "source": "auto",  # auto | densify | depth_camera: which depth maps (auto: densify's,
    # else the depth-camera frames)
    "stride_px": 3,  # sample every stride_px-th pixel of each row and column
    "min_confidence": 0.0,  # ignore depth pixels with a lower confidence
    "max_edge_strides": 2.5,  # drop triangles with an image edge longer than this many strides
    "max_depth_jump": 0.03,  # drop triangles whose z-depths differ by more than this share
    "max_angle_deg": 80.0,  # drop triangles seen at a larger angle to their normal
    "agree_rel_depth": 0.01,  # another view "sees" a triangle when its depth agrees this well
    **CLEAN_PARAMS,
    "min_component_share": 0.005,  # (the views' patches are not welded: keep smaller pieces)
    "close_holes_max_edges": 0,  # (off: a small patch's outline would be capped as a "hole")
    **EVAL_PARAMS,
}

BPA_PARAMS: dict = {
    "radii": [1.5, 3.0, 6.0],  # ball radii in median point spacings (of the thinned cloud)
    "max_points": 250000,  # thin the cloud on a voxel grid to at most this many points (0: all)
    "orient_normals": "auto",  # as for poisson
    "normal_knn": 20,  # as for poisson
    **CLEAN_PARAMS,
    "close_holes_max_edges": 60,  # ball pivoting leaves many small holes
    **EVAL_PARAMS,
}

CLEAN_KEYS = list(CLEAN_PARAMS)
EVAL_KEYS = ["tau_m", "eval_sample_m", "eval_spacing_m", "eval_max_angle_deg", "eval_min_views"]
RENDER_KEYS = ["render_views", "render_width"]


def _build_keys(defaults: dict) -> list[str]:
    return [k for k in defaults if k not in EVAL_KEYS and k not in RENDER_KEYS]


# ------------------------------------------------------------------------------------------
# Libraries
# ------------------------------------------------------------------------------------------

# The pymeshlab filters this stage applies; each must be loaded.
PYMESHLAB_FILTERS = (
    "meshing_remove_duplicate_vertices",
    "meshing_remove_duplicate_faces",
    "meshing_remove_null_faces",
    "meshing_remove_unreferenced_vertices",
    "meshing_repair_non_manifold_edges",
    "meshing_repair_non_manifold_vertices",
    "meshing_remove_connected_component_by_diameter",
    "meshing_close_holes",
    "meshing_decimation_quadric_edge_collapse",
)


def check_pymeshlab():
    """Import pymeshlab and check that it loaded its plugins; returns the module.

    Without ``libOpenGL.so.0`` (Debian ``libopengl0``) pymeshlab loads 9 of its 58 plugins
    less and only prints a warning; this raises :class:`InputError` naming the fix instead.
    """
    import ctypes

    try:
        ctypes.CDLL("libOpenGL.so.0")
    except OSError:
        gl_ok = False
    else:
        gl_ok = True
    try:
        import pymeshlab
    except ImportError as exc:  # pragma: no cover - dependency missing
        raise InputError(f"mesh: pymeshlab cannot be imported ({exc})") from exc
    missing = [f for f in PYMESHLAB_FILTERS if f not in set(pymeshlab.filter_list())]
    if missing or not gl_ok:
        why = "libOpenGL.so.0 is missing" if not gl_ok else "some plugins did not load"
        raise InputError(
            f"mesh: pymeshlab is unusable here: {why} ({pymeshlab.plugin_number()} plugins "
            f"loaded; missing filters: {missing or 'none'}). Install the system package "
            "libopengl0 (Debian/Ubuntu: apt-get install libopengl0) and run again"
        )
    return pymeshlab


# ------------------------------------------------------------------------------------------
# Mesh helpers (numpy)
# ------------------------------------------------------------------------------------------


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) unnormalised face normals ``(b - a) x (c - a)`` (twice the area, right-hand)."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    return np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) float32 unit area-weighted vertex normals (zeros for unreferenced vertices)."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    fn = face_normals(V, F)
    out = np.zeros_like(V)
    for k in range(3):
        np.add.at(out, F[:, k], fn)
    n = np.linalg.norm(out, axis=1, keepdims=True)
    return (out / np.maximum(n, 1e-300)).astype(np.float32)


def surface_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Sum of the triangle areas (units of the vertices, squared)."""
    return float(0.5 * np.linalg.norm(face_normals(vertices, faces), axis=1).sum())


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Divergence theorem ``sum v0 . (v1 x v2) / 6``: positive for a closed outward mesh."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(F) == 0:
        return 0.0
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def topology(faces: np.ndarray, n_vertices: int | None = None) -> dict:
    """Edge and component counts of a triangle mesh.

    Returns ``boundary_edges`` (edges of one face), ``non_manifold_edges`` (of three or more),
    ``inconsistent_edges`` (two faces that traverse the edge the same way: a winding flip),
    ``components`` (face-connected), ``watertight`` (no boundary, no non-manifold edge, and
    consistently wound).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    F = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(F) == 0:
        return {
            "boundary_edges": 0,
            "non_manifold_edges": 0,
            "inconsistent_edges": 0,
            "components": 0,
            "watertight": False,
        }
    nv = int(F.max()) + 1 if n_vertices is None else int(n_vertices)
    directed = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    lo, hi = directed.min(1), directed.max(1)
    key = lo * nv + hi
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    forward = (directed[:, 0] < directed[:, 1]).astype(np.int64)
    fwd_count = np.bincount(inv, forward, len(counts))
    two = counts == 2
    inconsistent = int(np.sum(two & (fwd_count != 1)))
    face_of = np.tile(np.arange(len(F)), 3)
    # faces sharing an edge are connected: link each face to the first face of its edges
    order = np.argsort(inv, kind="stable")
    first = np.zeros(len(counts), np.int64)
    first[inv[order[::-1]]] = face_of[order[::-1]]
    a = face_of
    b = first[inv]
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(len(F), len(F)))
    n_comp, _ = connected_components(graph, directed=False)
    boundary = int(np.sum(counts == 1))
    non_manifold = int(np.sum(counts > 2))
    return {
        "boundary_edges": boundary,
        "non_manifold_edges": non_manifold,
        "inconsistent_edges": inconsistent,
        "components": int(n_comp),
        "watertight": bool(boundary == 0 and non_manifold == 0 and inconsistent == 0),
    }


def keep_vertices(faces: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """(F', 3) the faces whose three vertices are all in the (V,) bool mask ``keep``."""
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    return F[np.all(np.asarray(keep, bool)[F], axis=1)]


def compact(vertices: np.ndarray, faces: np.ndarray, *per_vertex: np.ndarray):
    """Drop unreferenced vertices; returns ``(vertices, faces, *per_vertex)`` re-indexed."""
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    used = np.zeros(len(vertices), bool)
    used[F.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    out = [np.asarray(vertices)[used], remap[F].astype(np.int32)]
    out += [np.asarray(a)[used] if a is not None and len(a) == len(used) else a for a in per_vertex]
    return tuple(out)


def median_spacing(points: np.ndarray, max_samples: int = 20000) -> float:
    """Median distance of (a deterministic subset of) the points to their nearest neighbour."""
    from scipy.spatial import cKDTree

    P = np.asarray(points, np.float64).reshape(-1, 3)
    if len(P) < 2:
        raise InputError(f"mesh: {len(P)} point(s): need at least 2 to measure their spacing")
    step = max(1, len(P) // max_samples)
    d, _ = cKDTree(P).query(P[::step], k=2, workers=1)
    s = float(np.median(d[:, 1]))
    if not s > 0:  # duplicated points: the median of the non-zero distances
        nz = d[:, 1][d[:, 1] > 0]
        s = float(np.median(nz)) if len(nz) else 0.0
    if not s > 0:
        raise InputError("mesh: all points coincide; no surface can be made")
    return s


def local_spacing(points: np.ndarray, knn: int = 8, tree=None) -> np.ndarray:
    """(P,) each point's own spacing: the median nearest-neighbour distance of its ``knn``
    nearest points (itself included), so one isolated point does not set it."""
    from scipy.spatial import cKDTree

    P = np.asarray(points, np.float64).reshape(-1, 3)
    tree = tree if tree is not None else cKDTree(P)
    k = max(2, int(knn))
    _, idx = tree.query(P, k=min(k, len(P)), workers=1)
    d1, _ = tree.query(P, k=2, workers=1)
    return np.median(d1[:, 1][idx], axis=1)


def colours_from_points(
    query: np.ndarray, points: np.ndarray, colors: np.ndarray, k: int = 4
) -> np.ndarray:
    """(Q, 3) uint8: inverse-distance mean colour of the ``k`` nearest ``points``."""
    from scipy.spatial import cKDTree

    Q = np.asarray(query, np.float64).reshape(-1, 3)
    P = np.asarray(points, np.float64).reshape(-1, 3)
    C = np.asarray(colors, np.float64).reshape(-1, 3)
    if len(Q) == 0 or len(P) == 0 or len(C) != len(P):
        return np.full((len(Q), 3), 160, np.uint8)
    k = max(1, min(int(k), len(P)))
    d, idx = cKDTree(P).query(Q, k=k, workers=1)
    if k == 1:
        d, idx = d[:, None], idx[:, None]
    w = 1.0 / np.maximum(d, 1e-12)
    col = np.einsum("qk,qkc->qc", w, C[idx]) / w.sum(1, keepdims=True)
    return np.clip(np.rint(col), 0, 255).astype(np.uint8)


def _check_cloud(cloud: PointCloud, method: str, min_points: int = 20) -> np.ndarray:
    P = np.asarray(cloud.points_xyz, np.float64).reshape(-1, 3)
    if len(P) == 0:
        raise InputError(
            f"mesh={method}: the input point cloud is empty (0 points): nothing to mesh. "
            "Check the fuse / densify results (dense.points in metrics.json)"
        )
    if not np.isfinite(P).all():
        raise InputError(f"mesh={method}: the input cloud has non-finite coordinates")
    if len(P) < min_points:
        raise InputError(
            f"mesh={method}: the input cloud has {len(P)} points; at least {min_points} are needed"
        )
    return P


# ------------------------------------------------------------------------------------------
# Normals
# ------------------------------------------------------------------------------------------


def orient_normals(
    points: np.ndarray,
    normals: np.ndarray,
    cam_centres: np.ndarray | None = None,
    vis_offsets: np.ndarray | None = None,
    vis_views: np.ndarray | None = None,
    cameras: Sequence | None = None,
) -> tuple[np.ndarray, int]:
    """Flip (P, 3) normals to face the cameras that saw each point; returns (normals, flipped).

    ``cam_centres``: (N, 3) camera centres (model frame, NaN for unregistered views) indexed by
    ``vis_views``; a point is oriented by the sign of ``sum_v n . (c_v - x) / |c_v - x|`` over
    its views.  Points without (usable) visibility use ``cameras`` =
    ``[(K, cam_from_world, width, height)]``: the nearest camera they project into (in front).
    Points that no camera sees keep their normal.
    """
    P = np.asarray(points, np.float64).reshape(-1, 3)
    N = np.array(normals, np.float64).reshape(-1, 3)
    score = np.zeros(len(P))
    if cam_centres is not None and vis_offsets is not None and vis_views is not None:
        off = np.asarray(vis_offsets, np.int64)
        views = np.asarray(vis_views, np.int64)
        C = np.asarray(cam_centres, np.float64).reshape(-1, 3)
        if len(off) == len(P) + 1 and len(views) and views.max() < len(C):
            owner = np.repeat(np.arange(len(P)), np.diff(off))
            ok = views >= 0
            owner, views = owner[ok], views[ok]
            d = C[views] - P[owner]
            good = np.isfinite(d).all(1)
            d, owner = d[good], owner[good]
            d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
            score = np.bincount(owner, np.einsum("ij,ij->i", N[owner], d), len(P))
    rest = np.flatnonzero(score == 0)
    if len(rest) and cameras:
        # without occlusion tests every camera "sees" both sides of an object: use the
        # nearest camera the point projects into
        s2 = np.zeros(len(rest))
        best = np.full(len(rest), np.inf)
        X = P[rest]
        for K, pose, w, h in cameras:
            pose = np.asarray(pose, np.float64)
            if not np.isfinite(pose).all():
                continue
            xc = X @ pose[:, :3].T + pose[:, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                uvw = xc @ np.asarray(K, np.float64).T
                u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
            inside = (xc[:, 2] > 0) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
            d = camera_center(pose) - X
            dist = np.linalg.norm(d, axis=1)
            nearer = inside & (dist < best)
            best[nearer] = dist[nearer]
            s2[nearer] = np.einsum("ij,ij->i", N[rest][nearer], d[nearer])
        score[rest] = s2
    flip = score < 0
    N[flip] *= -1.0
    return N, int(flip.sum())


def _cloud_cameras(model: SparseModel | None):
    if model is None:
        return None, None
    reg = np.asarray(model.registered, bool)
    poses = np.asarray(model.cam_from_world, np.float64)
    centres = np.full((len(model.names), 3), np.nan)
    cams = []
    for i in np.flatnonzero(reg):
        centres[i] = camera_center(poses[i])
        cams.append((model.K[i], poses[i], int(model.width[i]), int(model.height[i])))
    return centres, cams


def oriented_normals(
    cloud: PointCloud,
    model: SparseModel | None,
    mode: str,
    knn: int,
    progress: Progress = None,
) -> tuple[np.ndarray, list[str]]:
    """(P, 3) unit normals of ``cloud`` oriented towards its cameras, and notes."""
    from tasks._o3d import import_open3d

    if mode not in ("auto", "visibility", "keep"):
        raise InputError(f"mesh.orient_normals={mode!r}: use auto, visibility or keep")
    P = np.asarray(cloud.points_xyz, np.float64).reshape(-1, 3)
    N = np.asarray(cloud.normals, np.float64).reshape(-1, 3)
    notes = []
    lengths = np.linalg.norm(N, axis=1) if len(N) == len(P) else np.zeros(len(P))
    missing = ~(lengths > 0.5)
    if missing.any():
        o3d = import_open3d()
        if progress:
            progress(f"estimating {int(missing.sum())} missing normals")
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(int(knn)))
        est = np.asarray(pcd.normals, np.float64)
        N = np.where(missing[:, None], est, N if len(N) == len(P) else est)
        notes.append(f"normals estimated for {int(missing.sum())} points ({knn} neighbours)")
        if mode == "keep":
            mode = "auto"  # estimated normals have no sign: they must be oriented
    N = N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-300)
    if mode == "keep":
        return N, notes
    centres, cams = _cloud_cameras(model)
    if centres is None:
        if mode == "visibility":
            raise InputError("mesh.orient_normals=visibility needs the SfM cameras (sfm=...)")
        if missing.any():
            o3d = import_open3d()
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
            pcd.normals = o3d.utility.Vector3dVector(N)
            pcd.orient_normals_consistent_tangent_plane(int(knn))
            N = np.asarray(pcd.normals, np.float64)
            notes.append("no cameras: normals oriented by tangent-plane propagation")
        return N, notes
    N, flipped = orient_normals(P, N, centres, cloud.vis_offsets, cloud.vis_views, cams)
    notes.append(f"normals oriented towards the cameras ({flipped} flipped)")
    return N, notes


# ------------------------------------------------------------------------------------------
# Cleaning (pymeshlab)
# ------------------------------------------------------------------------------------------


def clean_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    colors: np.ndarray | None,
    params: dict,
    progress: Progress = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, list[str]]:
    """pymeshlab cleaning of an in-memory mesh (see the module docstring).

    ``vertices`` (V, 3) float64, ``faces`` (F, 3) int, ``colors`` (V, 3) uint8 or None.
    Returns ``(vertices, faces int32, colors or None, notes)``.
    """
    ml = check_pymeshlab()
    V = np.ascontiguousarray(vertices, np.float64).reshape(-1, 3)
    F = np.ascontiguousarray(faces, np.int32).reshape(-1, 3)
    kwargs = {}
    if colors is not None and len(colors) == len(V):
        rgba = np.ones((len(V), 4))
        rgba[:, :3] = np.asarray(colors, np.float64) / 255.0
        kwargs["v_color_matrix"] = rgba
    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(vertex_matrix=V, face_matrix=F, **kwargs))
    notes = []

    def step(label, filt, **kw):
        before = ms.current_mesh().face_number()
        getattr(ms, filt)(**kw)
        after = ms.current_mesh().face_number()
        if after != before:
            notes.append(f"{label}: {before} -> {after} faces")
        if progress:
            progress(f"cleaning: {label}")

    if params["remove_duplicates"]:
        step("duplicate vertices", "meshing_remove_duplicate_vertices")
        step("duplicate faces", "meshing_remove_duplicate_faces")
        step("zero-area faces", "meshing_remove_null_faces")
    if params["repair_non_manifold"]:
        step("non-manifold edges", "meshing_repair_non_manifold_edges", method="Remove Faces")
        step("non-manifold vertices", "meshing_repair_non_manifold_vertices")
    share = float(params["min_component_share"] or 0.0)
    if share > 0 and ms.current_mesh().face_number() > 0:
        step(
            f"components < {100 * share:g} % of the diagonal",
            "meshing_remove_connected_component_by_diameter",
            mincomponentdiag=ml.PercentageValue(100.0 * share),
        )
    holes = int(params["close_holes_max_edges"] or 0)
    if holes > 0 and ms.current_mesh().face_number() > 0:
        try:
            step(
                f"holes <= {holes} edges closed",
                "meshing_close_holes",
                maxholesize=holes,
                newfaceselected=False,  # a selection would stop the decimation
            )
        except ml.PyMeshLabException as exc:  # refuses non-manifold input
            notes.append(f"holes not closed: {exc}")
    target = int(params["target_faces"] or 0)
    if target > 0 and ms.current_mesh().face_number() > target:
        step(
            f"decimated to {target} faces",
            "meshing_decimation_quadric_edge_collapse",
            targetfacenum=target,
            preservenormal=True,
            planarquadric=True,
            autoclean=True,
        )
    if params["repair_non_manifold"] and (holes > 0 or target > 0):
        step("non-manifold edges", "meshing_repair_non_manifold_edges", method="Remove Faces")
        step("non-manifold vertices", "meshing_repair_non_manifold_vertices")
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    V2 = np.asarray(m.vertex_matrix(), np.float64)
    F2 = np.asarray(m.face_matrix(), np.int32).reshape(-1, 3)
    C2 = None
    if "v_color_matrix" in kwargs and m.has_vertex_color():
        C2 = np.clip(np.rint(np.asarray(m.vertex_color_matrix())[:, :3] * 255), 0, 255)
        C2 = C2.astype(np.uint8)
    return V2, F2, C2, notes


def orient_coherently(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Wind every face like its neighbours; returns ``(faces (F, 3) int64, component (F,))``.

    Faces are linked across manifold edges (edges of exactly two faces); two linked faces
    are consistent when they traverse their edge in opposite directions.  A breadth-first
    tree from one face per component fixes each face's flip relative to its tree parent; the
    flips to the root are accumulated by pointer jumping (numpy).  Components are those of
    this face graph (a non-manifold edge or vertex separates them).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, connected_components

    F = np.asarray(faces, np.int64).reshape(-1, 3).copy()
    nf = len(F)
    if nf == 0:
        return F, np.zeros(0, np.int64)
    directed = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    key = directed.min(1) * int(n_vertices) + directed.max(1)
    order = np.argsort(key, kind="stable")
    _, start, counts = np.unique(key[order], return_index=True, return_counts=True)
    first = start[counts == 2]
    ea, eb = order[first], order[first + 1]
    fa, fb = ea % nf, eb % nf
    rel = (directed[ea, 0] == directed[eb, 0]).astype(np.int64)  # 1: same way, inconsistent
    ok = fa != fb
    fa, fb, rel = fa[ok], fb[ok], rel[ok]
    pair = np.minimum(fa, fb) * nf + np.maximum(fa, fb)
    _, uniq = np.unique(pair, return_index=True)  # two faces sharing two edges: once
    fa, fb, rel = fa[uniq], fb[uniq], rel[uniq]
    graph = coo_matrix((np.ones(len(fa)), (fa, fb)), shape=(nf, nf))
    _, comp = connected_components(graph, directed=False)
    roots = np.unique(comp, return_index=True)[1]
    # a virtual root (index nf) joined to one face per component, so one BFS covers all
    a = np.concatenate([fa, np.full(len(roots), nf)])
    b = np.concatenate([fb, roots])
    r = np.concatenate([rel, np.zeros(len(roots), np.int64)]) + 1  # stored as 1 / 2
    G = coo_matrix((r, (a, b)), shape=(nf + 1, nf + 1)).tocsr()
    G = (G + G.T).tocsr()
    _, pred = breadth_first_order(G, nf, directed=False, return_predecessors=True)
    pred = np.where(pred < 0, np.arange(nf + 1), pred)
    pred[nf] = nf
    idx = np.arange(nf + 1)
    parity = (np.asarray(G[idx, pred]).ravel() == 2).astype(np.int8)
    parity[pred == idx] = 0
    ptr = pred.copy()
    for _ in range(64):
        if np.all(ptr[ptr] == ptr):
            parity ^= np.where(ptr == idx, 0, parity[ptr]).astype(np.int8)
            break
        parity = parity ^ parity[ptr]
        ptr = ptr[ptr]
    flip = parity[:nf].astype(bool)
    F[flip] = F[flip][:, [0, 2, 1]]
    return F, comp.astype(np.int64)


def inconsistent_faces(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(F,) bool: faces on an edge that its two faces traverse the same way."""
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    nf = len(F)
    if nf == 0:
        return np.zeros(0, bool)
    directed = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    key = directed[:, 0] * int(n_vertices) + directed[:, 1]  # directed edges
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    bad = np.zeros(nf, bool)
    bad[np.flatnonzero(counts[inv.reshape(-1)] > 1) % nf] = True
    return bad


def orient_outwards(
    vertices: np.ndarray, faces: np.ndarray, reference_normals: np.ndarray | None = None
) -> tuple[np.ndarray, int]:
    """Wind faces coherently, then flip each component to face its reference normals.

    A component (:func:`orient_coherently`) whose area-weighted face normals point against
    the summed reference vertex normals of its faces (without them: that encloses negative
    volume) is flipped.  Returns ``(faces int32, flipped components)``.
    """
    F, comp = orient_coherently(faces, len(vertices))
    if len(F) == 0:
        return F.astype(np.int32), 0
    fn = face_normals(vertices, F)
    if reference_normals is not None and len(reference_normals) == len(vertices):
        R = np.asarray(reference_normals, np.float64)
        agree = np.einsum("ij,ij->i", fn, R[F].sum(1))
    else:  # signed volume contribution per face
        V = np.asarray(vertices, np.float64)
        agree = np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]]))
    total = np.bincount(comp, agree, comp.max() + 1)
    bad = total < 0
    flip = bad[comp]
    F[flip] = F[flip][:, [0, 2, 1]]
    return F.astype(np.int32), int(bad.sum())


def _roi_keep(V: np.ndarray, roi, params: dict) -> np.ndarray:
    from tasks.views import points_in_box

    if roi is None or not params["crop_roi"]:
        return np.ones(len(V), bool)
    margin = float(params["roi_margin"])
    A, lo, hi = roi
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    pad = float(margin) * (hi - lo)
    return points_in_box(V, A, lo - pad, hi + pad)


def _finish(
    V: np.ndarray,
    F: np.ndarray,
    C: np.ndarray | None,
    params: dict,
    notes: list,
    method: str,
    units: str,
    reference_normals_fn: Callable | None,
    t0: float,
    progress: Progress = None,
) -> TriangleMesh:
    """Clean, orient, compute normals; the TriangleMesh (raises InputError when empty)."""
    if len(F) == 0:
        raise InputError(
            f"mesh={method}: no faces left before cleaning ({'; '.join(notes) or 'no notes'}); "
            "loosen the trimming / filter parameters or check the input"
        )
    V, F, C, clean_notes = clean_mesh(V, F, C, params, progress)
    notes += clean_notes
    if len(F) == 0:
        raise InputError(
            f"mesh={method}: cleaning removed every face ({'; '.join(notes)}); lower "
            "mesh.min_component_share or check the input"
        )
    ref = reference_normals_fn(V) if reference_normals_fn is not None else None
    F, flipped = orient_outwards(V, F, ref)
    if flipped:
        notes.append(f"{flipped} component(s) re-oriented outwards")
    bad = inconsistent_faces(F, len(V))
    if bad.any():  # a non-orientable fold (odd cycle of flips): cut it out
        F = F[~bad]
        V, F, C = compact(V, F, C)
        notes.append(f"{int(bad.sum())} faces of non-orientable folds removed")
    if C is None or len(C) != len(V):
        C = np.full((len(V), 3), 160, np.uint8)
    seconds = time.perf_counter() - t0
    notes.append(f"built in {seconds:.2f} s")
    return TriangleMesh(
        vertices=np.asarray(V, np.float64),
        faces=np.asarray(F, np.int32),
        vertex_normals=vertex_normals(V, F),
        vertex_colors=np.asarray(C, np.uint8),
        units=units,
        method=method,
        notes=notes,
    )


def mesh_seconds(mesh: TriangleMesh) -> float:
    """The build time recorded in a mesh's notes (NaN when absent)."""
    for n in reversed(list(mesh.notes)):
        m = re.fullmatch(r"built in ([0-9.]+) s", str(n))
        if m:
            return float(m.group(1))
    return float("nan")


def _reference_from_cloud(points: np.ndarray, normals: np.ndarray):
    def ref(V):
        from scipy.spatial import cKDTree

        _, idx = cKDTree(points).query(np.asarray(V, np.float64), k=1, workers=1)
        return normals[idx]

    return ref


# ------------------------------------------------------------------------------------------
# Screened Poisson
# ------------------------------------------------------------------------------------------


def poisson_mesh(
    cloud: PointCloud,
    params: dict | None = None,
    model: SparseModel | None = None,
    roi=None,
    progress: Progress = None,
) -> TriangleMesh:
    """Screened Poisson surface of an oriented cloud, trimmed, cropped, cleaned.

    ``cloud``: model frame; ``model``: cameras for orienting normals (None: keep or estimate);
    ``roi``: None or ``(roi_from_model (3, 4), lo, hi)`` (:func:`tasks.views.roi_of`).
    """
    from scipy.spatial import cKDTree

    from tasks._o3d import import_open3d

    p = with_defaults(POISSON_PARAMS, params, "mesh=poisson")
    t0 = time.perf_counter()
    P = _check_cloud(cloud, "poisson")
    depth = int(p["depth"])
    if not 4 <= depth <= 14:
        raise InputError(f"mesh.depth={depth} but expected 4..14 (octree depth)")
    N, notes = oriented_normals(cloud, model, p["orient_normals"], int(p["normal_knn"]), progress)
    o3d = import_open3d()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    pcd.normals = o3d.utility.Vector3dVector(N)
    if progress:
        progress(f"screened Poisson, depth {depth}, {len(P)} points")
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd,
            depth=depth,
            scale=float(p["scale"]),
            linear_fit=bool(p["linear_fit"]),
            n_threads=int(p["threads"]),
            samples_per_node=float(p["samples_per_node"]),
            point_weight=float(p["point_weight"]),
        )
    V = np.asarray(mesh.vertices, np.float64)
    F = np.asarray(mesh.triangles, np.int64)
    density = np.asarray(dens, np.float64)
    notes.append(f"poisson depth {depth}: {len(F)} faces, {len(V)} vertices")
    if len(F) == 0:
        raise InputError(
            f"mesh=poisson: Poisson returned an empty surface for {len(P)} points at depth "
            f"{depth}; check the cloud's normals (mesh.orient_normals) or lower mesh.depth"
        )
    keep = np.ones(len(V), bool)
    spacing = median_spacing(P)
    max_dist = p["max_dist_spacing"]
    if p["trim_spacing"] not in ("global", "local"):
        raise InputError(f"mesh.trim_spacing={p['trim_spacing']!r}: use global or local")
    if max_dist:
        tree = cKDTree(P)
        d, nearest = tree.query(V, k=1, workers=1)
        unit = np.full(len(V), spacing)
        if p["trim_spacing"] == "local":
            unit = np.maximum(unit, local_spacing(P, int(p["trim_knn"]), tree)[nearest])
        far = d > float(max_dist) * unit
        keep &= ~far
        notes.append(
            f"trimmed {int(far.sum())} vertices farther than {float(max_dist):g} "
            f"{p['trim_spacing']} spacings (median spacing {spacing:.4g}) from the points"
        )
    q = float(p["density_quantile"] or 0.0)
    if q > 0:
        if not 0 < q < 1:
            raise InputError(f"mesh.density_quantile={q} but expected in [0, 1)")
        thr = float(np.quantile(density, q))
        low = density < thr
        keep &= ~low
        notes.append(f"trimmed {int(low.sum())} vertices below density quantile {q:g}")
    inside = _roi_keep(V, roi, p)
    if not inside.all():
        notes.append(f"cropped {int((~inside).sum())} vertices outside the region of interest")
    keep &= inside
    F = keep_vertices(F, keep)
    V, F = compact(V, F)[:2]
    C = colours_from_points(V, P, cloud.colors, int(p["color_knn"]))
    return _finish(
        V,
        F,
        C,
        p,
        notes,
        "poisson",
        cloud.units,
        _reference_from_cloud(P, N),
        t0,
        progress,
    )


# ------------------------------------------------------------------------------------------
# Ball pivoting
# ------------------------------------------------------------------------------------------


def bpa_mesh(
    cloud: PointCloud,
    params: dict | None = None,
    model: SparseModel | None = None,
    roi=None,
    progress: Progress = None,
) -> TriangleMesh:
    """Ball-pivoting surface of the (thinned, oriented) cloud, cropped and cleaned."""
    from tasks._o3d import import_open3d

    p = with_defaults(BPA_PARAMS, params, "mesh=bpa")
    t0 = time.perf_counter()
    P = _check_cloud(cloud, "bpa")
    radii = [float(r) for r in (p["radii"] or [])]
    if not radii or min(radii) <= 0:
        raise InputError(f"mesh.radii={p['radii']} but expected positive multiples of spacing")
    N, notes = oriented_normals(cloud, model, p["orient_normals"], int(p["normal_knn"]), progress)
    inside = _roi_keep(P, roi, p)
    P, N, colors = P[inside], N[inside], np.asarray(cloud.colors)[inside]
    if len(P) < 20:
        raise InputError(f"mesh=bpa: {len(P)} points inside the region of interest")
    o3d = import_open3d()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    pcd.normals = o3d.utility.Vector3dVector(N)
    pcd.colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64) / 255.0)
    spacing = median_spacing(P)
    max_points = int(p["max_points"] or 0)
    if max_points and len(P) > max_points:
        voxel = spacing * np.sqrt(len(P) / max_points)
        for _ in range(6):  # a surface thins as 1 / voxel^2; grow until under budget
            thin = pcd.voxel_down_sample(voxel)
            if len(thin.points) <= max_points:
                break
            voxel *= 1.15
        pcd = thin
        nrm = np.asarray(pcd.normals)
        pcd.normals = o3d.utility.Vector3dVector(
            nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
        )
        spacing = median_spacing(np.asarray(pcd.points))
        notes.append(f"thinned to {len(pcd.points)} points (voxel {voxel:.4g})")
    if progress:
        progress(f"ball pivoting, {len(pcd.points)} points, radii {radii} x {spacing:.4g}")
    mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(
        pcd, o3d.utility.DoubleVector([r * spacing for r in radii])
    )
    V = np.asarray(mesh.vertices, np.float64)
    F = np.asarray(mesh.triangles, np.int64)
    notes.append(f"ball pivoting radii {radii} spacings: {len(F)} faces")
    C = (
        np.clip(np.rint(np.asarray(mesh.vertex_colors) * 255), 0, 255).astype(np.uint8)
        if mesh.has_vertex_colors()
        else None
    )
    V, F, C = compact(V, F, C)
    return _finish(
        V,
        F,
        C,
        p,
        notes,
        "bpa",
        cloud.units,
        _reference_from_cloud(np.asarray(pcd.points), np.asarray(pcd.normals)),
        t0,
        progress,
    )


# ------------------------------------------------------------------------------------------
# Per-view 2.5D Delaunay
# ------------------------------------------------------------------------------------------


def _project(X, K, pose):
    xc = X @ np.ascontiguousarray(pose[:, :3].T) + pose[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = xc @ np.ascontiguousarray(np.asarray(K, np.float64).T)
        u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    return u, v, xc[:, 2]


def view_triangles(dm: DepthMap, params: dict) -> dict:
    """One depth map's 2.5D Delaunay triangles (before merging).

    Returns ``{"vertices" (n, 3) model frame, "faces" (m, 3) (CCW seen from the camera),
    "centroids" (m, 3), "normals" (m, 3) unit, "quality" (m,) footprint z / f / cos(angle)}``.
    """
    from scipy.spatial import Delaunay

    from tasks.geometry import backproject

    depth = np.asarray(dm.depth_z_m, np.float64)
    K = np.asarray(dm.K, np.float64)
    pose = np.asarray(dm.cam_from_world, np.float64)
    empty = {
        "vertices": np.zeros((0, 3)),
        "faces": np.zeros((0, 3), np.int64),
        "centroids": np.zeros((0, 3)),
        "normals": np.zeros((0, 3)),
        "quality": np.zeros(0),
    }
    if depth.ndim != 2 or depth.size == 0 or not np.isfinite(pose).all():
        return empty
    s = max(1, int(params["stride_px"]))
    vv, uu = np.mgrid[0 : depth.shape[0] : s, 0 : depth.shape[1] : s]
    z = depth[vv, uu]
    ok = np.isfinite(z) & (z > 0)
    conf = np.asarray(dm.confidence)
    if float(params["min_confidence"]) > 0 and conf.shape == depth.shape:
        ok &= conf[vv, uu] >= float(params["min_confidence"])
    uv = np.stack([uu[ok], vv[ok]], 1).astype(np.float64)
    z = z[ok]
    if len(uv) < 3:
        return empty
    try:
        tri = Delaunay(uv).simplices.astype(np.int64)
    except Exception:  # scipy.spatial.QhullError: collinear samples
        return empty
    X = backproject(K, pose, uv, z)
    # image-space edge lengths (bridging holes) and relative depth jumps (discontinuities)
    e = uv[tri[:, [1, 2, 0]]] - uv[tri]
    longest = np.linalg.norm(e, axis=2).max(1)
    zt = z[tri]
    jump = (zt.max(1) - zt.min(1)) / zt.mean(1)
    keep = (longest <= float(params["max_edge_strides"]) * s) & (
        jump <= float(params["max_depth_jump"])
    )
    tri = tri[keep]
    fn = face_normals(X, tri)
    area2 = np.linalg.norm(fn, axis=1)
    cent = X[tri].mean(1)
    to_cam = camera_center(pose) - cent
    dist = np.linalg.norm(to_cam, axis=1)
    good = area2 > 0
    n = fn / np.maximum(area2, 1e-300)[:, None]
    cosang = np.einsum("ij,ij->i", n, to_cam) / np.maximum(dist, 1e-300)
    flip = cosang < 0  # wind every face counter-clockwise seen from this camera
    tri[flip] = tri[flip][:, [0, 2, 1]]
    n[flip] *= -1
    cosang = np.abs(cosang)
    good &= cosang >= np.cos(np.radians(float(params["max_angle_deg"])))
    tri, n, cent, cosang = tri[good], n[good], cent[good], cosang[good]
    zc = _project(cent, K, pose)[2]
    quality = zc / (0.5 * (K[0, 0] + K[1, 1])) / np.maximum(cosang, 1e-6)
    return {"vertices": X, "faces": tri, "centroids": cent, "normals": n, "quality": quality}


def _sees(dm: DepthMap, X: np.ndarray, n: np.ndarray, params: dict):
    """For (m, 3) points with normals: does ``dm`` see them (its depth agrees), and its quality."""
    depth = np.asarray(dm.depth_z_m, np.float64)
    K = np.asarray(dm.K, np.float64)
    pose = np.asarray(dm.cam_from_world, np.float64)
    u, v, z = _project(X, K, pose)
    h, w = depth.shape
    ui, vi = np.rint(u), np.rint(v)
    ok = (z > 0) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    ui = np.where(ok, ui, 0).astype(np.int64)
    vi = np.where(ok, vi, 0).astype(np.int64)
    d = depth[vi, ui]
    with np.errstate(invalid="ignore"):
        ok &= np.abs(d - z) <= float(params["agree_rel_depth"]) * z
    to_cam = camera_center(pose) - X
    cosang = np.einsum("ij,ij->i", n, to_cam) / np.maximum(np.linalg.norm(to_cam, axis=1), 1e-300)
    ok &= cosang >= np.cos(np.radians(float(params["max_angle_deg"])))
    quality = z / (0.5 * (K[0, 0] + K[1, 1])) / np.maximum(cosang, 1e-6)
    return ok, quality


def delaunay_mesh(
    depth_maps: Sequence[DepthMap],
    colours: Sequence[tuple | None] = (),
    params: dict | None = None,
    roi=None,
    progress: Progress = None,
) -> TriangleMesh:
    """Per-view 2.5D Delaunay meshes merged by ownership (see the module docstring).

    ``colours``: per depth map None or ``(rgb (H, W, 3) uint8, K (3, 3), cam_from_world
    (3, 4))`` of its colour image (vertices are projected into it); ``roi``: as for
    :func:`poisson_mesh`.
    """
    p = with_defaults(DELAUNAY_PARAMS, params, "mesh=delaunay")
    t0 = time.perf_counter()
    maps = list(depth_maps)
    if not maps:
        raise InputError("mesh=delaunay: no depth maps to triangulate")
    if not any(np.isfinite(np.asarray(d.depth_z_m, np.float64)).any() for d in maps):
        raise InputError(
            f"mesh=delaunay: all {len(maps)} depth maps are empty (no finite depth): "
            "nothing to mesh"
        )
    colours = list(colours) + [None] * (len(maps) - len(colours))
    per_view = [view_triangles(dm, p) for dm in maps]
    Vs, Fs, Cs = [], [], []
    offset, dropped, raw = 0, 0, 0
    for i, tv in enumerate(per_view):
        tri = tv["faces"]
        raw += len(tri)
        if len(tri) == 0:
            continue
        own = np.ones(len(tri), bool)
        for j, other in enumerate(maps):
            if j == i:
                continue
            sees, qj = _sees(other, tv["centroids"], tv["normals"], p)
            better = sees & ((qj < tv["quality"] * (1 - 1e-9)) | ((qj <= tv["quality"]) & (j < i)))
            own &= ~better
        dropped += int((~own).sum())
        tri = tri[own]
        X = tv["vertices"]
        X, tri = compact(X, tri)[:2]
        col = None
        if colours[i] is not None:
            rgb, Kc, pc = colours[i]
            u, v, z = _project(X, np.asarray(Kc, np.float64), np.asarray(pc, np.float64))
            h, w = rgb.shape[:2]
            ui = np.clip(np.rint(np.nan_to_num(u)), 0, w - 1).astype(np.int64)
            vi = np.clip(np.rint(np.nan_to_num(v)), 0, h - 1).astype(np.int64)
            col = np.asarray(rgb)[vi, ui]
        Vs.append(X)
        Fs.append(np.asarray(tri, np.int64) + offset)
        Cs.append(col if col is not None else np.full((len(X), 3), 160, np.uint8))
        offset += len(X)
        if progress:
            progress(f"view {i + 1}/{len(maps)}: {len(tri)} triangles kept")
    notes = [
        f"delaunay: {raw} triangles in {len(maps)} views, {dropped} owned by a finer view",
    ]
    V = np.concatenate(Vs) if Vs else np.zeros((0, 3))
    F = np.concatenate(Fs) if Fs else np.zeros((0, 3), np.int64)
    C = np.concatenate(Cs) if Cs else np.zeros((0, 3), np.uint8)
    inside = _roi_keep(V, roi, p)
    if not inside.all():
        F = keep_vertices(F, inside)
        notes.append(f"cropped {int((~inside).sum())} vertices outside the region of interest")
        V, F, C = compact(V, F, C)
    units = maps[0].units
    # every face faces its camera: the pre-cleaning vertex normals are the outward reference
    ref = _reference_from_cloud(V, vertex_normals(V, F)) if len(F) else None
    return _finish(V, F, C, p, notes, "delaunay", units, ref, t0, progress)


# ------------------------------------------------------------------------------------------
# Pictures (ray casting)
# ------------------------------------------------------------------------------------------


@dataclass
class MeshViews(Artifact):
    """Pictures of a mesh from some cameras (``mesh.views``)."""

    names: list = field(default_factory=list)  # [k] view names
    images: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0, 3), np.uint8))
    # (k, H, W, 3) uint8 sRGB


def render_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    colors: np.ndarray | None,
    K: np.ndarray,
    cam_from_world: np.ndarray,
    width: int,
    height: int,
    background=(40, 40, 40),
) -> np.ndarray:
    """(height, width, 3) uint8 picture: ray cast, vertex colours, Lambert light at the camera.

    ``K`` in our pixel convention for the (width, height) grid; the shade is
    ``0.2 + 0.8 |n . ray|`` (two-sided, so open surfaces seen from behind are visible).
    """
    from tasks._o3d import import_open3d
    from tasks.geometry import k_to_colmap

    o3d = import_open3d()
    V = np.asarray(vertices, np.float32)
    F = np.asarray(faces, np.uint32)
    img = np.empty((height, width, 3), np.uint8)
    img[:] = np.asarray(background, np.uint8)
    if len(F) == 0:
        return img
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V), o3d.core.Tensor(F))
    pose4 = np.eye(4)
    pose4[:3] = np.asarray(cam_from_world, np.float64)
    rays = scene.create_rays_pinhole(
        o3d.core.Tensor(k_to_colmap(K)), o3d.core.Tensor(pose4), int(width), int(height)
    )
    hit = scene.cast_rays(rays)
    t = hit["t_hit"].numpy()
    ok = np.isfinite(t)
    if not ok.any():
        return img
    prim = hit["primitive_ids"].numpy()[ok].astype(np.int64)
    bary = hit["primitive_uvs"].numpy()[ok].astype(np.float64)
    d = rays.numpy()[ok][:, 3:].astype(np.float64)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    fn = face_normals(V, F.astype(np.int64))[prim]
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    shade = 0.2 + 0.8 * np.abs(np.einsum("ij,ij->i", fn, d))
    if colors is not None and len(colors) == len(V):
        C = np.asarray(colors, np.float64)[F[prim].astype(np.int64)]
        w = np.stack([1 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], 1)
        albedo = np.einsum("ik,ikc->ic", w, C)
    else:
        albedo = np.full((len(prim), 3), 200.0)
    img[ok] = np.clip(np.rint(albedo * shade[:, None]), 0, 255).astype(np.uint8)
    return img


def pick_views(model: SparseModel, count: int) -> list[int]:
    """Indices of ``count`` registered views spread evenly in dataset order."""
    reg = np.flatnonzero(np.asarray(model.registered, bool))
    if count <= 0 or len(reg) == 0:
        return []
    pick = np.unique(np.round(np.linspace(0, len(reg) - 1, min(count, len(reg)))).astype(int))
    return [int(reg[k]) for k in pick]


def mesh_views(mesh: TriangleMesh, model: SparseModel, count: int, width: int) -> MeshViews:
    """Pictures of ``mesh`` from ``count`` SfM cameras at ``width`` pixels."""
    names, images = [], []
    for i in pick_views(model, count):
        w0, h0 = int(model.width[i]), int(model.height[i])
        s = float(width) / w0
        w, h = int(round(w0 * s)), int(round(h0 * s))
        K = np.array(model.K[i], np.float64)
        K[0, 0] *= s
        K[1, 1] *= s
        K[0, 2] = (K[0, 2] + 0.5) * s - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * s - 0.5
        images.append(
            render_mesh(
                mesh.vertices, mesh.faces, mesh.vertex_colors, K, model.cam_from_world[i], w, h
            )
        )
        names.append(str(model.names[i]))
    if not images:
        return MeshViews(names=[], images=np.zeros((0, 0, 0, 3), np.uint8))
    return MeshViews(names=names, images=np.stack(images))


# ------------------------------------------------------------------------------------------
# Metrics
# ------------------------------------------------------------------------------------------


def mesh_metrics(
    mesh: TriangleMesh,
    model: SparseModel | None = None,
    meta: DatasetMeta | None = None,
    params: dict | None = None,
    seed: int = 0,
) -> dict:
    """``mesh.*`` metrics (flat names; see the module docstring)."""
    from tasks import evaluate as ev

    p = with_defaults(EVAL_PARAMS, params, "mesh metrics")
    V = np.asarray(mesh.vertices, np.float64)
    F = np.asarray(mesh.faces, np.int64)
    topo = topology(F, len(V))
    out: dict = {
        "mesh.faces": int(len(F)),
        "mesh.vertices": int(len(V)),
        "mesh.seconds": mesh_seconds(mesh),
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
    reg = np.asarray(model.registered, bool)
    s, R, t = ev.similarity_from_cameras(
        np.asarray(model.cam_from_world)[reg], np.asarray(meta.cam_from_world)[reg]
    )
    Vg = ev.apply_similarity(V, s, R, t)
    out["mesh.area_m2"] = surface_area(Vg, F)
    samples, _, _ = ev.sample_surface(Vg, F, float(p["eval_sample_m"]), seed)
    names = [o.get("name", f"object{k}") for k, o in enumerate(meta.gt_objects)]
    cams = [
        (meta.K[i], meta.cam_from_world[i], int(model.width[i]), int(model.height[i]))
        for i in np.flatnonzero(reg)
    ]
    box = None
    if meta.roi_min is not None and meta.roi_max is not None:
        box = (np.asarray(meta.roi_min, np.float64), np.asarray(meta.roi_max, np.float64))
    m = ev.cloud_metrics(
        samples,
        meta.gt_vertices,
        meta.gt_faces,
        meta.gt_face_object,
        names,
        cams,
        tau=float(p["tau_m"]),
        roi=box,
        spacing=float(p["eval_spacing_m"]),
        max_angle_deg=float(p["eval_max_angle_deg"]),
        min_views=int(p["eval_min_views"]),
        textureless=[o["name"] for o in meta.gt_objects if o.get("textureless")],
        seed=seed,
    )
    for k, v in m.items():
        key = {"points": "samples", "points_in_roi": "samples_in_roi"}.get(k, k)
        out[f"mesh.{key}"] = v
    out["mesh.scale_to_gt"] = float(s)
    return out


# ------------------------------------------------------------------------------------------
# Export
# ------------------------------------------------------------------------------------------


def write_mesh_ply(mesh: TriangleMesh, path: Path) -> None:
    """Binary little-endian PLY: float x y z nx ny nz, uchar red green blue; int32 faces."""
    V = np.asarray(mesh.vertices, np.float32).reshape(-1, 3)
    F = np.asarray(mesh.faces, np.int32).reshape(-1, 3)
    n = len(V)
    N = np.asarray(mesh.vertex_normals, np.float32).reshape(-1, 3)
    if len(N) != n:
        N = np.zeros((n, 3), np.float32)
    C = np.asarray(mesh.vertex_colors, np.uint8).reshape(-1, 3)
    if len(C) != n:
        C = np.full((n, 3), 160, np.uint8)
    vdt = [(a, "<f4") for a in ("x", "y", "z", "nx", "ny", "nz")]
    vdt += [(a, "u1") for a in ("red", "green", "blue")]
    vert = np.empty(n, dtype=vdt)
    for k, a in enumerate("xyz"):
        vert[a] = V[:, k]
        vert["n" + a] = N[:, k]
    for k, a in enumerate(("red", "green", "blue")):
        vert[a] = C[:, k]
    face = np.empty(len(F), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face["n"] = 3
    face["idx"] = F
    header = [
        "ply",
        "format binary_little_endian 1.0",
        f"comment units {mesh.units}, method {mesh.method}",
        f"element vertex {n}",
    ]
    header += [f"property float {a}" for a in ("x", "y", "z", "nx", "ny", "nz")]
    header += [f"property uchar {a}" for a in ("red", "green", "blue")]
    header += [f"element face {len(F)}", "property list uchar int vertex_indices", "end_header"]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(vert.tobytes())
        f.write(face.tobytes())


def export_mesh(mesh: TriangleMesh, run_dir: Path) -> dict:
    write_mesh_ply(mesh, Path(run_dir) / "mesh.ply")
    return {"mesh": "mesh.ply"}


def export_views(views: MeshViews, run_dir: Path) -> dict:
    import cv2

    out = {}
    folder = Path(run_dir) / "mesh_views"
    for name, img in zip(views.names, views.images):
        folder.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(folder / f"{name}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        out[f"mesh_view_{name}"] = f"mesh_views/{name}.png"
    return out


def export_metrics(metrics: Metrics, run_dir: Path) -> dict:
    return {}  # merged into metrics.json by the engine


# ------------------------------------------------------------------------------------------
# Stage wiring
# ------------------------------------------------------------------------------------------

VERSION = {"poisson": "3", "delaunay": "3", "bpa": "3", "metrics": "2", "views": "2"}

PoissonMeshConfig = schema("PoissonMeshConfig", "tasks.mesh:plan_poisson", POISSON_PARAMS)
DelaunayMeshConfig = schema("DelaunayMeshConfig", "tasks.mesh:plan_delaunay", DELAUNAY_PARAMS)
BpaMeshConfig = schema("BpaMeshConfig", "tasks.mesh:plan_bpa", BPA_PARAMS)
CONFIGS = {
    ("mesh", "poisson"): PoissonMeshConfig,
    ("mesh", "delaunay"): DelaunayMeshConfig,
    ("mesh", "bpa"): BpaMeshConfig,
}


def _roi(selection: ViewSelection | None):
    from tasks.views import roi_of

    return roi_of(selection) if selection is not None else None


def _poisson_task(
    params: dict,
    cloud: PointCloud,
    model: SparseModel | None = None,
    selection: ViewSelection | None = None,
    progress=None,
) -> TriangleMesh:
    mesh = poisson_mesh(cloud, params, model, _roi(selection), progress)
    log.info("mesh=poisson: %d faces (%s)", len(mesh.faces), "; ".join(mesh.notes))
    return mesh


def _bpa_task(
    params: dict,
    cloud: PointCloud,
    model: SparseModel | None = None,
    selection: ViewSelection | None = None,
    progress=None,
) -> TriangleMesh:
    mesh = bpa_mesh(cloud, params, model, _roi(selection), progress)
    log.info("mesh=bpa: %d faces (%s)", len(mesh.faces), "; ".join(mesh.notes))
    return mesh


def _delaunay_task(
    params: dict,
    depth_maps: list,
    images: list | None = None,
    model: SparseModel | None = None,
    selection: ViewSelection | None = None,
    progress=None,
) -> TriangleMesh:
    from tasks.densify_planesweep import undistort_rgb

    colours: list = [None] * len(depth_maps)
    if images and model is not None:
        index = {n: i for i, n in enumerate(model.names)}
        by_name = {im.name: im for im in images}
        for k, dm in enumerate(depth_maps):
            im, i = by_name.get(dm.name), index.get(dm.name)
            if im is None or not im.ok or i is None or not model.registered[i]:
                continue
            dist = model.dist[i] if len(model.dist) else None
            rgb = undistort_rgb(im.rgb, model.K[i], dist)
            colours[k] = (rgb, model.K[i], model.cam_from_world[i])
    mesh = delaunay_mesh(depth_maps, colours, params, _roi(selection), progress)
    log.info("mesh=delaunay: %d faces (%s)", len(mesh.faces), "; ".join(mesh.notes))
    return mesh


def _metrics_task(
    params: dict, mesh: TriangleMesh, model: SparseModel | None = None, meta=None
) -> Metrics:
    return Metrics(values=mesh_metrics(mesh, model, meta, params))


def _views_task(params: dict, mesh: TriangleMesh, model: SparseModel) -> MeshViews:
    return mesh_views(mesh, model, int(params["render_views"]), int(params["render_width"]))


def _common_inputs(g) -> dict:
    """SfM model and view selection (roi) where the run has them."""
    out = {}
    if configured(g, "sfm"):
        out["model"] = g.stage("sfm")["model"]
    if configured(g, "views"):
        out["selection"] = g.stage("views")["selection"]
    elif configured(g, "densify") and g.stage("densify").get("selection") is not None:
        out["selection"] = g.stage("densify")["selection"]
    return out


def _cloud_node(g, option: str):
    from pipeline.graph import PlanError

    if configured(g, "fuse"):
        fused = g.stage("fuse")
        if "cloud" in fused:
            return fused["cloud"]
        raise PlanError(
            f"mesh={option} meshes a point cloud, but fuse={g.config['fuse']['impl']} makes "
            "none (use fuse=depth; fuse=tsdf already makes a mesh)"
        )
    if configured(g, "densify") and "cloud" in g.stage("densify"):
        return g.stage("densify")["cloud"]
    raise PlanError(
        f"mesh={option} meshes a point cloud: configure fuse=depth (with densify=planesweep) "
        "or densify=pmvs"
    )


def _plan_outputs(g, p: dict, mesh, common: dict) -> dict:
    out = {"mesh": mesh}
    extra = {}
    if "model" in common:
        extra["model"] = common["model"]
    extra["meta"] = g.stage("ingest")["meta"]
    out["metrics"] = g.task(
        _metrics_task,
        name="mesh.metrics",
        version=VERSION["metrics"],
        params={k: p[k] for k in EVAL_KEYS},
        inputs={"mesh": mesh, **extra},
        exports=export_metrics,
        describes="mesh vs the ground truth",
    )
    if "model" in common and int(p["render_views"]) > 0:
        out["views"] = g.task(
            _views_task,
            name="mesh.views",
            version=VERSION["views"],
            params={k: p[k] for k in RENDER_KEYS},
            inputs={"mesh": mesh, "model": common["model"]},
            exports=export_views,
            describes="mesh pictures from SfM cameras",
        )
    return out


def _plan_check(option: str) -> None:
    from pipeline.graph import PlanError

    try:
        check_pymeshlab()
    except InputError as exc:
        raise PlanError(str(exc)) from None


def _plan_cloud_method(cfg: dict, g, option: str, defaults: dict, fn) -> dict:
    p = with_defaults(defaults, {k: v for k, v in cfg.items() if k in defaults}, f"mesh={option}")
    _plan_check(option)
    cloud = _cloud_node(g, option)
    common = _common_inputs(g)
    mesh = g.task(
        fn,
        name=f"mesh.{option}",
        version=VERSION[option],
        params={k: p[k] for k in _build_keys(defaults)},
        inputs={"cloud": cloud, **common},
        exports=export_mesh,
        describes="fused point cloud",
    )
    return _plan_outputs(g, p, mesh, common)


def plan_poisson(cfg: dict, g) -> dict:
    """``mesh.poisson`` on the fused cloud, then ``mesh.metrics`` and ``mesh.views``."""
    return _plan_cloud_method(cfg, g, "poisson", POISSON_PARAMS, _poisson_task)


def plan_bpa(cfg: dict, g) -> dict:
    """``mesh.bpa`` on the fused cloud, then ``mesh.metrics`` and ``mesh.views``."""
    return _plan_cloud_method(cfg, g, "bpa", BPA_PARAMS, _bpa_task)


def plan_delaunay(cfg: dict, g) -> dict:
    """``mesh.delaunay`` over the per-view depth maps, then ``mesh.metrics`` / ``mesh.views``."""
    from pipeline.graph import PlanError

    p = with_defaults(
        DELAUNAY_PARAMS, {k: v for k, v in cfg.items() if k in DELAUNAY_PARAMS}, "mesh=delaunay"
    )
    _plan_check("delaunay")
    source = p["source"]
    if source not in ("auto", "densify", "depth_camera"):
        raise PlanError(f"mesh.source={source!r}: use auto, densify or depth_camera")
    maps, names = None, []
    if source in ("auto", "densify") and configured(g, "densify"):
        dense = g.stage("densify")
        if "depth_maps" in dense:
            maps, names = dense["depth_maps"], list(dense["names"])
    if maps is None and source in ("auto", "depth_camera") and configured(g, "depth_camera"):
        dc = g.stage("depth_camera")
        maps = dc["frames"]
        names = [v["name"] for v in g.stage("dataset").get("views", [])][: len(maps)]
    if maps is None:
        raise PlanError(
            "mesh=delaunay triangulates per-view depth maps: configure densify=planesweep "
            "(or depth_camera=default with mesh.source=depth_camera)"
        )
    common = _common_inputs(g)
    inputs = {"depth_maps": maps, **common}
    images = {im.label[len("ingest.image[") : -1]: im for im in g.stage("ingest")["images"]}
    if "model" in common:  # colours: the views' images (matched by name in the task)
        wanted = [n for n in names if n in images] or list(images)
        inputs["images"] = [images[n] for n in wanted]
    mesh = g.task(
        _delaunay_task,
        name="mesh.delaunay",
        version=VERSION["delaunay"],
        params={k: p[k] for k in _build_keys(DELAUNAY_PARAMS)},
        inputs=inputs,
        exports=export_mesh,
        describes=f"{len(maps)} depth maps",
    )
    return _plan_outputs(g, p, mesh, common)
