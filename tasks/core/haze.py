"""Atmospheric haze: the scattering model, its removal with a depth map, and the dark channel
prior (He, Sun and Tang 2009) as the baseline that has no depth.  Shared: the built-in
outdoor scene hazes its renders with :func:`add_haze`, the terrain stage scores the prior's
depth, the enhancement stage removes haze.

Images are float arrays in linear light, (H, W, 3) in [0, 1]; depth maps (H, W) z-depth in
metres, ``inf`` (or NaN) for the sky.  The model (METHODS.md "Depth from a terrain model"):

    I = J t + A (1 - t),   t = exp(-beta d)

with J the haze-free radiance, A the atmospheric light (the colour of the sky at infinity),
beta the scattering coefficient (1/m) and d the distance.  Removal inverts it per pixel:
``J = A + (I - A) / max(t, t_min)``; ``t_min`` = 0.1 keeps the far pixels from amplifying
noise tenfold and more.  With depth, beta is set so that the farthest point keeps a
transmission of 0.75 (``beta = -ln 0.75 / d_max``, about 0.3 / d_max) unless it is known, and
A is the mean colour of the brightest 0.1 % of the dark channel, taken in the sky when the
depth map has one.

The dark channel prior: in haze-free outdoor photos most patches have a pixel dark in some
colour channel, so the dark channel of the hazy image measures the haze,
``t = 1 - omega min_patch min_c I_c / A_c`` (omega = 0.95 keeps a little haze for depth
perception), refined by a guided filter with the grey image as the guide (He, Sun and Tang
2013, written here with box filters: opencv-python has no ximgproc), then J as above.  Its
depth, for the terrain evaluation's baseline, is ``-ln t / beta``.  Hand-written numpy and
OpenCV box filters / erosion; no library does these.
"""

from __future__ import annotations

import numpy as np

from pipeline.artifacts import InputError

T_FAR = 0.75  # transmission kept at the farthest point when beta is set from the depth


def _check_rgb(rgb: np.ndarray, name: str = "image") -> np.ndarray:
    a = np.asarray(rgb, np.float64)
    if a.ndim != 3 or a.shape[2] != 3:
        raise InputError(f"{name}: expected (H, W, 3) linear RGB, got {a.shape}")
    return a


def _check_depth(depth: np.ndarray, shape: tuple, name: str = "depth") -> np.ndarray:
    d = np.asarray(depth, np.float64)
    if d.shape != tuple(shape[:2]):
        raise InputError(f"{name}: shape {d.shape} does not match the image's {shape[:2]}")
    if np.any(d[np.isfinite(d)] <= 0):
        raise InputError(f"{name}: depths must be > 0 (inf or NaN for the sky)")
    return np.where(np.isnan(d), np.inf, d)


def transmission(depth_m: np.ndarray, beta: float) -> np.ndarray:
    """(H, W) ``t = exp(-beta d)``; 0 for the sky (``d = inf``)."""
    with np.errstate(over="ignore"):
        return np.exp(-float(beta) * np.asarray(depth_m, np.float64))


def add_haze(rgb: np.ndarray, depth_m: np.ndarray, beta: float, airlight) -> np.ndarray:
    """The hazy image ``I = J t + A (1 - t)`` of the haze-free ``rgb`` (linear, (H, W, 3))."""
    J = _check_rgb(rgb)
    t = transmission(_check_depth(depth_m, J.shape), beta)[..., None]
    return J * t + np.asarray(airlight, np.float64) * (1.0 - t)


def beta_from_depth(depth_m: np.ndarray, t_far: float = T_FAR) -> float:
    """``beta`` such that the farthest finite depth keeps transmission ``t_far``."""
    d = np.asarray(depth_m, np.float64)
    finite = d[np.isfinite(d) & (d > 0)]
    if finite.size == 0:
        raise InputError("dehaze: the depth map has no finite depth to set beta from")
    return float(-np.log(t_far) / finite.max())


def estimate_beta(rgb: np.ndarray, depth_m: np.ndarray, airlight_rgb, bins: int = 24) -> float:
    """``beta`` fitted to a hazy image and its depth: per pixel ``min_c I_c / A_c`` is
    ``1 - t`` where the scene's own darkest channel is black (the dark channel prior), more
    elsewhere; over log-spaced depth bins its 5th percentile ``y`` follows
    ``1 - (1 - c) exp(-beta d)`` (c: the scene's darkest level, fitted with beta), whose beta
    (log grid from 1e-6 to 1 per metre, then refined) fits them best."""
    img = _check_rgb(rgb)
    d = _check_depth(depth_m, img.shape)
    A = np.maximum(np.asarray(airlight_rgb, np.float64), 1e-6)
    dark = np.clip((img / A).min(axis=2), 0.0, 1.0)
    fin = np.isfinite(d)
    if fin.sum() < 100:
        return beta_from_depth(d)
    dv, kv = d[fin], dark[fin]
    edges = np.geomspace(dv.min(), dv.max() * (1 + 1e-9), bins + 1)
    idx = np.searchsorted(edges, dv, side="right") - 1
    xs, ys = [], []
    for b in range(bins):
        m = idx == b
        if m.sum() >= 20:
            xs.append(float(np.median(dv[m])))
            ys.append(float(np.percentile(kv[m], 5)))
    if len(xs) < 3:
        return beta_from_depth(d)
    xs, ys = np.asarray(xs), np.asarray(ys)

    def err(beta):
        # the darkest scene pixels are not quite black: ``1 - y = (1 - c) t``, with the
        # scene's own dark level c fitted for each beta in closed form
        e = np.exp(-beta * xs)
        k = float(np.clip((1.0 - ys) @ e / max(e @ e, 1e-300), 0.0, 1.0))
        return float(np.sum((1.0 - ys - k * e) ** 2))

    grid = np.geomspace(1e-6, 1.0, 121)
    best = grid[int(np.argmin([err(b) for b in grid]))]
    fine = np.geomspace(best / 1.2, best * 1.2, 41)
    return float(fine[int(np.argmin([err(b) for b in fine]))])


