"""``depth_camera``: filter depth-camera frames and register them to the reconstruction frame.

Reads
    * the dataset's depth frames: ``dataset=rgbd``'s :class:`~tasks.dataset_rgbd.DepthFrame`
      (``depth_frames``) or the built-in scene's :class:`~tasks.scene.RenderedView`
      (``renders``: ``depth_camera_mm`` (Hd, Wd) uint16 mm, ``K_depth``, ``cam_from_world``);
    * when ``sfm`` is configured, its :class:`~tasks.artifacts.SparseModel` (points, their
      observations, K and poses of the colour cameras; arbitrary units unless ``metric``);
    * the ingest :class:`~tasks.artifacts.DatasetMeta` (ground-truth poses and mesh, for
      ``scale.rel_error`` and ``depth_camera.metrics``).

Writes (per frame ``<name>``)
    * ``depth_camera.filter[<name>]``: the filtered frame, a
      :class:`~tasks.artifacts.DepthMap` in the depth camera's own metric frame (``units="m"``,
      ``cam_from_world`` the frame's known metric pose or NaN, normals in the camera frame);
      it depends on the frame and the filter keys only, so it stays cached when SfM changes;
    * ``depth_camera.register[<name>]``: a :class:`FrameRegistration`, the similarity
      ``X_model = s R X_depth + t`` (``X_depth`` metres in the depth camera frame);
    * ``depth_camera.scale``: :class:`~tasks.artifacts.Metrics` ``scale.model_to_m`` (metres per
      model unit, from all frames: weighted median then Huber IRLS on log s), ``scale.frames``,
      ``scale.spread`` and, when the dataset has metric ground-truth poses and the model is not
      metric, ``scale.true_model_to_m`` (Umeyama similarity of the SfM camera centres to the
      ground-truth ones) and ``scale.rel_error`` = |estimated / true - 1| (true = 1 when
      ``registration=sfm`` is run on a metric model, e.g. ``sfm=known_poses``: a check);
    * ``depth_camera.frame[<name>]``: the frame as a :class:`~tasks.artifacts.DepthMap` in the
      model frame: ``depth_z_m`` in model units (z_m / model_to_m), K of the depth grid and
      ``cam_from_world`` in the model frame (empty depth where the frame is not registered);
      without SfM it does not read the scale task (the frames' own poses are the metric model
      frame), so appending frames to a sequence leaves the earlier frames cached;
    * ``depth_camera.metrics`` (built-in scene): accuracy / completeness / F-score per object of
      the frames' points against the ground-truth mesh (``tasks.evaluate.cloud_metrics``).

Registration (``registration``)
    * ``known``: the frame's own pose (dataset trajectory, built-in scene) is the model frame;
      used by ``auto`` when no SfM is configured, or with the SfM pose (s = 1) when the SfM
      model is metric (known poses); colour and depth camera share the pose (identity
      extrinsics, as in the data sets and the built-in scene).
    * ``sfm`` (``auto`` with a non-metric SfM model): correspondences are the SfM observations
      of the frame's view whose pixel (mapped to the depth grid by ``K_depth K_colour^-1``,
      same centre and orientation) has depth (bilinear over 4 valid neighbours); RANSAC over
      3-point Umeyama similarities with the residual measured in the depth frame (metres,
      threshold ``max(ransac_min_m, ransac_rel * z)``), refit on the inliers, then point-to-plane
      ICP of the view's SfM points (mapped into the depth frame) against the frame's dense
      points and normals refines R, t at fixed s (open3d ``pipelines.registration`` with a
      Tukey kernel).  Each frame gives its own s; the scale task combines them and the output
      maps use the combined s, with t re-centred on the inliers' centroid.

Measured (built-in scene, 12 views, 320x240 simulated depth camera, default params):
``sfm=colmap`` (arbitrary units) scale error 0.028 % (per-frame scales within 0.1 %);
``sfm=known_poses`` with ``registration=sfm`` as a check 0.021 %; the frames' cloud scores
F 0.93 at 5 mm (precision 0.99, completeness 0.88, median accuracy 0.6 mm).  On
livingroom1_micro (20 frames, stride 3, ``sfm=colmap``) the scale differs by 1.15 % from the
one implied by Open3D's *estimated* trajectory (not ground truth; short camera baseline).

Filtering (hand-written numpy): range limits ``[depth_min_m, depth_max_m]``; flying-pixel
removal (a pixel is dropped when any valid 8-neighbour differs by more than
``max(flying_jump_rel * z, flying_jump_min_m)``, i.e. at depth discontinuities, and when fewer
than ``min_neighbors`` neighbours are valid); then an edge-preserving bilateral filter over
valid pixels (spatial sigma ``bilateral_sigma_px``, range sigma ``bilateral_sigma_rel * z``,
radius ``bilateral_radius``), which keeps steps (weights across them vanish) and averages noise
on smooth surfaces.  Normals from central differences of the back-projected points.
Library: open3d (point-to-plane ICP, via ``tasks._o3d``), ``tasks.evaluate`` (GT metrics);
hand-written: the filters, correspondences, RANSAC, scale combination; Umeyama from
:mod:`tasks.geometry`.  Shapes: depth (H, W) float32, K (3, 3), poses (3, 4), points (N, 3).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tasks._config import configured, schema, with_defaults
from tasks.artifacts import Artifact, DatasetMeta, DepthMap, InputError, Metrics, SparseModel
from tasks.geometry import compose, umeyama

log = logging.getLogger(__name__)
VERSION = {"filter": "1", "register": "1", "scale": "2", "frame": "1", "metrics": "1"}

DEFAULT_PARAMS: dict = {
    # --- filter (depth_camera.filter: per frame, independent of SfM) ---
    "depth_min_m": 0.3,  # closer measurements are dropped (structured light: ~0.4 m)
    "depth_max_m": 4.0,  # farther ones too (noise grows with z^2)
    "flying_jump_rel": 0.04,  # neighbour depth jump (relative to z) that marks a discontinuity
    "flying_jump_min_m": 0.01,  # ... but at least this many metres
    "min_neighbors": 3,  # of 8: fewer valid neighbours drops a pixel (isolated speckle)
    "bilateral_radius": 2,  # window half-size, pixels (0: no smoothing)
    "bilateral_sigma_px": 1.5,  # spatial sigma, pixels
    "bilateral_sigma_rel": 0.01,  # range sigma relative to z (depth noise is ~0.2-0.5 % of z)
    # --- registration (depth_camera.register) ---
    "registration": "auto",  # auto | known (frame poses) | sfm (estimate from the SfM points)
    "min_correspondences": 12,  # fewer SfM observations with depth: the frame is not registered
    "ransac_iterations": 500,
    "ransac_min_m": 0.01,  # inlier threshold in the depth frame, metres ...
    "ransac_rel": 0.02,  # ... or this share of the depth, whichever is larger
    "icp": True,  # point-to-plane ICP refinement of R, t after RANSAC
    "icp_max_dist_m": 0.03,  # ICP correspondence distance, metres
    "icp_iterations": 30,
    "seed": 0,  # RANSAC sampling
    # --- scale (depth_camera.scale) ---
    "scale_huber": 0.01,  # Huber threshold on log(s_i) of the IRLS combination (1 %)
    # --- evaluation (depth_camera.metrics, built-in scene) ---
    "tau_m": 0.005,  # distance threshold of precision / completeness / F-score
    "eval_spacing_m": 0.0025,
    "eval_stride": 2,  # use every n-th pixel of each frame for the evaluation cloud
}
_KEYS = list(DEFAULT_PARAMS)
FILTER_KEYS = _KEYS[: _KEYS.index("registration")]
REGISTER_KEYS = _KEYS[_KEYS.index("registration") : _KEYS.index("scale_huber")]
SCALE_KEYS = ["scale_huber"]
EVAL_KEYS = ["tau_m", "eval_spacing_m", "eval_stride"]

DepthCameraConfig = schema(
    "DepthCameraConfig", "tasks.depth_camera:plan_depth_camera", DEFAULT_PARAMS
)
CONFIGS = {("depth_camera", "default"): DepthCameraConfig}


def _empty(*shape, dtype=np.float64):
    return field(default_factory=lambda: np.zeros(shape, dtype=dtype))


@dataclass
class FrameRegistration(Artifact):
    """``X_model = scale * R @ X_depth + t`` for one depth frame (X_depth: metres)."""

    name: str
    ok: bool = False
    mode: str = ""  # known | sfm
    problem: str = ""
    scale: float = float("nan")  # model units per metre (this frame's own estimate)
    R: np.ndarray = _empty(3, 3)
    t: np.ndarray = _empty(3)
    centroid_depth_m: np.ndarray = _empty(3)  # inliers' centroid, depth frame (metres)
    centroid_model: np.ndarray = _empty(3)  # the same point in the model frame
    n_correspondences: int = 0
    n_inliers: int = 0
    inlier_rmse_m: float = float("nan")
    icp_fitness: float = float("nan")
    icp_rmse_m: float = float("nan")


def resolve_params(params: dict | None) -> dict:
    out = with_defaults(DEFAULT_PARAMS, params, "depth_camera")
    if out["registration"] not in ("auto", "known", "sfm"):
        raise InputError(f"depth_camera.registration={out['registration']!r}: auto|known|sfm")
    return out


# ------------------------------------------------------------------------------ filtering


def _shift(a: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """``out[v, u] = a[v + dy, u + dx]``, NaN outside."""
    h, w = a.shape[:2]
    out = np.full_like(a, np.nan)
    ys, yd = (slice(dy, h), slice(0, h - dy)) if dy >= 0 else (slice(0, h + dy), slice(-dy, h))
    xs, xd = (slice(dx, w), slice(0, w - dx)) if dx >= 0 else (slice(0, w + dx), slice(-dx, w))
    out[yd, xd] = a[ys, xs]
    return out


_NEIGHBOURS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]


def remove_flying_pixels(z: np.ndarray, jump_rel: float, jump_min_m: float, min_nb: int):
    """(H, W) z-depth (NaN missing) with pixels at depth discontinuities and speckle removed."""
    z = np.asarray(z, np.float32)
    valid = np.isfinite(z)
    thr = np.maximum(jump_rel * z, jump_min_m)
    bad = np.zeros(z.shape, bool)
    count = np.zeros(z.shape, np.int32)
    for dy, dx in _NEIGHBOURS:
        nb = _shift(z, dy, dx)
        ok = np.isfinite(nb)
        count += ok
        with np.errstate(invalid="ignore"):
            bad |= ok & (np.abs(nb - z) > thr)
    out = z.copy()
    out[~valid | bad | (count < min_nb)] = np.nan
    return out


def bilateral_depth(z: np.ndarray, radius: int, sigma_px: float, sigma_rel: float) -> np.ndarray:
    """Edge-preserving smoothing of (H, W) z-depth over valid pixels (range sigma ~ z)."""
    z = np.asarray(z, np.float32)
    if radius <= 0:
        return z.copy()
    valid = np.isfinite(z)
    zz = np.where(valid, z, 0.0).astype(np.float32)
    num = np.zeros_like(zz)
    den = np.zeros_like(zz)
    inv_r = 1.0 / np.maximum(sigma_rel * zz, 1e-6)
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            ws = math.exp(-(dx * dx + dy * dy) / (2.0 * sigma_px**2))
            nb = _shift(z, dy, dx)
            ok = np.isfinite(nb)
            nbz = np.where(ok, nb, 0.0)
            w = ws * np.exp(-0.5 * ((nbz - zz) * inv_r) ** 2) * ok
            num += w * nbz
            den += w
    out = np.where(valid & (den > 0), num / np.maximum(den, 1e-12), np.nan)
    return out.astype(np.float32)


def camera_points(z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) points in the camera frame of (H, W) z-depth (NaN where missing)."""
    h, w = z.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z.astype(np.float64)], axis=-1)


