"""Haze, depth of field and focus distance from depth (tasks/enhance), on scenes with known
answers: the scattering model inverted exactly, thin-lens formulas against hand-computed
values, and a thin-lens ray tracer of textured planes (rays averaged over the aperture) as
the reference for the layered depth of field."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.artifacts import InputError
from tasks.core import haze
from tasks.enhance import lens

# ------------------------------------------------------------------------------------------
# Scenes
# ------------------------------------------------------------------------------------------


def texture(h: int, w: int, seed: int, cell: int = 3) -> np.ndarray:
    """(h, w, 3) colourful detail in [0, 1]: blocks of ``cell`` px, slightly smoothed."""
    import cv2

    rng = np.random.default_rng(seed)
    coarse = rng.uniform(0.0, 1.0, (h // cell + 1, w // cell + 1, 3))
    img = cv2.resize(coarse, (w + cell, h + cell), interpolation=cv2.INTER_NEAREST)[:h, :w]
    return np.clip(cv2.GaussianBlur(img, (0, 0), 0.6), 0.0, 1.0)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return 10 * math.log10(1.0 / float(np.mean((a - b) ** 2)))


H, W = 120, 160


class Planes:
    """Fronto-parallel textured planes seen by a camera at the origin looking along +z.

    Plane k at depth ``z[k]`` shows ``tex[k]`` where ``mask[k]``, both given in the pinhole
    image of focal ``fpx`` (the all-in-focus photo is their front-to-back composite)."""

    def __init__(self, z, masks, seed=0, fpx=150.0):
        self.z = list(z)
        self.mask = [np.asarray(m, bool) for m in masks]
        self.tex = [texture(H, W, seed + k) for k in range(len(self.z))]
        self.fpx, self.cx, self.cy = fpx, (W - 1) / 2, (H - 1) / 2

    def pinhole(self):
        rgb = np.zeros((H, W, 3))
        depth = np.full((H, W), np.inf)
        for k in np.argsort(self.z)[::-1]:  # far to near, nearer overwrite
            m = self.mask[k]
            rgb[m], depth[m] = self.tex[k][m], self.z[k]
        return rgb, depth

    def thin_lens(self, L: lens.ThinLens, samples: int = 24) -> np.ndarray:
        """Rays from a ``samples`` x ``samples`` stratified grid over the aperture (diameter
        f / N) through each pixel's point on the focus plane, the first plane hit coloured
        (bilinear in its texture), averaged."""
        f = L.focal_mm / 1000.0
        D = f / L.f_number
        s = L.focus_m
        g = (np.arange(samples) + 0.5) / samples * 2 - 1
        lx, ly = np.meshgrid(g, g)
        inside = lx**2 + ly**2 <= 1.0
        lx, ly = lx[inside] * D / 2, ly[inside] * D / 2
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        px = (u - self.cx) / self.fpx * s  # the pixel's point on the focus plane
        py = (v - self.cy) / self.fpx * s
        out = np.zeros((H, W, 3))
        order = np.argsort(self.z)
        for ax, ay in zip(lx, ly):
            col = np.zeros((H, W, 3))
            done = np.zeros((H, W), bool)
            for k in order:  # near to far: the first hit wins
                z = self.z[k]
                X = ax + (px - ax) * z / s
                Y = ay + (py - ay) * z / s
                uu = X / z * self.fpx + self.cx
                vv = Y / z * self.fpx + self.cy
                ok = (uu >= 0) & (uu <= W - 1) & (vv >= 0) & (vv <= H - 1)
                ui = np.clip(np.rint(uu).astype(int), 0, W - 1)
                vi = np.clip(np.rint(vv).astype(int), 0, H - 1)
                hit = ok & self.mask[k][vi, ui] & ~done
                c = bilinear(self.tex[k], uu, vv)
                col[hit] = c[hit]
                done |= hit
            out += col
        return out / len(lx)


def bilinear(img, x, y):
    x = np.clip(x, 0, img.shape[1] - 1.001)
    y = np.clip(y, 0, img.shape[0] - 1.001)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    return (
        img[y0, x0] * (1 - fx) * (1 - fy)
        + img[y0, x0 + 1] * fx * (1 - fy)
        + img[y0 + 1, x0] * (1 - fx) * fy
        + img[y0 + 1, x0 + 1] * fx * fy
    )


def lens_for(fpx: float, focus_m: float, focal_mm=100.0, f_number=0.7) -> lens.ThinLens:
    """A lens whose blur formula matches a pinhole image of focal ``fpx``: the sensor
    diagonal such that the image distance (f s / (s - f)) spans ``fpx`` pixels."""
    f = focal_mm / 1000.0
    v_mm = focal_mm * focus_m / (focus_m - f)
    diag_px = math.hypot(H, W)
    return lens.ThinLens(focal_mm, f_number, focus_m, sensor_diagonal_mm=v_mm * diag_px / fpx)


# ------------------------------------------------------------------------------------------
# Thin-lens formulas
# ------------------------------------------------------------------------------------------


def test_thin_lens_values_computed_by_hand():
    # 50 mm f/2 on full frame focused at 5 m; a point at 10 m
    L = lens.ThinLens(50.0, 2.0, 5.0)
    assert L.coc_mm == pytest.approx(43.267 / 1500)  # 0.028845 mm
    assert L.hyperfocal_m == pytest.approx(2500 / (2 * 0.028845) / 1000, rel=1e-4)  # 43.33 m
    m_s = 0.05 / (5.0 - 0.05)  # 0.010101
    b_far = 0.05 * m_s / 2.0 * (10.0 - 5.0) / (5.0 + 5.0) * 1000  # x_d / (s + x_d): 0.12626 mm
    assert float(L.blur_mm(10.0)) == pytest.approx(b_far, rel=1e-12)
    assert float(L.blur_mm(10.0)) == pytest.approx(0.126263, rel=1e-5)
    b_near = 0.05 * m_s / 2.0 * (5.0 - 2.5) / (5.0 - 2.5) * 1000  # x_d / (s - x_d) at 2.5 m
    assert float(L.blur_mm(2.5)) == pytest.approx(b_near, rel=1e-12)  # 0.25253 mm
    assert float(L.blur_mm(5.0)) == 0.0
    assert float(L.blur_mm(np.inf)) == pytest.approx(0.05 * m_s / 2.0 * 1000)  # 0.25253 mm
    # a 6000 x 4000 photo: 7211.1 px over 43.267 mm, 166.7 px per mm
    assert float(L.blur_px(10.0, math.hypot(6000, 4000))) == pytest.approx(21.044, rel=1e-4)
    with pytest.raises(InputError, match="must exceed the focal"):
        lens.ThinLens(50.0, 2.0, 0.04)


def test_disk_kernel_is_a_normalised_disk_of_the_diameter():
    k = lens.disk_kernel(9.0)
    assert k.shape == (9, 9) and k.sum() == pytest.approx(1.0)
    assert k[4, 4] == k.max() and k[0, 0] == 0.0  # the corners lie outside
    yy, xx = np.mgrid[-4:5, -4:5]
    r2 = float((k * (xx**2 + yy**2)).sum())
    assert r2 == pytest.approx((9.0 / 2) ** 2 / 2, rel=0.05)  # E[r^2] of a disk: R^2 / 2
    assert lens.disk_kernel(0.7).shape == (1, 1)


# ------------------------------------------------------------------------------------------
# Depth of field against the ray-traced reference
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def two_planes():
    fg = np.zeros((H, W), bool)
    fg[25:95, 20:80] = True  # a card at 2 m in front of a wall at 20 m
    return Planes([2.0, 20.0], [fg, np.ones((H, W), bool)])


@pytest.mark.parametrize("focus_m", [2.0, 20.0])
def test_layered_depth_of_field_matches_the_thin_lens_rays(two_planes, focus_m):
    rgb, depth = two_planes.pinhole()
    L = lens_for(two_planes.fpx, focus_m)
    ref = two_planes.thin_lens(L)
    ours, info = lens.depth_of_field(rgb, depth, L)
    gauss = lens.gaussian_per_pixel(rgb, depth, L)
    m = 12  # the border, where the rays leave the textures
    crop = (slice(m, H - m), slice(m, W - m))
    p_ours, p_gauss = psnr(ours[crop], ref[crop]), psnr(gauss[crop], ref[crop])
    p_sharp = psnr(rgb[crop], ref[crop])
    print(
        f"\nfocus {focus_m} m: blur up to {info['max_blur_px']:.1f} px, {info['layers']} "
        f"layers: layered {p_ours:.2f} dB, Gaussian per pixel {p_gauss:.2f}, none {p_sharp:.2f}"
    )
    assert info["max_blur_px"] > 8.0  # real defocus to model
    assert p_ours >= 30.0
    assert p_ours > p_gauss + 1.0
    assert p_sharp < p_ours - 8.0


def test_focus_distance_of_a_ray_traced_photo():
    fg = np.zeros((H, W), bool)
    fg[15:65, 10:70] = True
    mid = np.zeros((H, W), bool)
    mid[50:110, 60:150] = True
    scene = Planes([2.0, 6.0, 30.0], [fg, mid, np.ones((H, W), bool)], seed=7)
    rgb, depth = scene.pinhole()
    for focus in (2.0, 6.0, 30.0):
        photo = scene.thin_lens(lens_for(scene.fpx, focus), samples=16)
        est, info = lens.focus_distance(photo, depth)
        assert info["pixels"] > 100
        assert abs(est / focus - 1.0) <= 0.10, (focus, est)


# ------------------------------------------------------------------------------------------
# Haze
# ------------------------------------------------------------------------------------------


def hazy_landscape(seed: int = 1):
    """(J, depth) of a colourful landscape receding from 100 m to 3 km, sky in the top rows."""
    J = texture(H, W, seed)
    rows = np.linspace(1.0, 0.0, H - 30)[:, None] * np.ones((1, W))
    depth = np.full((H, W), np.inf)
    depth[30:] = 100.0 * (30.0**rows)  # 100 m at the bottom, 3000 m at the horizon
    J[:30] = 0.0  # the sky is the airlight itself
    return J, depth


def test_haze_removed_with_its_depth_is_the_scene():
    J, depth = hazy_landscape()
    A = np.array([0.8, 0.85, 0.9])
    beta = haze.beta_from_depth(depth)
    assert np.exp(-beta * 3000.0) == pytest.approx(haze.T_FAR)
    hazy = haze.add_haze(J, depth, beta, A)
    assert np.allclose(hazy[:30], A)  # the sky
    out, info = haze.dehaze_with_depth(hazy, depth, beta="far")
    assert info["beta"] == pytest.approx(beta)
    assert np.allclose(info["airlight"], A)  # found in the sky, from the dark channel
    assert np.allclose(out[30:], J[30:], atol=1e-9)


def test_depth_dehazing_beats_the_dark_channel_prior():
    J, depth = hazy_landscape(seed=4)
    A = np.array([0.8, 0.85, 0.9])
    beta = 2.0 / 3000.0  # thick haze: t = 0.14 at the horizon
    hazy = haze.add_haze(J, depth, beta, A)
    ground = slice(30, H)
    ours, _ = haze.dehaze_with_depth(hazy, depth, beta=beta)
    dcp, t, A_dcp = haze.dehaze_dark_channel(hazy)
    p_hazy = psnr(hazy[ground], J[ground])
    p_ours, p_dcp = psnr(ours[ground], J[ground]), psnr(dcp[ground], J[ground])
    assert p_dcp > p_hazy + 2.0  # the baseline works ...
    assert p_ours > p_dcp + 3.0  # ... and depth does better
    # the prior's transmission gives a depth that grows with the true one
    d = haze.depth_from_transmission(t, beta)[ground]
    r = np.corrcoef(np.log(d.ravel()), np.log(depth[ground].ravel()))[0, 1]
    assert r > 0.5


def test_beta_is_fitted_from_the_image_and_its_depth():
    J, depth = hazy_landscape(seed=5)
    A = np.array([0.8, 0.85, 0.9])
    for beta in (2e-4, 6e-4, 1.5e-3):
        hazy = haze.add_haze(J, depth, beta, A)
        assert haze.estimate_beta(hazy, depth, A) == pytest.approx(beta, rel=0.15)
    out, info = haze.dehaze_with_depth(haze.add_haze(J, depth, 6e-4, A), depth)
    assert info["beta"] == pytest.approx(6e-4, rel=0.15)  # the default: fitted


def test_guided_filter_keeps_the_guides_edges():
    guide = np.zeros((40, 40))
    guide[:, 20:] = 1.0
    rng = np.random.default_rng(0)
    src = guide * 0.6 + 0.2 + rng.normal(0, 0.05, guide.shape)
    out = haze.guided_filter(guide, src, radius=5, eps=1e-3)
    assert abs(out[:, 17].mean() - 0.2) < 0.02 and abs(out[:, 22].mean() - 0.8) < 0.02
    assert out[:, :15].std() < 0.5 * src[:, :15].std()  # and smooths the noise
    flat = haze.guided_filter(np.full((40, 40), 0.5), src, radius=5, eps=1e-3)
    assert flat[:, :10].std() < 0.02  # a flat guide: a box mean


def test_bad_inputs_name_the_problem():
    with pytest.raises(InputError, match="does not match"):
        haze.dehaze_with_depth(np.zeros((4, 4, 3)), np.ones((5, 4)))
    with pytest.raises(InputError, match="must be > 0"):
        haze.add_haze(np.zeros((4, 4, 3)), np.zeros((4, 4)), 0.1, [1, 1, 1])
    with pytest.raises(InputError, match="no finite depth"):
        haze.beta_from_depth(np.full((4, 4), np.inf))
