"""Step 3 of the texture stage (:mod:`tasks.surface.texture`): photo-consistency, the views
whose colour of a face (or vertex) is an outlier among the views that see it."""

from __future__ import annotations

import numpy as np


def _sorted_median(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Median along axis 0 of ``values`` (L, n, ...) sorted with NaN last; counts (n,) > 0."""
    lo = ((counts - 1) // 2).astype(np.int64)
    hi = (counts // 2).astype(np.int64)
    shape = (1,) + values.shape[1:]
    lo_i = np.broadcast_to(lo.reshape((1, -1) + (1,) * (values.ndim - 2)), shape)
    hi_i = np.broadcast_to(hi.reshape((1, -1) + (1,) * (values.ndim - 2)), shape)
    return 0.5 * (
        np.take_along_axis(values, lo_i, axis=0)[0] + np.take_along_axis(values, hi_i, axis=0)[0]
    )


def photo_consistent(
    visible: np.ndarray,
    colour: np.ndarray,
    p,
    spread: np.ndarray | None = None,
    chunk: int = 65536,
) -> np.ndarray:
    """(L, N) bool: ``visible`` without the views whose colour is an outlier (step 3).

    ``visible`` (L, N) bool and ``colour`` (L, N, 3) of N faces (or vertices).  A view is an
    outlier when its colour is farther from the per-channel median than
    ``outlier_factor * max(median distance, outlier_min_colour) + spread``, ``spread`` being
    the median over the views of the colour spread inside the face ((L, N), 0 when None): a
    face with texture inside it gives each view's mean colour that much sampling freedom.
    Items seen by fewer than ``outlier_min_views`` views are left as they are.
    """
    out = visible.copy()
    counts = visible.sum(axis=0)
    check = np.flatnonzero(counts >= max(int(p["outlier_min_views"]), 2))
    factor = float(p["outlier_factor"])
    floor = float(p["outlier_min_colour"])
    for s in range(0, len(check), chunk):
        idx = check[s : s + chunk]
        vis = visible[:, idx]
        c = colour[:, idx].astype(np.float32)
        c[~vis] = np.nan
        n = counts[idx]
        med = _sorted_median(np.sort(c, axis=0), n)  # (n, 3)
        d = np.linalg.norm(c - med[None], axis=2)  # (L, n), NaN where not visible
        dmed = _sorted_median(np.sort(d, axis=0), n)
        thr = factor * np.maximum(dmed, floor)
        if spread is not None:
            sp = spread[:, idx].astype(np.float32)
            sp[~vis] = np.nan
            thr = thr + _sorted_median(np.sort(sp, axis=0), n)
        with np.errstate(invalid="ignore"):
            bad = vis & (d > thr[None])
        out[:, idx] = vis & ~bad
    return out
