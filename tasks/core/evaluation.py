"""Metrics of dense reconstructions against ground truth (pure functions, no task wiring).

Used by ``fuse`` (``dense.metrics``) and by later stages and tests.  Inputs are numpy arrays in
the frames named by the arguments; nothing is read from or written to disk.

* :func:`similarity_from_cameras`: a model frame to the ground-truth frame by the least-squares
  similarity of the camera centres (:func:`tasks.core.geometry.umeyama`), so that distances are in
  metres even for an SfM model of arbitrary scale; :func:`model_to_world_similarity` does it for
  a :class:`~tasks.core.artifacts.SparseModel` and the dataset's known poses (the one place the
  views of the two are matched).
* :func:`sample_surface`: uniform area-weighted samples of a triangle mesh.
* :func:`visible_samples`: which samples are seen (unoccluded, facing the camera within an angle)
  by at least a number of cameras: the reconstructable part of the surface.
* :func:`mesh_distances`: point-to-surface distance and nearest face (open3d
  ``t.geometry.RaycastingScene.compute_closest_points``).
* :func:`accuracy_completeness`: accuracy (point-to-surface distances), precision and
  completeness at a threshold tau (cloud-to-sample nearest neighbours with scipy's cKDTree),
  F-score ``2 P R / (P + R)``.
* :func:`depth_errors`: AbsRel ``mean |d - d*| / d*`` and the shares within 1 % and 5 %.
* :func:`compare_images`: PSNR, SSIM and coverage of a rendered or synthesised view against
  its photo over the covered pixels; :func:`side_by_side`: render | photo | error.

Library: open3d (ray casting, closest points), scipy (k-d tree); the rest is numpy.
"""

from __future__ import annotations

import numpy as np

from tasks.core.geometry import camera_center, umeyama


def similarity_from_cameras(
    model_cam_from_world: np.ndarray, ref_cam_from_world: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray]:
    """``(s, R, t)`` with ``x_ref ~ s R x_model + t`` from (N, 3, 4) poses of the same views.

    Views with a NaN pose in either set are ignored; at least 3 are needed.
    """
    a = np.asarray(model_cam_from_world, np.float64)
    b = np.asarray(ref_cam_from_world, np.float64)
    ok = np.isfinite(a).all(axis=(1, 2)) & np.isfinite(b).all(axis=(1, 2))
    if ok.sum() < 3:
        raise ValueError(f"similarity_from_cameras: {int(ok.sum())} common poses, need 3")
    return umeyama(camera_center(a[ok]), camera_center(b[ok]))


def model_to_world_similarity(model, meta) -> tuple[float, np.ndarray, np.ndarray]:
    """``(s, R, t)`` with ``x_world ~ s R x_model + t``: a model frame to the dataset's frame.

    ``model``: a :class:`~tasks.core.artifacts.SparseModel` (``names``, ``registered``,
    ``cam_from_world``); ``meta``: a :class:`~tasks.core.artifacts.DatasetMeta` with known poses
    (``names``, ``cam_from_world`` in the frame of the ground truth / region of interest).  The
    views are matched by name; the registered model views whose pose is known on both sides
    (finite) give the least-squares similarity of the camera centres
    (:func:`similarity_from_cameras`).  Raises ValueError when fewer than 3 views have both.
    Whether to align at all (``meta.poses_known``, ``model.metric``) is the caller's choice.
    """
    names = list(model.names)
    by_name = {n: i for i, n in enumerate(meta.names)}
    ref = np.full((len(names), 3, 4), np.nan)
    for i, n in enumerate(names):
        if n in by_name:
            ref[i] = meta.cam_from_world[by_name[n]]
    reg = np.asarray(model.registered, bool).reshape(-1)
    cams = np.where(reg[:, None, None], np.asarray(model.cam_from_world, np.float64), np.nan)
    return similarity_from_cameras(cams, ref)


def apply_similarity(points: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 3) ``s R x + t``."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    return s * pts @ np.ascontiguousarray(np.asarray(R).T) + np.asarray(t)


def in_box(points: np.ndarray, lo, hi, margin: float = 0.0) -> np.ndarray:
    """(N,) bool: points (N, 3) inside the axis-aligned box [lo - margin, hi + margin]."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    lo = np.asarray(lo, np.float64) - margin
    hi = np.asarray(hi, np.float64) + margin
    return np.all((pts >= lo) & (pts <= hi), axis=1)


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, spacing: float, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Uniform random samples, about one per ``spacing``^2 of area.

    Returns ``(points (S, 3), face_index (S,), face_normals (S, 3))`` (normals follow the
    faces' winding).
    """
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    total = float(area.sum())
    n = max(1, int(round(total / float(spacing) ** 2)))
    rng = np.random.default_rng(seed)
    face = rng.choice(len(F), size=n, p=area / total)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    pts = (
        (1 - r1)[:, None] * a[face]
        + (r1 * (1 - r2))[:, None] * b[face]
        + (r1 * r2)[:, None] * c[face]
    )
    nrm = cross[face] / np.maximum(np.linalg.norm(cross[face], axis=1, keepdims=True), 1e-300)
    return pts, face.astype(np.int64), nrm


