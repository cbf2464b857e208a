"""View selection: which views a run uses, and each reference view's source views.

Plain functions over a :class:`~tasks.core.artifacts.SparseModel` (poses, intrinsics, SfM
points and their observations, model frame) and the dataset's
:class:`~tasks.core.artifacts.DatasetMeta` (known poses, region of interest), giving a
:class:`~tasks.core.artifacts.ViewSelection`.  The ``views`` stage (:mod:`tasks.sparse.views`)
runs :func:`select_views` as its task; other stages (``densify=pmvs``) call it too, which is
why it lives in ``core``.

Everything here is hand-written numpy (no library does it):

* Global score (METHODS.md "View selection", after Goesele et al. 2007)
  ``g_R(V) = sum over SfM points f seen by R and V of w_N(f) * w_S(f)`` with
  ``w_N = min((alpha / alpha_max)^2, 1)`` (alpha: triangulation angle of f between the two
  camera centres) and ``w_S`` the footprint ratio weight: with ``r = s_R(f) / s_V(f)`` (pixel
  footprint ``s = z / f_pixels``), ``w_S = 2 / r`` for ``r >= 2``, 1 for ``1 <= r < 2`` and
  ``r`` for ``r < 1``.  Views that share fewer than ``min_shared_points`` points score 0.
* Spread: sources are picked greedily; a candidate's score is multiplied, for every source
  already picked, by ``max(spread_min, min(gamma / spread_angle_deg, 1))`` where ``gamma`` is
  the angle between the two baselines' directions across the reference image (the epipole
  directions), so that the sources are not all on one side of the reference.
* Depth range of view i: robust percentiles (``depth_percentiles``) of the z-depths of the SfM
  points it observes (those inside the region of interest when there is one), widened by
  ``depth_margin`` (near / (1 + m), far * (1 + m)) and clipped to the z-span of the region of
  interest's corners.
* Region of interest (``roi``): with known poses in the dataset, the similarity
  ``roi_from_model`` is fitted to the camera centres (:func:`tasks.core.geometry.umeyama`;
  the identity up to rounding for ``sfm=known_poses``).  Without known poses a region of
  interest cannot be placed in an arbitrary SfM frame: it is ignored with a warning.  With
  ``roi: auto`` and no dataset box, the box is found from the cameras and the SfM points
  (:func:`tasks.core.roi.auto_roi`), for a folder of photos.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from tasks.core.artifacts import DatasetMeta, InputError, SparseModel, ViewSelection
from tasks.core.geometry import camera_center
from tasks.core.roi import auto_roi, box_corners_model, points_in_box, roi_transform

log = logging.getLogger(__name__)

# The selection's values and their defaults (the ``views`` stage's config schema is built
# from them; :func:`select_views` takes them complete, or None for exactly these).
DEFAULT_PARAMS: dict = {
    # None or "all": every registered view; an int n: n views evenly spread over the registered
    # views (in dataset order); a list of view names: exactly those.  Sources are chosen within
    # the subset.
    "subset": None,
    # Views kept out for evaluation (evaluate=heldout): registered by SfM but never used by the
    # dense stages nor by texturing (not in the subset, never a source view).  0 or None: none;
    # an int k: k views evenly spread over the registered views; a list of view names.
    # (None rather than 0 by default so that the schema accepts a list.)
    "holdout": None,
    "num_sources": 4,  # source views per reference view (fewer where fewer qualify)
    "alpha_max_deg": 10.0,  # w_N = min((alpha / alpha_max)^2, 1), triangulation angle
    "min_shared_points": 10,  # a candidate must share at least this many SfM points
    "spread_angle_deg": 45.0,  # baselines at least this far apart (across the image) are "spread"
    "spread_min": 0.25,  # factor for a candidate on the same side as an already chosen source
    "depth_percentiles": [1.0, 99.0],  # robust near / far of a view's SfM point depths
    "depth_margin": 0.15,  # near / (1 + m), far * (1 + m)
    "min_depth_points": 10,  # fewer SfM points seen by a view: its depth range is NaN
    # Region of interest: "dataset" (the dataset's box, when it has one and known poses to
    # place it) | "auto" (the dataset's box, else one found from the cameras and the SfM
    # points: tasks.core.roi.auto_roi) | "none"
    "roi": "dataset",
}


def _count_or_views(value, option: str, usage: str, names: list, registered, skipped: str):
    """A view selector: an int count (also as text, from a command line) or a list of names.

    Returns the count, or the indices of the named views that SfM registered (the others are
    skipped with a warning ending in ``skipped``).  InputError naming ``option`` for unknown
    names or anything else.
    """
    if isinstance(value, str):
        try:
            value = int(value)
        except ValueError:
            raise InputError(f"{option}={value!r}: {usage}") from None
    if isinstance(value, int | np.integer) and not isinstance(value, bool):
        return int(value)
    if isinstance(value, list | tuple):
        index = {n: i for i, n in enumerate(names)}
        unknown = [str(v) for v in value if str(v) not in index]
        if unknown:
            raise InputError(
                f"{option} names {unknown} are not views of the model "
                f"(e.g. {names[:3]}; {len(names)} views)"
            )
        picked = []
        for v in value:
            i = index[str(v)]
            if not registered[i]:
                log.warning("%s: %s is not registered by sfm; %s", option, v, skipped)
                continue
            picked.append(i)
        return picked
    raise InputError(f"{option}={value!r}: {usage}")


def resolve_subset(subset, names: Sequence[str], registered: np.ndarray) -> np.ndarray:
    """(N,) bool: the views of ``names`` that ``subset`` selects (registered ones only).

    ``subset``: None / "all", an int count (evenly spread over the registered views in dataset
    order) or a list of names.  Raises InputError for unknown names or a count below 2.
    """
    names = list(names)
    registered = np.asarray(registered, bool)
    reg_idx = np.flatnonzero(registered)
    used = np.zeros(len(names), bool)
    if subset is None or (isinstance(subset, str) and subset.lower() == "all"):
        used[reg_idx] = True
        return used
    usage = "use 'all', a count or a list of view names"
    picked = _count_or_views(subset, "views.subset", usage, names, registered, "skipped")
    if isinstance(picked, list):
        used[picked] = True
        return used
    if picked < 2:
        raise InputError(f"views.subset={picked}: at least 2 views are needed")
    if picked >= len(reg_idx):
        used[reg_idx] = True
        return used
    pick = np.unique(np.round(np.linspace(0, len(reg_idx) - 1, picked)).astype(int))
    used[reg_idx[pick]] = True
    return used


def resolve_holdout(holdout, names: Sequence[str], registered: np.ndarray) -> np.ndarray:
    """(N,) bool: the registered views of ``names`` that ``holdout`` keeps out.

    ``holdout``: 0 / None / "none" / [] (none), an int k (k views evenly spread over the
    registered views in dataset order, the first one half a step in) or a list of names.
    At least 2 registered views must remain.  Raises InputError for unknown names, a negative
    count or one that leaves fewer than 2 views.
    """
    names = list(names)
    registered = np.asarray(registered, bool)
    reg_idx = np.flatnonzero(registered)
    held = np.zeros(len(names), bool)
    if holdout is None or (isinstance(holdout, str) and holdout.lower() in ("none", "")):
        return held
    usage = "use 0 (none), a count or a list of view names"
    picked = _count_or_views(
        holdout, "views.holdout", usage, names, registered, "it cannot be held out"
    )
    if isinstance(picked, list):
        held[picked] = True
        if registered.sum() - held.sum() < 2:
            raise InputError(
                f"views.holdout={list(holdout)} leaves {int(registered.sum() - held.sum())} "
                "registered view(s); at least 2 must remain"
            )
        return held
    k = picked
    if k < 0:
        raise InputError(f"views.holdout={k}: the count must be >= 0")
    if k == 0:
        return held
    if k > len(reg_idx) - 2:
        raise InputError(
            f"views.holdout={k}: {len(reg_idx)} views are registered; at least 2 must "
            "remain for reconstruction"
        )
    # evenly spread, centred: positions (j + 1/2) n / k
    pos = np.floor((np.arange(k) + 0.5) * len(reg_idx) / k).astype(int)
    held[reg_idx[pos]] = True
    return held


def _footprint_weight(r: np.ndarray) -> np.ndarray:
    """w_S of the footprint ratio r = s_R / s_V (Goesele et al. 2007)."""
    return np.where(r >= 2.0, 2.0 / np.maximum(r, 1e-12), np.where(r >= 1.0, 1.0, r))


def pair_scores(model: SparseModel, used: np.ndarray, p: dict) -> np.ndarray:
    """(N, N) global scores g_R(V) between used views (0 elsewhere and on the diagonal)."""
    n = len(model.names)
    used = np.asarray(used, bool)
    poses = np.asarray(model.cam_from_world, np.float64)
    K = np.asarray(model.K, np.float64)
    centres = np.full((n, 3), np.nan)
    for i in np.flatnonzero(used):
        centres[i] = camera_center(poses[i])
    pts = np.asarray(model.points_xyz, np.float64)
    obs_v = np.asarray(model.obs_view, np.int64)
    obs_p = np.asarray(model.obs_point, np.int64)
    keep = used[obs_v] if len(obs_v) else np.zeros(0, bool)
    obs_v, obs_p = obs_v[keep], obs_p[keep]
    seen = [np.unique(obs_p[obs_v == i]) for i in range(n)]
    # footprint s = z / f of every (view, point) pair, computed per view when needed
    alpha_max = np.radians(float(p["alpha_max_deg"]))
    min_shared = int(p["min_shared_points"])
    scores = np.zeros((n, n))
    idx = np.flatnonzero(used)
    for a, i in enumerate(idx):
        for j in idx[a + 1 :]:
            shared = np.intersect1d(seen[i], seen[j], assume_unique=True)
            if len(shared) < max(min_shared, 1):
                continue
            X = pts[shared]
            ri = X - centres[i]
            rj = X - centres[j]
            di = np.linalg.norm(ri, axis=1)
            dj = np.linalg.norm(rj, axis=1)
            cosang = np.einsum("ij,ij->i", ri, rj) / np.maximum(di * dj, 1e-300)
            alpha = np.arccos(np.clip(cosang, -1.0, 1.0))
            w_n = np.minimum((alpha / alpha_max) ** 2, 1.0)
            zi = X @ poses[i, 2, :3] + poses[i, 2, 3]
            zj = X @ poses[j, 2, :3] + poses[j, 2, 3]
            fi = 0.5 * (K[i, 0, 0] + K[i, 1, 1])
            fj = 0.5 * (K[j, 0, 0] + K[j, 1, 1])
            s_i = np.maximum(zi, 1e-300) / fi
            s_j = np.maximum(zj, 1e-300) / fj
            ok = (zi > 0) & (zj > 0)
            # g_R(V) uses r = s_R / s_V, so the two directions differ
            scores[i, j] = float(np.sum((w_n * _footprint_weight(s_i / s_j))[ok]))
            scores[j, i] = float(np.sum((w_n * _footprint_weight(s_j / s_i))[ok]))
    return scores


def _lateral_direction(pose_ref: np.ndarray, centre_src: np.ndarray) -> np.ndarray | None:
    """Unit (2,) direction of the baseline across the reference image, None if along the axis."""
    b_cam = pose_ref[:, :3] @ centre_src + pose_ref[:, 3]  # source centre in the ref frame
    lat = b_cam[:2]
    norm = np.linalg.norm(lat)
    if norm < 1e-6 * max(np.linalg.norm(b_cam), 1e-300):
        return None
    return lat / norm


def rank_sources(
    scores: np.ndarray, model: SparseModel, used: np.ndarray, p: dict
) -> tuple[np.ndarray, np.ndarray]:
    """(N, k) source indices (best first, -1 padded) and (N, k) their global scores."""
    n = len(model.names)
    k = int(p["num_sources"])
    if k < 1:
        raise InputError(f"views.num_sources={k}: at least 1 source view is needed")
    poses = np.asarray(model.cam_from_world, np.float64)
    sources = np.full((n, k), -1, np.int32)
    out_scores = np.zeros((n, k))
    gamma_max = np.radians(float(p["spread_angle_deg"]))
    spread_min = float(p["spread_min"])
    for i in np.flatnonzero(used):
        cand = [j for j in np.flatnonzero(used) if j != i and scores[i, j] > 0]
        dirs = {j: _lateral_direction(poses[i], camera_center(poses[j])) for j in cand}
        chosen: list[int] = []
        while cand and len(chosen) < k:
            best, best_val = -1, -1.0
            for j in cand:
                val = scores[i, j]
                for c in chosen:
                    if dirs[j] is None or dirs[c] is None:
                        continue
                    gamma = np.arccos(np.clip(float(dirs[j] @ dirs[c]), -1.0, 1.0))
                    val *= max(spread_min, min(gamma / gamma_max, 1.0))
                if val > best_val:
                    best, best_val = j, val
            chosen.append(best)
            cand.remove(best)
        sources[i, : len(chosen)] = chosen
        out_scores[i, : len(chosen)] = scores[i, chosen]
    return sources, out_scores


def depth_ranges(
    model: SparseModel, used: np.ndarray, p: dict, roi=None
) -> tuple[np.ndarray, np.ndarray]:
    """(N,) near and far z-depth of each used view (model units), NaN where unknown/empty.

    ``roi``: None or ``(roi_from_model, lo, hi)``.
    """
    n = len(model.names)
    near = np.full(n, np.nan)
    far = np.full(n, np.nan)
    pts = np.asarray(model.points_xyz, np.float64)
    poses = np.asarray(model.cam_from_world, np.float64)
    obs_v = np.asarray(model.obs_view, np.int64)
    obs_p = np.asarray(model.obs_point, np.int64)
    inside = np.ones(len(pts), bool)
    corners = None
    if roi is not None and roi[0] is not None:
        inside = points_in_box(pts, *roi)
        corners = box_corners_model(*roi)
    lo_pct, hi_pct = (float(x) for x in p["depth_percentiles"])
    margin = float(p["depth_margin"])
    min_pts = int(p["min_depth_points"])
    for i in np.flatnonzero(used):
        ids = np.unique(obs_p[obs_v == i])
        if corners is not None and inside[ids].sum() >= min_pts:
            ids = ids[inside[ids]]
        if len(ids) < min_pts:
            log.warning("view %s sees %d SfM points: no depth range", model.names[i], len(ids))
            continue
        z = pts[ids] @ poses[i, 2, :3] + poses[i, 2, 3]
        z = z[z > 0]
        if len(z) < min_pts:
            continue
        zn, zf = np.percentile(z, [lo_pct, hi_pct])
        zn, zf = zn / (1.0 + margin), zf * (1.0 + margin)
        if corners is not None:
            zc = corners @ poses[i, 2, :3] + poses[i, 2, 3]
            zf = min(zf, float(zc.max()))
            zn = max(zn, float(max(zc.min(), 1e-3 * zc.max())))
        if not (np.isfinite(zn) and np.isfinite(zf)) or zf <= zn or zn <= 0:
            log.warning("view %s: empty depth range [%g, %g]", model.names[i], zn, zf)
            continue
        near[i], far[i] = zn, zf
    return near, far


def _region_of_interest(model: SparseModel, meta: DatasetMeta | None, used, mode: str):
    """``(roi_from_model, lo, hi)`` of ``views.roi`` (all None: no region)."""
    if mode not in ("dataset", "auto", "none"):
        raise InputError(f"views.roi={mode!r}: use dataset, auto or none")
    if mode == "none":
        return None, None, None
    roi = roi_transform(model, meta)
    if roi[0] is not None or mode == "dataset":
        return roi
    found = auto_roi(model, used)
    if found is None:
        log.warning("views.roi=auto: too few SfM points to find a region of interest: none")
        return None, None, None
    size = found[2] - found[1]
    log.info(
        "views.roi=auto: region of interest %.3g x %.3g x %.3g (model units) around the SfM "
        "points seen by most views",
        *size,
    )
    return found


def select_views(
    model: SparseModel, params: dict | None = None, meta: DatasetMeta | None = None
) -> ViewSelection:
    """Subset, ranked source views, depth ranges and region of interest (see module doc).

    ``params``: every value of :data:`DEFAULT_PARAMS` (as given; nothing is filled in), or
    None for the defaults themselves.  Raises InputError when fewer than 2 views are
    registered / in the subset.
    """
    p = DEFAULT_PARAMS if params is None else params
    names = list(model.names)
    registered = np.asarray(model.registered, bool)
    if registered.sum() < 2:
        raise InputError(
            f"views: {int(registered.sum())} of {len(names)} views are registered by sfm; "
            "dense reconstruction needs at least 2"
        )
    held = resolve_holdout(p["holdout"], names, registered)
    subset = p["subset"]
    if isinstance(subset, list | tuple) and held.any():
        both = [str(s) for s in subset if str(s) in set(np.asarray(names)[held])]
        if both:
            log.warning(
                "views: %s held out (views.holdout): not used although in views.subset", both
            )
            subset = [s for s in subset if str(s) not in both]
    used = resolve_subset(subset, names, registered & ~held)
    if used.sum() < 2:
        raise InputError(
            f"views.subset={p['subset']!r} with views.holdout={p['holdout']!r} leaves "
            f"{int(used.sum())} view(s); need 2"
        )
    if held.any():
        log.info("views: held out for evaluation: %s", [names[i] for i in np.flatnonzero(held)])
    roi = _region_of_interest(model, meta, used, p["roi"])
    scores = pair_scores(model, used, p)
    sources, src_scores = rank_sources(scores, model, used, p)
    near, far = depth_ranges(model, used, p, roi if roi[0] is not None else None)
    no_src = [names[i] for i in np.flatnonzero(used) if sources[i, 0] < 0]
    if no_src:
        log.warning("views: no source view shares enough points with %s", no_src)
    sel = ViewSelection(
        names=names,
        used=used,
        held_out=held,
        sources=sources,
        scores=src_scores,
        depth_min_m=near,
        depth_max_m=far,
    )
    if roi[0] is not None:
        sel.roi_from_model = roi[0]
        sel.roi_min = [float(x) for x in roi[1]]
        sel.roi_max = [float(x) for x in roi[2]]
    sel.units = "m" if model.metric else "model"
    return sel
