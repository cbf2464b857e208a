"""New views from depth maps: depth-image-based rendering (DIBR) and multi-plane images (MPI).

Pure functions over numpy arrays in the conventions of :mod:`tasks.core.geometry` (poses
``cam_from_world`` (3, 4), our pixel centres, ``depth_z_m`` z-depth, NaN unknown).  Used by
the ``synthesize`` stage (held-out and novel views) and meant for the next-frame prediction
(MPIs warped by their homographies).

A *source* (:class:`Source`) is one view: its colour image with the K of the image grid, its
depth map with the K of the depth grid (the two may differ in size: the plane sweep may run
on a smaller grid), and its pose.

DIBR (:func:`dibr`), p' = K' G(T F(d(p) K^-1 p)):

1. every source's depth map is forward-warped to the target camera
   (:func:`forward_warp_depth`): each source pixel is lifted by its depth, moved to the target
   frame and projected to its nearest pixel, a z-buffer keeping the nearest sample per pixel
   (``np.minimum.at``); pixels no sample hit take the nearest sample whose 2 x 2 footprint
   covers them (magnification up to 2x leaves no cracks, and the foreground does not grow
   over the background at depth edges); single-pixel cracks that remain are filled by the
   median of their valid 3 x 3 neighbours;
2. the sources' warped depths are merged per pixel (:func:`merge_depths`): the nearest depth
   that at least two sources agree on within ``depth_tol`` (a lone near sample from one
   source's noise is dropped), the nearest one where no two agree;
3. each target pixel is lifted by the merged depth and its colour is fetched *backwards* from
   every source (``cv2.remap``, bilinear) where that source sees the point (its own depth at
   the projection agrees within ``depth_tol``): colours keep the sources' sharpness instead
   of the blur of splatted colours (Mori et al. 2009, "View generation with 3D warping using
   depth information for FTV", do the same: forward-warp depth, filter, backward-warp colour);
4. the sources are blended per pixel by angle and distance to the target (:func:`view_weights`,
   in the spirit of the unstructured lumigraph: w = 1 / (theta + rho + eps)^2, theta the angle
   between the target's and the source's rays to the point, rho the distance of the camera
   centres over the point's depth);
5. pixels no source sees (disocclusions, the image border) are filled from their surroundings
   (:func:`fill_holes`, push-pull), and reported as not covered.

MPI (:func:`mpi`): Z planes uniform in inverse depth between the nearest and farthest depth
of a source (:func:`mpi_plane_depths`); every pixel goes with alpha 1 to its nearest plane
(:func:`build_mpi`); every plane is warped to the target by its homography
H = K' (R + t n^T / d) K^-1 (:func:`plane_homography`, ``cv2.warpPerspective`` of the
premultiplied colour and the alpha) and composited back to front with "over"
(:func:`render_mpi`).  Several sources' MPIs are rendered each and blended as in DIBR, using
the composited plane depth for the weights and the depth agreement.

Hand-written: OpenCV has the image warps (remap, warpPerspective, inpaint) but no forward
warping of depth with a z-buffer, no MPI and no view blending; open3d and pycolmap neither.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tasks.core.geometry import camera_center, check_pose


@dataclass(frozen=True)
class Source:
    """One source view for synthesis.

    ``rgb`` (H, W, 3) uint8 or float; ``K_image`` (3, 3) of its grid; ``depth_z_m`` (Hd, Wd)
    float, NaN unknown; ``K_depth`` (3, 3) of the depth grid; ``cam_from_world`` (3, 4).
    """

    name: str
    rgb: np.ndarray
    K_image: np.ndarray
    depth_z_m: np.ndarray
    K_depth: np.ndarray
    cam_from_world: np.ndarray


def relative_pose(src_cam_from_world: np.ndarray, dst_cam_from_world: np.ndarray):
    """(R (3, 3), t (3,)) of ``dst_from_src``: ``x_dst = R @ x_src + t``."""
    a, b = check_pose(src_cam_from_world), check_pose(dst_cam_from_world)
    R = b[:, :3] @ a[:, :3].T
    t = b[:, 3] - R @ a[:, 3]
    return R, t


def _pixel_map(A: np.ndarray, width: int, height: int) -> tuple:
    """The rows of ``A @ [u, v, 1]`` ((k, 3) ``A``) over the pixel grid, each (height, width)
    float32."""
    u = np.arange(width, dtype=np.float32)[None, :]
    v = np.arange(height, dtype=np.float32)[:, None]
    A = np.atleast_2d(np.asarray(A, np.float32))
    return tuple(A[r, 0] * u + (A[r, 1] * v + A[r, 2]) for r in range(len(A)))


def _pixel_grid(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """``(u, v)`` (height, width) float32 pixel coordinates of the grid (read-only views)."""
    u = np.broadcast_to(np.arange(width, dtype=np.float32)[None, :], (height, width))
    v = np.broadcast_to(np.arange(height, dtype=np.float32)[:, None], (height, width))
    return u, v


def forward_warp_depth(
    depth_z_m: np.ndarray,
    K_src: np.ndarray,
    src_cam_from_world: np.ndarray,
    K_dst: np.ndarray,
    dst_cam_from_world: np.ndarray,
    width: int,
    height: int,
    fill_cracks: bool = True,
) -> np.ndarray:
    """The source depth map seen from the target camera: (height, width) float32 z-depth of
    the target frame, NaN where nothing lands.

    Each valid source pixel lands on its nearest target pixel, the nearest sample winning
    (z-buffer); target pixels no sample hit take the nearest sample whose 2 x 2 footprint
    around its projection covers them (cracks of magnification).  ``fill_cracks``: invalid
    pixels with at least 5 valid 3 x 3 neighbours take their median (cracks of slightly more
    than 2x magnification).
    In homogeneous target pixels p' = z (K' R K^-1) [u, v, 1] + K' t, so the per-pixel work is
    a few multiply-adds (:func:`_pixel_map`).
    """
    z = np.asarray(depth_z_m, np.float32)
    hs, ws = z.shape
    R, t = relative_pose(src_cam_from_world, dst_cam_from_world)
    Kd = np.asarray(K_dst, np.float64)
    ax, ay, az = _pixel_map(Kd @ R @ np.linalg.inv(K_src), ws, hs)
    b = (Kd @ t).astype(np.float32)
    # over the whole grid (NaN depth stays NaN and fails every test below): one selection of
    # the landing samples instead of gathering each term
    with np.errstate(invalid="ignore", divide="ignore"):
        pz = z * az
        pz += b[2]
        inv = np.float32(1.0) / pz
        u = z * ax
        u += b[0]
        u *= inv
        v = z * ay
        v += b[1]
        v *= inv
        keep = (z > 0) & (z < np.inf) & (pz > 1e-6)
        keep &= (u > -1.0) & (u < width)
        keep &= (v > -1.0) & (v < height)
    idx = np.flatnonzero(keep)
    u, v, pz = u.reshape(-1)[idx], v.reshape(-1)[idx], pz.reshape(-1)[idx]
    # pad by one pixel on each side so that the 2 x 2 footprint needs no bounds checks
    wp = width + 2
    near = np.full((height + 2) * wp, np.inf, np.float32)  # each sample at its nearest pixel
    np.minimum.at(
        near, (np.rint(v).astype(np.int32) + 1) * wp + np.rint(u).astype(np.int32) + 1, pz
    )
    # and over its 2 x 2 footprint: the nearest sample whose footprint's top-left pixel is
    # here, then the 2 x 2 minimum of that (one scatter instead of four)
    corner = np.full((height + 2) * wp, np.inf, np.float32)
    np.minimum.at(
        corner, (np.floor(v).astype(np.int32) + 1) * wp + np.floor(u).astype(np.int32) + 1, pz
    )
    corner = corner.reshape(height + 2, wp)
    splat = corner.copy()
    np.minimum(splat[:, 1:], corner[:, :-1], out=splat[:, 1:])
    np.minimum(splat[1:], splat[:-1].copy(), out=splat[1:])
    # the footprint only fills what no sample hit: it would grow the foreground by a pixel
    # over the background at every depth edge
    near = near.reshape(height + 2, wp)
    out = np.where(np.isfinite(near), near, splat)[1:-1, 1:-1].copy()
    out[np.isinf(out)] = np.nan
    if fill_cracks:
        out = _fill_cracks(out)
    return out


def _fill_cracks(z: np.ndarray, min_valid: int = 5) -> np.ndarray:
    """Invalid pixels with at least ``min_valid`` valid 3 x 3 neighbours take their median."""
    import cv2

    hole = ~np.isfinite(z)
    count = cv2.boxFilter((~hole).astype(np.float32), -1, (3, 3), normalize=False,
                          borderType=cv2.BORDER_CONSTANT)  # fmt: skip
    take = hole & (count >= min_valid - 0.5)
    if not take.any():
        return z
    h, w = z.shape
    ys, xs = np.nonzero(take)
    pad = np.pad(z, 1, constant_values=np.nan)
    nb = np.stack([pad[ys + dy, xs + dx] for dy in range(3) for dx in range(3)])
    out = z.copy()
    out[ys, xs] = nanmedian_axis0(nb)
    return out


def nanmedian_axis0(a: np.ndarray) -> np.ndarray:
    """``np.nanmedian(a, axis=0)`` of a (K, N) array with at least one finite value per
    column, by one sort (NaN sorts last): the mean of the middle two of a column's k finite
    values.  np.nanmedian goes through masked arrays for small K: 0.11 of a 120 px DIBR's
    0.70 s in 60 syntheses, measured."""
    s = np.sort(a, axis=0)
    k = np.isfinite(a).sum(axis=0)
    cols = np.arange(a.shape[1])
    lo = s[np.maximum(k - 1, 0) // 2, cols]
    hi = s[k // 2 - (k == 0), cols]
    return (0.5 * (lo + hi)).astype(a.dtype, copy=False)


def remove_speckles(depth_z_m: np.ndarray, max_px: int, depth_tol: float) -> np.ndarray:
    """(H, W) float32 copy of ``depth_z_m`` with the small islands made unknown (NaN): the
    4-connected regions of at most ``max_px`` pixels whose neighbouring depths differ by at
    most about ``depth_tol`` (relative) and that no larger region continues
    (``cv2.filterSpeckles`` on log depth in steps of ``log(1 + depth_tol)``).  A depth map
    clipped to a region of interest keeps, near the region's border, scattered pixels whose
    depth *errors* put them inside it; warped, each is a spot of the wrong colour.
    ``max_px`` 0: unchanged."""
    import cv2

    z = np.array(depth_z_m, np.float32, copy=True)
    if int(max_px) <= 0:
        return z
    if not float(depth_tol) > 0:
        raise ValueError(f"remove_speckles: depth_tol={depth_tol}, expected > 0")
    invalid = np.int16(-32768)
    with np.errstate(invalid="ignore", divide="ignore"):
        ok = np.isfinite(z) & (z > 0)
        q = np.where(ok, np.log(np.where(ok, z, 1.0)) / np.log1p(float(depth_tol)), 0.0)
    q16 = np.where(ok, np.clip(np.rint(q), -32000, 32000), invalid).astype(np.int16)
    cv2.filterSpeckles(q16, int(invalid), int(max_px), 1)
    z[q16 == invalid] = np.nan
    return z


def agree(z: np.ndarray, z_ref: np.ndarray, depth_tol: float, inv_tol: float = 0.0):
    """Whether depths ``z`` agree with ``z_ref``: |z - z_ref| <= depth_tol z_ref + inv_tol
    z_ref^2 (a relative tolerance plus one in inverse depth, e.g. an MPI's plane step)."""
    with np.errstate(invalid="ignore"):
        return np.abs(z - z_ref) <= z_ref * (depth_tol + inv_tol * z_ref)


def sort_small_axis0(z: np.ndarray) -> None:
    """Sort (k, ...) ``z`` along its first axis in place: for a few planes (the sources of a
    synthesis, a view's array neighbours) an odd-even transposition network of elementwise
    minima and maxima (k rounds of compare-exchanges, each over contiguous planes) is several
    times faster than ``np.sort`` or ``np.partition`` along axis 0, whose k-element sorts
    stride across the planes."""
    k = len(z)
    if k > 8:
        z.sort(axis=0)
        return
    lo = np.empty_like(z[0])
    for r in range(k):
        for i in range(r % 2, k - 1, 2):
            np.minimum(z[i], z[i + 1], out=lo)
            np.maximum(z[i], z[i + 1], out=z[i + 1])
            z[i] = lo


def lowest_sorted(z: np.ndarray, k: int) -> np.ndarray:
    """The ``k`` smallest of (n, ...) ``z`` along its first axis, ascending: ``z[:k]``
    afterwards (``z`` is overwritten; bit for bit what sorting all n gives there).  For
    n = 6 or 8 and ``k = n / 2`` (best-half window costs) by Batcher's half-cleaner: each
    half sorted, then ``min(a_i, b_(k-1-i))`` holds exactly the k smallest, sorted once more
    (16 compare-exchanges for n = 8 where sorting all takes 28; for fewer planes sorting all
    is as quick)."""
    n = len(z)
    if n in (6, 8) and k == n // 2:
        a, b = z[:k], z[k:]
        sort_small_axis0(a)
        sort_small_axis0(b)
        np.minimum(a, b[::-1], out=a)
        sort_small_axis0(a)
        return a
    sort_small_axis0(z)
    return z[:k]


def merge_depths(warped: np.ndarray, depth_tol: float, inv_tol: float = 0.0) -> np.ndarray:
    """(k, H, W) warped depths of k sources (NaN: none) to one (H, W) target depth.

    Per pixel: the nearest depth that at least two sources agree on (:func:`agree`); where no
    two agree, the nearest one; NaN where no source has one.
    """
    z = np.asarray(warped, np.float32)
    if z.ndim != 3:
        raise ValueError(f"{z.shape=} but expected (k, H, W)")
    zs = np.where(np.isnan(z), np.float32(np.inf), z)
    sort_small_axis0(zs)  # nearest first, inf last
    if len(zs) == 1:
        out = zs[0]
    else:
        # sorted: another depth agrees with zs[i] (within its tolerance) exactly when one of
        # its sorted neighbours zs[i - 1], zs[i + 1] does, as they lie between it and any
        # other; inf - inf is NaN: no agreement.  The nearest supported one wins.
        out = zs[0].copy()
        for i in range(len(zs) - 1, -1, -1):  # the nearest last, so that it wins
            support = np.zeros(out.shape, bool)  # no depth (inf): no tolerance either
            if i > 0:
                support |= agree(zs[i - 1], zs[i], depth_tol, inv_tol)
            if i + 1 < len(zs):
                support |= agree(zs[i + 1], zs[i], depth_tol, inv_tol)
            np.copyto(out, zs[i], where=support & np.isfinite(zs[i]))
    out = out.astype(np.float32)
    out[~np.isfinite(out)] = np.nan
    return out


def backward_colour(
    source: Source,
    target_depth_z_m: np.ndarray,
    K_dst: np.ndarray,
    dst_cam_from_world: np.ndarray,
    depth_tol: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Colours of the target pixels fetched from one source where it sees them.

    Returns ``(rgb (H, W, 3) of the source's dtype, visible (H, W) bool)``:
    the target pixel lifted by ``target_depth_z_m`` projects inside the source image, in
    front of it, and the source's own depth there agrees within ``depth_tol`` (relative).
    """
    zt = np.asarray(target_depth_z_m, np.float32)
    h, w = zt.shape
    u, v = _pixel_grid(w, h)
    return backward_colour_at(source, u, v, zt, K_dst, dst_cam_from_world, depth_tol)


def backward_colour_at(
    source: Source,
    u: np.ndarray,
    v: np.ndarray,
    target_depth_z_m: np.ndarray,
    K_dst: np.ndarray,
    dst_cam_from_world: np.ndarray,
    depth_tol: float,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`backward_colour` at given target pixels: ``u``, ``v`` (h, w) float32 pixel
    coordinates (e.g. one (1, N) row of the known pixels) with their z-depths
    ``target_depth_z_m`` (h, w); returns ``(rgb (h, w, 3), visible (h, w) bool)``."""
    import cv2

    zt = np.asarray(target_depth_z_m, np.float32)
    R, t = relative_pose(dst_cam_from_world, source.cam_from_world)  # src_from_dst
    A = (R @ np.linalg.inv(K_dst)).astype(np.float32)
    ax, ay, az = (A[r, 0] * u + (A[r, 1] * v + A[r, 2]) for r in range(3))
    t32 = t.astype(np.float32)
    zs = zt * az + t32[2]
    valid = zs > 1e-6  # False where zt is NaN
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = np.where(valid, 1.0 / zs, np.float32(np.nan))
        xn = (zt * ax + t32[0]) * inv
        yn = (zt * ay + t32[1]) * inv
    rgb = np.asarray(source.rgb)
    ds = np.asarray(source.depth_z_m, np.float32)
    Ki, Kd = np.asarray(source.K_image), np.asarray(source.K_depth)

    def pixels(Kx):
        # Python floats: float32 arithmetic (a NumPy float64 scalar would make it float64)
        f, s, c, g, e = (float(Kx[0, 0]), float(Kx[0, 1]), float(Kx[0, 2]), float(Kx[1, 1]),
                         float(Kx[1, 2]))  # fmt: skip
        pu = f * xn + (s * yn + c)
        pv = g * yn + e
        np.copyto(pu, np.float32(-10.0), where=~valid)  # outside: remap's border
        np.copyto(pv, np.float32(-10.0), where=~valid)
        return pu, pv

    ud, vd = pixels(Kd)
    same_grid = ds.shape == rgb.shape[:2] and np.allclose(Kd, Ki)
    ui, vi = (ud, vd) if same_grid else pixels(Ki)
    # the source's depth at the projection: nearest (no mixing across depth edges); 0 outside
    d_at = cv2.remap(
        np.nan_to_num(ds, nan=0.0), ud, vd, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
        borderValue=0.0,
    )  # fmt: skip
    with np.errstate(invalid="ignore"):
        valid &= (d_at > 0) & (np.abs(zs - d_at) <= depth_tol * d_at)
    col = cv2.remap(np.ascontiguousarray(rgb), ui, vi, cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
    col[~valid] = 0
    return col, valid


def view_weights(
    target_depth_z_m: np.ndarray,
    K_dst: np.ndarray,
    dst_cam_from_world: np.ndarray,
    source_cam_from_world: np.ndarray,
    eps: float = 1e-3,
    step: int = 4,
) -> np.ndarray:
    """(H, W) float32 blending weight of one source for the target's pixels lifted by their
    depth: 1 / (theta + rho + eps)^2, theta the angle (rad) between the rays from the target
    and the source centres to the point, rho the distance of the two centres over the point's
    distance from the target.  The weights vary slowly: they are computed on every ``step``-th
    pixel (unknown depths there take the median depth) and interpolated."""
    import cv2

    zt = np.asarray(target_depth_z_m, np.float32)
    h, w = zt.shape
    zc = zt[::step, ::step]
    known = np.isfinite(zc)
    if not known.any():
        return np.zeros((h, w), np.float32)
    zc = np.where(known, zc, np.median(zc[known]))
    Kc = np.array(K_dst, np.float64, copy=True)
    Kc[:2] /= step  # pixel (i, j) of the coarse grid is (step i, step j) of the full one
    rx, ry, rz = _pixel_map(np.linalg.inv(Kc), zc.shape[1], zc.shape[0])
    pose = check_pose(dst_cam_from_world)
    c = (pose[:, :3] @ camera_center(source_cam_from_world) + pose[:, 3]).astype(np.float32)
    ax, ay, az = zc * rx, zc * ry, zc * rz  # the point, target frame (its centre at 0)
    bx, by, bz = ax - c[0], ay - c[1], az - c[2]
    na = np.sqrt(ax * ax + ay * ay + az * az)
    nb = np.sqrt(bx * bx + by * by + bz * bz)
    with np.errstate(invalid="ignore", divide="ignore"):
        cosang = np.clip((ax * bx + ay * by + az * bz) / (na * nb), -1.0, 1.0)
        theta = np.arccos(cosang)
        rho = float(np.linalg.norm(c)) / na
        weight = 1.0 / (theta + rho + eps) ** 2
    weight = np.nan_to_num(weight, nan=0.0, posinf=0.0).astype(np.float32)
    return cv2.resize(weight, (w, h), interpolation=cv2.INTER_LINEAR)


def push_pull(values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """(H, W) or (H, W, C) float32 ``values`` with the pixels outside ``known`` (H, W) filled
    from their surroundings by push-pull (Gortler et al. 1996): the known values are averaged
    down an image pyramid (``cv2.resize`` INTER_AREA of value times coverage, and of
    coverage), then every level, from the coarsest, fills what the finer one lacks (blended
    by how much of each pixel the finer level covers).  O(pixels).  Returns the filled
    float32 array (known pixels too are the pyramid's value: take them from ``values``)."""
    import cv2

    v = np.asarray(values, np.float32)

    def per_pixel(w):  # a coverage (H, W) against values (H, W) or (H, W, C)
        return w[..., None] if v.ndim == 3 else w

    w0 = np.asarray(known).astype(np.float32)
    levels = [(v * per_pixel(w0), w0)]
    while min(levels[-1][1].shape) > 1:
        c, w = levels[-1]
        size = ((c.shape[1] + 1) // 2, (c.shape[0] + 1) // 2)
        levels.append((cv2.resize(c, size, interpolation=cv2.INTER_AREA),
                       cv2.resize(w, size, interpolation=cv2.INTER_AREA)))  # fmt: skip

    def normalised(c, w):
        return c / per_pixel(np.maximum(w, 1e-6))

    fill = normalised(*levels[-1])
    for c, w in reversed(levels[:-1]):
        up = cv2.resize(fill, (c.shape[1], c.shape[0]), interpolation=cv2.INTER_LINEAR)
        a = per_pixel(np.minimum(w * 4.0, 1.0))  # a quarter covered is enough to trust
        fill = a * normalised(c, w) + (1.0 - a) * up
    return fill


def fill_holes(rgb: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 with the pixels outside ``covered`` filled from their surroundings by
    push-pull (:func:`push_pull`), where ``cv2.inpaint`` grows with the holes' area (0.2 s
    for a 10 % hole at 640 x 480).  Covered pixels are kept; nothing covered: black.
    """
    img = np.ascontiguousarray(rgb, np.uint8)
    if covered.all() or not covered.any():
        return img.copy()
    import cv2

    fill = push_pull(img.astype(np.float32), covered)
    # rounded and saturated as a whole (a masked gather and scatter of the holes costs more)
    out = cv2.convertScaleAbs(fill)  # the fill is a mean of colours: >= 0, no sign to lose
    np.copyto(out, img, where=covered[..., None])
    return out


def blend(colours: list[np.ndarray], weights: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean of per-source colours: ``(rgb (H, W, 3) uint8, covered (H, W) bool)``;
    ``weights`` are 0 where a source does not see the pixel."""
    total = np.zeros(weights[0].shape, np.float32)
    acc = np.zeros(colours[0].shape, np.float32)
    for c, w in zip(colours, weights, strict=True):
        w = np.asarray(w, np.float32)
        total += w
        acc += c * w[..., None]  # uint8 times float32: float32, no copy of the colours
    covered = total > 0
    out = np.zeros_like(acc)
    np.divide(acc, total[..., None], out=out, where=covered[..., None])
    np.rint(out, out=out)
    return np.clip(out, 0, 255).astype(np.uint8), covered


@dataclass
class Synthesised:
    """A synthesised view: ``rgb`` (H, W, 3) uint8 holes filled, ``covered`` (H, W) bool
    (pixels some source saw), ``depth_z_m`` (H, W) float32 target depth (NaN unknown)."""

    rgb: np.ndarray
    covered: np.ndarray
    depth_z_m: np.ndarray


PACK_BELOW = 0.75  # dibr packs the known target pixels when fewer than this share are known


def dibr(
    sources: list[Source],
    K_dst: np.ndarray,
    dst_cam_from_world: np.ndarray,
    width: int,
    height: int,
    depth_tol: float = 0.02,
    forward=None,
) -> Synthesised:
    """Depth-image-based rendering of the target camera from ``sources`` (module doc).  The
    colours are fetched and blended at the target pixels with a merged depth only (the
    others are holes whatever the sources hold): packed into rows when fewer than
    :data:`PACK_BELOW` of them are (the same result either way).  ``forward``: a callable
    (source) -> its :func:`forward_warp_depth` into this target, for a caller that keeps
    them across syntheses of one target (None: computed here)."""
    if not sources:
        raise ValueError("dibr needs at least one source view")
    if forward is None:
        forward = lambda s: forward_warp_depth(  # noqa: E731
            s.depth_z_m, s.K_depth, s.cam_from_world, K_dst, dst_cam_from_world, width, height
        )
    warped = np.stack([forward(s) for s in sources])
    zt = merge_depths(warped, depth_tol)
    # the known target pixels packed into rows of the image's width (remap takes images of
    # fewer than 2^15 columns), the last row padded with unknown depth; when most pixels are
    # known, the image itself (packing would cost more than it saves)
    at = np.flatnonzero(np.isfinite(zt))
    n = len(at)
    packed = n < PACK_BELOW * width * height
    rows = max(1, -(-n // width))

    def pack(values: np.ndarray, pad, flat: bool = False) -> np.ndarray:
        if not packed:
            return values
        out = np.full(rows * width, pad, np.float32)
        out[:n] = values if flat else values.reshape(-1)[at]
        return out.reshape(rows, width)

    if packed:
        u, v = pack(at % width, 0.0, True), pack(at // width, 0.0, True)
    else:
        u, v = _pixel_grid(width, height)
    z = pack(zt, np.nan)
    colours, weights = [], []
    for s in sources:
        col, vis = backward_colour_at(s, u, v, z, K_dst, dst_cam_from_world, depth_tol)
        colours.append(col)
        vw = pack(view_weights(zt, K_dst, dst_cam_from_world, s.cam_from_world), 0.0)
        weights.append(np.where(vis, vw, np.float32(0.0)))
    rgb, covered = blend(colours, weights)
    if packed:
        rgb_at, covered_at = rgb, covered
        rgb = np.zeros((height, width, 3), np.uint8)
        covered = np.zeros((height, width), bool)
        rgb.reshape(-1, 3)[at] = rgb_at.reshape(-1, 3)[:n]
        covered.reshape(-1)[at] = covered_at.reshape(-1)[:n]
    return Synthesised(fill_holes(rgb, covered), covered, zt)


# ------------------------------------------------------------------------------------------
# Multi-plane images
# ------------------------------------------------------------------------------------------


def mpi_plane_depths(near_m: float, far_m: float, n_planes: int) -> np.ndarray:
    """(n_planes,) float64 depths uniform in inverse depth, far to near (compositing order)."""
    if not (0 < near_m < far_m) or n_planes < 2:
        raise ValueError(f"{near_m=}, {far_m=}, {n_planes=}: need 0 < near < far, >= 2 planes")
    inv = np.linspace(1.0 / far_m, 1.0 / near_m, int(n_planes))
    return 1.0 / inv


def plane_homography(
    K_src: np.ndarray, K_dst: np.ndarray, R: np.ndarray, t: np.ndarray, depth_m: float
) -> np.ndarray:
    """(3, 3) homography taking source pixels on the fronto-parallel plane z = ``depth_m`` of
    the source frame to the target's: H = K_dst (R + t n^T / d) K_src^-1, n = (0, 0, 1),
    (R, t) = ``dst_from_src``."""
    n = np.array([0.0, 0.0, 1.0])
    H = np.asarray(K_dst) @ (R + np.outer(t, n) / float(depth_m)) @ np.linalg.inv(K_src)
    return H / H[2, 2]


def depth_on_image_grid(
    depth_z_m: np.ndarray, K_depth: np.ndarray, K_image: np.ndarray, width: int, height: int
) -> np.ndarray:
    """A depth map resampled (nearest) onto the image grid of the same camera."""
    import cv2

    d = np.asarray(depth_z_m, np.float32)
    if d.shape == (height, width) and np.allclose(K_depth, K_image):
        return d
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    Ki, Kd = np.asarray(K_image, np.float64), np.asarray(K_depth, np.float64)
    xn = (u - Ki[0, 2]) / Ki[0, 0]
    yn = (v - Ki[1, 2]) / Ki[1, 1]
    ud = (Kd[0, 0] * xn + Kd[0, 2]).astype(np.float32)
    vd = (Kd[1, 1] * yn + Kd[1, 2]).astype(np.float32)
    return cv2.remap(d, ud, vd, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=float("nan"))  # fmt: skip


def build_mpi(depth_z_m: np.ndarray, plane_depths: np.ndarray) -> np.ndarray:
    """(H, W) int16 plane index of every pixel (nearest plane in inverse depth), -1 where the
    depth is unknown; ``plane_depths`` as :func:`mpi_plane_depths` gives them (far to near,
    i.e. inverse depth increasing)."""
    d = np.asarray(depth_z_m, np.float64)
    inv_planes = 1.0 / np.asarray(plane_depths, np.float64)
    if np.any(np.diff(inv_planes) <= 0):
        raise ValueError("plane_depths must go from far to near")
    ok = np.isfinite(d) & (d > 0)
    idx = np.full(d.shape, -1, np.int16)
    mid = 0.5 * (inv_planes[1:] + inv_planes[:-1])
    idx[ok] = np.searchsorted(mid, 1.0 / d[ok]).astype(np.int16)
    return idx


def _translation(dx: float, dy: float) -> np.ndarray:
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])


def _target_box(H: np.ndarray, x0, y0, x1, y1, width, height):
    """Target pixel box (tx0, ty0, tx1, ty1), inclusive, of the source box warped by ``H``
    (one pixel of margin); the whole image when a corner falls behind the camera."""
    corners = np.array([[x0 - 1, y0 - 1, 1], [x1 + 1, y0 - 1, 1], [x0 - 1, y1 + 1, 1],
                        [x1 + 1, y1 + 1, 1]], np.float64) @ H.T  # fmt: skip
    if np.any(corners[:, 2] <= 1e-9):
        return 0, 0, width - 1, height - 1
    xy = corners[:, :2] / corners[:, 2:]
    tx0, ty0 = np.floor(xy.min(axis=0)).astype(int) - 1
    tx1, ty1 = np.ceil(xy.max(axis=0)).astype(int) + 1
    return max(tx0, 0), max(ty0, 0), min(tx1, width - 1), min(ty1, height - 1)


def render_mpi(
    rgb: np.ndarray,
    plane_index: np.ndarray,
    plane_depths: np.ndarray,
    K_src: np.ndarray,
    src_cam_from_world: np.ndarray,
    K_dst: np.ndarray,
    dst_cam_from_world: np.ndarray,
    width: int,
    height: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One source's MPI composited at the target camera, back to front with "over".

    ``rgb`` (H, W, 3) and ``plane_index`` (H, W) on the same grid (K ``K_src``).  Returns
    ``(rgb (height, width, 3) float32, alpha (height, width) float32, depth (height, width)
    float32)``: premultiplied colour, alpha, and the composited plane depth in the target
    frame (NaN where alpha is 0).  Each plane is warped only over the box its pixels cover.
    """
    import cv2

    R, t = relative_pose(src_cam_from_world, dst_cam_from_world)
    # the plane z_src = d in the target frame: n . X = d + n . t with n = R e_z; the target
    # ray through a pixel, X = z (K'^-1 [u, v, 1]), meets it at z = (d + n . t) / (n . ray)
    n_dst = R[:, 2]
    denom = _pixel_map(n_dst @ np.linalg.inv(K_dst), width, height)[0]
    offset = float(n_dst @ t)
    col = np.ascontiguousarray(rgb, np.float32)
    acc = np.zeros((height, width, 3), np.float32)
    alpha = np.zeros((height, width), np.float32)
    zacc = np.zeros((height, width), np.float32)
    for i in range(len(plane_depths)):  # far to near
        on = plane_index == i
        rows, cols = np.flatnonzero(on.any(axis=1)), np.flatnonzero(on.any(axis=0))
        if rows.size == 0:
            continue
        y0, y1, x0, x1 = rows[0], rows[-1], cols[0], cols[-1]
        m = on[y0 : y1 + 1, x0 : x1 + 1, None].astype(np.float32)
        rgba = np.concatenate([col[y0 : y1 + 1, x0 : x1 + 1] * m, m], axis=2)
        H = plane_homography(K_src, K_dst, R, t, float(plane_depths[i]))
        tx0, ty0, tx1, ty1 = _target_box(H, x0, y0, x1, y1, width, height)
        if tx1 < tx0 or ty1 < ty0:
            continue
        Hc = _translation(-tx0, -ty0) @ H @ _translation(x0, y0)
        warped = cv2.warpPerspective(
            rgba, Hc, (int(tx1 - tx0 + 1), int(ty1 - ty0 + 1)), flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0),
        )  # fmt: skip
        box = (slice(ty0, ty1 + 1), slice(tx0, tx1 + 1))
        a = np.clip(warped[..., 3], 0.0, 1.0)
        keep = 1.0 - a
        with np.errstate(invalid="ignore", divide="ignore"):
            z_plane = (float(plane_depths[i]) + offset) / denom[box]
        acc[box] = warped[..., :3] + acc[box] * keep[..., None]
        zacc[box] = a * np.nan_to_num(z_plane, nan=0.0, posinf=0.0, neginf=0.0) + zacc[box] * keep
        alpha[box] = a + alpha[box] * keep
    with np.errstate(invalid="ignore", divide="ignore"):
        depth = np.where(alpha > 1e-3, zacc / alpha, np.nan).astype(np.float32)
    return acc, alpha, depth


def mpi(
    sources: list[Source],
    K_dst: np.ndarray,
    dst_cam_from_world: np.ndarray,
    width: int,
    height: int,
    n_planes: int = 32,
    depth_tol: float = 0.02,
    min_alpha: float = 0.5,
) -> Synthesised:
    """Multi-plane-image rendering of the target camera from ``sources`` (module doc).

    Each source gets its own MPI (planes between its own nearest and farthest depth, 1st and
    99th percentiles); a pixel counts as covered by a source where the source's composited
    alpha is at least ``min_alpha``; sources are blended as in :func:`dibr`, those whose plane
    depth agrees with the merged one within ``depth_tol`` plus one plane step (:func:`agree`).
    """
    if not sources:
        raise ValueError("mpi needs at least one source view")
    colours, depths, steps, used = [], [], [], []
    for s in sources:
        hi, wi = np.asarray(s.rgb).shape[:2]
        d = depth_on_image_grid(s.depth_z_m, s.K_depth, s.K_image, wi, hi)
        finite = d[np.isfinite(d) & (d > 0)]
        if finite.size < 16:
            continue
        near, far = np.percentile(finite, [1, 99])
        far = max(far, near * 1.001)
        planes = mpi_plane_depths(float(near), float(far), n_planes)
        idx = build_mpi(d, planes)
        acc, a, z = render_mpi(
            s.rgb, idx, planes, s.K_image, s.cam_from_world, K_dst, dst_cam_from_world, width,
            height,
        )  # fmt: skip
        with np.errstate(invalid="ignore", divide="ignore"):
            c = np.where(a[..., None] > 1e-3, acc / a[..., None], 0.0)
        colours.append(c.astype(np.float32))
        used.append(s)
        depths.append(np.where(a >= min_alpha, z, np.nan))
        steps.append(float((1.0 / near - 1.0 / far) / (n_planes - 1)))  # inverse depth
    if not colours:
        z = np.full((height, width), np.nan, np.float32)
        return Synthesised(np.zeros((height, width, 3), np.uint8), np.isfinite(z), z)
    step = max(steps)
    zt = merge_depths(np.stack(depths), depth_tol, step)
    weights = []
    for s, z in zip(used, depths, strict=True):
        same = np.isfinite(z) & agree(z, zt, depth_tol, step)
        vw = view_weights(zt, K_dst, dst_cam_from_world, s.cam_from_world)
        weights.append(np.where(same, vw, 0.0))
    rgb, covered = blend(colours, weights)
    return Synthesised(fill_holes(rgb, covered), covered, zt)
