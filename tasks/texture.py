"""Texture stage: ``texture=mrf`` (a texture atlas by MRF view selection) or ``texture=vertex``.

Reads
    * the :class:`~tasks.artifacts.TriangleMesh` of the mesh stage (``g.stage("mesh")["mesh"]``,
      model frame, faces counter-clockwise seen from outside),
    * the ingest :class:`~tasks.artifacts.ImageArtifact` of every *used* view
      (``ViewSelection.used``: views held out by ``views.holdout`` are never read here), the
      :class:`~tasks.artifacts.SparseModel` (K, lens distortion, ``cam_from_world``) and the
      :class:`~tasks.artifacts.ViewSelection`.

Writes
    * ``texture.mesh``: a :class:`~tasks.artifacts.TexturedMesh`; exports
      ``textured/mesh.obj`` + ``mesh.mtl`` + ``mesh.png`` (the atlas) and ``textured/mesh.glb``
      (binary glTF, written by trimesh) for ``texture=mrf``; ``textured/mesh.ply`` (binary PLY
      with vertex colours) for ``texture=vertex``;
    * ``texture.metrics``: :class:`~tasks.artifacts.Metrics` ``texture.*`` (faces, unseen
      faces, seam edges, patches, atlas size, rejected observations, seconds per phase).

Method (METHODS.md "Texture by MRF view selection", after Waechter, Moehrle and Goesele 2014).
Hand-written numpy unless named; open3d only casts rays, PyMaxflow computes the min cuts,
trimesh writes the glTF file.

1. Visibility (per view, open3d ``RaycastingScene``): the mesh is ray cast at every pixel of
   the (undistorted) image, giving a z-buffer and the face seen at each pixel.  Face f is
   visible in view l when it faces the camera within ``max_view_angle_deg``, and its three
   vertices and its centroid project inside the image, in front of the camera and not behind
   the z-buffer (``z <= (1 + depth_tolerance) z_buffer``), and the pixels where the ray
   casting hit it are not fewer than its projected area minus what pixel sampling explains
   (20 % of the area + half its perimeter + 1 px): the whole face must be seen, as partly
   occluded faces would be textured with the occluder.
2. Data term: ``q(f, l) = area of f's projection (px^2) x (mean gradient magnitude over it +
   gradient_floor)``, i.e. the gradient magnitude integrated over the projection (large, sharp,
   frontal views win; the floor lets the largest projection win on textureless surfaces).
   The mean runs over the pixels where the ray casting hit f plus a bilinear sample at the
   projected centroid (faces smaller than a pixel have no pixel of their own).  Gradient: 3x3
   Sobel of the grey image / 8 (grey levels per pixel).  ``E_data(f, l) = -q(f, l) / q_ref``
   with ``q_ref`` the median over faces of their best ``q``: a face's best view costs about
   -1, so ``smoothness`` reads "a seam edge costs as much as a typical face's data term".
   Views that do not see f are not allowed labels (infinite cost).  A face whose corners or
   centroid lie within ``edge_margin_px`` of a depth discontinuity of the view's z-buffer
   (an occlusion edge) has its ``q`` in that view scaled by ``edge_penalty``: there, small
   errors of the geometry or the poses put the colours of the other side of the edge on the
   face, so a view that sees the face away from its edges is preferred.
3. Photo-consistency (``outlier_rejection``): for every face seen by at least
   ``outlier_min_views`` views, its mean colour in each view is compared with the per-channel
   median over those views; a view farther than ``outlier_factor`` times the median distance
   (at least ``outlier_min_colour``, 8-bit levels) plus the face's own colour spread (the
   median over its views of the RMS deviation of its pixels' colours: a textured face's mean
   colour depends on how each view samples it) is no longer an allowed label for the face
   (moving people, specular highlights).  At least half the views always stay.
4. Labelling: ``E(l) = sum_f E_data(f, l_f) + smoothness * sum_{(f, g) adjacent} [l_f != l_g]``
   (Potts over faces sharing an edge) minimised by alpha-expansion (Boykov, Veksler, Zabih
   2001): start from each face's best view, then for every label alpha solve the binary
   "keep or switch to alpha" problem exactly by one s-t min cut (PyMaxflow, the standard
   submodular construction in :func:`alpha_expansion`), accept it when the energy falls, and
   cycle over the labels until a cycle changes nothing (at most ``max_cycles``).
   ``smoothness = 0``: best view per face.
5. Atlas: connected faces with the same view form a patch.  Each patch's bounding box in its
   (undistorted) image, grown by ``padding`` pixels of real image content, is copied into one
   atlas image by shelf packing (largest side at most ``atlas_max_size``; all patches are
   scaled down alike when they do not fit); a corner's atlas position is its vertex's
   projection into the patch's view, i.e. the area (barycentric) coordinates of a point on a
   face are those of its image point.  The image content around each patch (not a neighbour
   patch) is what bilinear lookups and mip-maps at a patch border see.  Faces no view sees
   point at a small block of ``empty_color``.
6. Seam levelling (``seam_levelling``): one RGB offset ``g_p`` per patch minimising
   ``sum over seam samples (c_p + g_p - c_q - g_q)^2 + seam_regularization sum_p g_p^2``, the
   samples being the two vertices and the midpoint of every edge between two patches, coloured
   from both patches' views; samples whose colours differ by more than ``seam_max_diff`` are
   misregistrations, not exposure, and are left out.  Sparse normal equations (scipy).

Limits: a face must be seen whole by a view to take its texture, and atlas positions are
interpolated linearly over a face, which is exact only for faces small against their depth:
meshes with large faces (synthetic ground truth) should be split first
(:func:`split_long_faces`).  Each face takes one view's image, so the surface must be as smooth
as the geometry is accurate: on a mesh finer than that (noise as bumps) every view's image
lands on it differently, and a per-vertex average over the views (``texture=vertex``) scores a
higher held-out PSNR by blurring.  Mesh a noisy cloud at a lower Poisson depth and decimate
before texturing (benchmarks/texture_mesh_resolution.py: on the temple, MRF is 0.3 dB behind
vertex colours at depth 9 / 195k faces and 1.0 dB ahead at depth 8 / 25k).

``texture=vertex`` (the simple option): each vertex takes the weighted mean colour of the views
that see it (same visibility test on the vertex, its normal from the faces; weight
``(cos(angle) f / z)^2``, the area a pixel of that view covers per unit surface), after the same
photo-consistency check; vertices no view sees get ``empty_color``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tasks._config import schema, with_defaults
from tasks.artifacts import (
    ImageArtifact,
    InputError,
    Metrics,
    SparseModel,
    TexturedMesh,
    TriangleMesh,
    ViewSelection,
)
from tasks.geometry import camera_center, check_pose, k_to_colmap

log = logging.getLogger(__name__)

Progress = Callable[[str], None] | None

DEFAULT_PARAMS: dict = {
    # Potts weight: cost of one edge between faces textured from different views, in units of
    # a typical face's best data term (see the module doc); 0: no smoothness term
    "smoothness": 1.0,
    "max_view_angle_deg": 75.0,  # a face / vertex is seen within this angle of its normal
    "depth_tolerance": 0.01,  # z-buffer test: unoccluded when z <= (1 + tol) z_buffer
    "gradient_floor": 1.0,  # added to the mean gradient magnitude (grey levels per pixel)
    # a face within edge_margin_px of a depth discontinuity of a view (an occlusion edge of the
    # mesh there) has its data term in that view scaled by edge_penalty: there, small errors of
    # geometry or pose put the other side's colours on it; 1: no penalty
    "edge_penalty": 0.1,
    "edge_margin_px": 2,
    "edge_rel_depth": 0.03,  # a depth discontinuity: a jump of this relative z in 3 x 3 pixels
    "outlier_rejection": True,  # photo-consistency check of each face's views
    "outlier_factor": 3.0,  # reject views farther than this x the median colour distance
    "outlier_min_colour": 8.0,  # ... but never closer than this (8-bit levels)
    "outlier_min_views": 3,  # check only faces (vertices) seen by at least this many views
    "max_cycles": 5,  # alpha-expansion: at most this many cycles over all labels
    "atlas_max_size": 8192,  # largest side of the atlas image (px)
    "padding": 2,  # image pixels kept around every patch in the atlas (against bleeding)
    "seam_levelling": True,  # per-patch colour offsets, least squares along the seams
    "seam_regularization": 0.1,  # weight of g_p^2 per patch, in seam samples
    "seam_max_diff": 60.0,  # seam samples differing more (8-bit levels) are left out
    "empty_color": [128, 128, 128],  # sRGB of faces / vertices no view sees
}

VERTEX_KEYS = [
    "max_view_angle_deg",
    "depth_tolerance",
    "outlier_rejection",
    "outlier_factor",
    "outlier_min_colour",
    "outlier_min_views",
    "empty_color",
]

_INVALID = np.uint32(0xFFFFFFFF)  # open3d's primitive id of a ray that hits nothing


def _params(params: dict | None) -> dict:
    return with_defaults(DEFAULT_PARAMS, params, "texture")


def _empty_color(p: dict) -> np.ndarray:
    c = np.asarray(p["empty_color"], np.float64).reshape(-1)
    if c.shape != (3,) or not np.all((c >= 0) & (c <= 255)):
        raise InputError(f"texture.empty_color={p['empty_color']!r}: give [r, g, b] in 0..255")
    return np.round(c).astype(np.uint8)


# ------------------------------------------------------------------------------------------
# Inputs
# ------------------------------------------------------------------------------------------


@dataclass
class TextureView:
    """One view to texture from: undistorted image and its camera (model frame)."""

    name: str
    rgb: np.ndarray  # (H, W, 3) uint8, undistorted (pinhole with K)
    K: np.ndarray  # (3, 3) our pixel convention
    cam_from_world: np.ndarray  # (3, 4)

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])


def check_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float64 and (F, 3) int64 arrays, or InputError for an empty / invalid mesh."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise InputError(f"texture: mesh arrays {V.shape=} {F.shape=}, expected (V, 3), (F, 3)")
    if len(F) == 0 or len(V) == 0:
        raise InputError(
            f"texture: the mesh is empty ({len(V)} vertices, {len(F)} faces); nothing to "
            "texture (check the mesh stage's output and its notes)"
        )
    F = F.astype(np.int64)
    if F.min() < 0 or F.max() >= len(V):
        raise InputError(f"texture: face indices span {F.min()}..{F.max()} but V = {len(V)}")
    if not np.isfinite(V).all():
        raise InputError("texture: the mesh has non-finite vertex coordinates")
    return V, F


def views_from_images(
    images: Sequence[ImageArtifact], model: SparseModel, names: Sequence[str] | None = None
) -> tuple[list[TextureView], list[str]]:
    """Undistorted :class:`TextureView` of the registered views among ``images``.

    Views whose image is unusable (``ok`` False), not registered by SfM or of another size than
    the model's camera are skipped with a warning naming them; returns ``(views, notes)``.
    """
    from tasks.densify_planesweep import undistort_rgb

    index = {n: i for i, n in enumerate(model.names)}
    out, notes = [], []
    for im in images:
        if names is not None and im.name not in names:
            continue
        i = index.get(im.name)
        problem = ""
        if not im.ok:
            problem = f"image missing or unreadable ({im.problem or im.source})"
        elif i is None or not bool(np.asarray(model.registered)[i]):
            problem = "not registered by sfm"
        elif (im.size[0], im.size[1]) != (int(model.width[i]), int(model.height[i])):
            problem = (
                f"image is {im.size[0]}x{im.size[1]} but its camera is "
                f"{model.width[i]}x{model.height[i]}"
            )
        if problem:
            msg = f"texture: view {im.name} skipped: {problem}"
            log.warning(msg)
            notes.append(msg)
            continue
        dist = np.asarray(model.dist)[i] if len(model.dist) else None
        K = np.asarray(model.K[i], np.float64)
        out.append(
            TextureView(
                name=im.name,
                rgb=undistort_rgb(np.asarray(im.rgb), K, dist),
                K=K,
                cam_from_world=check_pose(model.cam_from_world[i]),
            )
        )
    return out, notes


# ------------------------------------------------------------------------------------------
# Geometry helpers
# ------------------------------------------------------------------------------------------


def face_geometry(V: np.ndarray, F: np.ndarray):
    """(F, 3) unit face normals (right-hand rule; NaN-free, zero for degenerate faces),
    (F, 3) centroids and (F,) areas."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cr = np.cross(b - a, c - a)
    n2 = np.linalg.norm(cr, axis=1)
    normals = cr / np.maximum(n2, 1e-300)[:, None]
    return normals, (a + b + c) / 3.0, 0.5 * n2


