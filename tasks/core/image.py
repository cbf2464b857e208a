"""Image helpers shared by the stages: decoding a file, undistortion, grey levels, false colour.

Pixel conventions are those of :mod:`tasks.core.geometry`; images are (H, W, 3) uint8 sRGB.
OpenCV does the filtering; Pillow the decoding.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from pipeline.artifacts import InputError

log = logging.getLogger(__name__)


def undistort_rgb(rgb: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    """(H, W, 3) image with OpenCV (k1, k2, p1, p2) distortion -> pinhole image with the same K."""
    if dist is None or not np.any(np.asarray(dist) != 0):
        return rgb
    Kf = np.asarray(K, np.float64)
    return cv2.undistort(rgb, Kf, np.asarray(dist, np.float64).reshape(-1), None, Kf)


def to_gray(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 sRGB -> (H, W) float32 grey in [0, 1]."""
    rgb = np.asarray(rgb)
    if rgb.ndim == 2:
        g = rgb
    else:
        g = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    return g.astype(np.float32) / (255.0 if g.dtype == np.uint8 else 1.0)


def colourise(values: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """(H, W) float (NaN: unknown) -> (H, W, 3) uint8 BGR (turbo colour map, black unknown)."""
    v = np.asarray(values, np.float64)
    ok = np.isfinite(v)
    if lo is None or hi is None:
        if ok.any():
            lo, hi = np.percentile(v[ok], [2, 98])
        else:
            lo, hi = 0.0, 1.0
    x = np.clip((v - lo) / max(hi - lo, 1e-12), 0, 1)
    img = cv2.applyColorMap((np.nan_to_num(x) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[~ok] = 0
    return img


def decode_image(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB pixels of an image file; InputError naming the file otherwise."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from exc
    if size == 0:
        raise InputError(f"{path}: empty file (0 bytes)")
    try:
        with Image.open(path) as im:
            im.load()  # raises on truncated data
            if im.mode in ("I;16", "I;16B", "I", "F"):
                arr = np.asarray(im, dtype=np.float64)
                top = arr.max() or 1.0
                arr = np.clip(arr / top * 255.0 + 0.5, 0, 255).astype(np.uint8)
                return np.repeat(arr[:, :, None], 3, axis=2)
            return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()
    except UnidentifiedImageError as exc:
        raise InputError(f"{path}: not a decodable image (unknown or corrupt format)") from exc
    except (OSError, SyntaxError, ValueError) as exc:
        raise InputError(f"{path}: corrupt image ({exc})") from exc
