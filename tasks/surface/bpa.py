"""Ball pivoting (``mesh=bpa``, open3d) over the thinned, oriented cloud, cropped and cleaned
(the method: :mod:`tasks.surface.mesh`)."""

from __future__ import annotations

import numpy as np

from pipeline.artifacts import InputError, Progress
from tasks.core.artifacts import PointCloud, SparseModel, TriangleMesh
from tasks.core.o3d import import_open3d
from tasks.surface.clean import finish_mesh, reference_from_cloud, roi_keep
from tasks.surface.meshops import check_cloud, compact, median_spacing
from tasks.surface.normals import oriented_normals


def bpa_mesh(
    cloud: PointCloud,
    params,
    model: SparseModel | None = None,
    roi=None,
    progress: Progress = None,
) -> TriangleMesh:
    """Ball-pivoting surface of the (thinned, oriented) cloud, cropped and cleaned."""
    p = params
    P = check_cloud(cloud, "bpa")
    radii = [float(r) for r in (p["radii"] or [])]
    if not radii or min(radii) <= 0:
        raise InputError(f"mesh.radii={p['radii']} but expected positive multiples of spacing")
    N, notes = oriented_normals(cloud, model, p["orient_normals"], int(p["normal_knn"]), progress)
    inside = roi_keep(P, roi, p)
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
    ref = reference_from_cloud(np.asarray(pcd.points), np.asarray(pcd.normals))
    return finish_mesh(V, F, C, p, notes, "bpa", cloud.units, ref, progress)
