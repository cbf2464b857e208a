"""Depth frames (depth camera, stereo): filtering, back-projection, normals, scale fusion, and
their evaluation against a ground-truth mesh.  Shared by the dense and fusion stages.

Depths are z-depths in metres (``depth_z_m``), (H, W) float, 0 or NaN where unknown; pixel
conventions of :mod:`tasks.core.geometry`.
"""

from __future__ import annotations

import math

import numpy as np

from tasks.core.artifacts import DatasetMeta, DepthMap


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
    p = params
    z = np.array(z, np.float32, copy=True)
    with np.errstate(invalid="ignore"):
        z[~(z >= p["depth_min_m"]) | ~(z <= p["depth_max_m"])] = np.nan
    z = remove_flying_pixels(z, p["flying_jump_rel"], p["flying_jump_min_m"], p["min_neighbors"])
    return bilateral_depth(
        z, int(p["bilateral_radius"]), p["bilateral_sigma_px"], p["bilateral_sigma_rel"]
    )


# The values :func:`filter_depth` reads and their defaults (``depth_camera``'s filter, also
# fuse=tsdf's ``filter_*`` values when it filters the dataset's frames itself).
FILTER_DEFAULTS: dict = {
    "depth_min_m": 0.3,  # closer measurements are dropped (structured light: ~0.4 m)
    "depth_max_m": 4.0,  # farther ones too (noise grows with z^2)
    "flying_jump_rel": 0.04,  # neighbour depth jump (relative to z) that marks a discontinuity
    "flying_jump_min_m": 0.01,  # ... but at least this many metres
    "min_neighbors": 3,  # of 8: fewer valid neighbours drops a pixel (isolated speckle)
    "bilateral_radius": 2,  # window half-size, pixels (0: no smoothing)
    "bilateral_sigma_px": 1.5,  # spatial sigma, pixels
    "bilateral_sigma_rel": 0.01,  # range sigma relative to z (depth noise is ~0.2-0.5 % of z)
}
FILTER_KEYS = tuple(FILTER_DEFAULTS)


def filtered_depth_map(frame, params: dict | None) -> DepthMap:
    """One depth frame as a metric :class:`~tasks.core.artifacts.DepthMap` in its own camera.

    ``frame``: anything :func:`frame_inputs` reads; ``params``: the :data:`FILTER_KEYS` values
    of :func:`filter_depth`, or None to keep the depth as it is.  Normals from the (filtered)
    depth (:func:`depth_normals`), confidence 1 where there is depth, ``cam_from_world`` the
    frame's own metric pose (NaN when unknown).
    """
    name, z, K, pose = frame_inputs(frame)
    zf = filter_depth(z, params) if params is not None else np.asarray(z, np.float32)
    valid = np.isfinite(zf)
    return DepthMap(
        name=name,
        depth_z_m=zf,
        confidence=valid.astype(np.float32),
        normals_cam=depth_normals(zf, K),
        K=K,
        cam_from_world=np.asarray(pose, np.float64).reshape(3, 4),
        sources=[name],
        units="m",
        method="depth_camera" if params is not None else "depth_camera (unfiltered)",
    )


def frame_inputs(frame) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    """``(name, depth_m (H, W) float32 NaN missing, K (3, 3), cam_from_world (3, 4) or NaN)``.

    ``frame``: a :class:`~tasks.datasets.rgbd.DepthFrame`, a rendered view of the built-in
    scene (``depth_camera_mm``) or a :class:`~tasks.core.artifacts.DepthMap` (metres).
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


def frame_points(dm: DepthMap, stride: int = 1) -> np.ndarray:
    """(N, 3) world (model-frame) points of a DepthMap, every ``stride``-th pixel."""
    from tasks.core.geometry import invert_pose, transform

    z = np.asarray(dm.depth_z_m, np.float64)
    if z.size == 0 or not np.isfinite(dm.cam_from_world).all():
        return np.zeros((0, 3))
    P = camera_points(z, dm.K)[::stride, ::stride].reshape(-1, 3)
    P = P[np.isfinite(P).all(1)]
    return transform(invert_pose(dm.cam_from_world), P)


def gt_cloud_metrics(
    pts: np.ndarray, meta: DatasetMeta, model=None, tau: float = 0.005, spacing: float = 0.0025
) -> dict:
    """``tasks.core.evaluation.cloud_metrics`` of (N, 3) model-frame points against the GT mesh.

    A non-metric ``model`` frame is mapped to the ground-truth frame by the similarity of the
    SfM camera centres to the true ones (``model_to_world_similarity``); otherwise the model
    frame is the ground-truth frame.
    """
    from tasks.core import evaluation as ev

    pts = np.asarray(pts, np.float64).reshape(-1, 3)
    if model is not None and not model.metric:
        s, R, t = ev.model_to_world_similarity(model, meta)
        pts = ev.apply_similarity(pts, s, R, t)
    cameras = [
        (meta.K[i], meta.cam_from_world[i], meta.width[i], meta.height[i])
        for i in range(len(meta.names))
    ]
    scoring = {
        "tau_m": tau,
        "eval_spacing_m": spacing,
        "eval_max_angle_deg": 80.0,
        "eval_min_views": 2,
    }
    return ev.score_against_ground_truth(pts, meta, cameras, scoring)