def depth_normals(z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 unit normals (camera frame, facing the camera), NaN where unknown."""
    P = camera_points(z, K)
    du = _shift(P, 0, 1) - _shift(P, 0, -1)
    dv = _shift(P, 1, 0) - _shift(P, -1, 0)
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm
        flip = np.einsum("hwc,hwc->hw", n, P) > 0
    n[flip] *= -1
    return n.astype(np.float32)


def filter_depth(z: np.ndarray, params: dict) -> np.ndarray:
    """Range limits, flying-pixel removal, bilateral smoothing of (H, W) metres (NaN missing)."""
    p = {**DEFAULT_PARAMS, **params}
    z = np.array(z, np.float32, copy=True)
    with np.errstate(invalid="ignore"):
        z[~(z >= p["depth_min_m"]) | ~(z <= p["depth_max_m"])] = np.nan
    z = remove_flying_pixels(z, p["flying_jump_rel"], p["flying_jump_min_m"], p["min_neighbors"])
    return bilateral_depth(
        z, int(p["bilateral_radius"]), p["bilateral_sigma_px"], p["bilateral_sigma_rel"]
    )


def frame_inputs(frame) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    """``(name, depth_m (H, W) float32 NaN missing, K (3, 3), cam_from_world (3, 4) or NaN)``.

    ``frame``: a :class:`~tasks.dataset_rgbd.DepthFrame`, a rendered view of the built-in
    scene (``depth_camera_mm``) or a :class:`~tasks.artifacts.DepthMap` (metres).
    """
    if hasattr(frame, "depth_camera_mm"):
        mm = np.asarray(frame.depth_camera_mm)
        z = mm.astype(np.float32) / 1000.0
        z[mm == 0] = np.nan
        return frame.name, z, np.asarray(frame.K_depth, np.float64), frame.cam_from_world
    if hasattr(frame, "depth_raw"):
        return frame.name, frame.depth_m, np.asarray(frame.K, np.float64), frame.cam_from_world
    z = np.asarray(frame.depth_z_m, np.float32)
    return frame.name, z, np.asarray(frame.K, np.float64), frame.cam_from_world


def filter_task(params: dict, frame) -> DepthMap:
    """Task ``depth_camera.filter``: one frame, filtered, in its own metric frame."""
    name, z, K, pose = frame_inputs(frame)
    zf = filter_depth(z, params)
    valid = np.isfinite(zf)
    log.debug("%s: %.1f %% of pixels kept", name, 100 * valid.mean())
    return DepthMap(
        name=name,
        depth_z_m=zf,
        confidence=valid.astype(np.float32),
        normals_cam=depth_normals(zf, K),
        K=K,
        cam_from_world=np.asarray(pose, np.float64).reshape(3, 4),
        sources=[name],
        units="m",
        method="depth_camera",
    )


# ------------------------------------------------------------------------------ registration


def bilinear_depth(z: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N,) depth at (N, 2) sub-pixel positions; NaN unless all 4 neighbours are valid."""
    h, w = z.shape
    u, v = uv[:, 0], uv[:, 1]
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    inside = (u0 >= 0) & (v0 >= 0) & (u0 + 1 < w) & (v0 + 1 < h)
    out = np.full(len(uv), np.nan)
    i = np.flatnonzero(inside)
    a, b = u[i] - u0[i], v[i] - v0[i]
    z00, z01 = z[v0[i], u0[i]], z[v0[i], u0[i] + 1]
    z10, z11 = z[v0[i] + 1, u0[i]], z[v0[i] + 1, u0[i] + 1]
    out[i] = (1 - b) * ((1 - a) * z00 + a * z01) + b * ((1 - a) * z10 + a * z11)
    return out


def ransac_similarity(
    src: np.ndarray,
    dst: np.ndarray,
    threshold: np.ndarray,
    iterations: int = 500,
    seed: int = 0,
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Robust ``dst ~ s R src + t`` from (N, 3) correspondences.

    The residual of a correspondence is measured in the frame of ``src``:
    ``|R^T (dst - t) / s - src|`` against ``threshold`` (scalar or (N,)), so that it does not
    depend on the unknown units of ``dst``.  Minimal samples of 3, the best consensus is refit
    by :func:`tasks.geometry.umeyama` on its inliers twice.  Returns ``(s, R, t, inliers)``;
    raises ValueError with fewer than 3 non-degenerate correspondences.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    n = len(src)
    if n < 3:
        raise ValueError(f"{n} correspondences, need 3")
    thr = np.broadcast_to(np.asarray(threshold, np.float64), (n,))
    rng = np.random.default_rng(seed)

    def residual(s, R, t):
        back = (dst - t) @ R / s
        return np.linalg.norm(back - src, axis=1)

    best, best_count = None, -1
    scale_src = np.linalg.norm(src - src.mean(0), axis=1).mean() + 1e-12
    for _ in range(int(iterations)):
        idx = rng.choice(n, 3, replace=False)
        a = src[idx]
        area = np.linalg.norm(np.cross(a[1] - a[0], a[2] - a[0]))
        if area < 1e-4 * scale_src**2:
            continue
        try:
            s, R, t = umeyama(a, dst[idx])
        except (ValueError, np.linalg.LinAlgError):
            continue
        if not (s > 0 and np.isfinite(s)):
            continue
        inl = residual(s, R, t) < thr
        c = int(inl.sum())
        if c > best_count:
            best, best_count = inl, c
    if best is None or best_count < 3:
        raise ValueError("no non-degenerate sample of 3 correspondences")
    inl = best
    for _ in range(3):
        s, R, t = umeyama(src[inl], dst[inl])
        new = residual(s, R, t) < thr
        if new.sum() < 3 or np.array_equal(new, inl):
            break
        inl = new
    s, R, t = umeyama(src[inl], dst[inl])
    return s, R, t, inl


def icp_refine(src_pts_depth, target_pts, target_normals, max_dist, iterations):
    """Point-to-plane ICP (open3d, Tukey kernel) of sparse points onto a dense cloud.

    Returns ``(T (4, 4) mapping source to target, fitness, inlier_rmse)``.
    """
    from tasks._o3d import import_open3d

    o3d = import_open3d()
    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(src_pts_depth, np.float64)))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(target_pts, np.float64)))
    tgt.normals = o3d.utility.Vector3dVector(np.asarray(target_normals, np.float64))
    est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=max_dist / 2))
    res = reg.registration_icp(
        src,
        tgt,
        max_dist,
        np.eye(4),
        est,
        reg.ICPConvergenceCriteria(max_iteration=int(iterations)),
    )
    return np.asarray(res.transformation), float(res.fitness), float(res.inlier_rmse)


