"""Pictures of a mesh for the report (``mesh.views``): ray cast from SfM cameras, vertex
colours under a Lambert light at the camera."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.artifacts import Artifact, empty
from tasks.core.artifacts import SparseModel, TriangleMesh
from tasks.core.o3d import import_open3d
from tasks.core.raycast import RayCaster, pinhole_rays
from tasks.surface.meshops import face_normals


@dataclass
class MeshViews(Artifact, stored_as="mesh_views"):
    """Pictures of a mesh from some cameras (``mesh.views``)."""

    names: list = field(default_factory=list)  # [k] view names
    images: np.ndarray = empty(0, 0, 0, 3, dtype=np.uint8)


def ray_directions(K: np.ndarray, cam_from_world: np.ndarray, width: int, height: int):
    """(height, width, 3) float32 world-frame directions of the rays that
    :meth:`tasks.core.raycast.RayCaster.cast` shoots through our pixel centres (open3d's
    ``create_rays_pinhole``, as there)."""
    rays = pinhole_rays(import_open3d(), K, cam_from_world, width, height)
    return np.array(rays.numpy().reshape(height, width, 6)[..., 3:])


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
    V = np.asarray(vertices, np.float32)
    F = np.asarray(faces, np.uint32)
    img = np.empty((height, width, 3), np.uint8)
    img[:] = np.asarray(background, np.uint8)
    if len(F) == 0:
        return img
    t, prim, bary = RayCaster(V, F).cast(K, cam_from_world, width, height)
    ok = np.isfinite(t)
    if not ok.any():
        return img
    prim = prim[ok].astype(np.int64)
    bary = bary[ok].astype(np.float64)
    d = ray_directions(K, cam_from_world, width, height)[ok].astype(np.float64)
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
