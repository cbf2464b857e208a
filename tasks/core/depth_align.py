"""Relative (monocular) depth made metric: a per-image affine fit to sparse metric depth.

A monocular network gives each pixel a *relative* value ``r`` (unitless, often normalised to
[0, 1]) that is, up to noise, an unknown affine map of depth or, more often, of inverse depth.
A few pixels have a metric depth ``m`` (z-depth, metres: depth-camera pixels, SfM points).
This module fits, per image, one of two forms to those samples

* ``linear``:  ``d = a r + b``          (the network outputs something affine in depth)
* ``inverse``: ``1 / d = a r + b``      (affine in inverse depth: disparity-like outputs)

and applies it to the whole relative map.  Everything here is hand-written numpy:

* :func:`fit_binned`, the robust fit (METHODS.md "Novel and future views", last paragraph:
  "averaging metric values per relative value to resist noise").  The samples are put into
  quantile bins of ``r`` (``bins`` bins of about equal counts, at least
  :data:`MIN_PER_BIN` samples each); in each bin the *median* of ``r`` and the *median* of the
  form's target (``m`` for linear, ``1 / m`` for inverse) are taken; ``a, b`` are the weighted
  least-squares line through those bin medians, each bin weighted by its sample count over
  its target squared (so that the line minimises the *relative* error of the target, which
  to first order is the relative error of depth for both forms).  Then the samples whose log
  depth ratio ``log(d(r) / m)`` lies farther from its median than ``trim_k`` robust standard
  deviations (1.4826 x the median absolute deviation; at least :data:`TRIM_FLOOR`) are set
  aside and the bins and the line are made again from the rest, up to ``iterations`` times
  or until the kept set stops changing.  Samples wrong by a factor of 2 (log ratio +-0.69)
  are far beyond the threshold for any sensible noise, so after the first pass they no
  longer pull the line.
* :func:`fit_lstsq`, the plain least-squares comparison: the same two forms, an ordinary
  unweighted least-squares line of the target on ``r`` over every sample, no bins, no
  trimming.
* The form: both fits try the forms they are allowed (``forms``) and keep the one with the
  smaller **residual**, defined for both fits alike as the median over *all* valid samples of
  the relative depth error ``|d(r_i) - m_i| / m_i`` (a sample whose predicted depth is not
  positive counts as an infinite error).  The median is indifferent to a minority of wrong
  samples, so the choice is not swayed by them either.
* :func:`apply_fit`: the fit applied to an (H, W) relative map; unknown (NaN) where the
  relative value is NaN, where the predicted depth is not finite and positive (in the
  inverse form ``a r + b <= 0``: "beyond infinity", the sky of an inverse-depth output), where
  it exceeds an optional ``max_depth`` and, with ``range_margin``, where ``r`` lies farther
  than ``range_margin`` times the samples' span outside the range of relative values the fit
  was made on (an extrapolation no sample supports: sky, or surfaces nearer or farther than
  anything measured).
* :func:`absrel`: AbsRel = mean ``|d - d*| / d*`` over the pixels valid in both maps
  (:func:`tasks.core.evaluation.depth_errors`).
* :func:`synthetic_relative`: the acceptance's input, an unknown affine map of true inverse
  depth normalised into [0, 1] plus Gaussian noise; :func:`corrupt`: a share of the metric
  samples made wrong by a factor of 2 (times 2 or times 0.5); :func:`depth_camera_samples` /
  :func:`sfm_samples`: sparse metric samples on the colour image's pixel grid (conventions of
  :mod:`tasks.core.geometry`).

Shapes and units: relative maps (H, W) float, unitless, NaN unknown; depths z-depth (metres
when the samples are metric, else the samples' units), NaN unknown; samples (N,) arrays;
pixels (N, 2) in our convention (centre of the top-left pixel at (0, 0)).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from tasks.core.evaluation import depth_errors
from tasks.core.geometry import backproject, project, transform

FORMS = ("linear", "inverse")
MIN_SAMPLES = 8  # fewer valid samples: no fit
MIN_PER_BIN = 5  # each quantile bin holds at least this many samples (fewer bins otherwise)
TRIM_FLOOR = 0.002  # the trimming threshold is never below 0.2 % (log depth ratio)


@dataclass(frozen=True)
class DepthFit:
    """One fitted map from relative value ``r`` to depth ``d``.

    ``form``: ``"linear"`` (``d = a r + b``) or ``"inverse"`` (``1 / d = a r + b``);
    ``residual``: median relative depth error over all valid samples (see the module
    docstring); ``n_samples``: valid samples given; ``n_inliers``: those kept by the trimming
    (all of them for the plain least squares); ``n_bins``: bins of the last pass (0: no bins);
    ``r_min`` / ``r_max``: range of the relative values of the kept samples.
    """

    form: str
    a: float
    b: float
    residual: float
    n_samples: int
    n_inliers: int
    n_bins: int
    r_min: float
    r_max: float

    def depth(self, r: np.ndarray) -> np.ndarray:
        """Depth (same shape as ``r``, float64) predicted at relative values ``r``; NaN where
        it is not finite and positive."""
        return predict(self.form, self.a, self.b, r)

    def to_dict(self) -> dict:
        return asdict(self)


def predict(form: str, a: float, b: float, r: np.ndarray) -> np.ndarray:
    """Depth of ``form`` with coefficients ``a, b`` at relative values ``r`` (any shape);
    NaN where not finite and positive."""
    r = np.asarray(r, np.float64)
    lin = a * r + b
    with np.errstate(divide="ignore", invalid="ignore"):
        d = lin if form == "linear" else 1.0 / lin
    if form not in FORMS:
        raise ValueError(f"form {form!r}: one of {FORMS}")
    return np.where(np.isfinite(d) & (d > 0), d, np.nan)


def relative_errors(form: str, a: float, b: float, r: np.ndarray, m: np.ndarray) -> np.ndarray:
    """(N,) ``|d(r) - m| / m`` of a fit at the samples; inf where the prediction is invalid."""
    d = predict(form, a, b, r)
    e = np.abs(d - m) / m
    return np.where(np.isfinite(e), e, np.inf)


def log_ratios(form: str, a: float, b: float, r: np.ndarray, m: np.ndarray) -> np.ndarray:
    """(N,) ``log(d(r) / m)`` of a fit at the samples; inf where the prediction is invalid."""
    d = predict(form, a, b, r)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = np.log(d / m)
    return np.where(np.isfinite(rho), rho, np.inf)


def _target(form: str, m: np.ndarray) -> np.ndarray:
    return m if form == "linear" else 1.0 / m


def _weighted_line(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """``y ~ a x + b`` by weighted least squares (weights ``w`` on squared residuals)."""
    sw = np.sqrt(w)
    A = np.stack([x * sw, sw], axis=1)
    (a, b), *_ = np.linalg.lstsq(A, y * sw, rcond=None)
    return float(a), float(b)


def _valid_samples(r, m) -> tuple[np.ndarray, np.ndarray]:
    r = np.asarray(r, np.float64).ravel()
    m = np.asarray(m, np.float64).ravel()
    if r.shape != m.shape:
        raise ValueError(f"{r.shape=} and {m.shape=}: one relative value per metric sample")
    ok = np.isfinite(r) & np.isfinite(m) & (m > 0)
    r, m = r[ok], m[ok]
    if len(r) < MIN_SAMPLES:
        raise ValueError(f"{len(r)} valid samples (relative and metric depth known), need "
                         f"{MIN_SAMPLES}")  # fmt: skip
    if float(r.max() - r.min()) <= 0.0:
        raise ValueError("the relative depth is the same at every sample: no scale to fit")
    return r, m


def bin_medians(r: np.ndarray, t: np.ndarray, bins: int) -> tuple[np.ndarray, ...]:
    """Quantile bins of ``r``: per non-empty bin (median r, median t, count), (B,) each.

    ``bins`` is lowered so that each bin holds about :data:`MIN_PER_BIN` samples or more;
    equal quantile edges (many equal ``r``) merge into one bin."""
    n = len(r)
    k = int(max(2, min(int(bins), n // MIN_PER_BIN)))
    edges = np.unique(np.quantile(r, np.linspace(0.0, 1.0, k + 1)))
    idx = np.clip(np.searchsorted(edges, r, side="right") - 1, 0, max(len(edges) - 2, 0))
    xs, ys, cs = [], [], []
    for j in np.unique(idx):
        sel = idx == j
        xs.append(np.median(r[sel]))
        ys.append(np.median(t[sel]))
        cs.append(int(sel.sum()))
    return np.asarray(xs), np.asarray(ys), np.asarray(cs, np.float64)


def _fit_form_binned(r, m, form, bins, trim_k, iterations) -> DepthFit:
    t = _target(form, m)
    keep = np.ones(len(r), bool)
    a = b = float("nan")
    nb = 0
    for _ in range(int(iterations) + 1):
        x, y, c = bin_medians(r[keep], t[keep], bins)
        nb = len(x)
        if nb < 2:
            break
        a, b = _weighted_line(x, y, c / np.maximum(y, 1e-300) ** 2)
        rho = log_ratios(form, a, b, r, m)
        dev = np.abs(rho - np.median(rho[keep]))
        thr = max(float(trim_k) * 1.4826 * float(np.median(dev[keep])), TRIM_FLOOR)
        new = dev <= thr
        if new.sum() < MIN_SAMPLES or np.array_equal(new, keep):
            break
        keep = new
    e = relative_errors(form, a, b, r, m)
    return DepthFit(form=form, a=a, b=b, residual=float(np.median(e)), n_samples=len(r),
                    n_inliers=int(keep.sum()), n_bins=nb, r_min=float(r[keep].min()),
                    r_max=float(r[keep].max()))  # fmt: skip


def _best(fits: list[DepthFit]) -> DepthFit:
    ok = [f for f in fits if math.isfinite(f.a) and math.isfinite(f.b)]
    if not ok:
        raise ValueError("no form could be fitted")
    return min(ok, key=lambda f: (f.residual, FORMS.index(f.form)))


def _check_forms(forms) -> tuple[str, ...]:
    forms = tuple(forms)
    bad = [f for f in forms if f not in FORMS]
    if bad or not forms:
        raise ValueError(f"forms {forms}: a non-empty subset of {FORMS}")
    return forms


def fit_binned(
    r: np.ndarray,
    m: np.ndarray,
    forms=FORMS,
    bins: int = 32,
    trim_k: float = 3.0,
    iterations: int = 5,
) -> DepthFit:
    """The robust binned fit of metric depth ``m`` (N,) to relative values ``r`` (N,) at the
    same pixels (module docstring), over the allowed ``forms``; the form with the smaller
    residual.  Non-finite samples and ``m <= 0`` are ignored.  ValueError with fewer than
    :data:`MIN_SAMPLES` valid samples or a constant ``r``."""
    r, m = _valid_samples(r, m)
    forms = _check_forms(forms)
    return _best([_fit_form_binned(r, m, f, bins, trim_k, iterations) for f in forms])


def fit_lstsq(r: np.ndarray, m: np.ndarray, forms=FORMS) -> DepthFit:
    """Plain least squares (no bins, no robustness): per form the ordinary least-squares line
    of the target (``m`` or ``1 / m``) on ``r`` over every valid sample; the form with the
    smaller residual (the same residual as :func:`fit_binned`)."""
    r, m = _valid_samples(r, m)
    fits = []
    for form in _check_forms(forms):
        a, b = _weighted_line(r, _target(form, m), np.ones(len(r)))
        e = relative_errors(form, a, b, r, m)
        fits.append(DepthFit(form=form, a=a, b=b, residual=float(np.median(e)),
                             n_samples=len(r), n_inliers=len(r), n_bins=0,
                             r_min=float(r.min()), r_max=float(r.max())))  # fmt: skip
    return _best(fits)


def apply_fit(
    fit: DepthFit,
    relative: np.ndarray,
    range_margin: float | None = None,
    max_depth: float | None = None,
) -> np.ndarray:
    """(H, W) float32 depth of the (H, W) ``relative`` map under ``fit``; NaN where
    ``relative`` is NaN, where the predicted depth is not finite and positive, above
    ``max_depth`` (None: no limit) or, with ``range_margin`` (None: no limit), where the
    relative value lies more than ``range_margin * (r_max - r_min)`` outside the fit's
    ``[r_min, r_max]`` (sky, or anything beyond what the samples measured)."""
    r = np.asarray(relative, np.float64)
    d = fit.depth(r)
    if range_margin is not None:
        pad = float(range_margin) * (fit.r_max - fit.r_min)
        with np.errstate(invalid="ignore"):
            d[(r < fit.r_min - pad) | (r > fit.r_max + pad)] = np.nan
    if max_depth is not None:
        with np.errstate(invalid="ignore"):
            d[d > float(max_depth)] = np.nan
    return d.astype(np.float32)


def absrel(depth: np.ndarray, depth_gt: np.ndarray) -> float:
    """AbsRel = mean ``|d - d*| / d*`` over the pixels where both (H, W) maps are finite and
    ``d* > 0`` (NaN when there is none)."""
    return depth_errors(depth, depth_gt)["absrel"]


# ------------------------------------------------------------------------------ inputs


def synthetic_relative(depth_z: np.ndarray, noise: float, rng: np.random.Generator) -> np.ndarray:
    """A simulated monocular network output for a true (H, W) z-depth map (NaN / inf: sky).

    ``r = lo + (hi - lo) (q - q_min) / (q_max - q_min) + N(0, noise)`` with ``q = 1 / depth``
    (0 for the sky: inverse depth at infinity), ``q_min`` / ``q_max`` over the pixels with a
    depth, and ``lo ~ U(0, 0.2)``, ``hi ~ U(0.8, 1)`` drawn from ``rng``: an affine map of true
    inverse depth the fit does not know, its noise-free values inside [0, 1] (the sky below
    ``lo``), Gaussian noise of std ``noise`` in those units.  (H, W) float32.
    """
    z = np.asarray(depth_z, np.float64)
    hit = np.isfinite(z) & (z > 0)
    if not hit.any():
        raise ValueError("no pixel has a depth")
    q = np.where(hit, 1.0 / np.where(hit, z, 1.0), 0.0)
    q_min, q_max = float(q[hit].min()), float(q[hit].max())
    lo, hi = rng.uniform(0.0, 0.2), rng.uniform(0.8, 1.0)
    r = lo + (hi - lo) * (q - q_min) / max(q_max - q_min, 1e-12)
    if noise > 0:
        r = r + rng.normal(0.0, float(noise), r.shape)
    return r.astype(np.float32)


def corrupt(
    m: np.ndarray, fraction: float, rng: np.random.Generator, factors=(2.0, 0.5)
) -> tuple[np.ndarray, np.ndarray]:
    """``(m', wrong)``: a copy of the (N,) metric samples with ``round(fraction * N)`` of them,
    chosen at random, multiplied by one of ``factors`` (each with equal chance: wrong by a
    factor of 2 either way), and the (N,) bool mask of those."""
    m = np.array(m, np.float64, copy=True)
    n = len(m)
    k = int(round(float(fraction) * n))
    wrong = np.zeros(n, bool)
    if k > 0:
        idx = rng.choice(n, k, replace=False)
        wrong[idx] = True
        m[idx] *= rng.choice(np.asarray(factors, np.float64), k)
    return m, wrong


def depth_camera_samples(
    depth_m: np.ndarray,
    K_depth: np.ndarray,
    K_color: np.ndarray,
    n: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``n`` random valid pixels of a depth frame, on the colour image's grid.

    ``depth_m``: (Hd, Wd) z-depth, NaN or <= 0 missing; the depth and colour cameras share
    their centre and orientation (identity extrinsics, as in the built-in scene and RGB-D
    data sets) and differ in ``K``.  Each pixel is back-projected with ``K_depth`` and
    projected with ``K_color`` (:func:`tasks.core.geometry.backproject`, ``project``; the
    same z).  Returns ``(uv (N, 2) colour pixels, z (N,) metres)``.
    """
    z = np.asarray(depth_m, np.float64)
    vv, uu = np.nonzero(np.isfinite(z) & (z > 0))
    if len(uu) > n:
        pick = np.sort(rng.choice(len(uu), int(n), replace=False))
        vv, uu = vv[pick], uu[pick]
    zs = z[vv, uu]
    eye = np.hstack([np.eye(3), np.zeros((3, 1))])
    X = backproject(K_depth, eye, np.stack([uu, vv], 1).astype(np.float64), zs)
    uv, zc = project(K_color, eye, X)
    return uv, zc


def sfm_samples(
    model, view: int, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``n`` SfM observations of view index ``view`` of a
    :class:`~tasks.core.artifacts.SparseModel`: ``(uv (N, 2) the observed pixels, z (N,) the
    points' z in that camera, model units)``; points behind the camera are dropped."""
    sel = np.flatnonzero(np.asarray(model.obs_view) == view)
    uv = np.asarray(model.obs_uv, np.float64)[sel]
    X = np.asarray(model.points_xyz, np.float64)[np.asarray(model.obs_point)[sel]]
    if len(X) == 0:
        return np.zeros((0, 2)), np.zeros(0)
    z = transform(np.asarray(model.cam_from_world[view], np.float64), X)[:, 2]
    ok = np.isfinite(z) & (z > 0) & np.isfinite(uv).all(1)
    uv, z = uv[ok], z[ok]
    if len(z) > n:
        pick = np.sort(rng.choice(len(z), int(n), replace=False))
        uv, z = uv[pick], z[pick]
    return uv, z