def sfm_correspondences(depth: DepthMap, model: SparseModel, view: int):
    """SfM observations of ``view`` with depth: ``(X_depth (N, 3) m, X_model (N, 3), z (N,))``."""
    sel = np.asarray(model.obs_view) == view
    uv = np.asarray(model.obs_uv, np.float64)[sel]
    X = np.asarray(model.points_xyz, np.float64)[np.asarray(model.obs_point)[sel]]
    Kc = np.asarray(model.K[view], np.float64)
    Kd = np.asarray(depth.K, np.float64)
    H = Kd @ np.linalg.inv(Kc)
    uvd = np.hstack([uv, np.ones((len(uv), 1))]) @ H.T
    uvd = uvd[:, :2] / uvd[:, 2:3]
    z = bilinear_depth(np.asarray(depth.depth_z_m, np.float64), uvd)
    ok = np.isfinite(z) & np.isfinite(X).all(axis=1)
    uvd, z, X = uvd[ok], z[ok], X[ok]
    Xd = np.stack(
        [(uvd[:, 0] - Kd[0, 2]) / Kd[0, 0] * z, (uvd[:, 1] - Kd[1, 2]) / Kd[1, 1] * z, z], axis=1
    )
    return Xd, X, z


def register_frame(depth: DepthMap, model: SparseModel | None, params: dict) -> FrameRegistration:
    """The similarity from the filtered frame's metric camera frame to the model frame."""
    p = {**DEFAULT_PARAMS, **params}
    name = depth.name
    mode = p["registration"]
    view = None
    if model is not None:
        names = list(model.names)
        view = names.index(name) if name in names else None
    if mode == "auto":
        mode = "sfm" if (model is not None and not model.metric) else "known"

    def fail(problem):
        log.warning("depth_camera: frame %s not registered: %s", name, problem)
        return FrameRegistration(name=name, ok=False, mode=mode, problem=problem)

    if mode == "known":
        if model is not None:
            if not model.metric:
                raise InputError(
                    f"depth_camera.registration=known but the SfM model of {name} is not metric:"
                    " use registration=sfm (or auto)"
                )
            if view is None or not model.registered[view]:
                return fail("view not in the SfM model")
            pose = np.asarray(model.cam_from_world[view], np.float64)
        else:
            pose = np.asarray(depth.cam_from_world, np.float64)
            if not np.isfinite(pose).all():
                raise InputError(
                    f"depth_camera: frame {name} has no pose: give the dataset a trajectory "
                    "(dataset.trajectory) or configure sfm to register the frames"
                )
        R, t = pose[:, :3].T, -pose[:, :3].T @ pose[:, 3]
        c = np.nanmedian(camera_points(np.asarray(depth.depth_z_m), depth.K).reshape(-1, 3), 0)
        c = np.nan_to_num(c)
        return FrameRegistration(
            name=name,
            ok=True,
            mode="known",
            scale=1.0,
            R=R,
            t=t,
            centroid_depth_m=c,
            centroid_model=R @ c + t,
        )

    if model is None:
        raise InputError("depth_camera.registration=sfm needs an sfm stage (set sfm=colmap)")
    if view is None or not bool(model.registered[view]):
        return fail("view not in the SfM model")
    Xd, X, z = sfm_correspondences(depth, model, view)
    if len(Xd) < int(p["min_correspondences"]):
        return fail(f"{len(Xd)} SfM observations with depth (< {p['min_correspondences']})")
    thr = np.maximum(float(p["ransac_min_m"]), float(p["ransac_rel"]) * z)
    try:
        s, R, t, inl = ransac_similarity(Xd, X, thr, int(p["ransac_iterations"]), int(p["seed"]))
    except ValueError as exc:
        return fail(str(exc))
    if inl.sum() < int(p["min_correspondences"]):
        return fail(f"{int(inl.sum())} RANSAC inliers of {len(Xd)}")
    back = (X[inl] - t) @ R / s
    rmse = float(np.sqrt(np.mean(np.sum((back - Xd[inl]) ** 2, axis=1))))
    fitness = icp_rmse = float("nan")
    if p["icp"]:
        zmap = np.asarray(depth.depth_z_m, np.float64)
        P = camera_points(zmap, depth.K).reshape(-1, 3)
        N = np.asarray(depth.normals_cam, np.float64).reshape(-1, 3)
        ok = np.isfinite(P).all(1) & np.isfinite(N).all(1)
        # the view's SfM points (all of them, not only those with depth) in the depth frame
        sel = np.asarray(model.obs_view) == view
        Xall = np.asarray(model.points_xyz, np.float64)[np.asarray(model.obs_point)[sel]]
        src = (Xall - t) @ R / s
        if ok.sum() > 100 and len(src) >= 3:
            T, fitness, icp_rmse = icp_refine(
                src, P[ok], N[ok], float(p["icp_max_dist_m"]), int(p["icp_iterations"])
            )
            # X_depth ~ T_R (R^T (X - t) / s) + T_t  =>  X = s R T_R^T (X_depth - T_t) + t
            TR, Tt = T[:3, :3], T[:3, 3]
            t = t - s * R @ TR.T @ Tt
            R = R @ TR.T
    cm = X[inl].mean(0)
    cd = (cm - t) @ R / s
    return FrameRegistration(
        name=name,
        ok=True,
        mode="sfm",
        scale=float(s),
        R=R,
        t=t,
        centroid_depth_m=cd,
        centroid_model=cm,
        n_correspondences=int(len(Xd)),
        n_inliers=int(inl.sum()),
        inlier_rmse_m=rmse,
        icp_fitness=fitness,
        icp_rmse_m=icp_rmse,
    )


