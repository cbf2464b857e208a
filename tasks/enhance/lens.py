"""Depth of field from a depth map (thin lens), and the focus distance of a photo.

Images are float arrays in linear light, (H, W, 3) in [0, 1] (blur mixes light, so it is done
before any sRGB encoding); depth maps (H, W) z-depth in metres, ``inf`` for the sky.

Thin-lens formulas (METHODS.md "Depth from a terrain model, and what depth makes possible"),
with f the focal length, N the f-number, s the focus distance and x a point's distance:

* circle of confusion limit ``c = d_sensor / 1500`` (the sensor diagonal over 1500);
* hyperfocal distance ``H = f^2 / (N c)``;
* blur disk diameter on the sensor ``b = (f m_s / N) x_d / (s +- x_d)``, ``m_s = f / (s - f)``,
  ``x_d = |x - s|`` (+ behind the focus plane, - before it): since ``s +- x_d = x``,
  ``b = (f m_s / N) |x - s| / x``, linear in inverse depth; ``f m_s / N`` at infinity;
* in pixels: ``b`` times the image diagonal (px) over the sensor diagonal.

Rendering (:func:`depth_of_field`): a layered gather.  The image is cut into layers by depth,
uniform in inverse depth so that the blur diameter changes by at most ``layer_px`` pixels
within one; each layer's colour (premultiplied by its coverage) and its coverage are blurred
with its disk kernel (of the layer's mean blur) and the layers are composited back to front
with "over", and the result divided by the coverage accumulated.  Behind the nearer layers a
layer's colours are extended from around them (push-pull over an image pyramid, as Kraus and
Strengert 2007 extend their sub-images) and counted as covered: a lens sees round the edge of
a near object what a pinhole photo hides, and without it a blurred near edge would show
nothing behind it (the tests' two planes, 9.6 px of blur, focus on the far one: 35.2 dB
against the ray-traced reference; 29.9 dB without the extension and with each layer blurred
by its depth bin's centre; one Gaussian per pixel, 29.9 dB).  A sharp foreground is then
not smeared by the blurred background behind it, and a blurred foreground spreads over the
background as real defocus does: the halos of one Gaussian per pixel
(:func:`gaussian_per_pixel`, the baseline) come from mixing both sides of a depth edge in
one gather.  Hand-written with OpenCV filters; no
library here does layered defocus.

Focus distance (:func:`focus_distance`): the median depth of the 2 % sharpest pixels, by the
magnitude of the Laplacian of Gaussian of the grey image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.artifacts import InputError

FULL_FRAME_DIAGONAL_MM = 43.267  # 36 x 24 mm


@dataclass(frozen=True)
class ThinLens:
    """A camera's lens and sensor: ``focal_mm``, ``f_number``, ``focus_m`` (focus distance),
    ``sensor_diagonal_mm`` (43.27 for 36 x 24 mm)."""

    focal_mm: float
    f_number: float
    focus_m: float
    sensor_diagonal_mm: float = FULL_FRAME_DIAGONAL_MM

    def __post_init__(self):
        f = self.focal_mm / 1000.0
        if not (self.focal_mm > 0 and self.f_number > 0 and self.sensor_diagonal_mm > 0):
            raise InputError(f"lens: focal, f-number and sensor must be > 0 ({self})")
        if not self.focus_m > f:
            raise InputError(f"lens: focus distance {self.focus_m} m must exceed the focal {f} m")

    @property
    def coc_mm(self) -> float:
        """Circle of confusion limit on the sensor, ``d_sensor / 1500`` (mm)."""
        return self.sensor_diagonal_mm / 1500.0

    @property
    def hyperfocal_m(self) -> float:
        """``H = f^2 / (N c)`` (m)."""
        return self.focal_mm**2 / (self.f_number * self.coc_mm) / 1000.0

    def blur_mm(self, depth_m) -> np.ndarray:
        """Blur disk diameter on the sensor (mm) of points at ``depth_m`` (inf allowed)."""
        f = self.focal_mm / 1000.0
        s = float(self.focus_m)
        m_s = f / (s - f)
        x = np.asarray(depth_m, np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            rel = np.where(np.isinf(x), 1.0, np.abs(x - s) / x)  # x_d / (s +- x_d)
        return f * m_s / self.f_number * rel * 1000.0

    def blur_px(self, depth_m, image_diagonal_px: float) -> np.ndarray:
        """Blur disk diameter in pixels of an image of diagonal ``image_diagonal_px``."""
        return self.blur_mm(depth_m) * float(image_diagonal_px) / self.sensor_diagonal_mm


def image_diagonal(shape) -> float:
    return float(np.hypot(shape[0], shape[1]))


def disk_kernel(diameter_px: float) -> np.ndarray:
    """Normalised disk of ``diameter_px``, its rim anti-aliased (each texel weighted by the
    share of it inside the disk, estimated on a 4 x 4 subgrid); a single 1 below 1 px."""
    if diameter_px <= 1.0:
        return np.ones((1, 1))
    r = 0.5 * float(diameter_px)
    n = int(np.ceil(r - 0.5))
    sub = (np.arange(4) + 0.5) / 4.0 - 0.5
    g = np.arange(-n, n + 1, dtype=np.float64)
    yy = (g[:, None, None, None] + sub[None, None, :, None]) ** 2
    xx = (g[None, :, None, None] + sub[None, None, None, :]) ** 2
    k = ((xx + yy) <= r * r).mean(axis=(2, 3))
    return k / k.sum()


def _filter(img: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    import cv2

    if kernel.size == 1:
        return img.astype(np.float64, copy=True)
    return cv2.filter2D(img.astype(np.float64), -1, kernel, borderType=cv2.BORDER_REFLECT)


def _check(rgb: np.ndarray, depth_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    img = np.asarray(rgb, np.float64)
    d = np.asarray(depth_m, np.float64)
    if img.ndim != 3 or img.shape[2] != 3 or d.shape != img.shape[:2]:
        raise InputError(f"depth of field: image {img.shape} and depth {d.shape} do not match")
    d = np.where(np.isnan(d), np.inf, d)
    if np.any(d <= 0):
        raise InputError("depth of field: depths must be > 0 (inf for the sky)")
    return img, d


def signed_blur_px(depth_m: np.ndarray, lens: ThinLens, image_diagonal_px: float) -> np.ndarray:
    """(H, W) blur diameter in pixels, negative before the focus plane (nearer than
    ``focus_m``): a quantity linear in inverse depth, increasing with depth."""
    b = lens.blur_px(depth_m, image_diagonal_px)
    return np.where(np.asarray(depth_m) < lens.focus_m, -b, b)


def depth_of_field(
    rgb: np.ndarray, depth_m: np.ndarray, lens: ThinLens, layer_px: float = 1.0, max_layers=64
) -> tuple[np.ndarray, dict]:
    """The image as ``lens`` would show it (module doc, layered gather): ``(image, info)``.

    ``rgb``: an all-in-focus linear image of the scene whose z-depth is ``depth_m``.
    ``info``: ``layers`` used, ``max_blur_px``.
    """
    img, d = _check(rgb, depth_m)
    sb = signed_blur_px(d, lens, image_diagonal(img.shape))
    lo, hi = float(sb.min()), float(sb.max())
    n = int(np.clip(np.ceil((hi - lo) / float(layer_px)), 1, int(max_layers)))
    edges = np.linspace(lo, hi, n + 1)
    idx = np.clip(np.searchsorted(edges, sb, side="right") - 1, 0, n - 1)
    acc = np.zeros_like(img)
    alpha = np.zeros(img.shape[:2])
    used = 0
    for k in range(n - 1, -1, -1):  # back (largest signed blur: farthest) to front
        m = idx == k
        if not m.any():
            continue
        used += 1
        kern = disk_kernel(abs(float(sb[m].mean())))
        # behind the nearer layers the layer goes on (what the pinhole photo cannot show):
        # its colours are extended there, so that a blurred nearer edge shows this layer
        nearer = idx < k
        cover = m | nearer
        colour = fill_from(img, m, nearer) if nearer.any() else img
        a = np.clip(_filter(cover.astype(np.float64), kern), 0.0, 1.0)
        c = _filter(colour * cover[..., None], kern)
        acc = c + (1.0 - a)[..., None] * acc
        alpha = a + (1.0 - a) * alpha
    out = acc / np.maximum(alpha, 1e-9)[..., None]
    return np.clip(out, 0.0, 1.0), {"layers": used, "max_blur_px": float(np.abs(sb).max())}


def fill_from(rgb: np.ndarray, known: np.ndarray, where: np.ndarray) -> np.ndarray:
    """``rgb`` with the pixels ``where`` set from the ``known`` ones around them (push-pull:
    coverage-weighted means over an image pyramid, the finest level that has data wins)."""
    import cv2

    num = [np.asarray(rgb, np.float64) * known[..., None]]
    den = [known.astype(np.float64)]
    while min(den[-1].shape) > 1 and (den[-1] <= 1e-6).any():
        num.append(cv2.pyrDown(num[-1]))
        den.append(cv2.pyrDown(den[-1]))
    est = num[-1] / np.maximum(den[-1], 1e-12)[..., None]
    for lv in range(len(num) - 2, -1, -1):  # pull: coarse estimates where a level lacks data
        h, w = den[lv].shape
        up = cv2.resize(est, (w, h), interpolation=cv2.INTER_LINEAR)
        wgt = np.clip(den[lv], 0.0, 1.0)[..., None]
        own = num[lv] / np.maximum(den[lv], 1e-12)[..., None]
        est = wgt * own + (1.0 - wgt) * up
    out = np.asarray(rgb, np.float64).copy()
    out[where] = est[where]
    return out


def gaussian_per_pixel(rgb: np.ndarray, depth_m: np.ndarray, lens: ThinLens) -> np.ndarray:
    """The baseline: each pixel takes a Gaussian blur of the image whose standard deviation
    matches its blur disk's (``sigma = b / 4``, the disk's own), interpolated between 1 px
    levels; depth edges mix both sides (halos)."""
    import cv2

    img, d = _check(rgb, depth_m)
    b = lens.blur_px(d, image_diagonal(img.shape))
    levels = np.arange(0.0, np.ceil(b.max()) + 1.0)
    stack = []
    for lv in levels:
        sigma = lv / 4.0
        stack.append(img.copy() if sigma < 0.25 else cv2.GaussianBlur(img, (0, 0), sigma))
    k0 = np.clip(np.floor(b).astype(int), 0, len(levels) - 1)
    k1 = np.minimum(k0 + 1, len(levels) - 1)
    w = (b - k0)[..., None]
    S = np.stack(stack)
    yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    return np.clip(S[k0, yy, xx] * (1.0 - w) + S[k1, yy, xx] * w, 0.0, 1.0)


def focus_distance(
    rgb: np.ndarray, depth_m: np.ndarray, share: float = 0.02, sigma_px: float = 1.0
) -> tuple[float, dict]:
    """The focus distance of a photo with known depth: median depth of the ``share``
    sharpest pixels by |Laplacian of Gaussian| of the grey image (``sigma_px``), among the
    pixels of finite depth away from depth edges (a depth edge is sharp whatever the focus).
    Returns ``(metres, info)``."""
    import cv2

    img, d = _check(rgb, depth_m)
    grey = img @ np.array([0.299, 0.587, 0.114])
    log = np.abs(cv2.Laplacian(cv2.GaussianBlur(grey, (0, 0), float(sigma_px)), cv2.CV_64F))
    finite = np.isfinite(d)
    inv = np.where(finite, 1.0 / np.where(finite, d, 1.0), 0.0)
    k = 2 * int(np.ceil(3 * sigma_px)) + 1
    spread = cv2.dilate(inv, np.ones((k, k))) - cv2.erode(inv, np.ones((k, k)))
    smooth = finite & (spread <= 0.05 * np.maximum(inv, 1e-12))
    smooth &= cv2.erode(finite.astype(np.uint8), np.ones((k, k))).astype(bool)
    vals = log[smooth]
    if vals.size == 0:
        raise InputError("focus distance: no pixel of finite depth away from depth edges")
    n = max(int(round(share * vals.size)), 1)
    top = np.argpartition(-vals, n - 1)[:n]
    return float(np.median(d[smooth][top])), {"pixels": int(n)}