def _raycasting_scene(vertices, faces):
    from tasks.core.o3d import import_open3d

    o3d = import_open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(vertices, np.float32)),
        o3d.core.Tensor(np.asarray(faces, np.uint32)),
    )
    return o3d, scene


def visible_samples(
    points: np.ndarray,
    normals: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    cameras: list,
    max_angle_deg: float = 80.0,
    min_views: int = 2,
) -> np.ndarray:
    """(S,) bool: samples seen by at least ``min_views`` cameras.

    ``cameras``: ``[(K (3, 3), cam_from_world (3, 4), width, height), ...]`` in the frame of the
    mesh.  Seen: inside the image, in front, the angle between the sample's normal (either
    side: the mesh may be two-sided) and the direction to the camera below ``max_angle_deg``,
    and no other surface in between (open3d ray casting).
    """
    pts = np.asarray(points, np.float64)
    nrm = np.asarray(normals, np.float64)
    o3d, scene = _raycasting_scene(vertices, faces)
    count = np.zeros(len(pts), np.int32)
    cos_max = np.cos(np.radians(max_angle_deg))
    for K, pose, w, h in cameras:
        pose = np.asarray(pose, np.float64)
        c = camera_center(pose)
        xc = pts @ np.ascontiguousarray(pose[:, :3].T) + pose[:, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = xc @ np.ascontiguousarray(np.asarray(K, np.float64).T)
            u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        to_cam = c - pts
        dist = np.linalg.norm(to_cam, axis=1)
        cosang = np.abs(np.einsum("ij,ij->i", nrm, to_cam)) / np.maximum(dist, 1e-300)
        cand = (xc[:, 2] > 0) & (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
        cand &= cosang >= cos_max
        idx = np.flatnonzero(cand)
        if len(idx) == 0:
            continue
        d = -to_cam[idx] / dist[idx, None]
        rays = np.hstack([np.broadcast_to(c, (len(idx), 3)), d]).astype(np.float32)
        t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        tol = np.maximum(1e-3, 1e-3 * dist[idx])
        count[idx[t_hit >= dist[idx] - tol]] += 1
    return count >= int(min_views)


def mesh_distances(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(N,) distance of each point to the mesh surface and (N,) index of the nearest face."""
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    if len(pts) == 0:
        return np.zeros(0), np.zeros(0, np.int64)
    o3d, scene = _raycasting_scene(vertices, faces)
    res = scene.compute_closest_points(o3d.core.Tensor(pts))
    closest = res["points"].numpy().astype(np.float64)
    face = res["primitive_ids"].numpy().astype(np.int64)
    return np.linalg.norm(closest - pts, axis=1), face


def nearest_distances(query: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    """(Q,) distance of each query point to its nearest point of ``cloud`` (inf if empty)."""
    from scipy.spatial import cKDTree

    q = np.asarray(query, np.float64).reshape(-1, 3)
    c = np.asarray(cloud, np.float64).reshape(-1, 3)
    if len(c) == 0:
        return np.full(len(q), np.inf)
    d, _ = cKDTree(c).query(q, k=1, workers=1)
    return d


def fscore(precision: float, recall: float) -> float:
    """Harmonic mean; 0 when both are 0."""
    if precision + recall <= 0:
        return 0.0
    return float(2 * precision * recall / (precision + recall))


def accuracy_completeness(
    point_dist: np.ndarray, sample_dist: np.ndarray, tau: float
) -> dict[str, float]:
    """Summary of point-to-surface (``point_dist``) and sample-to-cloud (``sample_dist``) distances.

    Returns ``accuracy_median``, ``accuracy_mean`` (of the points), ``precision`` (share of
    points within tau), ``completeness`` (share of samples within tau), ``fscore``; NaN where
    there is nothing to measure.
    """
    pd = np.asarray(point_dist, np.float64)
    sd = np.asarray(sample_dist, np.float64)
    out = {
        "accuracy_median": float(np.median(pd)) if len(pd) else float("nan"),
        "accuracy_mean": float(np.mean(pd)) if len(pd) else float("nan"),
        "precision": float(np.mean(pd <= tau)) if len(pd) else float("nan"),
        "completeness": float(np.mean(sd <= tau)) if len(sd) else float("nan"),
    }
    if len(pd) and len(sd):
        out["fscore"] = fscore(out["precision"], out["completeness"])
    else:
        out["fscore"] = float("nan")
    return out


def depth_errors(depth: np.ndarray, depth_gt: np.ndarray) -> dict[str, float]:
    """AbsRel and shares within 1 % / 5 % over pixels where both (H, W) maps are finite > 0."""
    d = np.asarray(depth, np.float64)
    g = np.asarray(depth_gt, np.float64)
    ok = np.isfinite(d) & np.isfinite(g) & (g > 0)
    if not ok.any():
        return {
            "absrel": float("nan"),
            "within_1pct": float("nan"),
            "within_5pct": float("nan"),
            "pixels": 0,
        }
    rel = np.abs(d[ok] - g[ok]) / g[ok]
    return {
        "absrel": float(rel.mean()),
        "within_1pct": float(np.mean(rel < 0.01)),
        "within_5pct": float(np.mean(rel < 0.05)),
        "pixels": int(ok.sum()),
    }


def cloud_metrics(
    points_gt_frame: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    face_object: np.ndarray,
    object_names: list,
    cameras: list,
    tau: float = 0.005,
    roi: tuple | None = None,
    spacing: float = 0.0015,
    max_angle_deg: float = 80.0,
    min_views: int = 2,
    textureless: list | None = None,
    seed: int = 0,
) -> dict[str, float]:
    """Accuracy / completeness / F-score of a cloud against a ground-truth mesh (metres).

    The evaluated region is the box ``roi = (lo, hi)`` (all of the mesh when None): points
    outside it are not scored (their distance is to the whole mesh), and the reference surface
    is made of the faces entirely inside it (for the built-in scene: the table and the objects;
    the room's floor and walls cross the box with large faces and are not part of it),
    (when no face lies entirely inside, the samples of all faces that fall inside the box),
    restricted to what ``cameras`` see (:func:`visible_samples`, at least ``min_views`` views
    within ``max_angle_deg``).  Per object (``face_object`` indexes ``object_names``, -1 elsewhere):
    precision over the points whose nearest face is the object's, completeness over its
    samples.  ``textured``: everything but the objects named in ``textureless``.

    Returns flat names: ``points``, ``points_in_roi``, ``accuracy_median_m``,
    ``accuracy_mean_m``, ``precision``, ``completeness``, ``fscore``, ``<object>.*``,
    ``textured.*``.
    """
    pts = np.asarray(points_gt_frame, np.float64).reshape(-1, 3)
    face_object = np.asarray(face_object, np.int64)
    out: dict[str, float] = {"points": int(len(pts)), "tau_m": float(tau)}
    keep = in_box(pts, *roi) if roi is not None else np.ones(len(pts), bool)
    pts = pts[keep]
    out["points_in_roi"] = int(len(pts))
    ref_faces = np.arange(len(faces))
    if roi is not None:  # the faces entirely inside the box
        corners = np.asarray(vertices, np.float64)[np.asarray(faces).reshape(-1)]
        ref_faces = np.flatnonzero(np.all(in_box(corners, *roi, 1e-6).reshape(-1, 3), axis=1))
        if len(ref_faces) == 0:  # no face fits: the samples inside the box instead
            ref_faces = np.arange(len(faces))
    s_pts, s_face, s_nrm = sample_surface(vertices, np.asarray(faces)[ref_faces], spacing, seed)
    s_face = ref_faces[s_face]
    if roi is not None:
        inside = in_box(s_pts, *roi)
        s_pts, s_face, s_nrm = s_pts[inside], s_face[inside], s_nrm[inside]
    vis = visible_samples(s_pts, s_nrm, vertices, faces, cameras, max_angle_deg, min_views)
    s_pts, s_face = s_pts[vis], s_face[vis]
    out["gt_samples"] = int(len(s_pts))
    p_dist, p_face = mesh_distances(pts, vertices, faces)
    s_dist = nearest_distances(s_pts, pts)
    p_obj = face_object[p_face] if len(p_face) else np.zeros(0, np.int64)
    s_obj = face_object[s_face]
    summary = accuracy_completeness(p_dist, s_dist, tau)
    out.update(
        accuracy_median_m=summary["accuracy_median"],
        accuracy_mean_m=summary["accuracy_mean"],
        precision=summary["precision"],
        completeness=summary["completeness"],
        fscore=summary["fscore"],
    )
    for k, name in enumerate(object_names):
        r = accuracy_completeness(p_dist[p_obj == k], s_dist[s_obj == k], tau)
        out[f"{name}.completeness"] = r["completeness"]
        out[f"{name}.precision"] = r["precision"]
        out[f"{name}.fscore"] = r["fscore"]
        out[f"{name}.accuracy_median_m"] = r["accuracy_median"]
    bad = [k for k, n in enumerate(object_names) if n in set(textureless or [])]
    p_tex = ~np.isin(p_obj, bad)
    s_tex = ~np.isin(s_obj, bad)
    r = accuracy_completeness(p_dist[p_tex], s_dist[s_tex], tau)
    out["textured.accuracy_median_m"] = r["accuracy_median"]
    out["textured.accuracy_mean_m"] = r["accuracy_mean"]
    out["textured.precision"] = r["precision"]
    out["textured.completeness"] = r["completeness"]
    out["textured.fscore"] = r["fscore"]
    return out


def registered_cameras(model, meta) -> list:
    """``[(K, cam_from_world, width, height)]``: the dataset's true cameras of the views the
    model registered (what :func:`cloud_metrics` takes as ``cameras``)."""
    reg = np.flatnonzero(np.asarray(model.registered, bool))
    return [
        (meta.K[i], meta.cam_from_world[i], int(model.width[i]), int(model.height[i])) for i in reg
    ]


def score_against_ground_truth(
    points_gt_frame: np.ndarray, meta, cameras: list, params, seed: int = 0
) -> dict[str, float]:
    """:func:`cloud_metrics` of (N, 3) points (ground-truth frame) against the ground-truth mesh
    of ``meta`` (a DatasetMeta of a synthetic scene), with its objects, its textureless ones
    and its region of interest.  ``params``: ``tau_m``, ``eval_spacing_m``,
    ``eval_max_angle_deg``, ``eval_min_views`` (a stage's evaluation values)."""
    box = None
    if meta.roi_min is not None and meta.roi_max is not None:
        box = (np.asarray(meta.roi_min, np.float64), np.asarray(meta.roi_max, np.float64))
    return cloud_metrics(
        points_gt_frame,
        meta.gt_vertices,
        meta.gt_faces,
        meta.gt_face_object,
        [o.get("name", f"object{k}") for k, o in enumerate(meta.gt_objects)],
        cameras,
        tau=float(params["tau_m"]),
        roi=box,
        spacing=float(params["eval_spacing_m"]),
        max_angle_deg=float(params["eval_max_angle_deg"]),
        min_views=int(params["eval_min_views"]),
        textureless=[o["name"] for o in meta.gt_objects if o.get("textureless")],
        seed=seed,
    )


def psnr_db(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """10 log10(255^2 / MSE) of 8-bit images ``a`` and ``b`` ((H, W, 3)) over the RGB values
    of the ``mask`` (H, W) pixels (all: None); inf where they are equal there."""
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2
    mse = float(np.mean(d if mask is None else d[np.asarray(mask, bool)]))
    return float("inf") if mse == 0 else float(10.0 * np.log10(255.0**2 / mse))


# the error picture's colour of a pixel the render does not cover (side_by_side); a covered
# pixel's error is grey, so the covered mask can be read back from the picture
UNCOVERED_RGB = (0, 0, 96)


def compare_images(
    render: np.ndarray, photo: np.ndarray, covered: np.ndarray, ssim_window: int = 7
) -> dict:
    """PSNR (dB), mean SSIM and coverage of ``render`` vs ``photo`` ((H, W, 3) uint8).

    PSNR = 10 log10(255^2 / MSE) over the RGB values of the ``covered`` (H, W) pixels; SSIM:
    ``skimage.metrics.structural_similarity`` (RGB, ``ssim_window`` windows, data range 255)
    of the photo and the render with its uncovered pixels filled with the photo's, averaged
    over the covered pixels; coverage: the covered share of the image.
    """
    from skimage.metrics import structural_similarity

    r = np.asarray(render, np.float64)
    ph = np.asarray(photo, np.float64)
    if r.shape != ph.shape:
        raise ValueError(f"{render.shape=} but the photo is {photo.shape}")
    n = int(covered.sum())
    out = {"coverage": float(covered.mean()), "pixels": n}
    if n == 0:
        out.update(psnr_db=float("nan"), ssim=float("nan"))
        return out
    out["psnr_db"] = psnr_db(r, ph, covered)
    filled = np.where(covered[..., None], r, ph)
    _, smap = structural_similarity(
        ph, filled, channel_axis=2, data_range=255.0, win_size=int(ssim_window), full=True
    )
    out["ssim"] = float(smap[covered].mean())
    return out


def side_by_side(
    render: np.ndarray, photo: np.ndarray, covered: np.ndarray, gain: float = 4.0
) -> np.ndarray:
    """(H, 3 W, 3) uint8: render | photo | error (|render - photo| x gain, grey; uncovered blue)."""
    err = np.abs(render.astype(np.float32) - photo.astype(np.float32)).mean(axis=2) * gain
    err = np.clip(np.rint(err), 0, 255).astype(np.uint8)
    err_rgb = np.repeat(err[..., None], 3, axis=2)
    err_rgb[~covered] = UNCOVERED_RGB
    return np.concatenate([render, photo, err_rgb], axis=1)