def dark_channel(rgb: np.ndarray, patch: int = 15) -> np.ndarray:
    """(H, W) minimum over the colour channels and a ``patch`` x ``patch`` square."""
    import cv2

    m = np.asarray(rgb, np.float32).min(axis=2)
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (int(patch), int(patch)))
    return cv2.erode(m, kernel, borderType=cv2.BORDER_REFLECT).astype(np.float64)


def airlight(
    rgb: np.ndarray, dark: np.ndarray, sky: np.ndarray | None = None, share: float = 0.001
) -> np.ndarray:
    """(3,) mean colour of the ``share`` brightest pixels of the dark channel, among the
    ``sky`` pixels when that mask is given and not empty."""
    img = _check_rgb(rgb)
    d = np.asarray(dark, np.float64)
    pool = np.ones(d.shape, bool) if sky is None or not np.any(sky) else np.asarray(sky, bool)
    vals = d[pool]
    n = max(int(round(share * vals.size)), 1)
    idx = np.argpartition(-vals, n - 1)[:n]
    return img[pool][idx].mean(axis=0)


def recover(rgb: np.ndarray, t: np.ndarray, airlight, t_min: float = 0.1) -> np.ndarray:
    """``J = A + (I - A) / max(t, t_min)``, clipped to [0, 1]."""
    img = _check_rgb(rgb)
    A = np.asarray(airlight, np.float64)
    tt = np.maximum(np.asarray(t, np.float64), float(t_min))[..., None]
    return np.clip(A + (img - A) / tt, 0.0, 1.0)


def dehaze_with_depth(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    beta: float | None = None,
    airlight_rgb=None,
    t_min: float = 0.1,
    patch: int = 15,
) -> tuple[np.ndarray, dict]:
    """Haze removed with a depth map: ``(J, info)``; info has ``beta``, ``airlight``.

    ``airlight_rgb`` None: :func:`airlight` of the dark channel in the sky (pixels of
    infinite depth) or over the image when there is none.  ``beta``: a value, "far" (the
    farthest point keeps t = 0.75, :func:`beta_from_depth`) or None (fitted,
    :func:`estimate_beta`).
    """
    img = _check_rgb(rgb)
    d = _check_depth(depth_m, img.shape)
    if airlight_rgb is None:
        A = airlight(img, dark_channel(img, patch), sky=~np.isfinite(d))
    else:
        A = np.asarray(airlight_rgb, np.float64)
    if beta is None:
        b = estimate_beta(img, d, A)
    elif beta == "far":
        b = beta_from_depth(d)
    else:
        b = float(beta)
    J = recover(img, transmission(d, b), A, t_min)
    return J, {"beta": b, "airlight": [float(a) for a in A]}


def guided_filter(guide: np.ndarray, src: np.ndarray, radius: int, eps: float) -> np.ndarray:
    """He et al.'s guided filter of ``src`` (H, W) by a grey ``guide`` (H, W), box radius
    ``radius``, regularisation ``eps``: edge-preserving smoothing that follows the guide."""
    import cv2

    k = (2 * int(radius) + 1, 2 * int(radius) + 1)

    def box(x):
        return cv2.boxFilter(x, cv2.CV_64F, k, borderType=cv2.BORDER_REFLECT)

    img, p = np.asarray(guide, np.float64), np.asarray(src, np.float64)
    mean_I, mean_p = box(img), box(p)
    var_I = box(img * img) - mean_I * mean_I
    cov_Ip = box(img * p) - mean_I * mean_p
    a = cov_Ip / (var_I + float(eps))
    b = mean_p - a * mean_I
    return box(a) * img + box(b)


def dehaze_dark_channel(
    rgb: np.ndarray,
    patch: int = 15,
    omega: float = 0.95,
    t_min: float = 0.1,
    radius: int = 30,
    eps: float = 1e-3,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The dark channel prior's dehazing: ``(J, t, A)``; ``t`` refined by the guided filter."""
    img = _check_rgb(rgb)
    A = airlight(img, dark_channel(img, patch))
    t_raw = 1.0 - float(omega) * dark_channel(img / np.maximum(A, 1e-6), patch)
    grey = img @ np.array([0.299, 0.587, 0.114])
    t = np.clip(guided_filter(grey, t_raw, radius, eps), 0.0, 1.0)
    return recover(img, t, A, t_min), t, A


def depth_from_transmission(t: np.ndarray, beta: float, t_floor: float = 1e-3) -> np.ndarray:
    """``d = -ln t / beta`` (metres; ``t`` clipped to ``t_floor`` so the sky stays finite)."""
    return -np.log(np.clip(np.asarray(t, np.float64), float(t_floor), 1.0)) / float(beta)
