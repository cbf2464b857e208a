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
adds one view per step until ``n_max`` views are chosen or every left-out view is predicted
within ``tol`` grey levels RMS:

* ``criterion=worst``: the view predicted worst (it adds what the chosen views miss most);
* ``criterion=mean``: of the ``candidates`` left-out views farthest from the chosen ones
  (:func:`farthest_first`), the one whose addition predicts the others best on average (the
  distance minimised one view at a time; each candidate costs one synthesis of every other
  left-out view).

Only the chosen views' depth is needed (a left-out view is compared by its colour alone), so
it asks for depth through ``sources_of`` for the chosen views and each subset tried (the
caller decides what depth a subset gives its views).  A left-out view's error depends only on
the few sources it is synthesised from, so it is kept per (view, those sources), and each
source's forward warp per view: a candidate's trial synthesises again only the views whose
nearest sources it changes (the same errors; on the built-in array at 160 px, 265 syntheses
instead of 306 and 1.7 s instead of 2.9 s for 7 views, 2.1 s instead of 4.4 s for 11).
Hand-written: no library chooses views this way; the synthesis is :mod:`tasks.core.warp`'s.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from tasks.core.artifacts import InputError
from tasks.core.geometry import camera_center
from tasks.core.multibaseline import grid_step
from tasks.core.warp import Source, dibr, forward_warp_depth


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
    chosen: Sequence[Source],
    view: Source,
    depth_tol: float = 0.02,
    n_sources: int = 0,
    forward=None,
) -> float:
    """RMS RGB difference (grey levels, 0..255) over all pixels of ``view`` between its
    colour and its synthesis from ``chosen`` (holes filled; from the ``n_sources`` nearest of
    them, 0: all).  ``view``'s own depth is not used.  ``forward``: as :func:`dibr`'s."""
    rgb = np.asarray(view.rgb)
    h, w = rgb.shape[:2]
    srcs = nearest(chosen, view, n_sources) if n_sources > 0 else list(chosen)
    out = dibr(srcs, view.K_image, view.cam_from_world, w, h, depth_tol=depth_tol,
               forward=forward)  # fmt: skip
    sq = ((out.rgb.astype(np.float32) - rgb.astype(np.float32)) ** 2).mean(axis=2)
    return float(np.sqrt(sq.mean()))


CRITERIA = ("mean", "worst")


def farthest_first(chosen: Sequence[str], rest: Sequence[str], centres: dict, k: int) -> list[str]:
    """The ``k`` of ``rest`` (0: all) farthest from their nearest ``chosen`` view (camera
    centres ``centres``: name -> (3,)), farthest first, ties by name."""
    C = np.stack([np.asarray(centres[c], np.float64) for c in chosen])
    d = {n: float(np.min(np.linalg.norm(C - np.asarray(centres[n], np.float64), axis=1)))
         for n in rest}  # fmt: skip
    ranked = sorted(rest, key=lambda n: (-round(d[n], 9), n))
    return ranked if k <= 0 else ranked[: int(k)]


