"""Image helpers shared by the stages: decoding a file, undistortion, grey levels, sRGB and
linear light, false colour.

Pixel conventions are those of :mod:`tasks.core.geometry`; images are (H, W, 3) uint8 sRGB.
OpenCV does the filtering; Pillow the decoding.

Pillow's decompression-bomb limit is one process-wide value (``Image.MAX_IMAGE_PIXELS``: a
warning above 89 Mpx, an error above 179 Mpx, which would refuse a 200 Mpx phone photo) and
cannot be given per call; importing this module switches it off, and :func:`decode_image`
checks its caller's ``max_pixels`` from the header instead, before any pixel is decoded.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from pipeline.artifacts import InputError

log = logging.getLogger(__name__)

Image.MAX_IMAGE_PIXELS = None  # decode_image's max_pixels replaces it (module docstring)

EXIF_ORIENTATION_TAG = 0x0112
# EXIF orientation values (2-8) and what a viewer does to show the stored pixels upright.
EXIF_ORIENTATIONS = {
    2: "mirrored left-right",
    3: "rotated 180 degrees",
    4: "mirrored top-bottom",
    5: "mirrored and rotated 90 degrees",
    6: "rotated 90 degrees clockwise",
    7: "mirrored and rotated 90 degrees",
    8: "rotated 90 degrees counter-clockwise",
}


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


# sRGB (IEC 61966-2-1) of the 256 8-bit levels in linear light; float32 for the renderers
SRGB_TO_LINEAR_F64 = np.where(
    (_x := np.arange(256) / 255.0) <= 0.04045, _x / 12.92, ((_x + 0.055) / 1.055) ** 2.4
)
SRGB_TO_LINEAR = SRGB_TO_LINEAR_F64.astype(np.float32)


def srgb_to_linear(rgb: np.ndarray) -> np.ndarray:
    """uint8 sRGB (any shape) -> float64 linear light in [0, 1]."""
    return SRGB_TO_LINEAR_F64[np.asarray(rgb, np.uint8)]


def linear_to_srgb_u8(lin: np.ndarray) -> np.ndarray:
    """Linear intensities (clipped to [0, 1]) to 8-bit sRGB; ``SRGB_TO_LINEAR[v]`` is the
    inverse (a 256-entry table)."""
    lin = np.clip(lin, 0.0, 1.0)
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * np.power(lin, 1 / 2.4) - 0.055)
    return np.round(srgb * 255.0).astype(np.uint8)


def depth_picture(depth_z_m: np.ndarray) -> np.ndarray:
    """(H, W) z-depth (inf: sky) -> (H, W, 3) uint8 RGB: log depth in the turbo colour map
    between its 1st and 99th percentiles, near red and far blue, the sky light blue."""
    z = np.asarray(depth_z_m, np.float64)
    fin = np.isfinite(z)
    lz = np.log(np.where(fin, z, 1.0))
    lo, hi = np.percentile(lz[fin], [1, 99]) if fin.any() else (0.0, 1.0)
    g = np.clip((lz - lo) / max(hi - lo, 1e-9), 0, 1)
    c = cv2.applyColorMap((255 * (1 - g)).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    c[~fin] = (135, 206, 235)
    return np.ascontiguousarray(c)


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


def decode_image(
    path: str | Path, *, exif_orientation: bool = False, max_pixels: int | None = None
) -> np.ndarray:
    """(H, W, 3) uint8 RGB pixels of an image file; InputError naming the file otherwise.

    ``exif_orientation``: turn the pixels upright as the file's EXIF orientation tag says
    (Pillow's ``ImageOps.exif_transpose``: a portrait phone photo stored as landscape with
    orientation 6 becomes (W, H) portrait pixels); False keeps the pixels as stored and
    warns, naming the file, when it has a tag that a viewer would apply.  ``max_pixels``:
    a file whose header gives more pixels (width x height) is refused before it is decoded
    (a decompression bomb, or a picture too large to hold); None: no limit.
    """
    from PIL import ImageOps, UnidentifiedImageError
    from PIL.Image import DecompressionBombError

    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from exc
    if size == 0:
        raise InputError(f"{path}: empty file (0 bytes)")
    try:
        with Image.open(path) as im:
            w, h = im.size
            if max_pixels is not None and w * h > int(max_pixels):
                raise InputError(
                    f"{path}: image too large: {w}x{h} is {round(w * h / 1e6, 1):g} Mpx, more "
                    f"than ingest.max_pixels={int(max_pixels)} (a decompression bomb, or a "
                    "scan too large to hold): not decoded"
                )
            im.load()  # raises on truncated data
            orientation = im.getexif().get(EXIF_ORIENTATION_TAG, 1)
            if orientation in EXIF_ORIENTATIONS:
                if exif_orientation:
                    im = ImageOps.exif_transpose(im)
                else:
                    log.warning(
                        "%s: EXIF orientation %d (%s) not applied: the pixels are used as "
                        "stored, as the dataset's calibration expects",
                        path,
                        orientation,
                        EXIF_ORIENTATIONS[orientation],
                    )
            if im.mode in ("I;16", "I;16B", "I", "F"):
                arr = np.asarray(im, dtype=np.float64)
                top = arr.max() or 1.0
                arr = np.clip(arr / top * 255.0 + 0.5, 0, 255).astype(np.uint8)
                return np.repeat(arr[:, :, None], 3, axis=2)
            return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()
    except UnidentifiedImageError as exc:
        raise InputError(f"{path}: not a decodable image (unknown or corrupt format)") from exc
    except DecompressionBombError as exc:  # Pillow's own limit, where someone set it again
        raise InputError(f"{path}: image too large ({exc}): not decoded") from exc
    except (OSError, SyntaxError, ValueError) as exc:
        raise InputError(f"{path}: corrupt image ({exc})") from exc


def write_picture(rgb: np.ndarray, run_dir, rel: str) -> str:
    """Write an (H, W, 3) uint8 RGB picture to ``run_dir / rel`` (PNG, folders made);
    returns ``rel`` (a run folder's exports name files relative to it)."""
    from pathlib import Path

    import cv2

    out = Path(run_dir) / rel
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), cv2.cvtColor(np.ascontiguousarray(rgb, np.uint8), cv2.COLOR_RGB2BGR))
    return rel
