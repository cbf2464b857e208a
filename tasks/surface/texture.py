"""Texture stage: ``texture=mrf`` (a texture atlas by MRF view selection) or ``texture=vertex``.

Reads
    * the :class:`~tasks.core.artifacts.TriangleMesh` of the mesh stage (``MeshOutput.mesh``,
      model frame, faces counter-clockwise seen from outside),
    * the ingest :class:`~tasks.core.artifacts.ImageArtifact` of every *used* view
      (``ViewSelection.used``: views held out by ``views.holdout`` are never read here), the
      :class:`~tasks.core.artifacts.SparseModel` (K, lens distortion, ``cam_from_world``) and the
      :class:`~tasks.core.artifacts.ViewSelection`.

Writes
    * ``texture.mesh``: a :class:`~tasks.core.artifacts.TexturedMesh`; exports
      ``textured/mesh.obj`` + ``mesh.mtl`` + ``mesh.png`` (the atlas) and ``textured/mesh.glb``
      (binary glTF, written by trimesh) for ``texture=mrf``; ``textured/mesh.ply`` (binary PLY
      with vertex colours) for ``texture=vertex``;
    * ``texture.metrics``: :class:`~tasks.core.artifacts.Metrics` ``texture.*`` (faces, unseen
      faces, seam edges, patches, atlas size, rejected observations; no times: a cached result
      holds no wall-clock time, :func:`texture_mrf` hands its phases' seconds to a caller's
      ``times`` dict).

Method (METHODS.md "Texture by MRF view selection", after Waechter, Moehrle and Goesele 2014;
steps 1-2 in :mod:`tasks.surface.visibility`, 3 :mod:`tasks.surface.consistency`, 4
:mod:`tasks.surface.labelling`, 5-6 :mod:`tasks.surface.atlas`, files
:mod:`tasks.surface.exports`).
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
   submodular construction in :func:`~tasks.surface.labelling.alpha_expansion`), accept it
   when the energy falls, and cycle over the labels until a cycle changes nothing (at most
   ``max_cycles``).
   ``smoothness = 0``: best view per face.
5. Atlas: connected faces with the same view form a patch.  Each patch's bounding box in its
   (undistorted) image, grown by ``padding`` pixels of real image content, is copied into one
   atlas image by shelf packing (largest side at most ``atlas_max_size``; all patches are
   scaled down alike when they do not fit); a corner's atlas position is its vertex's
   projection into the patch's view, i.e. the area (barycentric) coordinates of a point on a
   face are those of its image point.  The image content around each patch (not a neighbour
   patch) is what bilinear lookups and mip-maps at a patch border see.  Faces no view sees
   point at a small block of ``empty_color``.
6. Seam levelling (``seam_levelling``, with ``blend_views`` 1 only): one RGB offset ``g_p``
   per patch minimising
   ``sum over seam samples (c_p + g_p - c_q - g_q)^2 + seam_regularization sum_p g_p^2``, the
   samples being the two vertices and the midpoint of every edge between two patches, coloured
   from both patches' views; samples whose colours differ by more than ``seam_max_diff`` are
   misregistrations, not exposure, and are left out.  Sparse normal equations (scipy).
7. Blending (``blend_views``, default 0: every view allowed for the face; 1: the label's view
   only, as Waechter et al.): every texel inside a face's atlas triangle is lifted to its
   surface point and takes the mean of that point's colour in the face's ``blend_views`` best
   allowed views (steps 1-3), weighted by their data term ``q`` (pixel footprint and
   sharpness; a view that sees the face at an occlusion edge counts ``edge_penalty`` as
   much).  The labels still choose which view's pixel grid each patch is sampled on.  With
   ``exposure_compensation``, each view's colours are first multiplied by per-view RGB gains
   that bring its face colours to their consensus (medians of ratios, the gains' geometric
   mean kept at 1).  Why: the MRF's single view per face carries that view's noise, exposure
   and its share of the pose and geometry errors into the texture, and a held-out view sees
   them all; the mean over the views averages them out.  On the temple (5 held out,
   +experiment=temple with mesh.depth/target_faces auto) held-out PSNR rose from 21.5 to
   22.2 dB by blending, and 0.03 dB more by the gains; blending only the 3 best views gave
   21.8 dB.
8. Unseen faces (``fill_unseen``): faces no view sees take, ring by ring over shared edges,
   the mean colour of their coloured neighbours (a flat colour each, in 4 x 4 blocks added
   below the atlas); faces in components that no view sees keep ``empty_color``.  They stay
   unseen (``face_seen``): the held-out PSNR over textured pixels leaves them out, the one over
   all the mesh's pixels (what a viewer shows) counts their fill.

Limits: a face must be seen whole by a view to take its texture, and atlas positions are
interpolated linearly over a face, which is exact only for faces small against their depth:
meshes with large faces (synthetic ground truth) should be split first
(:func:`~tasks.surface.meshops.split_long_faces`).  The surface must be as smooth as the
geometry is accurate: on a mesh finer than that (noise as bumps) every view's image lands
on it differently (blurring the blend; with ``blend_views`` 1, a per-vertex average over
the views, ``texture=vertex``, scores higher).  Mesh a noisy cloud at a lower Poisson depth
and decimate before texturing (benchmarks/texture_mesh_resolution.py: on the temple, single
view MRF was 0.3 dB behind vertex colours at depth 9 / 195k faces and 1.0 dB ahead at depth
8 / 25k).

``texture=vertex`` (the simple option): each vertex takes the weighted mean colour of the views
that see it (same visibility test on the vertex, its normal from the faces; weight
``(cos(angle) f / z)^2``, the area a pixel of that view covers per unit surface), after the same
photo-consistency check; vertices no view sees get ``empty_color``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence

import numpy as np

from pipeline.artifacts import InputError, Metrics, Progress, export_metrics
from pipeline.taskdef import schema, task
from tasks.core.artifacts import (
    ImageArtifact,
    SparseModel,
    TexturedMesh,
    TriangleMesh,
    ViewSelection,
)
from tasks.core.geometry import camera_center, check_pose, project_uvz
from tasks.core.image import undistort_rgb
from tasks.core.outputs import TextureOutput
from tasks.core.raycast import RayCaster
from tasks.surface.atlas import (
    append_colour_blocks,
    blend_atlas,
    build_atlas,
    empty_color,
    exposure_gains,
    fill_unseen_colours,
    label_patches,
    seam_offsets,
)
from tasks.surface.consistency import photo_consistent
from tasks.surface.exports import export_textured
from tasks.surface.labelling import alpha_expansion, data_costs, face_adjacency, seam_edge_count
from tasks.surface.visibility import (
    TextureView,
    bilinear,
    observe_faces,
    points_unoccluded,
    vertex_normals_from_faces,
)

log = logging.getLogger(__name__)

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
    # texels take the weighted mean of the blend_views best views of their face (step 7;
    # weight: the data term q); 1: the face's label view only (with seam levelling); 0: all
    # the views allowed for the face
    "blend_views": 0,
    # per-view RGB gains levelling the views' exposure before blending (step 7)
    "exposure_compensation": True,
    # faces no view sees take the mean colour of their seen neighbours, grown ring by ring
    # (step 8); false: empty_color.  They stay unseen (TexturedMesh.face_seen)
    "fill_unseen": True,
    "empty_color": [128, 128, 128],  # sRGB of faces / vertices no view sees
}

MRF_KEYS = tuple(DEFAULT_PARAMS)  # texture=mrf reads every value
# texture=vertex: the values of the visibility test, the photo-consistency check and the
# colour of unseen vertices (its schema has only these)
VERTEX_KEYS = (
    "max_view_angle_deg",
    "depth_tolerance",
    "outlier_rejection",
    "outlier_factor",
    "outlier_min_colour",
    "outlier_min_views",
    "empty_color",
)

VERSION = {"mrf": "2", "vertex": "1", "metrics": "1"}

MrfTextureConfig = schema("MrfTextureConfig", "tasks.surface.texture:plan_mrf", DEFAULT_PARAMS)
VertexTextureConfig = schema(
    "VertexTextureConfig", "tasks.surface.texture:plan_vertex", DEFAULT_PARAMS, keys=VERTEX_KEYS
)
CONFIGS = {("texture", "mrf"): MrfTextureConfig, ("texture", "vertex"): VertexTextureConfig}


# ------------------------------------------------------------------------------------------
# Inputs
# ------------------------------------------------------------------------------------------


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
# The whole stage
# ------------------------------------------------------------------------------------------


def blend_weights(quality: np.ndarray, allowed: np.ndarray, k: int) -> np.ndarray:
    """(L, F) blending weights: the data term ``quality`` where the view is ``allowed`` for
    the face, kept for the face's ``k`` best such views only (``k`` 0: all of them)."""
    w = np.where(allowed, quality, 0.0).astype(np.float64)
    if 0 < k < w.shape[0]:
        kth = -np.partition(-w, k - 1, axis=0)[k - 1]  # each face's k-th largest weight
        w = np.where(w >= kth[None, :], w, 0.0)
    return w