def choose_views(
    views: dict[str, Source],
    grid_rc: dict[str, tuple[int, int]],
    n_max: int,
    tol: float,
    depth_tol: float = 0.02,
    n_sources: int = 0,
    progress=None,
    sources_of=None,
    criterion: str = "mean",
    candidates: int = 0,
) -> tuple[list[str], list[dict]]:
    """Greedy adaptive choice (module doc).

    ``views``: every grid view's (coarse) colour, K and pose (a left-out view's depth is not
    read); ``grid_rc``: its (row, column) on the grid; ``n_sources``: each left-out view is
    synthesised from its nearest this many chosen views (0: all of them; the synthesis stage
    takes 4); ``progress``: a callable given a line per step; ``sources_of``: a list of
    names -> those views as synthesis sources with the depth the caller gives that subset
    (``views=array``: their coarse depth against the whole grid, or matched among the subset
    alone), called for the chosen views and for each candidate subset (None: the views of
    ``views`` as they are, their depth given).  ``criterion``: ``mean``, add the candidate
    whose addition predicts the left-out views best on average (the distance of the result
    from n views to the result from all, minimised one view at a time); ``worst``, add the
    view the chosen ones predict worst.  ``candidates``: with ``mean``, the views tried at
    each step are the this many farthest from the chosen ones (0: every left-out view).
    Returns ``(chosen names, history)``; ``history[k]``: the chosen views after step k, the
    worst-predicted left-out view and its error, the mean error, every left-out view's
    error (``errors``) and, with ``mean``, each candidate's mean error (``tried``).
    """
    names = list(views)
    if n_max < 1:
        raise ValueError(f"{n_max=}: at least one view must be chosen")
    if criterion not in CRITERIA:
        raise InputError(f"views.criterion={criterion!r}: use one of {', '.join(CRITERIA)}")
    if sources_of is None:
        sources_of = lambda subset: [views[n] for n in subset]  # noqa: E731
    centres = {n: camera_center(np.asarray(v.cam_from_world, np.float64)) for n, v in views.items()}

    # A left-out view's error depends only on the sources it is synthesised from (its
    # n_sources nearest of the subset, each with the depth sources_of gives it): kept per
    # (view, those sources), as is each source's forward warp into each view.  Exact: the
    # same syntheses, each computed once.
    kept: dict[tuple, float] = {}
    warps: dict[tuple, np.ndarray] = {}
    alive: dict[int, Source] = {}  # the sources keyed by id() stay referenced

    def errors_of(subset: list[str]) -> dict[str, float]:
        srcs = sources_of(subset)
        alive.update((id(s), s) for s in srcs)
        out = {}
        for n in names:
            if n in subset:
                continue
            view = views[n]
            used = nearest(srcs, view, n_sources) if n_sources > 0 else list(srcs)
            key = (n, tuple(sorted(id(s) for s in used)))
            if key not in kept:
                h, w = np.asarray(view.rgb).shape[:2]

                def forward(s, view=view, n=n, h=h, w=w):
                    if (id(s), n) not in warps:
                        warps[(id(s), n)] = forward_warp_depth(
                            s.depth_z_m, s.K_depth, s.cam_from_world, view.K_image,
                            view.cam_from_world, w, h,
                        )  # fmt: skip
                    return warps[(id(s), n)]

                kept[key] = prediction_error(used, view, depth_tol, 0, forward)
            out[n] = kept[key]
        return out

    chosen = [n for n in corner_views({n: grid_rc[n] for n in names})][: int(n_max)]
    errors = errors_of(chosen)
    history = []
    while True:
        rest = [n for n in names if n not in chosen]
        if not rest:
            history.append({"chosen": list(chosen), "worst": None, "worst_error": 0.0,
                            "mean_error": 0.0})  # fmt: skip
            break
        worst = max(rest, key=lambda n: (errors[n], n))
        history.append({"chosen": list(chosen), "worst": worst, "worst_error": errors[worst],
                        "mean_error": float(np.mean(list(errors.values()))),
                        "errors": {n: round(float(e), 3) for n, e in errors.items()}})  # fmt: skip
        if progress is not None:
            progress(f"{len(chosen)} views chosen, mean {history[-1]['mean_error']:.2f} RMS, "
                     f"worst {worst} {errors[worst]:.2f}")  # fmt: skip
        if errors[worst] <= tol or len(chosen) >= n_max:
            break
        if criterion == "worst":
            chosen.append(worst)
            errors = errors_of(chosen)
            continue
        tried = {c: errors_of([*chosen, c]) for c in farthest_first(chosen, rest, centres,
                                                                     candidates)}  # fmt: skip
        best = min(tried, key=lambda c: (float(np.mean(list(tried[c].values()))), c))
        history[-1]["tried"] = {c: round(float(np.mean(list(e.values()))), 3)
                                for c, e in tried.items()}  # fmt: skip
        chosen.append(best)
        errors = tried[best]
    return chosen, history
