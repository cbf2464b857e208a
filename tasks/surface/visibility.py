"""Steps 1-2 of the texture stage (:mod:`tasks.surface.texture`): which views see which faces
(ray-cast z-buffers), the data term ``q(f, l)`` and each face's mean colour per view; the
views themselves (:class:`TextureView`) and the pixel helpers the later steps share.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.artifacts import Progress
from tasks.core.geometry import camera_center, project_uvz
from tasks.core.raycast import RayCaster

_INVALID = np.uint32(0xFFFFFFFF)  # open3d's primitive id of a ray that hits nothing


@dataclass
class TextureView:
    """One view to texture from: undistorted image and its camera (model frame)."""

    name: str
    rgb: np.ndarray  # (H, W, 3) uint8, undistorted (pinhole with K)
    K: np.ndarray  # (3, 3) our pixel convention
    cam_from_world: np.ndarray  # (3, 4)

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])


def face_geometry(V: np.ndarray, F: np.ndarray):
    """(F, 3) unit face normals (right-hand rule; NaN-free, zero for degenerate faces),
    (F, 3) centroids and (F,) areas."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cr = np.cross(b - a, c - a)
    n2 = np.linalg.norm(cr, axis=1)
    normals = cr / np.maximum(n2, 1e-300)[:, None]
    return normals, (a + b + c) / 3.0, 0.5 * n2


def vertex_normals_from_faces(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(V, 3) area-weighted unit vertex normals of the faces' winding (zero where isolated)."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cr = np.cross(b - a, c - a)  # length 2 x area: area-weighted
    acc = np.zeros_like(V)
    for k in range(3):
        np.add.at(acc, F[:, k], cr)
    return acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-300)


def bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of (H, W) or (H, W, C) ``img`` at our pixel coordinates (N,) x, y.

    Coordinates are clamped to the image (border pixels repeat).  Returns float32 (N,) or
    (N, C).
    """
    h, w = img.shape[:2]
    x = np.clip(np.asarray(x, np.float64), 0.0, w - 1.0)
    y = np.clip(np.asarray(y, np.float64), 0.0, h - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), max(w - 2, 0))
    y0 = np.minimum(np.floor(y).astype(np.int64), max(h - 2, 0))
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    fx = (x - x0).astype(np.float32)
    fy = (y - y0).astype(np.float32)
    if img.ndim == 3:
        fx, fy = fx[:, None], fy[:, None]
    im = img.astype(np.float32, copy=False)
    top = im[y0, x0] * (1 - fx) + im[y0, x1] * fx
    bot = im[y1, x0] * (1 - fx) + im[y1, x1] * fx
    return top * (1 - fy) + bot * fy


def gradient_magnitude(rgb: np.ndarray) -> np.ndarray:
    """(H, W) float32 gradient magnitude of the grey image, grey levels (0..255) per pixel."""
    import cv2

    g = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY).astype(np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    return np.sqrt(gx * gx + gy * gy) / 8.0


def depth_edges(zbuf: np.ndarray, rel: float, margin: int) -> np.ndarray:
    """(H, W) bool: pixels within ``margin`` of a depth discontinuity of a z-buffer.

    A discontinuity: the 3 x 3 neighbourhood's z spans more than ``rel`` times its nearest z,
    or mixes hits and misses.
    """
    import cv2

    z = np.where(np.isfinite(zbuf), zbuf, np.float32(1e30)).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    zmax = cv2.dilate(z, k)
    zmin = cv2.erode(z, k)
    edge = zmax - zmin > rel * zmin
    if margin > 0:
        edge = cv2.dilate(edge.astype(np.uint8), np.ones((2 * margin + 1,) * 2, np.uint8))
    return edge.astype(bool)


def sample_mask(mask: np.ndarray, u: np.ndarray, v: np.ndarray, w: int, h: int) -> np.ndarray:
    """(N,) values of (H, W) ``mask`` at the nearest pixels of (N,) u, v (clamped)."""
    ui = np.clip(np.rint(np.nan_to_num(u)), 0, w - 1).astype(np.int64)
    vi = np.clip(np.rint(np.nan_to_num(v)), 0, h - 1).astype(np.int64)
    return mask[vi, ui]


def points_unoccluded(u, v, z, zbuf, w, h, tol):
    """(N,) bool: projected points inside the image, in front, not behind the z-buffer."""
    inside = (z > 0) & (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
    ui = np.clip(np.rint(np.nan_to_num(u)), 0, w - 1).astype(np.int64)
    vi = np.clip(np.rint(np.nan_to_num(v)), 0, h - 1).astype(np.int64)
    zb = zbuf[vi, ui]
    with np.errstate(invalid="ignore"):
        ok = ~np.isfinite(zb) | (z <= zb * (1.0 + tol))
    return inside & ok


@dataclass
class Observations:
    """Per view and face: visibility, data quality q and mean colour (see module doc)."""

    visible: np.ndarray  # (L, F) bool
    quality: np.ndarray  # (L, F) float32, q(f, l) in grey levels x px^2; 0 where not visible
    colour: np.ndarray  # (L, F, 3) uint8 mean colour of the face in the view
    spread: np.ndarray  # (L, F) float32 RMS colour deviation over the face's pixels (8-bit)


def observe_faces(
    V: np.ndarray,
    F: np.ndarray,
    views: Sequence[TextureView],
    p,
    caster: RayCaster | None = None,
    progress: Progress = None,
) -> Observations:
    """Visibility, data term and face colours of every face in every view (steps 1-2).

    ``p``: the texture values ``max_view_angle_deg``, ``depth_tolerance``,
    ``gradient_floor``, ``edge_penalty``, ``edge_rel_depth``, ``edge_margin_px``.
    """
    caster = caster or RayCaster(V, F)
    nF = len(F)
    L = len(views)
    visible = np.zeros((L, nF), bool)
    quality = np.zeros((L, nF), np.float32)
    colour = np.zeros((L, nF, 3), np.uint8)
    spread = np.zeros((L, nF), np.float32)
    normals, centroids, _ = face_geometry(V, F)
    cos_max = np.cos(np.radians(float(p["max_view_angle_deg"])))
    tol = float(p["depth_tolerance"])
    floor = float(p["gradient_floor"])
    penalty = float(p["edge_penalty"])
    for j, view in enumerate(views):
        K, pose, w, h = view.K, view.cam_from_world, view.width, view.height
        zbuf, prim, _ = caster.cast(K, pose, w, h)
        u, v, z = project_uvz(K, pose, V)
        vert_ok = points_unoccluded(u, v, z, zbuf, w, h, tol)
        to_cam = camera_center(pose) - centroids
        cosang = np.einsum("ij,ij->i", normals, to_cam) / np.maximum(
            np.linalg.norm(to_cam, axis=1), 1e-300
        )
        cand = (cosang >= cos_max) & vert_ok[F].all(axis=1)
        idx = np.flatnonzero(cand)
        uc, vc, zc = project_uvz(K, pose, centroids[idx])
        ok = points_unoccluded(uc, vc, zc, zbuf, w, h, tol)
        idx, uc, vc = idx[ok], uc[ok], vc[ok]
        hit = prim != _INVALID
        pf = prim[hit].astype(np.int64)
        cnt = np.bincount(pf, minlength=nF)[idx].astype(np.float64)
        fu, fv = u[F[idx]], v[F[idx]]  # (n, 3)
        area_px = 0.5 * np.abs(
            (fu[:, 1] - fu[:, 0]) * (fv[:, 2] - fv[:, 0])
            - (fu[:, 2] - fu[:, 0]) * (fv[:, 1] - fv[:, 0])
        )
        # partly occluded inside (a large face whose corners and centroid are seen): fewer
        # pixels show it than its projection holds, beyond what pixel sampling explains
        perim = np.hypot(fu - np.roll(fu, 1, 1), fv - np.roll(fv, 1, 1)).sum(axis=1)
        ok = area_px - cnt <= 0.2 * area_px + 0.5 * perim + 1.0
        idx, uc, vc, cnt, area_px = idx[ok], uc[ok], vc[ok], cnt[ok], area_px[ok]
        fu, fv = fu[ok], fv[ok]
        visible[j, idx] = True
        # integrals over the face's pixels (ray casting) + one sample at the centroid
        G = gradient_magnitude(view.rgb)
        sum_g = np.bincount(pf, G[hit].astype(np.float64), nF)[idx]
        rgb_hit = view.rgb[hit].astype(np.float64)
        sum_c = np.stack([np.bincount(pf, rgb_hit[:, k], nF)[idx] for k in range(3)], 1)
        sum_c2 = sum(np.bincount(pf, rgb_hit[:, k] ** 2, nF)[idx] for k in range(3))
        with np.errstate(invalid="ignore", divide="ignore"):
            var = sum_c2 / cnt - np.einsum("ij,ij->i", sum_c, sum_c) / cnt**2
        spread[j, idx] = np.sqrt(np.where(cnt >= 2, np.maximum(var, 0.0), 0.0))
        mean_g = (sum_g + bilinear(G, uc, vc)) / (cnt + 1.0)
        mean_c = (sum_c + bilinear(view.rgb, uc, vc)) / (cnt + 1.0)[:, None]
        q = area_px * (mean_g + floor)
        if penalty != 1.0:
            band = depth_edges(zbuf, float(p["edge_rel_depth"]), int(p["edge_margin_px"]))
            near = sample_mask(band, uc, vc, w, h)
            for k in range(3):
                near |= sample_mask(band, fu[:, k], fv[:, k], w, h)
            q = np.where(near, q * penalty, q)
        quality[j, idx] = q.astype(np.float32)
        colour[j, idx] = np.clip(np.rint(mean_c), 0, 255).astype(np.uint8)
        if progress:
            progress(f"visibility {j + 1}/{L} ({view.name}): {len(idx)} faces seen")
    return Observations(visible=visible, quality=quality, colour=colour, spread=spread)