def combine_scales(scales, weights, huber: float = 0.01) -> tuple[float, float]:
    """Robust mean of per-frame scales: weighted median, then Huber IRLS on log s.

    Returns ``(scale, spread)`` with ``spread`` the weighted MAD of log s (relative spread).
    """
    ls = np.log(np.asarray(scales, np.float64))
    w = np.asarray(weights, np.float64)
    ok = np.isfinite(ls) & (w > 0)
    ls, w = ls[ok], w[ok]
    if not len(ls):
        return float("nan"), float("nan")
    order = np.argsort(ls)
    cw = np.cumsum(w[order])
    m = ls[order][np.searchsorted(cw, cw[-1] / 2)]
    for _ in range(20):
        r = np.abs(ls - m)
        wi = w * np.where(r <= huber, 1.0, huber / np.maximum(r, 1e-300))
        m_new = float(np.sum(wi * ls) / np.sum(wi))
        if abs(m_new - m) < 1e-10:
            break
        m = m_new
    spread = float(np.median(np.abs(ls - m)))
    return float(np.exp(m)), spread


def register_task(params: dict, depth: DepthMap, model: SparseModel | None = None):
    return register_frame(depth, model, params)


def scale_task(
    params: dict, registrations: list, meta: DatasetMeta, model: SparseModel | None = None
) -> Metrics:
    """Task ``depth_camera.scale``: one scale for all frames, and its error where GT is known."""
    ok = [r for r in registrations if r.ok]
    values: dict = {"scale.frames": len(ok), "scale.frames_total": len(registrations)}
    if not ok:
        raise InputError(
            f"depth_camera: none of the {len(registrations)} frames could be registered "
            f"({'; '.join(r.name + ': ' + r.problem for r in registrations[:3])})"
        )
    if all(r.mode == "known" for r in ok):
        s, spread = 1.0, 0.0
    else:
        sfm = [r for r in ok if r.mode == "sfm"]
        s, spread = combine_scales(
            [r.scale for r in sfm], [max(r.n_inliers, 1) for r in sfm], params["scale_huber"]
        )
    values["scale.model_to_m"] = 1.0 / s  # metres per model unit
    values["scale.spread"] = spread
    for r in ok:
        values[f"depth_camera.{r.name}.scale_model_to_m"] = 1.0 / r.scale
    if model is not None and model.metric and any(r.mode == "sfm" for r in ok):
        values["scale.true_model_to_m"] = 1.0  # registration=sfm on a metric model: a check
        values["scale.rel_error"] = abs(values["scale.model_to_m"] - 1.0)
    elif model is not None and not model.metric and meta.poses_known and meta.metric:
        from tasks.evaluate import similarity_from_cameras

        by_name = {n: i for i, n in enumerate(meta.names)}
        idx = [by_name.get(n, -1) for n in model.names]
        ref = np.full((len(model.names), 3, 4), np.nan)
        for i, j in enumerate(idx):
            if j >= 0:
                ref[i] = meta.cam_from_world[j]
        cams = np.where(np.asarray(model.registered)[:, None, None], model.cam_from_world, np.nan)
        try:
            s_true, _, _ = similarity_from_cameras(cams, ref)
            values["scale.true_model_to_m"] = float(s_true)
            values["scale.rel_error"] = abs(values["scale.model_to_m"] / s_true - 1.0)
        except ValueError as exc:
            log.warning("depth_camera: no scale error: %s", exc)
    log.info(
        "depth_camera: scale %.6g m per model unit from %d/%d frames (spread %.2g)%s",
        values["scale.model_to_m"],
        len(ok),
        len(registrations),
        spread,
        f", error {100 * values['scale.rel_error']:.3f} %" if "scale.rel_error" in values else "",
    )
    return Metrics(values=values)