def vertex_normals_from_faces(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(V, 3) area-weighted unit vertex normals of the faces' winding (zero where isolated)."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cr = np.cross(b - a, c - a)  # length 2 x area: area-weighted
    acc = np.zeros_like(V)
    for k in range(3):
        np.add.at(acc, F[:, k], cr)
    return acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-300)


def face_adjacency(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of faces sharing an edge: (E, 2) face indices and (E, 2) the edge's vertices.

    An edge shared by more than two faces (non-manifold) links consecutive ones.
    """
    F = np.asarray(F, np.int64)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    fid = np.tile(np.arange(len(F)), 3)
    e.sort(axis=1)
    nv = int(F.max()) + 1 if len(F) else 1
    key = e[:, 0] * nv + e[:, 1]
    order = np.argsort(key, kind="stable")
    ks = key[order]
    same = np.flatnonzero(ks[1:] == ks[:-1])
    fa, fb = fid[order[same]], fid[order[same + 1]]
    keep = fa != fb
    pairs = np.stack([fa[keep], fb[keep]], 1)
    return pairs, e[order[same[keep]]]


def _project(K: np.ndarray, pose: np.ndarray, X: np.ndarray):
    Xc = X @ np.ascontiguousarray(pose[:, :3].T) + pose[:, 3]
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (K[0, 0] * Xc[:, 0] + K[0, 1] * Xc[:, 1]) / z + K[0, 2]
        v = K[1, 1] * Xc[:, 1] / z + K[1, 2]
    return u, v, z


def bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of (H, W) or (H, W, C) ``img`` at our pixel coordinates (N,) x, y.

    Coordinates are clamped to the image (border pixels repeat).  Returns float32 (N,) or
    (N, C).
    """
    h, w = img.shape[:2]
    x = np.clip(np.asarray(x, np.float64), 0.0, w - 1.0)
    y = np.clip(np.asarray(y, np.float64), 0.0, h - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), max(w - 2, 0))
    y0 = np.minimum(np.floor(y).astype(np.int64), max(h - 2, 0))
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    fx = (x - x0).astype(np.float32)
    fy = (y - y0).astype(np.float32)
    if img.ndim == 3:
        fx, fy = fx[:, None], fy[:, None]
    im = img.astype(np.float32, copy=False)
    top = im[y0, x0] * (1 - fx) + im[y0, x1] * fx
    bot = im[y1, x0] * (1 - fx) + im[y1, x1] * fx
    return top * (1 - fy) + bot * fy