def texture_mrf(
    vertices: np.ndarray,
    faces: np.ndarray,
    views: Sequence[TextureView],
    params,
    progress: Progress = None,
    times: dict | None = None,
) -> TexturedMesh:
    """Texture atlas of a mesh (model frame) from ``views`` (steps 1-6 of the module doc).

    ``params``: the values of :data:`MRF_KEYS`.  ``stats`` of the result hold the
    ``texture.*`` metrics; ``times``, when given, receives the seconds of every phase
    (``visibility``, ``outliers``, ``labelling``, ``levelling``, ``atlas``, ``total``), which
    the result does not hold.  Raises InputError for an empty mesh or no usable view.
    """
    p = params
    V, F = check_mesh(vertices, faces)
    if not views:
        raise InputError("texture: no usable view to texture from (see the warnings above)")
    t0 = time.perf_counter()
    phases = {}
    caster = RayCaster(V, F)
    obs = observe_faces(V, F, views, p, caster, progress)
    phases["visibility"] = time.perf_counter() - t0
    t = time.perf_counter()
    allowed = obs.visible
    rejected = 0
    if p["outlier_rejection"]:
        allowed = photo_consistent(obs.visible, obs.colour, p, obs.spread)
        rejected = int(obs.visible.sum() - allowed.sum())
    phases["outliers"] = time.perf_counter() - t
    t = time.perf_counter()
    pairs, pair_verts = face_adjacency(F)
    D = data_costs(obs.quality, allowed)
    weight = float(p["smoothness"])
    if weight < 0:
        raise InputError(f"texture.smoothness={weight}: must be >= 0")
    labels, info = alpha_expansion(D, pairs, weight, None, int(p["max_cycles"]), progress)
    phases["labelling"] = time.perf_counter() - t
    t = time.perf_counter()
    patches = label_patches(labels, pairs)
    blend = int(p["blend_views"])
    if blend < 0:
        raise InputError(f"texture.blend_views={blend}: must be >= 0 (0: all views)")
    offsets, n_samples = None, 0
    if p["seam_levelling"] and blend == 1:
        offsets, n_samples = seam_offsets(V, labels, patches, pairs, pair_verts, views, p)
    phases["levelling"] = time.perf_counter() - t
    t = time.perf_counter()
    atlas, corner_px, atlas_info = build_atlas(V, F, labels, patches, views, p, offsets)
    phases["atlas"] = time.perf_counter() - t
    t = time.perf_counter()
    blended, gains = 0, None
    every = blend_weights(obs.quality, allowed, 0)  # each allowed view of each face
    if blend != 1:
        weights = every if blend == 0 else blend_weights(obs.quality, allowed, blend)
        if p["exposure_compensation"]:
            gains = exposure_gains(obs.colour, weights)
        atlas, blended = blend_atlas(atlas, corner_px, V, F, labels, weights, views, gains)
    filled = 0
    if p["fill_unseen"] and (labels < 0).any() and (labels >= 0).any():
        g = gains if gains is not None else np.ones((len(views), 3))
        wsum = every.sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            face_colour = np.einsum("lf,lfc->fc", every, obs.colour * g[:, None, :]) / wsum[:, None]
        colour, fill = fill_unseen_colours(face_colour, labels >= 0, pairs)
        atlas, corner_px = append_colour_blocks(
            atlas, corner_px, np.flatnonzero(fill), colour[fill]
        )
        filled = int(fill.sum())
        atlas_info["atlas_height"] = int(atlas.shape[0])
    phases["blending"] = time.perf_counter() - t
    phases["total"] = time.perf_counter() - t0
    if times is not None:
        times.update(phases)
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
    }
    if offsets is not None and len(offsets):
        stats["texture.seam_offset_mean_abs"] = float(np.abs(offsets).mean())
    if blend != 1:
        stats["texture.blended_texels"] = blended
        per_face = (weights > 0).sum(axis=0)[labels >= 0]
        stats["texture.blend_views_mean"] = float(per_face.mean()) if len(per_face) else 0.0
    stats["texture.faces_filled"] = filled
    if gains is not None:
        stats["texture.exposure_gain_min"] = float(gains.min())
        stats["texture.exposure_gain_max"] = float(gains.max())
    log.info(
        "texture (mrf): %d faces, %d views, %d patches, %d seam edges, atlas %dx%d in %.1f s",
        len(F),
        len(views),
        stats["texture.patches"],
        stats["texture.seam_edges"],
        atlas.shape[1],
        atlas.shape[0],
        phases["total"],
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
        empty_color=[int(c) for c in empty_color(p)],
        method="mrf",
        stats=stats,
    )