def frame_task(
    params: dict, depth: DepthMap, registration: FrameRegistration, scale: Metrics | None = None
):
    """Task ``depth_camera.frame``: the filtered frame in the model frame (model units).

    ``scale`` is None where the frames' own metric poses define the model frame (no SfM): then
    the frame does not depend on the other frames, so appending frames leaves it cached.
    """
    r = registration
    if not r.ok:
        return DepthMap(
            name=depth.name,
            cam_from_world=np.full((3, 4), np.nan),
            K=depth.K,
            units="model",
            method="depth_camera (not registered)",
        )
    s = 1.0 if scale is None else 1.0 / float(scale.values["scale.model_to_m"])
    R = np.asarray(r.R, np.float64)
    t = np.asarray(r.centroid_model) - s * R @ np.asarray(r.centroid_depth_m)
    if r.mode == "known":
        t = np.asarray(r.t, np.float64)
    return DepthMap(
        name=depth.name,
        depth_z_m=(np.asarray(depth.depth_z_m, np.float32) * np.float32(s)),
        confidence=depth.confidence,
        normals_cam=depth.normals_cam,
        K=np.asarray(depth.K, np.float64),
        cam_from_world=compose(R.T, -R.T @ t),
        sources=[depth.name],
        units="m" if r.mode == "known" else "model",
        method="depth_camera",
    )


