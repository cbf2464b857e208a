"""Screened Poisson reconstruction (``mesh=poisson``) of an oriented cloud, trimmed where it
is far from the points, cropped and cleaned (the method: :mod:`tasks.surface.mesh`)."""

from __future__ import annotations

import logging

import numpy as np

from pipeline.artifacts import InputError, Progress
from tasks.core.artifacts import PointCloud, SparseModel, TriangleMesh
from tasks.core.o3d import import_open3d
from tasks.surface.clean import AUTO_EDGE_NOISE, finish_mesh, reference_from_cloud, roi_keep
from tasks.surface.meshops import (
    check_cloud,
    colours_from_points,
    compact,
    keep_vertices,
    local_spacing,
    median_spacing,
    surface_noise,
)
from tasks.surface.normals import oriented_normals

log = logging.getLogger(__name__)

# depth: auto (see auto_depth)
AUTO_MIN_DEPTH, AUTO_MAX_DEPTH = 6, 10
# An octree cell spans at least this many point spacings and this many standard deviations
# of the surface noise.  Measured: the built-in scene's fused cloud (spacing 0.0043, noise
# 0.0026 model units over a cube of 5.6) -> depth 9, the temple's (0.28 mm, 0.32 mm over
# 0.18 m) -> depth 8: the depths chosen by hand from sweeps (tasks/surface/mesh.py and
# conf/experiment/temple.yaml).
AUTO_CELL_SPACINGS = 2.0
AUTO_CELL_NOISE = 2.0


def auto_depth(points: np.ndarray, scale: float, noise: float | None = None) -> tuple[int, str]:
    """Octree depth for a cloud (``mesh.depth=auto``) and the sentence that says why.

    The finest cell worth solving for is what the cloud resolves: no smaller than
    :data:`AUTO_CELL_SPACINGS` median point spacings (finer cells have no point to hold
    them) nor :data:`AUTO_CELL_NOISE` times the surface noise (finer cells carry the noise
    as bumps); the depth is the octree level whose cell, over the reconstruction cube
    (``scale`` times the cloud's largest side), comes nearest to it, within
    :data:`AUTO_MIN_DEPTH`..:data:`AUTO_MAX_DEPTH`.
    """
    P = np.asarray(points, np.float64).reshape(-1, 3)
    spacing = median_spacing(P)
    noise = surface_noise(P) if noise is None else float(noise)
    cell = max(AUTO_CELL_SPACINGS * spacing, AUTO_CELL_NOISE * noise)
    cube = float(scale) * float(np.max(P.max(axis=0) - P.min(axis=0)))
    depth = int(np.clip(np.round(np.log2(cube / cell)), AUTO_MIN_DEPTH, AUTO_MAX_DEPTH))
    why = (
        f"mesh.depth=auto: {depth} (cells of {cube / 2**depth:.3g} over a cube of {cube:.3g}; "
        f"the cloud resolves {cell:.3g}: point spacing {spacing:.3g}, surface noise {noise:.3g})"
    )
    return depth, why


def poisson_mesh(
    cloud: PointCloud,
    params,
    model: SparseModel | None = None,
    roi=None,
    progress: Progress = None,
) -> TriangleMesh:
    """Screened Poisson surface of an oriented cloud, trimmed, cropped, cleaned.

    ``cloud``: model frame; ``model``: cameras for orienting normals (None: keep or estimate);
    ``roi``: None or ``(roi_from_model (3, 4), lo, hi)`` (:func:`tasks.core.roi.roi_of`);
    ``params``: the values of :data:`tasks.surface.mesh.POISSON_KEYS`.
    """
    from scipy.spatial import cKDTree

    p = params
    P = check_cloud(cloud, "poisson")
    # the cloud's surface noise, measured once for depth=auto and target_faces=auto
    auto = "auto" in (p["depth"], p["target_faces"])
    noise = surface_noise(P) if auto else None

    chosen = None
    if p["depth"] == "auto":
        depth, chosen = auto_depth(P, float(p["scale"]), noise)
        log.info(chosen)
    else:
        try:
            depth = int(p["depth"])
        except (TypeError, ValueError):
            raise InputError(f"mesh.depth={p['depth']!r}: an octree depth 4..14 or auto") from None
    if not 4 <= depth <= 14:
        raise InputError(f"mesh.depth={depth} but expected 4..14 (octree depth)")
    N, notes = oriented_normals(cloud, model, p["orient_normals"], int(p["normal_knn"]), progress)
    if chosen:
        notes.append(chosen)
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
    inside = roi_keep(V, roi, p)
    if not inside.all():
        notes.append(f"cropped {int((~inside).sum())} vertices outside the region of interest")
    keep &= inside
    F = keep_vertices(F, keep)
    V, F = compact(V, F)[:2]
    C = colours_from_points(V, P, cloud.colors, int(p["color_knn"]))
    edge = AUTO_EDGE_NOISE * noise if p["target_faces"] == "auto" else None
    return finish_mesh(
        V, F, C, p, notes, "poisson", cloud.units, reference_from_cloud(P, N), progress, edge
    )
