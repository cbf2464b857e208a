"""Adaptive choice of a camera array's views: the few that predict all the others.

The all-views result of an array reproduces each of its views; a subset reproduces a view it
left out only as well as the view can be synthesised from the subset's colour and depth.  So
the distance between the result from n views and the result from all of them is measured, on
a coarse pass, as the error of every left-out view synthesised from the chosen ones by
:func:`tasks.core.warp.dibr`: the RMS RGB difference over the view's pixels of known depth
(the distance PSNR measures), the pixels no chosen view sees counted with their hole-filled
colour (so a view whose content the subset misses scores badly).

:func:`choose_views` is greedy: it starts from the grid's four corners (the widest baselines
a subset of four has; on a flat, fully visible scene they predict every other view), then
adds the view predicted worst, until ``n_max`` views are chosen or every left-out view is
predicted within ``tol`` grey levels RMS.  Hand-written: no library chooses views this way; the
synthesis is :mod:`tasks.core.warp`'s.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tasks.core.warp import Source, dibr


def corner_views(grid_rc: dict[str, tuple[int, int]]) -> list[str]:
    """The views at the grid's four corners (fewer if the grid has one row or column)."""
    rows = [rc[0] for rc in grid_rc.values()]
    cols = [rc[1] for rc in grid_rc.values()]
    corners = {(r, c) for r in (min(rows), max(rows)) for c in (min(cols), max(cols))}
    return sorted(n for n, rc in grid_rc.items() if tuple(rc) in corners)


def prediction_error(chosen: Sequence[Source], view: Source, depth_tol: float = 0.02) -> float:
    """RMS RGB difference (grey levels, 0..255) between ``view`` and its synthesis from
    ``chosen`` (holes filled), over the pixels of ``view`` whose depth is known."""
    rgb = np.asarray(view.rgb)
    h, w = rgb.shape[:2]
    out = dibr(list(chosen), view.K_image, view.cam_from_world, w, h, depth_tol=depth_tol)
    known = np.isfinite(np.asarray(view.depth_z_m)) if view.depth_z_m.shape == (h, w) else None
    sq = ((out.rgb.astype(np.float32) - rgb.astype(np.float32)) ** 2).mean(axis=2)
    return float(np.sqrt(sq[known].mean() if known is not None and known.any() else sq.mean()))


def choose_views(
    views: dict[str, Source],
    grid_rc: dict[str, tuple[int, int]],
    n_max: int,
    tol: float,
    depth_tol: float = 0.02,
) -> tuple[list[str], list[dict]]:
    """Greedy adaptive choice (module doc).

    ``views``: every grid view's (coarse) colour, depth, K and pose; ``grid_rc``: its (row,
    column) on the grid.  Returns ``(chosen names, history)``; ``history[k]``: the chosen
    views after step k, the worst-predicted left-out view and its error, and the mean error.
    """
    names = list(views)
    if n_max < 1:
        raise ValueError(f"{n_max=}: at least one view must be chosen")
    chosen = [n for n in corner_views({n: grid_rc[n] for n in names})][: int(n_max)]
    history = []
    while True:
        rest = [n for n in names if n not in chosen]
        if not rest:
            history.append({"chosen": list(chosen), "worst": None, "worst_error": 0.0,
                            "mean_error": 0.0})  # fmt: skip
            break
        errors = {n: prediction_error([views[c] for c in chosen], views[n], depth_tol)
                  for n in rest}  # fmt: skip
        worst = max(rest, key=lambda n: (errors[n], n))
        history.append({"chosen": list(chosen), "worst": worst, "worst_error": errors[worst],
                        "mean_error": float(np.mean(list(errors.values())))})  # fmt: skip
        if errors[worst] <= tol or len(chosen) >= n_max:
            break
        chosen.append(worst)
    return chosen, history