class RayCaster:
    """open3d ray casting of one mesh at full image resolution (z-buffer and face ids)."""

    def __init__(self, V: np.ndarray, F: np.ndarray):
        from tasks._o3d import import_open3d

        self.o3d = import_open3d()
        self.scene = self.o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            self.o3d.core.Tensor(np.ascontiguousarray(V, np.float32)),
            self.o3d.core.Tensor(np.ascontiguousarray(F, np.uint32)),
        )

    def cast(self, K: np.ndarray, pose: np.ndarray, width: int, height: int):
        """(H, W) z-depth (inf: no hit), (H, W) uint32 face id, (H, W, 2) barycentrics.

        Rays go through our pixel centres (:mod:`tasks.geometry`); barycentrics (b1, b2) put
        the hit at ``v0 + b1 (v1 - v0) + b2 (v2 - v0)``.
        """
        o3d = self.o3d
        ext = np.vstack([np.asarray(pose, np.float64), [0.0, 0.0, 0.0, 1.0]])
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            intrinsic_matrix=o3d.core.Tensor(k_to_colmap(K)),
            extrinsic_matrix=o3d.core.Tensor(ext),
            width_px=int(width),
            height_px=int(height),
        )
        ans = self.scene.cast_rays(rays)
        return (
            ans["t_hit"].numpy().reshape(height, width),
            ans["primitive_ids"].numpy().reshape(height, width),
            ans["primitive_uvs"].numpy().reshape(height, width, 2),
        )


