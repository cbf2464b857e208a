"""``depth_camera``: filter depth-camera frames and register them to the reconstruction frame.

Reads
    * the dataset's depth frames: ``dataset=rgbd``'s :class:`~tasks.core.artifacts.DepthFrame`
      (``depth_frames``) or the built-in scene's :class:`~tasks.core.artifacts.RenderedView`
      (``renders``: ``depth_camera_mm`` (Hd, Wd) uint16 mm, ``K_depth``, ``cam_from_world``);
    * when ``sfm`` is configured, its :class:`~tasks.core.artifacts.SparseModel` (points, their
      observations, K and poses of the colour cameras; arbitrary units unless ``metric``);
    * the ingest :class:`~tasks.core.artifacts.DatasetMeta` (ground-truth poses and mesh, for
      ``scale.rel_error`` and ``depth_camera.metrics``).

Writes (per frame ``<name>``)
    * ``depth_camera.filter[<name>]``: the filtered frame, a
      :class:`~tasks.core.artifacts.DepthMap` in the depth camera's own metric frame (``units="m"``,
      ``cam_from_world`` the frame's known metric pose or NaN, normals in the camera frame);
      it depends on the frame and the filter keys only, so it stays cached when SfM changes;
    * ``depth_camera.register[<name>]``: a :class:`FrameRegistration`, the similarity
      ``X_model = s R X_depth + t`` (``X_depth`` metres in the depth camera frame);
    * ``depth_camera.scale``: :class:`~tasks.core.artifacts.Metrics` ``scale.model_to_m``
      (metres per model unit, from all frames: weighted median then Huber IRLS on log s),
      ``scale.frames``,
      ``scale.spread`` and, when the dataset has metric ground-truth poses and the model is not
      metric, ``scale.true_model_to_m`` (Umeyama similarity of the SfM camera centres to the
      ground-truth ones) and ``scale.rel_error`` = |estimated / true - 1| (true = 1 when
      ``registration=sfm`` is run on a metric model, e.g. ``sfm=known_poses``: a check);
    * ``depth_camera.frame[<name>]``: the frame as a :class:`~tasks.core.artifacts.DepthMap` in the
      model frame: ``depth_z_m`` in model units (z_m / model_to_m), K of the depth grid and
      ``cam_from_world`` in the model frame (empty depth where the frame is not registered);
      without SfM it does not read the scale task (the frames' own poses are the metric model
      frame), so appending frames to a sequence leaves the earlier frames cached;
    * ``depth_camera.metrics`` (built-in scene): accuracy / completeness / F-score per object of
      the frames' points against the ground-truth mesh (``tasks.core.evaluation.cloud_metrics``).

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
Library: open3d (point-to-plane ICP, via ``tasks.core.o3d``), ``tasks.core.evaluation`` (GT
metrics); hand-written: the filters, correspondences, RANSAC, scale combination; Umeyama from
:mod:`tasks.core.geometry`.  Shapes: depth (H, W) float32, K (3, 3), poses (3, 4), points (N, 3).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from pipeline.artifacts import empty, export_metrics
from pipeline.taskdef import schema, task
from tasks.core.artifacts import (
    Artifact,
    DatasetMeta,
    DepthMap,
    InputError,
    Metrics,
    SparseModel,
)
from tasks.core.depth import (
    FILTER_DEFAULTS,
    FILTER_KEYS,
    camera_points,
    combine_scales,
    filtered_depth_map,
    frame_points,
    gt_cloud_metrics,
)
from tasks.core.evaluation import model_to_world_similarity
from tasks.core.geometry import compose, umeyama
from tasks.core.outputs import DepthCameraOutput

log = logging.getLogger(__name__)
VERSION = {"filter": "1", "register": "1", "scale": "2", "frame": "1", "metrics": "1"}

DEFAULT_PARAMS: dict = {
    # --- filter (depth_camera.filter: per frame, independent of SfM) ---
    # depth_min_m, depth_max_m, flying_jump_rel, flying_jump_min_m, min_neighbors,
    # bilateral_radius, bilateral_sigma_px, bilateral_sigma_rel: their defaults and meaning
    # are tasks.core.depth.FILTER_DEFAULTS (shared with fuse=tsdf's own filter)
    **FILTER_DEFAULTS,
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
REGISTRATIONS = ("auto", "known", "sfm")

DepthCameraConfig = schema(
    "DepthCameraConfig", "tasks.dense.depth_camera:plan_depth_camera", DEFAULT_PARAMS
)
CONFIGS = {("depth_camera", "default"): DepthCameraConfig}


@dataclass
class FrameRegistration(Artifact, stored_as="frame_registration"):
    """``X_model = scale * R @ X_depth + t`` for one depth frame (X_depth: metres)."""

    name: str
    ok: bool = False
    mode: str = ""  # known | sfm
    problem: str = ""
    scale: float = float("nan")  # model units per metre (this frame's own estimate)
    R: np.ndarray = empty(3, 3)
    t: np.ndarray = empty(3)
    centroid_depth_m: np.ndarray = empty(3)  # inliers' centroid, depth frame (metres)
    centroid_model: np.ndarray = empty(3)  # the same point in the model frame
    n_correspondences: int = 0
    n_inliers: int = 0
    inlier_rmse_m: float = float("nan")
    icp_fitness: float = float("nan")
    icp_rmse_m: float = float("nan")


def check_registration(mode: str) -> None:
    """InputError unless ``mode`` is one of :data:`REGISTRATIONS`."""
    if mode not in REGISTRATIONS:
        raise InputError(f"depth_camera.registration={mode!r}: auto|known|sfm")


# ------------------------------------------------------------------------------ filtering


@task("depth_camera.filter", version=VERSION["filter"], reads=FILTER_KEYS)
def filter_task(params, frame) -> DepthMap:
    """Task ``depth_camera.filter``: one frame, filtered (:func:`tasks.core.depth.filter_depth`,
    the values of ``FILTER_KEYS``), in its own metric frame."""
    dm = filtered_depth_map(frame, params)
    log.debug("%s: %.1f %% of pixels kept", dm.name, 100 * np.isfinite(dm.depth_z_m).mean())
    return dm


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
    by :func:`tasks.core.geometry.umeyama` on its inliers twice.  Returns ``(s, R, t, inliers)``;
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
    from tasks.core.o3d import import_open3d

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


def register_frame(depth: DepthMap, model: SparseModel | None, params) -> FrameRegistration:
    """The similarity from the filtered frame's metric camera frame to the model frame.

    ``params``: the registration values of :data:`DEFAULT_PARAMS` (``registration`` ...
    ``seed``)."""
    p = params
    name = depth.name
    mode = p["registration"]
    check_registration(mode)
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


@task(
    "depth_camera.register",
    version=VERSION["register"],
    reads=(
        "registration",
        "min_correspondences",
        "ransac_iterations",
        "ransac_min_m",
        "ransac_rel",
        "icp",
        "icp_max_dist_m",
        "icp_iterations",
        "seed",
    ),
)
def register_task(params, depth: DepthMap, model: SparseModel | None = None):
    return register_frame(depth, model, params)


@task("depth_camera.scale", version=VERSION["scale"], reads=("scale_huber",))
def scale_task(
    params, registrations: list, meta: DatasetMeta, model: SparseModel | None = None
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
        try:
            s_true, _, _ = model_to_world_similarity(model, meta)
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


@task("depth_camera.frame", version=VERSION["frame"])
def frame_task(
    params, depth: DepthMap, registration: FrameRegistration, scale: Metrics | None = None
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


@task(
    "depth_camera.metrics",
    version=VERSION["metrics"],
    reads=("tau_m", "eval_spacing_m", "eval_stride"),
)
def metrics_task(params, frames: list, meta: DatasetMeta, scale: Metrics, model=None):
    """Task ``depth_camera.metrics``: the frames' cloud against the ground-truth mesh."""
    pts = np.concatenate([frame_points(f, int(params["eval_stride"])) for f in frames])
    m = gt_cloud_metrics(pts, meta, model, params["tau_m"], params["eval_spacing_m"])
    return Metrics(values={f"depth_camera.{k}": v for k, v in m.items()})


