"""Adaptive choice of a camera array's views: the few that predict all the others.

The all-views result of an array reproduces each of its views; a subset reproduces a view it
left out only as well as the view can be synthesised from the subset's colour and depth.  So
the distance between the result from n views and the result from all of them is measured, on
a coarse pass, as the error of every left-out view synthesised from the chosen ones by
:func:`tasks.core.warp.dibr`: the RMS RGB difference over all the view's pixels (the distance
PSNR measures), the pixels no chosen view sees counted with their hole-filled colour (so a
view whose content the subset misses scores badly).

:func:`choose_views` is greedy: it starts from the grid's four corners (the widest baselines
a subset of four has; on a flat, fully visible scene they predict every other view), then
adds the view predicted worst, until ``n_max`` views are chosen or every left-out view is
predicted within ``tol`` grey levels RMS.  Only the chosen views' depth is needed (a left-out
view is compared by its colour alone), so it asks for a view's depth once it chooses the view.
Hand-written: no library chooses views this way; the synthesis is :mod:`tasks.core.warp`'s.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from tasks.core.artifacts import InputError
from tasks.core.geometry import camera_center
from tasks.core.multibaseline import grid_step
from tasks.core.warp import Source, dibr


def grid_positions(names: Sequence[str], poses: np.ndarray) -> dict[str, tuple[int, int]]:
    """Each view's (row, column) on the array's grid, from its pose.

    ``poses`` (N, 3, 4) ``cam_from_world`` of one rectified array (one rotation): the camera
    centres in the first view's camera frame, x to the right (columns) and y down (rows), in
    grid steps (:func:`tasks.core.multibaseline.grid_step`) from the top-left one, rounded.
    InputError when two views fall on one grid position.
    """
    poses = np.asarray(poses, np.float64)
    centres = camera_center(poses)
    step = grid_step(centres)
    if not np.isfinite(step) or step <= 0:
        raise InputError(f"views: {len(names)} view(s) at one place make no camera array")
    local = (poses[0][:, :3] @ (centres - centres[0]).T).T
    rows = np.round((local[:, 1] - local[:, 1].min()) / step).astype(int)
    cols = np.round((local[:, 0] - local[:, 0].min()) / step).astype(int)
    out: dict[str, tuple[int, int]] = {}
    seen: dict[tuple[int, int], str] = {}
    for n, r, c in zip(names, rows, cols):
        rc = (int(r), int(c))
        if rc in seen:
            raise InputError(
                f"views: {seen[rc]} and {n} are on one grid position {rc} of the array (grid "
                f"step {step:.4g}): views=array needs one view per position"
            )
        seen[rc] = str(n)
        out[str(n)] = rc
    return out


FIXED_COUNTS = (4, 5, 7, 11)


def fixed_pattern(grid_rc: dict[str, tuple[int, int]], n: int) -> list[str]:
    """The fixed patterns of METHODS.md, for a grid of any size (the 5 x 5 array's positions
    in brackets): 4, the corners; 5, the corners and the centre ([2, 2]; not a published one);
    7, the corners, the centre and the middle of the first and last columns ([2, 0], [2, 4]);
    11, the 3 x 3 pattern of the first, middle and last rows and columns, and the middle row's
    quarter columns ([2, 1], [2, 3]); the grid's count, every view.  InputError for any other
    n, or a pattern position without a view."""
    rows = sorted({rc[0] for rc in grid_rc.values()})
    cols = sorted({rc[1] for rc in grid_rc.values()})
    if n == len(grid_rc):
        return sorted(grid_rc)
    r0, rm, r1 = rows[0], rows[len(rows) // 2], rows[-1]
    c0, cm, c1 = cols[0], cols[len(cols) // 2], cols[-1]
    corners = [(r0, c0), (r0, c1), (r1, c0), (r1, c1)]
    if n == 4:
        want = corners
    elif n == 5:
        want = [*corners, (rm, cm)]
    elif n == 7:
        want = [*corners, (rm, cm), (rm, c0), (rm, c1)]
    elif n == 11:
        quarter = [cols[len(cols) // 4], cols[(3 * len(cols)) // 4]]
        want = [(r, c) for r in (r0, rm, r1) for c in (c0, cm, c1)] + [(rm, c) for c in quarter]
    else:
        raise InputError(
            f"views.n={n} with views.choice=fixed: the fixed patterns have "
            f"{', '.join(map(str, FIXED_COUNTS))} or all {len(grid_rc)} views"
        )
    at = {rc: name for name, rc in grid_rc.items()}
    missing = [rc for rc in dict.fromkeys(want) if rc not in at]
    if missing or len(set(want)) != n:
        raise InputError(
            f"views.n={n} with views.choice=fixed: the {len(rows)} x {len(cols)} grid has no "
            f"view at {missing or 'distinct positions'} of the pattern"
        )
    return [at[rc] for rc in want]


def coarse_view(rgb: np.ndarray, K: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """``(rgb resized to width pixels wide (area average), K of the resized grid)``; the
    image itself when it is no wider.  Pixel centres stay OpenCV's (u + 0.5 scales)."""
    h, w = rgb.shape[:2]
    if width >= w:
        return rgb, np.asarray(K, np.float64)
    s = width / w
    hh = max(1, int(round(h * s)))
    sx, sy = width / w, hh / h
    out = cv2.resize(rgb, (int(width), hh), interpolation=cv2.INTER_AREA)
    K2 = np.asarray(K, np.float64).copy()
    K2[0] *= sx
    K2[1] *= sy
    K2[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    K2[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    return out, K2


def nearest(chosen: Sequence[Source], view: Source, k: int) -> list[Source]:
    """The ``k`` of ``chosen`` whose camera centres are nearest ``view``'s (ties by name)."""
    c = camera_center(np.asarray(view.cam_from_world, np.float64))
    d = [(float(np.linalg.norm(camera_center(np.asarray(s.cam_from_world)) - c)), s.name, s)
         for s in chosen]  # fmt: skip
    return [s for _, _, s in sorted(d, key=lambda x: x[:2])[: max(1, int(k))]]


def corner_views(grid_rc: dict[str, tuple[int, int]]) -> list[str]:
    """The views at the grid's four corners (fewer if the grid has one row or column)."""
    rows = [rc[0] for rc in grid_rc.values()]
    cols = [rc[1] for rc in grid_rc.values()]
    corners = {(r, c) for r in (min(rows), max(rows)) for c in (min(cols), max(cols))}
    return sorted(n for n, rc in grid_rc.items() if tuple(rc) in corners)


def prediction_error(
    chosen: Sequence[Source], view: Source, depth_tol: float = 0.02, n_sources: int = 0
) -> float:
    """RMS RGB difference (grey levels, 0..255) over all pixels of ``view`` between its
    colour and its synthesis from ``chosen`` (holes filled; from the ``n_sources`` nearest of
    them, 0: all).  ``view``'s own depth is not used."""
    rgb = np.asarray(view.rgb)
    h, w = rgb.shape[:2]
    srcs = nearest(chosen, view, n_sources) if n_sources > 0 else list(chosen)
    out = dibr(srcs, view.K_image, view.cam_from_world, w, h, depth_tol=depth_tol)
    sq = ((out.rgb.astype(np.float32) - rgb.astype(np.float32)) ** 2).mean(axis=2)
    return float(np.sqrt(sq.mean()))


def choose_views(
    views: dict[str, Source],
    grid_rc: dict[str, tuple[int, int]],
    n_max: int,
    tol: float,
    depth_tol: float = 0.02,
    n_sources: int = 0,
    progress=None,
    source_of=None,
) -> tuple[list[str], list[dict]]:
    """Greedy adaptive choice (module doc).

    ``views``: every grid view's (coarse) colour, K and pose (a left-out view's depth is not
    read); ``grid_rc``: its (row, column) on the grid; ``n_sources``: each left-out view is
    synthesised from its nearest this many chosen views (0: all of them; the synthesis stage
    takes 4); ``progress``: a callable given a line per step; ``source_of``: name -> the view
    as a synthesis source with its depth, called once per view as it is chosen (None: the
    view of ``views`` as it is, its depth given).  Returns ``(chosen names, history)``;
    ``history[k]``: the chosen views after step k, the worst-predicted left-out view and its
    error, the mean error, and every left-out view's error (``errors``).
    """
    names = list(views)
    if n_max < 1:
        raise ValueError(f"{n_max=}: at least one view must be chosen")
    if source_of is None:
        source_of = views.__getitem__
    chosen = [n for n in corner_views({n: grid_rc[n] for n in names})][: int(n_max)]
    sources = {n: source_of(n) for n in chosen}
    history = []
    while True:
        rest = [n for n in names if n not in chosen]
        if not rest:
            history.append({"chosen": list(chosen), "worst": None, "worst_error": 0.0,
                            "mean_error": 0.0})  # fmt: skip
            break
        errors = {n: prediction_error([sources[c] for c in chosen], views[n], depth_tol,
                                      n_sources) for n in rest}  # fmt: skip
        worst = max(rest, key=lambda n: (errors[n], n))
        history.append({"chosen": list(chosen), "worst": worst, "worst_error": errors[worst],
                        "mean_error": float(np.mean(list(errors.values()))),
                        "errors": {n: round(float(e), 3) for n, e in errors.items()}})  # fmt: skip
        if progress is not None:
            progress(f"{len(chosen)} views chosen, worst {worst} {errors[worst]:.2f} RMS")
        if errors[worst] <= tol or len(chosen) >= n_max:
            break
        chosen.append(worst)
        sources[worst] = source_of(worst)
    return chosen, history
