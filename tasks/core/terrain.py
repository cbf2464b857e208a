"""Terrain grids (:class:`~tasks.core.artifacts.TerrainModel`) as meshes, sampled, refined.

Shared by the built-in outdoor scene (which renders a detailed terrain) and the terrain depth
stage (which ray casts the coarse one).  Frame: x east, y north, z up, metres
(:func:`tasks.core.geometry.cam_from_ypr`).
"""

from __future__ import annotations

import numpy as np

from pipeline.artifacts import InputError
from tasks.core.artifacts import TerrainModel


def cell_xy(t: TerrainModel) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) x and y of every cell centre."""
    h, w = np.asarray(t.height_m).shape
    x = t.origin_xy[0] + np.arange(w) * t.spacing_m
    y = t.origin_xy[1] - np.arange(h) * t.spacing_m
    return np.meshgrid(x, y)


def terrain_mesh(t: TerrainModel) -> tuple[np.ndarray, np.ndarray]:
    """``(V (N, 3), F (M, 3))``: the grid's cell centres as vertices, two triangles per grid
    square whose four corners have data, counter-clockwise seen from above (normals up)."""
    z = np.asarray(t.height_m, np.float64)
    if z.ndim != 2 or min(z.shape) < 2:
        raise InputError(f"terrain: a height grid of at least 2 x 2 cells, got {z.shape}")
    xx, yy = cell_xy(t)
    V = np.stack([xx.ravel(), yy.ravel(), z.ravel()], 1)
    h, w = z.shape
    idx = np.arange(h * w).reshape(h, w)
    a, b = idx[:-1, :-1], idx[:-1, 1:]  # north-west, north-east
    c, d = idx[1:, :-1], idx[1:, 1:]  # south-west, south-east
    ok = np.isfinite(z)
    quad = ok[:-1, :-1] & ok[:-1, 1:] & ok[1:, :-1] & ok[1:, 1:]
    # seen from above (x right, y up), south-west -> south-east -> north-east is
    # counter-clockwise
    F = np.concatenate([np.stack([c, d, b], -1)[quad], np.stack([c, b, a], -1)[quad]])
    used = np.unique(F)
    remap = np.full(h * w, -1, np.int64)
    remap[used] = np.arange(len(used))
    return V[used], remap[F]


def sample_height(t: TerrainModel, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear heights at world ``x``, ``y`` (NaN outside the grid or next to no data)."""
    z = np.asarray(t.height_m, np.float64)
    h, w = z.shape
    c = (np.asarray(x, np.float64) - t.origin_xy[0]) / t.spacing_m
    r = (t.origin_xy[1] - np.asarray(y, np.float64)) / t.spacing_m
    inside = (c >= 0) & (c <= w - 1) & (r >= 0) & (r <= h - 1)
    c0 = np.clip(np.floor(c).astype(np.int64), 0, w - 2)
    r0 = np.clip(np.floor(r).astype(np.int64), 0, h - 2)
    fc, fr = c - c0, r - r0
    out = (
        z[r0, c0] * (1 - fc) * (1 - fr)
        + z[r0, c0 + 1] * fc * (1 - fr)
        + z[r0 + 1, c0] * (1 - fc) * fr
        + z[r0 + 1, c0 + 1] * fc * fr
    )
    return np.where(inside, out, np.nan)


def fractal_noise(shape, octaves: int, seed: int, persistence: float = 0.5) -> np.ndarray:
    """(H, W) fractional Brownian motion in about [-1, 1]: random grids of 2, 4, 8 ...
    cells per side, cubic-upsampled, each octave ``persistence`` times the previous one."""
    import cv2

    rng = np.random.default_rng(seed)
    h, w = shape
    out = np.zeros((h, w))
    amp, total = 1.0, 0.0
    for o in range(int(octaves)):
        n = 2 ** (o + 1)
        grid = rng.uniform(-1.0, 1.0, (n + 3, n + 3)).astype(np.float32)
        up = cv2.resize(grid, (w + w * 3 // n, h + h * 3 // n), interpolation=cv2.INTER_CUBIC)
        out += amp * up[:h, :w]
        total += amp
        amp *= persistence
    return out / total


def refine(
    t: TerrainModel, factor: int, detail_m: float, seed: int, detail_scale=None
) -> TerrainModel:
    """The terrain at ``factor`` times finer spacing, plus fractal relief finer than its
    cells of amplitude ``detail_m`` (what a coarse elevation model leaves out).

    The fine grid interpolates the coarse one bilinearly, as the coarse model's own mesh
    does (:func:`terrain_mesh`), so without detail the two surfaces are the same;
    ``detail_scale`` (fine (H, W) array in [0, 1], or None) scales the detail per cell."""
    import cv2

    z = np.asarray(t.height_m, np.float64)
    if np.isnan(z).any():
        raise InputError("terrain: refine needs a grid without missing heights")
    h, w = z.shape
    H, W = (h - 1) * factor + 1, (w - 1) * factor + 1
    # cell centres stay put: sample the coarse grid at the fine centres
    xs = np.linspace(0, w - 1, W).astype(np.float32)
    ys = np.linspace(0, h - 1, H).astype(np.float32)
    mx, my = np.meshgrid(xs, ys)
    fine = cv2.remap(z, mx, my, cv2.INTER_LINEAR, cv2.BORDER_REPLICATE)
    octaves = max(int(np.log2(max(H, W))), 2)
    noise = fractal_noise((H, W), octaves, seed, persistence=0.55)
    # keep the relief finer than the coarse cells: remove what the coarse grid would show
    coarse = cv2.resize(
        cv2.resize(noise.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA),
        (W, H),
        interpolation=cv2.INTER_CUBIC,
    )
    detail = (noise - coarse) * (float(detail_m) / max(np.abs(noise - coarse).max(), 1e-9))
    if detail_scale is not None:
        detail = detail * np.asarray(detail_scale, np.float64)
    return TerrainModel(
        height_m=fine.astype(np.float64) + detail,
        spacing_m=t.spacing_m / factor,
        origin_xy=list(t.origin_xy),
        colour=t.colour,
        source=f"{t.source}, refined x{factor} with {detail_m} m of fractal relief",
    )