def frame_points(dm: DepthMap, stride: int = 1) -> np.ndarray:
    """(N, 3) world (model-frame) points of a DepthMap, every ``stride``-th pixel."""
    from tasks.geometry import invert_pose, transform

    z = np.asarray(dm.depth_z_m, np.float64)
    if z.size == 0 or not np.isfinite(dm.cam_from_world).all():
        return np.zeros((0, 3))
    P = camera_points(z, dm.K)[::stride, ::stride].reshape(-1, 3)
    P = P[np.isfinite(P).all(1)]
    return transform(invert_pose(dm.cam_from_world), P)


def gt_cloud_metrics(
    pts: np.ndarray, meta: DatasetMeta, model=None, tau: float = 0.005, spacing: float = 0.0025
) -> dict:
    """``tasks.evaluate.cloud_metrics`` of (N, 3) model-frame points against the GT mesh.

    A non-metric ``model`` frame is mapped to the ground-truth frame by the similarity of the
    SfM camera centres to the true ones (``similarity_from_cameras``); otherwise the model
    frame is the ground-truth frame.
    """
    from tasks import evaluate as ev

    pts = np.asarray(pts, np.float64).reshape(-1, 3)
    if model is not None and not model.metric:
        by_name = {n: i for i, n in enumerate(meta.names)}
        ref = np.full((len(model.names), 3, 4), np.nan)
        for i, n in enumerate(model.names):
            if n in by_name:
                ref[i] = meta.cam_from_world[by_name[n]]
        cams = np.where(np.asarray(model.registered)[:, None, None], model.cam_from_world, np.nan)
        s, R, t = ev.similarity_from_cameras(cams, ref)
        pts = ev.apply_similarity(pts, s, R, t)
    cameras = [
        (meta.K[i], meta.cam_from_world[i], meta.width[i], meta.height[i])
        for i in range(len(meta.names))
    ]
    box = None
    if meta.roi_min is not None and meta.roi_max is not None:
        box = (np.asarray(meta.roi_min, np.float64), np.asarray(meta.roi_max, np.float64))
    return ev.cloud_metrics(
        pts,
        meta.gt_vertices,
        meta.gt_faces,
        meta.gt_face_object,
        [o["name"] for o in meta.gt_objects],
        cameras,
        tau=float(tau),
        roi=box,
        spacing=float(spacing),
        textureless=[o["name"] for o in meta.gt_objects if o.get("textureless")],
    )