# ------------------------------------------------------------------------------ planner


def depth_sources(g) -> dict:
    """``{name: node}`` of the dataset's depth frames (RGB-D data set or built-in scene)."""
    frames = g.stage("dataset").depth_sources()
    if not frames:
        raise InputError(
            "depth_camera needs depth frames: use dataset=rgbd (colour + depth PNGs) or the "
            "built-in scene (dataset=indoor)"
        )
    return frames


def plan_filter(g, sources: dict | None = None) -> dict:
    """One ``depth_camera.filter`` task per depth frame (``sources``: :func:`depth_sources`)."""
    sources = depth_sources(g) if sources is None else sources
    return g.map(
        filter_task,
        {
            name: {"inputs": {"frame": node}, "describes": f"depth frame {name}"}
            for name, node in sources.items()
        },
    )


def plan_depth_camera(cfg: dict, g) -> DepthCameraOutput:
    """Per frame: filter, register, then one scale task and per frame the model-frame map.

    ``frames`` are the model-frame DepthMaps; ``metric`` is True when no SfM is configured
    (the frames' own poses, metres; the frames then do not depend on the scale task).
    """
    check_registration(cfg["registration"])
    sources = depth_sources(g)
    filtered = plan_filter(g, sources)
    meta = g.stage("ingest").meta
    model = g.stage("sfm").model if g.configured("sfm") else None
    if cfg["registration"] == "sfm" and model is None:
        raise InputError("depth_camera.registration=sfm needs an sfm stage (set sfm=colmap)")
    extra = {"model": model} if model is not None else {}
    regs = g.map(
        register_task,
        {
            name: {"inputs": {"depth": f, **extra}, "describes": f"depth frame {name}"}
            for name, f in filtered.items()
        },
    )
    scale = g.task(
        scale_task,
        inputs={"registrations": list(regs.values()), "meta": meta, **extra},
        exports=export_metrics,
        describes=f"{len(regs)} depth frames",
    )
    with_scale = {"scale": scale} if model is not None else {}
    frames = g.map(
        frame_task,
        {
            name: {
                "inputs": {"depth": f, "registration": regs[name], **with_scale},
                "describes": f"depth frame {name}",
            }
            for name, f in filtered.items()
        },
    )
    metrics = None
    if g.stage("dataset").ground_truth:  # the built-in scene: evaluate against its mesh
        metrics = g.task(
            metrics_task,
            inputs={"frames": list(frames.values()), "meta": meta, "scale": scale, **extra},
            exports=export_metrics,
            describes=f"{len(frames)} depth frames vs the ground-truth mesh",
        )
    return DepthCameraOutput(
        filtered=filtered,
        registrations=regs,
        scale=scale,
        frames=frames,
        metric=model is None,  # True: frames in metres in the dataset's frame
        metrics=metrics,
    )