def texture_vertex(
    vertices: np.ndarray,
    faces: np.ndarray,
    views: Sequence[TextureView],
    params,
    progress: Progress = None,
) -> TexturedMesh:
    """Vertex colours: weighted mean over the views that see each vertex (module doc).

    ``params``: the values of :data:`VERTEX_KEYS`."""
    p = params
    V, F = check_mesh(vertices, faces)
    if not views:
        raise InputError("texture: no usable view to texture from (see the warnings above)")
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
        u, v, z = project_uvz(view.K, view.cam_from_world, V)
        to_cam = camera_center(view.cam_from_world) - V
        dist = np.maximum(np.linalg.norm(to_cam, axis=1), 1e-300)
        cosang = np.einsum("ij,ij->i", vn, to_cam) / dist
        ok = points_unoccluded(u, v, z, zbuf, view.width, view.height, tol) & (cosang >= cos_max)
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
    out[:] = empty_color(p)
    out[seen] = np.clip(np.rint(num[seen] / wsum[seen, None]), 0, 255).astype(np.uint8)
    unseen = int(np.count_nonzero(~seen))
    if unseen:
        log.warning("texture: %d of %d vertices are seen by no view: empty_color", unseen, nV)
    face_seen = seen[F].all(axis=1)
    stats = {
        "texture.faces": int(len(F)),
        "texture.vertices": int(nV),
        "texture.vertices_unseen": unseen,
        "texture.faces_unseen": int(np.count_nonzero(~face_seen)),
        "texture.faces_unseen_share": float(np.mean(~face_seen)),
        "texture.views": L,
        "texture.rejected_observations": int(visible.sum() - allowed.sum()),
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
        empty_color=[int(c) for c in empty_color(p)],
        method="vertex",
        stats=stats,
    )