def metrics_task(params: dict, frames: list, meta: DatasetMeta, scale: Metrics, model=None):
    """Task ``depth_camera.metrics``: the frames' cloud against the ground-truth mesh."""
    pts = np.concatenate([frame_points(f, int(params["eval_stride"])) for f in frames])
    m = gt_cloud_metrics(pts, meta, model, params["tau_m"], params["eval_spacing_m"])
    return Metrics(values={f"depth_camera.{k}": v for k, v in m.items()})


def export_metrics(metrics: Metrics, run_dir: Path) -> dict:
    return {}  # merged into metrics.json by the engine


# ------------------------------------------------------------------------------ planner


def depth_sources(g) -> list[tuple[str, object]]:
    """``[(name, node)]`` of the dataset's depth frames (RGB-D data set or built-in scene)."""
    ds = g.stage("dataset")
    names = [v["name"] for v in ds.get("views", [])]
    frames = ds.get("depth_frames") or ds.get("renders")
    if not frames:
        raise InputError(
            "depth_camera needs depth frames: use dataset=rgbd (colour + depth PNGs) or the "
            "built-in scene (dataset=indoor)"
        )
    if len(names) != len(frames):
        names = [f"frame_{i:05d}" for i in range(len(frames))]
    return list(zip(names, frames))


