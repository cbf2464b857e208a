"""Elevation models from files: GSI terrain tiles (PNG) and GeoTIFF (rasterio).

GSI ("dem_png", Geospatial Information Authority of Japan): the height of each pixel is
packed in its RGB bytes, ``x = R * 2^16 + G * 2^8 + B``; ``x < 2^23``: ``x * 0.01`` m;
``x > 2^23``: ``(x - 2^24) * 0.01`` m (below sea level); ``x == 2^23``: no data (the sea).
A tile carries no coordinates: its ground spacing follows from its zoom level (about 4.8 m x
cos(latitude) at zoom 15) and is given by the caller, as is its origin.

GeoTIFF: band 1 through rasterio; its nodata value becomes NaN; the geotransform must be
north-up with square pixels (a rotated or sheared raster is refused), and gives the spacing
and the centre of the top-left pixel in the raster's own (projected, metric) coordinates.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.artifacts import InputError
from tasks.core.artifacts import TerrainModel

GSI_NO_DATA = 1 << 23


def decode_gsi(rgb: np.ndarray) -> np.ndarray:
    """(H, W) heights in metres (NaN: no data) of a GSI tile's (H, W, 3) uint8 RGB."""
    a = np.asarray(rgb).astype(np.int64)
    x = (a[..., 0] << 16) | (a[..., 1] << 8) | a[..., 2]
    h = np.where(x < GSI_NO_DATA, x, x - (1 << 24)).astype(np.float64) * 0.01
    return np.where(x == GSI_NO_DATA, np.nan, h)


def read_orthophoto(path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an orthophoto, or an empty array when ``path`` is None."""
    import cv2

    if not path:
        return np.zeros((0, 0, 3), np.uint8)
    c = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if c is None:
        raise InputError(f"{path}: unreadable orthophoto")
    return np.ascontiguousarray(c[..., ::-1])


def read_gsi_png(path, spacing_m: float, origin_xy=(0.0, 0.0), colour_path=None) -> TerrainModel:
    """A GSI elevation tile (and its orthophoto ``colour_path``) as a :class:`TerrainModel`."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such elevation tile")
    bgr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if bgr is None or bgr.ndim != 3 or bgr.shape[2] < 3 or bgr.dtype != np.uint8:
        raise InputError(f"{path}: not an 8-bit RGB PNG, so not a GSI elevation tile")
    height = decode_gsi(bgr[..., 2::-1])
    if np.isnan(height).all():
        raise InputError(f"{path}: every pixel is 'no data' (2^23): no terrain in this tile")
    if not spacing_m or spacing_m <= 0:
        raise InputError(f"{path}: give the tile's ground spacing (> 0 m), got {spacing_m!r}")
    return TerrainModel(
        height_m=height,
        spacing_m=float(spacing_m),
        origin_xy=[float(origin_xy[0]), float(origin_xy[1])],
        colour=read_orthophoto(colour_path),
        source=f"GSI tile {path.name}",
    )


def read_geotiff(path, colour_path=None) -> TerrainModel:
    """A GeoTIFF elevation model (band 1, metres) as a :class:`TerrainModel`."""
    import rasterio

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such elevation model")
    try:
        with rasterio.open(path) as ds:
            band = ds.read(1).astype(np.float64)
            nodata = ds.nodata
            tr = ds.transform
    except rasterio.errors.RasterioIOError as exc:
        raise InputError(f"{path}: not a raster rasterio can read ({exc})") from exc
    if tr.b != 0 or tr.d != 0 or tr.e >= 0 or not np.isclose(tr.a, -tr.e, rtol=1e-6):
        raise InputError(
            f"{path}: the raster must be north-up with square pixels (geotransform {tuple(tr)})"
        )
    if nodata is not None:
        band[band == nodata] = np.nan
    return TerrainModel(
        height_m=band,
        spacing_m=float(tr.a),
        origin_xy=[float(tr.c + 0.5 * tr.a), float(tr.f + 0.5 * tr.e)],
        colour=read_orthophoto(colour_path),
        source=f"GeoTIFF {path.name}",
    )