def _gradient_magnitude(rgb: np.ndarray) -> np.ndarray:
    """(H, W) float32 gradient magnitude of the grey image, grey levels (0..255) per pixel."""
    import cv2

    g = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY).astype(np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    return np.sqrt(gx * gx + gy * gy) / 8.0


def _depth_edges(zbuf: np.ndarray, rel: float, margin: int) -> np.ndarray:
    """(H, W) bool: pixels within ``margin`` of a depth discontinuity of a z-buffer.

    A discontinuity: the 3 x 3 neighbourhood's z spans more than ``rel`` times its nearest z,
    or mixes hits and misses.
    """
    import cv2

    z = np.where(np.isfinite(zbuf), zbuf, np.float32(1e30)).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    zmax = cv2.dilate(z, k)
    zmin = cv2.erode(z, k)
    edge = zmax - zmin > rel * zmin
    if margin > 0:
        edge = cv2.dilate(edge.astype(np.uint8), np.ones((2 * margin + 1,) * 2, np.uint8))
    return edge.astype(bool)


def _sample_mask(mask: np.ndarray, u: np.ndarray, v: np.ndarray, w: int, h: int) -> np.ndarray:
    ui = np.clip(np.rint(np.nan_to_num(u)), 0, w - 1).astype(np.int64)
    vi = np.clip(np.rint(np.nan_to_num(v)), 0, h - 1).astype(np.int64)
    return mask[vi, ui]


def _points_unoccluded(u, v, z, zbuf, w, h, tol):
    """(N,) bool: projected points inside the image, in front, not behind the z-buffer."""
    inside = (z > 0) & (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
    ui = np.clip(np.rint(np.nan_to_num(u)), 0, w - 1).astype(np.int64)
    vi = np.clip(np.rint(np.nan_to_num(v)), 0, h - 1).astype(np.int64)
    zb = zbuf[vi, ui]
    with np.errstate(invalid="ignore"):
        ok = ~np.isfinite(zb) | (z <= zb * (1.0 + tol))
    return inside & ok


def split_long_faces(V: np.ndarray, F: np.ndarray, n_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Split the faces with the longest edges into 4 (edge midpoints shared between faces
    split in the same round) until the mesh has at least ``n_faces`` faces.  Where only one
    side of an edge is split this leaves a T-junction (no gap: the midpoint lies on the edge).
    For meshes with faces too large for the texture stage (a face must be seen whole, and
    atlas positions interpolated linearly over a face are exact only for faces small against
    their depth), e.g. synthetic ground truth.  Returns (V', 3) float64 and (F', 3) int64.
    """
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    while len(F) < n_faces:
        e = np.stack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]], 1)  # (F, 3, 2)
        length = np.linalg.norm(V[e[..., 0]] - V[e[..., 1]], axis=2).max(1)
        # a quarter of the faces per round, longest first: the edge lengths even out
        k = int(min(max(len(F) // 4, 1), max(1, (n_faces - len(F) + 2) // 3)))
        pick = np.argsort(-length)[:k]
        keep = np.setdiff1d(np.arange(len(F)), pick)
        es = np.sort(e[pick], axis=2).reshape(-1, 2)
        uniq, inv = np.unique(es, axis=0, return_inverse=True)
        mids = len(V) + inv.reshape(-1, 3)
        V = np.vstack([V, 0.5 * (V[uniq[:, 0]] + V[uniq[:, 1]])])
        a, b, c = F[pick, 0], F[pick, 1], F[pick, 2]
        ab, bc, ca = mids[:, 0], mids[:, 1], mids[:, 2]
        new = np.concatenate(
            [np.stack(t, 1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))]
        )
        F = np.vstack([F[keep], new])
    return V, F


# ------------------------------------------------------------------------------------------
# 1-2. Visibility, data term and face colours per view
# ------------------------------------------------------------------------------------------


@dataclass
class Observations:
    """Per view and face: visibility, data quality q and mean colour (see module doc)."""

    visible: np.ndarray  # (L, F) bool
    quality: np.ndarray  # (L, F) float32, q(f, l) in grey levels x px^2; 0 where not visible
    colour: np.ndarray  # (L, F, 3) uint8 mean colour of the face in the view
    spread: np.ndarray  # (L, F) float32 RMS colour deviation over the face's pixels (8-bit)


def observe_faces(
    V: np.ndarray,
    F: np.ndarray,
    views: Sequence[TextureView],
    p: dict,
    caster: RayCaster | None = None,
    progress: Progress = None,
) -> Observations:
    """Visibility, data term and face colours of every face in every view (steps 1-2)."""
    p = _params(p)
    caster = caster or RayCaster(V, F)
    nF = len(F)
    L = len(views)
    visible = np.zeros((L, nF), bool)
    quality = np.zeros((L, nF), np.float32)
    colour = np.zeros((L, nF, 3), np.uint8)
    spread = np.zeros((L, nF), np.float32)
    normals, centroids, _ = face_geometry(V, F)
    cos_max = np.cos(np.radians(float(p["max_view_angle_deg"])))
    tol = float(p["depth_tolerance"])
    floor = float(p["gradient_floor"])
    penalty = float(p["edge_penalty"])
    for j, view in enumerate(views):
        K, pose, w, h = view.K, view.cam_from_world, view.width, view.height
        zbuf, prim, _ = caster.cast(K, pose, w, h)
        u, v, z = _project(K, pose, V)
        vert_ok = _points_unoccluded(u, v, z, zbuf, w, h, tol)
        to_cam = camera_center(pose) - centroids
        cosang = np.einsum("ij,ij->i", normals, to_cam) / np.maximum(
            np.linalg.norm(to_cam, axis=1), 1e-300
        )
        cand = (cosang >= cos_max) & vert_ok[F].all(axis=1)
        idx = np.flatnonzero(cand)
        uc, vc, zc = _project(K, pose, centroids[idx])
        ok = _points_unoccluded(uc, vc, zc, zbuf, w, h, tol)
        idx, uc, vc = idx[ok], uc[ok], vc[ok]
        hit = prim != _INVALID
        pf = prim[hit].astype(np.int64)
        cnt = np.bincount(pf, minlength=nF)[idx].astype(np.float64)
        fu, fv = u[F[idx]], v[F[idx]]  # (n, 3)
        area_px = 0.5 * np.abs(
            (fu[:, 1] - fu[:, 0]) * (fv[:, 2] - fv[:, 0])
            - (fu[:, 2] - fu[:, 0]) * (fv[:, 1] - fv[:, 0])
        )
        # partly occluded inside (a large face whose corners and centroid are seen): fewer
        # pixels show it than its projection holds, beyond what pixel sampling explains
        perim = np.hypot(fu - np.roll(fu, 1, 1), fv - np.roll(fv, 1, 1)).sum(axis=1)
        ok = area_px - cnt <= 0.2 * area_px + 0.5 * perim + 1.0
        idx, uc, vc, cnt, area_px = idx[ok], uc[ok], vc[ok], cnt[ok], area_px[ok]
        fu, fv = fu[ok], fv[ok]
        visible[j, idx] = True
        # integrals over the face's pixels (ray casting) + one sample at the centroid
        G = _gradient_magnitude(view.rgb)
        sum_g = np.bincount(pf, G[hit].astype(np.float64), nF)[idx]
        rgb_hit = view.rgb[hit].astype(np.float64)
        sum_c = np.stack([np.bincount(pf, rgb_hit[:, k], nF)[idx] for k in range(3)], 1)
        sum_c2 = sum(np.bincount(pf, rgb_hit[:, k] ** 2, nF)[idx] for k in range(3))
        with np.errstate(invalid="ignore", divide="ignore"):
            var = sum_c2 / cnt - np.einsum("ij,ij->i", sum_c, sum_c) / cnt**2
        spread[j, idx] = np.sqrt(np.where(cnt >= 2, np.maximum(var, 0.0), 0.0))
        mean_g = (sum_g + bilinear(G, uc, vc)) / (cnt + 1.0)
        mean_c = (sum_c + bilinear(view.rgb, uc, vc)) / (cnt + 1.0)[:, None]
        q = area_px * (mean_g + floor)
        if penalty != 1.0:
            band = _depth_edges(zbuf, float(p["edge_rel_depth"]), int(p["edge_margin_px"]))
            near = _sample_mask(band, uc, vc, w, h)
            for k in range(3):
                near |= _sample_mask(band, fu[:, k], fv[:, k], w, h)
            q = np.where(near, q * penalty, q)
        quality[j, idx] = q.astype(np.float32)
        colour[j, idx] = np.clip(np.rint(mean_c), 0, 255).astype(np.uint8)
        if progress:
            progress(f"visibility {j + 1}/{L} ({view.name}): {len(idx)} faces seen")
    return Observations(visible=visible, quality=quality, colour=colour, spread=spread)


# ------------------------------------------------------------------------------------------
# 3. Photo-consistency
# ------------------------------------------------------------------------------------------


def _sorted_median(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Median along axis 0 of ``values`` (L, n, ...) sorted with NaN last; counts (n,) > 0."""
    lo = ((counts - 1) // 2).astype(np.int64)
    hi = (counts // 2).astype(np.int64)
    shape = (1,) + values.shape[1:]
    lo_i = np.broadcast_to(lo.reshape((1, -1) + (1,) * (values.ndim - 2)), shape)
    hi_i = np.broadcast_to(hi.reshape((1, -1) + (1,) * (values.ndim - 2)), shape)
    return 0.5 * (
        np.take_along_axis(values, lo_i, axis=0)[0] + np.take_along_axis(values, hi_i, axis=0)[0]
    )


def photo_consistent(
    visible: np.ndarray,
    colour: np.ndarray,
    p: dict,
    spread: np.ndarray | None = None,
    chunk: int = 65536,
) -> np.ndarray:
    """(L, N) bool: ``visible`` without the views whose colour is an outlier (step 3).

    ``visible`` (L, N) bool and ``colour`` (L, N, 3) of N faces (or vertices).  A view is an
    outlier when its colour is farther from the per-channel median than
    ``outlier_factor * max(median distance, outlier_min_colour) + spread``, ``spread`` being
    the median over the views of the colour spread inside the face ((L, N), 0 when None): a
    face with texture inside it gives each view's mean colour that much sampling freedom.
    Items seen by fewer than ``outlier_min_views`` views are left as they are.
    """
    p = _params(p)
    out = visible.copy()
    counts = visible.sum(axis=0)
    check = np.flatnonzero(counts >= max(int(p["outlier_min_views"]), 2))
    factor = float(p["outlier_factor"])
    floor = float(p["outlier_min_colour"])
    for s in range(0, len(check), chunk):
        idx = check[s : s + chunk]
        vis = visible[:, idx]
        c = colour[:, idx].astype(np.float32)
        c[~vis] = np.nan
        n = counts[idx]
        med = _sorted_median(np.sort(c, axis=0), n)  # (n, 3)
        d = np.linalg.norm(c - med[None], axis=2)  # (L, n), NaN where not visible
        dmed = _sorted_median(np.sort(d, axis=0), n)
        thr = factor * np.maximum(dmed, floor)
        if spread is not None:
            sp = spread[:, idx].astype(np.float32)
            sp[~vis] = np.nan
            thr = thr + _sorted_median(np.sort(sp, axis=0), n)
        with np.errstate(invalid="ignore"):
            bad = vis & (d > thr[None])
        out[:, idx] = vis & ~bad
    return out


# ------------------------------------------------------------------------------------------
# 4. MRF labelling by alpha-expansion
# ------------------------------------------------------------------------------------------


def data_costs(quality: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """(L, F) E_data = -q / q_ref (q_ref: median best q over faces); +inf where not allowed."""
    q = np.where(allowed, quality.astype(np.float64), 0.0)
    best = q.max(axis=0)
    seen = allowed.any(axis=0)
    ref = float(np.median(best[seen])) if seen.any() else 1.0
    if not ref > 0:
        ref = float(best[seen].max()) if seen.any() and best[seen].max() > 0 else 1.0
    return np.where(allowed, -q / ref, np.inf)


def potts_energy(D: np.ndarray, labels: np.ndarray, pairs: np.ndarray, weight: float) -> float:
    """E = sum_f D[l_f, f] + weight * #{adjacent pairs with different labels} (seen faces)."""
    seen = labels >= 0
    f = np.flatnonzero(seen)
    e = pairs[seen[pairs[:, 0]] & seen[pairs[:, 1]]]
    cut = np.count_nonzero(labels[e[:, 0]] != labels[e[:, 1]])
    return float(D[labels[f], f].sum()) + float(weight) * cut


def seam_edge_count(labels: np.ndarray, pairs: np.ndarray) -> int:
    """Adjacent pairs of seen faces with different labels."""
    seen = labels >= 0
    e = pairs[seen[pairs[:, 0]] & seen[pairs[:, 1]]]
    return int(np.count_nonzero(labels[e[:, 0]] != labels[e[:, 1]]))


def alpha_expansion(
    D: np.ndarray,
    pairs: np.ndarray,
    weight: float,
    labels: np.ndarray | None = None,
    max_cycles: int = 5,
    progress: Progress = None,
) -> tuple[np.ndarray, dict]:
    """Minimise the Potts energy of :func:`potts_energy` over labels (alpha-expansion).

    ``D`` (L, F): data costs, +inf for labels a face may not take (a face with no finite cost
    gets -1).  ``pairs`` (E, 2): adjacent faces.  ``labels``: a start (default: argmin of D).
    Each expansion move is solved exactly by one min cut: with x_f = 1 meaning "switch to
    alpha", the Potts term of a pair (i, j) with both free is
    ``E(x_i, x_j) = A + (w - A) x_i - w x_j + (2w - A) (1 - x_i) x_j`` with
    ``A = w [l_i != l_j]``, i.e. unary terms plus an edge i -> j of capacity ``2w - A >= 0``;
    a pair with one face fixed (alpha not allowed, or already alpha) adds unary terms only.
    Returns ``(labels (F,), {"energy", "energy_start", "cycles", "moves"})``.
    """
    import maxflow

    L, nF = D.shape
    finite = np.isfinite(D)
    seen = finite.any(axis=0)
    if labels is None:
        lab = np.where(seen, np.argmin(np.where(finite, D, np.inf), axis=0), -1)
    else:
        lab = np.where(seen, np.asarray(labels, np.int64), -1)
    lab = lab.astype(np.int64)
    e = pairs[seen[pairs[:, 0]] & seen[pairs[:, 1]]].astype(np.int64)
    ei, ej = e[:, 0], e[:, 1]
    w = float(weight)
    energy = potts_energy(D, lab, pairs, w)
    info = {"energy_start": energy, "energy": energy, "cycles": 0, "moves": 0}
    if w <= 0 or L < 2 or len(e) == 0:
        return lab, info
    for cycle in range(int(max_cycles)):
        changed = False
        for a in range(L):
            var = finite[a] & seen & (lab != a)
            nodes = np.flatnonzero(var)
            n = len(nodes)
            if n == 0:
                continue
            nid = np.full(nF, -1, np.int64)
            nid[nodes] = np.arange(n)
            c0 = D[lab[nodes], nodes].astype(np.float64)  # keep the current label
            c1 = D[a, nodes].astype(np.float64)  # switch to alpha
            vi, vj = var[ei], var[ej]
            li, lj = lab[ei], lab[ej]
            diff = (li != lj).astype(np.float64)
            m = vi & ~vj  # j fixed at l_j
            c0 += w * np.bincount(nid[ei[m]], diff[m], n)
            c1 += w * np.bincount(nid[ei[m]], (lj[m] != a).astype(np.float64), n)
            m = vj & ~vi  # i fixed at l_i
            c0 += w * np.bincount(nid[ej[m]], diff[m], n)
            c1 += w * np.bincount(nid[ej[m]], (li[m] != a).astype(np.float64), n)
            m = vi & vj
            A = w * diff[m]
            c1 += np.bincount(nid[ei[m]], w - A, n)
            c1 -= w * np.bincount(nid[ej[m]], minlength=n)
            g = maxflow.Graph[float](n, int(m.sum()))
            g.add_nodes(n)
            if m.any():
                g.add_edges(nid[ei[m]], nid[ej[m]], 2.0 * w - A, np.zeros(int(m.sum())))
            low = np.minimum(c0, c1)
            ids = np.arange(n)
            # a node in the sink segment (x = 1) pays its source capacity
            g.add_grid_tedges(ids, c1 - low, c0 - low)
            g.maxflow()
            x = g.get_grid_segments(ids)
            if not x.any():
                continue
            new = lab.copy()
            new[nodes[x]] = a
            e_new = potts_energy(D, new, pairs, w)
            if e_new < energy - 1e-9 * max(abs(energy), 1.0):
                lab, energy, changed = new, e_new, True
                info["moves"] += 1
        info["cycles"] = cycle + 1
        if progress:
            progress(f"alpha-expansion cycle {cycle + 1}: energy {energy:.6g}")
        if not changed:
            break
    info["energy"] = energy
    return lab, info


# ------------------------------------------------------------------------------------------
# 5-6. Patches, seam levelling, atlas
# ------------------------------------------------------------------------------------------


def label_patches(labels: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """(F,) patch index (connected faces with one label), -1 for unlabelled faces."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    nF = len(labels)
    seen = labels >= 0
    m = seen[pairs[:, 0]] & seen[pairs[:, 1]] & (labels[pairs[:, 0]] == labels[pairs[:, 1]])
    e = pairs[m]
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(nF, nF))
    _, comp = connected_components(graph, directed=False)
    out = np.full(nF, -1, np.int64)
    _, out[seen] = np.unique(comp[seen], return_inverse=True)
    return out


def seam_offsets(
    V: np.ndarray,
    labels: np.ndarray,
    patches: np.ndarray,
    pairs: np.ndarray,
    pair_verts: np.ndarray,
    views: Sequence[TextureView],
    p: dict,
) -> tuple[np.ndarray, int]:
    """(P, 3) float per-patch RGB offsets levelling the seams (step 6) and the sample count."""
    from scipy.sparse import coo_matrix, identity
    from scipy.sparse.linalg import splu

    p = _params(p)
    P = int(patches.max()) + 1 if len(patches) and patches.max() >= 0 else 0
    if P == 0:
        return np.zeros((0, 3)), 0
    fi, fj = pairs[:, 0], pairs[:, 1]
    seam = (labels[fi] >= 0) & (labels[fj] >= 0) & (patches[fi] != patches[fj])
    if not seam.any():
        return np.zeros((P, 3)), 0
    fi, fj, ev = fi[seam], fj[seam], pair_verts[seam]
    X = np.concatenate([V[ev[:, 0]], V[ev[:, 1]], 0.5 * (V[ev[:, 0]] + V[ev[:, 1]])])
    side_i = np.tile(fi, 3)
    side_j = np.tile(fj, 3)
    ci = np.zeros((len(X), 3))
    cj = np.zeros((len(X), 3))
    for side, col in ((side_i, ci), (side_j, cj)):
        lab = labels[side]
        for lv in np.unique(lab):
            sel = np.flatnonzero(lab == lv)
            view = views[int(lv)]
            u, v, _ = _project(view.K, view.cam_from_world, X[sel])
            col[sel] = bilinear(view.rgb, u, v)
    r = cj - ci  # g_i - g_j should equal c_j - c_i
    ok = np.linalg.norm(r, axis=1) <= float(p["seam_max_diff"])
    pi, pj, r = patches[side_i[ok]], patches[side_j[ok]], r[ok]
    n = len(r)
    lam = float(p["seam_regularization"])
    # normal equations of sum (g_pi - g_pj - r)^2 + lam sum g^2: (Laplacian + lam I) g = b
    rows = np.concatenate([pi, pj, pi, pj])
    cols = np.concatenate([pi, pj, pj, pi])
    vals = np.concatenate([np.ones(n), np.ones(n), -np.ones(n), -np.ones(n)])
    A = coo_matrix((vals, (rows, cols)), shape=(P, P)).tocsc() + max(lam, 1e-6) * identity(
        P, format="csc"
    )
    b = np.zeros((P, 3))
    for k in range(3):
        b[:, k] = np.bincount(pi, r[:, k], P) - np.bincount(pj, r[:, k], P)
    g = splu(A).solve(b)
    return g, n


def _shelf_pack(sizes: np.ndarray, width: int) -> tuple[np.ndarray, int]:
    """Shelf packing of (P, 2) (w, h) boxes into ``width`` columns: (P, 2) x, y and height."""
    order = np.lexsort((-sizes[:, 0], -sizes[:, 1]))
    pos = np.zeros_like(sizes)
    x = y = shelf_h = 0
    for i in order:
        w, h = int(sizes[i, 0]), int(sizes[i, 1])
        if x + w > width:
            y += shelf_h
            x = shelf_h = 0
        pos[i] = (x, y)
        x += w
        shelf_h = max(shelf_h, h)
    return pos, int(y + shelf_h)


def build_atlas(
    V: np.ndarray,
    F: np.ndarray,
    labels: np.ndarray,
    patches: np.ndarray,
    views: Sequence[TextureView],
    p: dict,
    offsets: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Pack every patch's image region into one atlas (step 5).

    Returns ``(atlas (H, W, 3) uint8, corner_px (F, 3, 2) float32, info)``.  ``offsets``:
    (P, 3) colour offsets added to each patch (seam levelling).
    """
    import cv2

    p = _params(p)
    pad = max(int(p["padding"]), 0)
    empty = _empty_color(p)
    nF = len(F)
    P = int(patches.max()) + 1 if nF and patches.max() >= 0 else 0
    corner_img = np.zeros((nF, 3, 2))  # corner positions in their view's image
    for lv in np.unique(labels[labels >= 0]):
        sel = np.flatnonzero(labels == lv)
        view = views[int(lv)]
        u, v, _ = _project(view.K, view.cam_from_world, V[F[sel]].reshape(-1, 3))
        corner_img[sel] = np.stack([u, v], 1).reshape(-1, 3, 2)
    # bounding boxes of the patches (pixel-centre coordinates, inclusive), padded
    seen = np.flatnonzero(patches >= 0)
    pid = patches[seen]
    cu, cv_ = corner_img[seen, :, 0], corner_img[seen, :, 1]
    lo = np.full((P, 2), np.inf)
    hi = np.full((P, 2), -np.inf)
    np.minimum.at(lo[:, 0], pid, cu.min(1))
    np.minimum.at(lo[:, 1], pid, cv_.min(1))
    np.maximum.at(hi[:, 0], pid, cu.max(1))
    np.maximum.at(hi[:, 1], pid, cv_.max(1))
    patch_view = np.zeros(P, np.int64)
    patch_view[pid] = labels[seen]
    x0 = np.floor(lo).astype(np.int64) - pad
    x1 = np.ceil(hi).astype(np.int64) + pad
    sizes = np.vstack([x1 - x0 + 1, [[4, 4]]])  # the last box: the empty_color block
    total = float((sizes[:, 0] * sizes[:, 1]).sum())
    max_side = int(p["atlas_max_size"])
    scale = 1.0
    for _ in range(20):
        sz = np.maximum(np.ceil(sizes * scale).astype(np.int64), 1)
        sz[-1] = (4, 4)
        width = int(max(sz[:, 0].max(), np.ceil(np.sqrt(total * scale * scale * 1.2))))
        width = int(np.ceil(width / 4.0) * 4)
        pos, height = _shelf_pack(sz, width)
        if max(width, height) <= max_side:
            break
        scale *= 0.97 * max_side / max(width, height)
    else:
        raise InputError(f"texture: the patches do not fit into atlas_max_size={max_side}")
    if scale < 1.0:
        log.warning("texture: patches scaled by %.3f to fit the %d px atlas", scale, max_side)
    height = int(np.ceil(height / 4.0) * 4)
    atlas = np.empty((height, width, 3), np.uint8)
    atlas[:] = empty
    border = pad + 2
    padded = {}
    for k in range(P):
        lv = int(patch_view[k])
        if lv not in padded:
            padded[lv] = cv2.copyMakeBorder(
                views[lv].rgb, border, border, border, border, cv2.BORDER_REPLICATE
            )
        img = padded[lv]
        (a0, b0), (a1, b1) = x0[k], x1[k]
        crop = img[b0 + border : b1 + border + 1, a0 + border : a1 + border + 1]
        w_k, h_k = int(sz[k, 0]), int(sz[k, 1])
        if (w_k, h_k) != (crop.shape[1], crop.shape[0]):
            crop = cv2.resize(crop, (w_k, h_k), interpolation=cv2.INTER_AREA)
        if offsets is not None and np.any(offsets[k] != 0):
            crop = np.clip(crop.astype(np.float32) + offsets[k], 0, 255).round().astype(np.uint8)
        ox, oy = int(pos[k, 0]), int(pos[k, 1])
        atlas[oy : oy + h_k, ox : ox + w_k] = crop
    # corner atlas positions: image position relative to the box, scaled, plus the box origin
    corner_px = np.zeros((nF, 3, 2), np.float32)
    if len(seen):
        sx = (sz[pid, 0] / (x1[pid, 0] - x0[pid, 0] + 1.0))[:, None]
        sy = (sz[pid, 1] / (x1[pid, 1] - x0[pid, 1] + 1.0))[:, None]
        bx, by = x0[pid, 0][:, None], x0[pid, 1][:, None]
        px, py = pos[pid, 0][:, None], pos[pid, 1][:, None]
        corner_px[seen, :, 0] = (cu - bx + 0.5) * sx - 0.5 + px
        corner_px[seen, :, 1] = (cv_ - by + 0.5) * sy - 0.5 + py
    unseen = patches < 0
    corner_px[unseen] = (pos[-1, 0] + 1.5, pos[-1, 1] + 1.5)
    info = {"atlas_width": width, "atlas_height": height, "atlas_scale": float(scale)}
    return atlas, corner_px, info


# ------------------------------------------------------------------------------------------
# The whole stage
# ------------------------------------------------------------------------------------------


def texture_mrf(
    vertices: np.ndarray,
    faces: np.ndarray,
    views: Sequence[TextureView],
    params: dict | None = None,
    progress: Progress = None,
) -> TexturedMesh:
    """Texture atlas of a mesh (model frame) from ``views`` (steps 1-6 of the module doc).

    ``stats`` of the result hold the ``texture.*`` metrics and the seconds of every phase.
    Raises InputError for an empty mesh or no usable view.
    """
    p = _params(params)
    V, F = check_mesh(vertices, faces)
    if not views:
        raise InputError("texture: no usable view to texture from (see the warnings above)")
    t0 = time.perf_counter()
    times = {}
    caster = RayCaster(V, F)
    obs = observe_faces(V, F, views, p, caster, progress)
    times["visibility"] = time.perf_counter() - t0
    t = time.perf_counter()
    allowed = obs.visible
    rejected = 0
    if p["outlier_rejection"]:
        allowed = photo_consistent(obs.visible, obs.colour, p, obs.spread)
        rejected = int(obs.visible.sum() - allowed.sum())
    times["outliers"] = time.perf_counter() - t
    t = time.perf_counter()
    pairs, pair_verts = face_adjacency(F)
    D = data_costs(obs.quality, allowed)
    weight = float(p["smoothness"])
    if weight < 0:
        raise InputError(f"texture.smoothness={weight}: must be >= 0")
    labels, info = alpha_expansion(D, pairs, weight, None, int(p["max_cycles"]), progress)
    times["labelling"] = time.perf_counter() - t
    t = time.perf_counter()
    patches = label_patches(labels, pairs)
    offsets, n_samples = None, 0
    if p["seam_levelling"]:
        offsets, n_samples = seam_offsets(V, labels, patches, pairs, pair_verts, views, p)
    times["levelling"] = time.perf_counter() - t
    t = time.perf_counter()
    atlas, corner_px, atlas_info = build_atlas(V, F, labels, patches, views, p, offsets)
    times["atlas"] = time.perf_counter() - t
    total = time.perf_counter() - t0
    unseen = int(np.count_nonzero(labels < 0))
    if unseen:
        log.warning("texture: %d of %d faces are seen by no view: empty_color", unseen, len(F))
    stats = {
        "texture.faces": int(len(F)),
        "texture.faces_unseen": unseen,
        "texture.faces_unseen_share": unseen / len(F),
        "texture.seam_edges": seam_edge_count(labels, pairs),
        "texture.patches": int(patches.max()) + 1 if patches.max() >= 0 else 0,
        "texture.views": len(views),
        "texture.views_chosen": int(len(np.unique(labels[labels >= 0]))),
        "texture.rejected_observations": rejected,
        "texture.energy": info["energy"],
        "texture.energy_start": info["energy_start"],
        "texture.expansion_cycles": info["cycles"],
        "texture.seam_samples": int(n_samples),
        "texture.atlas_width": atlas_info["atlas_width"],
        "texture.atlas_height": atlas_info["atlas_height"],
        "texture.atlas_scale": atlas_info["atlas_scale"],
        "texture.seconds": total,
        **{f"texture.seconds_{k}": v for k, v in times.items()},
    }
    if offsets is not None and len(offsets):
        stats["texture.seam_offset_mean_abs"] = float(np.abs(offsets).mean())
    log.info(
        "texture (mrf): %d faces, %d views, %d patches, %d seam edges, atlas %dx%d in %.1f s",
        len(F),
        len(views),
        stats["texture.patches"],
        stats["texture.seam_edges"],
        atlas.shape[1],
        atlas.shape[0],
        total,
    )
    return TexturedMesh(
        vertices=V,
        faces=F.astype(np.int32),
        mode="atlas",
        atlas=atlas,
        corner_px=corner_px,
        face_view=labels.astype(np.int32),
        face_patch=patches.astype(np.int32),
        face_seen=labels >= 0,
        names=[v.name for v in views],
        empty_color=[int(c) for c in _empty_color(p)],
        method="mrf",
        stats=stats,
    )


def texture_vertex(
    vertices: np.ndarray,
    faces: np.ndarray,
    views: Sequence[TextureView],
    params: dict | None = None,
    progress: Progress = None,
) -> TexturedMesh:
    """Vertex colours: weighted mean over the views that see each vertex (module doc)."""
    p = _params(params)
    V, F = check_mesh(vertices, faces)
    if not views:
        raise InputError("texture: no usable view to texture from (see the warnings above)")
    t0 = time.perf_counter()
    caster = RayCaster(V, F)
    vn = vertex_normals_from_faces(V, F)
    cos_max = np.cos(np.radians(float(p["max_view_angle_deg"])))
    tol = float(p["depth_tolerance"])
    L, nV = len(views), len(V)
    visible = np.zeros((L, nV), bool)
    colour = np.zeros((L, nV, 3), np.uint8)
    weight = np.zeros((L, nV), np.float32)
    colour_f = np.zeros((L, nV, 3), np.float32)
    for j, view in enumerate(views):
        zbuf, _, _ = caster.cast(view.K, view.cam_from_world, view.width, view.height)
        u, v, z = _project(view.K, view.cam_from_world, V)
        to_cam = camera_center(view.cam_from_world) - V
        dist = np.maximum(np.linalg.norm(to_cam, axis=1), 1e-300)
        cosang = np.einsum("ij,ij->i", vn, to_cam) / dist
        ok = _points_unoccluded(u, v, z, zbuf, view.width, view.height, tol) & (cosang >= cos_max)
        idx = np.flatnonzero(ok)
        c = bilinear(view.rgb, u[idx], v[idx])
        visible[j, idx] = True
        colour_f[j, idx] = c
        colour[j, idx] = np.clip(np.rint(c), 0, 255).astype(np.uint8)
        f = 0.5 * (view.K[0, 0] + view.K[1, 1])
        weight[j, idx] = (cosang[idx] * f / z[idx]) ** 2
        if progress:
            progress(f"vertex colours {j + 1}/{L} ({view.name}): {len(idx)} vertices seen")
    allowed = photo_consistent(visible, colour, p) if p["outlier_rejection"] else visible
    wts = np.where(allowed, weight, 0.0).astype(np.float64)
    wsum = wts.sum(axis=0)
    num = np.einsum("ln,lnc->nc", wts, colour_f.astype(np.float64))
    seen = wsum > 0
    out = np.empty((nV, 3), np.uint8)
    out[:] = _empty_color(p)
    out[seen] = np.clip(np.rint(num[seen] / wsum[seen, None]), 0, 255).astype(np.uint8)
    unseen = int(np.count_nonzero(~seen))
    if unseen:
        log.warning("texture: %d of %d vertices are seen by no view: empty_color", unseen, nV)
    total = time.perf_counter() - t0
    face_seen = seen[F].all(axis=1)
    stats = {
        "texture.faces": int(len(F)),
        "texture.vertices": int(nV),
        "texture.vertices_unseen": unseen,
        "texture.faces_unseen": int(np.count_nonzero(~face_seen)),
        "texture.faces_unseen_share": float(np.mean(~face_seen)),
        "texture.views": L,
        "texture.rejected_observations": int(visible.sum() - allowed.sum()),
        "texture.seconds": total,
    }
    return TexturedMesh(
        vertices=V,
        faces=F.astype(np.int32),
        mode="vertex",
        vertex_colors=out,
        face_view=np.full(len(F), -1, np.int32),
        face_patch=np.full(len(F), -1, np.int32),
        face_seen=face_seen,
        names=[v.name for v in views],
        empty_color=[int(c) for c in _empty_color(p)],
        method="vertex",
        stats=stats,
    )


# ------------------------------------------------------------------------------------------
# Exports
# ------------------------------------------------------------------------------------------


def atlas_uv_mesh(tm: TexturedMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices split where their texture position differs (patch seams).

    Returns ``(vertex_index (U,), uv (U, 2), faces (F, 3))``: each new vertex's original
    vertex, its texture coordinate in the OBJ / OpenGL convention (u right, v up, (0, 0) the
    bottom-left corner of the image) and the faces over the new vertices.
    """
    F = np.asarray(tm.faces, np.int64)
    patch = np.asarray(tm.face_patch, np.int64)
    h, w = np.asarray(tm.atlas).shape[:2]
    key = F * (int(patch.max()) + 2) + (patch[:, None] + 1)
    uniq, first, inv = np.unique(key.reshape(-1), return_index=True, return_inverse=True)
    corner = np.asarray(tm.corner_px, np.float64).reshape(-1, 2)[first]
    uv = np.stack([(corner[:, 0] + 0.5) / w, 1.0 - (corner[:, 1] + 0.5) / h], 1)
    return F.reshape(-1)[first], uv, inv.reshape(-1, 3)


def write_obj(tm: TexturedMesh, folder: Path, stem: str = "mesh") -> list[Path]:
    """``<stem>.obj`` + ``<stem>.mtl`` + ``<stem>.png`` (the atlas) in ``folder``."""
    import io

    import cv2

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    V = np.asarray(tm.vertices, np.float64)
    vidx, uv, faces = atlas_uv_mesh(tm)
    png, mtl, obj = folder / f"{stem}.png", folder / f"{stem}.mtl", folder / f"{stem}.obj"
    cv2.imwrite(str(png), cv2.cvtColor(np.asarray(tm.atlas), cv2.COLOR_RGB2BGR))
    mtl.write_text(
        "newmtl material_0\nKa 1.000 1.000 1.000\nKd 1.000 1.000 1.000\n"
        f"Ks 0.000 0.000 0.000\nd 1.0\nillum 1\nmap_Kd {png.name}\n"
    )
    buf = io.StringIO()
    buf.write(f"# textured mesh: {len(V)} vertices, {len(faces)} faces\nmtllib {mtl.name}\n")
    np.savetxt(buf, V, fmt="v %.9g %.9g %.9g")
    np.savetxt(buf, uv, fmt="vt %.7f %.7f")
    buf.write("usemtl material_0\n")
    fv = np.asarray(tm.faces, np.int64) + 1
    ft = faces + 1
    np.savetxt(buf, np.stack([fv, ft], 2).reshape(-1, 6), fmt="f %d/%d %d/%d %d/%d")
    obj.write_text(buf.getvalue())
    return [obj, mtl, png]


def write_glb(tm: TexturedMesh, path: Path) -> Path:
    """Binary glTF (trimesh) with the atlas as its base-colour texture, or vertex colours."""
    import trimesh
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    V = np.asarray(tm.vertices, np.float64)
    if tm.mode == "atlas":
        vidx, uv, faces = atlas_uv_mesh(tm)
        material = trimesh.visual.material.PBRMaterial(
            baseColorTexture=Image.fromarray(np.asarray(tm.atlas)),
            metallicFactor=0.0,
            roughnessFactor=1.0,
        )
        visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
        mesh = trimesh.Trimesh(vertices=V[vidx], faces=faces, visual=visual, process=False)
    else:
        mesh = trimesh.Trimesh(
            vertices=V,
            faces=np.asarray(tm.faces),
            vertex_colors=np.asarray(tm.vertex_colors),
            process=False,
        )
    mesh.export(str(path), file_type="glb")
    return path


def write_vertex_ply(tm: TexturedMesh, path: Path) -> Path:
    """Binary little-endian PLY: float x y z, uchar red green blue; faces as int lists."""
    V = np.asarray(tm.vertices, np.float32).reshape(-1, 3)
    F = np.asarray(tm.faces, np.int32).reshape(-1, 3)
    C = np.asarray(tm.vertex_colors, np.uint8).reshape(-1, 3)
    if len(C) != len(V):
        C = np.empty((len(V), 3), np.uint8)
        C[:] = np.asarray(tm.empty_color, np.uint8)
    vd = np.empty(len(V), [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + [(c, "u1") for c in "rgb"])
    vd["x"], vd["y"], vd["z"] = V[:, 0], V[:, 1], V[:, 2]
    vd["r"], vd["g"], vd["b"] = C[:, 0], C[:, 1], C[:, 2]
    fd = np.empty(len(F), [("n", "u1"), ("a", "<i4"), ("b", "<i4"), ("c", "<i4")])
    fd["n"] = 3
    fd["a"], fd["b"], fd["c"] = F[:, 0], F[:, 1], F[:, 2]
    header = [
        "ply",
        "format binary_little_endian 1.0",
        f"element vertex {len(V)}",
        "property float x",
        "property float y",
        "property float z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        f"element face {len(F)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(vd.tobytes())
        f.write(fd.tobytes())
    return path


def export_textured(tm: TexturedMesh, run_dir: Path) -> dict:
    out = Path(run_dir) / "textured"
    if tm.mode == "atlas":
        write_obj(tm, out)
        write_glb(tm, out / "mesh.glb")
        return {
            "textured_obj": "textured/mesh.obj",
            "textured_mtl": "textured/mesh.mtl",
            "textured_png": "textured/mesh.png",
            "textured_glb": "textured/mesh.glb",
        }
    write_vertex_ply(tm, out / "mesh.ply")
    return {"textured_ply": "textured/mesh.ply"}


def export_metrics(metrics: Metrics, run_dir: Path) -> dict:
    return {}  # merged into metrics.json by the engine


# ------------------------------------------------------------------------------------------
# Stage wiring
# ------------------------------------------------------------------------------------------

VERSION = {"mrf": "1", "vertex": "1", "metrics": "1"}

MrfTextureConfig = schema("MrfTextureConfig", "tasks.texture:plan_mrf", DEFAULT_PARAMS)
VertexTextureConfig = schema(
    "VertexTextureConfig", "tasks.texture:plan_vertex", DEFAULT_PARAMS, keys=VERTEX_KEYS
)
CONFIGS = {("texture", "mrf"): MrfTextureConfig, ("texture", "vertex"): VertexTextureConfig}


def _texture_task(
    params: dict,
    mesh: TriangleMesh,
    images: list,
    model: SparseModel,
    selection: ViewSelection,
    progress=None,
) -> TexturedMesh:
    p = dict(params)
    mode = p.pop("mode")
    used = {n for n, u in zip(selection.names, np.asarray(selection.used, bool)) if u}
    views, notes = views_from_images(images, model, used)
    fn = texture_mrf if mode == "mrf" else texture_vertex
    tm = fn(mesh.vertices, mesh.faces, views, p, progress)
    tm.units = mesh.units
    tm.notes = list(notes)
    return tm


def _metrics_task(params: dict, textured: TexturedMesh) -> Metrics:
    return Metrics(values=dict(textured.stats))


def _plan(cfg: dict, g, mode: str) -> dict:
    keys = list(DEFAULT_PARAMS) if mode == "mrf" else VERTEX_KEYS
    p = _params({k: v for k, v in cfg.items() if k in keys})
    mesh = g.stage("mesh")["mesh"]
    model = g.stage("sfm")["model"]
    sel_node = g.stage("views")["selection"]
    sel = g.value(sel_node)
    images = {im.label[len("ingest.image[") : -1]: im for im in g.stage("ingest")["images"]}
    used = [n for n, u in zip(sel.names, np.asarray(sel.used, bool)) if u]
    missing = [n for n in used if n not in images]
    if missing:
        log.warning("texture: views %s have no ingested image; they are not used", missing)
    names = [n for n in used if n in images]
    textured = g.task(
        _texture_task,
        name="texture.mesh",
        version=VERSION[mode],
        params={"mode": mode, **{k: p[k] for k in keys}},
        inputs={
            "mesh": mesh,
            "images": [images[n] for n in names],
            "model": model,
            "selection": sel_node,
        },
        exports=export_textured,
        describes=f"mesh textured from {len(names)} views ({mode})",
    )
    metrics = g.task(
        _metrics_task,
        name="texture.metrics",
        version=VERSION["metrics"],
        inputs={"textured": textured},
        exports=export_metrics,
        describes="textured mesh",
    )
    return {"textured": textured, "metrics": metrics}


def plan_mrf(cfg: dict, g) -> dict:
    """``texture.mesh`` (atlas by MRF view selection) and ``texture.metrics``."""
    return _plan(cfg, g, "mrf")


def plan_vertex(cfg: dict, g) -> dict:
    """``texture.mesh`` (vertex colours) and ``texture.metrics``."""
    return _plan(cfg, g, "vertex")