def plan_filter(g, params: dict) -> list:
    """One ``depth_camera.filter`` task per depth frame (shared with ``fuse=tsdf``)."""
    sub = {k: params[k] for k in FILTER_KEYS}
    return [
        g.task(
            filter_task,
            name="depth_camera.filter",
            version=VERSION["filter"],
            params=sub,
            inputs={"frame": node},
            label=f"depth_camera.filter[{name}]",
            describes=f"depth frame {name}",
        )
        for name, node in depth_sources(g)
    ]


def plan_depth_camera(cfg: dict, g) -> dict:
    """Per frame: filter, register, then one scale task and per frame the model-frame map.

    Returns ``{"filtered", "registrations", "scale", "frames", "metric"[, "metrics"]}``;
    ``frames`` are the model-frame DepthMaps, ``metric`` is True when no SfM is configured
    (the frames' own poses, metres; the frames then do not depend on the scale task).
    """
    p = resolve_params(cfg)
    sources = depth_sources(g)
    filtered = plan_filter(g, p)
    meta = g.stage("ingest")["meta"]
    has_sfm = configured(g, "sfm")
    model = g.stage("sfm")["model"] if has_sfm else None
    if p["registration"] == "sfm" and model is None:
        raise InputError("depth_camera.registration=sfm needs an sfm stage (set sfm=colmap)")
    extra = {"model": model} if model is not None else {}
    reg_params = {k: p[k] for k in REGISTER_KEYS}
    regs = [
        g.task(
            register_task,
            name="depth_camera.register",
            version=VERSION["register"],
            params=reg_params,
            inputs={"depth": f, **extra},
            label=f"depth_camera.register[{name}]",
            describes=f"depth frame {name}",
        )
        for (name, _), f in zip(sources, filtered)
    ]
    scale = g.task(
        scale_task,
        name="depth_camera.scale",
        version=VERSION["scale"],
        params={k: p[k] for k in SCALE_KEYS},
        inputs={"registrations": regs, "meta": meta, **extra},
        exports=export_metrics,
        describes=f"{len(regs)} depth frames",
    )
    frames = [
        g.task(
            frame_task,
            name="depth_camera.frame",
            version=VERSION["frame"],
            inputs={
                "depth": f,
                "registration": r,
                **({"scale": scale} if model is not None else {}),
            },
            label=f"depth_camera.frame[{name}]",
            describes=f"depth frame {name}",
        )
        for (name, _), f, r in zip(sources, filtered, regs)
    ]
    out = {
        "filtered": filtered,
        "registrations": regs,
        "scale": scale,
        "frames": frames,
        "metric": model is None,  # True: frames in metres in the dataset's frame
    }
    if g.stage("dataset").get("renders"):  # the built-in scene: evaluate against its mesh
        out["metrics"] = g.task(
            metrics_task,
            name="depth_camera.metrics",
            version=VERSION["metrics"],
            params={k: p[k] for k in EVAL_KEYS},
            inputs={"frames": frames, "meta": meta, "scale": scale, **extra},
            exports=export_metrics,
            describes=f"{len(frames)} depth frames vs the ground-truth mesh",
        )
    return out