# ------------------------------------------------------------------------------------------
# Tasks and planners
# ------------------------------------------------------------------------------------------


def _texture(
    fn,
    params,
    mesh: TriangleMesh,
    images: list,
    model: SparseModel,
    selection: ViewSelection,
    progress,
) -> TexturedMesh:
    used = {n for n, u in zip(selection.names, np.asarray(selection.used, bool)) if u}
    views, notes = views_from_images(images, model, used)
    tm = fn(mesh.vertices, mesh.faces, views, params, progress)
    tm.units = mesh.units
    tm.notes = list(notes)
    return tm


@task("texture.mesh", version=VERSION["mrf"], reads=MRF_KEYS)
def mrf_task(
    params,
    mesh: TriangleMesh,
    images: list,
    model: SparseModel,
    selection: ViewSelection,
    progress=None,
) -> TexturedMesh:
    """The mesh textured by :func:`texture_mrf` from the used views' images."""
    return _texture(texture_mrf, params, mesh, images, model, selection, progress)


@task("texture.mesh", version=VERSION["vertex"], reads=VERTEX_KEYS)
def vertex_task(
    params,
    mesh: TriangleMesh,
    images: list,
    model: SparseModel,
    selection: ViewSelection,
    progress=None,
) -> TexturedMesh:
    """The mesh coloured by :func:`texture_vertex` from the used views' images."""
    return _texture(texture_vertex, params, mesh, images, model, selection, progress)


@task("texture.metrics", version=VERSION["metrics"])
def metrics_task(params, textured: TexturedMesh) -> Metrics:
    return Metrics(values=dict(textured.stats))


def _plan(g, fn, mode: str) -> TextureOutput:
    mesh = g.stage("mesh").mesh
    model = g.stage("sfm").model
    sel_node = g.stage("views").selection
    sel = g.value(sel_node)
    images = g.stage("ingest").images
    used = [n for n, u in zip(sel.names, np.asarray(sel.used, bool)) if u]
    missing = [n for n in used if n not in images]
    if missing:
        log.warning("texture: views %s have no ingested image; they are not used", missing)
    names = [n for n in used if n in images]
    textured = g.task(
        fn,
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
        metrics_task,
        inputs={"textured": textured},
        exports=export_metrics,
        describes="textured mesh",
    )
    return TextureOutput(textured=textured, metrics=metrics)


def plan_mrf(cfg: dict, g) -> TextureOutput:
    """``texture.mesh`` (atlas by MRF view selection) and ``texture.metrics``."""
    return _plan(g, mrf_task, "mrf")


def plan_vertex(cfg: dict, g) -> TextureOutput:
    """``texture.mesh`` (vertex colours) and ``texture.metrics``."""
    return _plan(g, vertex_task, "vertex")
