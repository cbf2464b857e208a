"""The region of interest: a box given in the dataset's (ground-truth) frame, carried into the
model frame by the similarity between known and reconstructed camera centres.

Every dense stage honours it the same way (``points_in_box`` of model-frame points).
"""

from __future__ import annotations

import logging

import numpy as np

from pipeline.artifacts import InputError
from tasks.core.artifacts import DatasetMeta, SparseModel, ViewSelection
from tasks.core.evaluation import model_to_world_similarity
from tasks.core.geometry import camera_center

log = logging.getLogger(__name__)


def roi_transform(model: SparseModel, meta: DatasetMeta | None):
    """(3, 4) ``roi_from_model`` similarity ``[s R | t]`` and the box, or (None, None, None).

    The region of interest ``meta.roi_min`` / ``roi_max`` lives in the frame of the dataset's
    known poses; the similarity from the model frame is fitted to the camera centres.
    """
    if meta is None or meta.roi_min is None or meta.roi_max is None:
        return None, None, None
    lo = np.asarray(meta.roi_min, np.float64).reshape(3)
    hi = np.asarray(meta.roi_max, np.float64).reshape(3)
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()) or np.any(hi <= lo):
        raise InputError(f"region of interest {lo.tolist()} - {hi.tolist()}: min must be < max")
    poses = np.asarray(meta.cam_from_world, np.float64)
    if not meta.poses_known or len(poses) != len(model.names):
        log.warning(
            "a region of interest is set but the dataset has no known poses to place it in the "
            "SfM frame: it is ignored"
        )
        return None, None, None
    reg = np.asarray(model.registered, bool) & np.isfinite(poses).all(axis=(1, 2))
    if reg.sum() < 3:
        raise InputError(
            f"region of interest: {int(reg.sum())} registered views with known poses, "
            "at least 3 are needed to place it in the model frame"
        )
    s, R, t = model_to_world_similarity(model, meta)  # known ~ s R model + t
    return np.hstack([s * R, t.reshape(3, 1)]), lo, hi


def points_in_box(points: np.ndarray, roi_from_model: np.ndarray, lo, hi) -> np.ndarray:
    """(N,) bool: model-frame points (N, 3) inside the box lo..hi of the roi frame."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    A = np.asarray(roi_from_model, np.float64)
    q = pts @ np.ascontiguousarray(A[:, :3].T) + A[:, 3]
    return np.all((q >= np.asarray(lo)) & (q <= np.asarray(hi)), axis=1)


def box_corners_model(roi_from_model: np.ndarray, lo, hi) -> np.ndarray:
    """(8, 3) corners of the roi box in the model frame."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    corners = np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )
    A = np.asarray(roi_from_model, np.float64)
    M = A[:, :3]
    return (corners - A[:, 3]) @ np.ascontiguousarray(np.linalg.inv(M).T)


def roi_of(sel: ViewSelection):
    """``(roi_from_model, lo, hi)`` of a selection, or None."""
    A = np.asarray(getattr(sel, "roi_from_model", np.zeros((0, 4))))
    if A.shape != (3, 4) or sel.roi_min is None:
        return None
    return A, np.asarray(sel.roi_min, np.float64), np.asarray(sel.roi_max, np.float64)


def roi_params(sel: ViewSelection) -> dict:
    """The selection's roi as plain task params (part of a dense task's key); {} when none."""
    roi = roi_of(sel)
    if roi is None:
        return {}
    return {
        "roi_from_model": np.asarray(roi[0]).tolist(),
        "roi_min": [float(x) for x in roi[1]],
        "roi_max": [float(x) for x in roi[2]],
    }


def roi_from_params(params) -> tuple | None:
    """The roi of a dense task's params (:func:`roi_params`) as ``(roi_from_model (3, 4),
    lo (3,), hi (3,))`` float64 arrays, or None when the params hold none."""
    if "roi_from_model" not in params:
        return None
    return (
        np.asarray(params["roi_from_model"], np.float64),
        np.asarray(params["roi_min"], np.float64),
        np.asarray(params["roi_max"], np.float64),
    )


MIN_AXIS_SPREAD_DEG = 15.0  # median angle between two optical axes, for them to converge


def auto_roi(
    model: SparseModel,
    used: np.ndarray,
    min_track_quantile: float = 0.5,
    percentiles: tuple[float, float] = (2.0, 98.0),
    margin: float = 0.1,
):
    """A region of interest found from the cameras and the SfM points, for photos without one:
    ``(roi_from_model (3, 4), lo (3,), hi (3,))`` or None when there is too little to go on.

    The part of the scene the cameras look at.  When the optical axes converge (the views
    turn around something: a point of closest approach, and the median angle between two
    views' axes above :data:`MIN_AXIS_SPREAD_DEG`): the SfM points seen by many of the
    ``used`` views (track length at least the ``min_track_quantile`` quantile of the tracks,
    and 3) nearer to the axes' point of closest approach than 0.8 times the cameras' median
    distance to it (what lies behind the object, a wall or the sky, goes).  When they do not
    (a walk down a street, a facade filmed sideways): every point seen by 3 views or more,
    the scene being all that was reconstructed (the long tracks alone are a band of it: on a
    synthetic street, 13 % of the road fell outside), with percentiles 1 and 99 and a margin
    of at least 0.2.  The box is the ``percentiles`` of those points along their principal
    axes, grown by ``margin`` of its size on every side;
    ``roi_from_model`` is the rotation into those axes (scale 1), so the box is tight
    whichever way the model frame is turned.
    """
    used = np.asarray(used, bool)
    pts = np.asarray(model.points_xyz, np.float64).reshape(-1, 3)
    obs_v = np.asarray(model.obs_view, np.int64)
    obs_p = np.asarray(model.obs_point, np.int64)
    if len(pts) < 20 or used.sum() < 2:
        return None
    seen = used[obs_v]
    track = np.bincount(obs_p[seen], minlength=len(pts))
    need = max(3.0, float(np.quantile(track[track > 0], min_track_quantile)))
    poses = np.asarray(model.cam_from_world, np.float64)[used]
    centres = np.stack([camera_center(P) for P in poses])
    axes = poses[:, 2, :3]  # optical axes in the model frame (third row of R)
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c, d in zip(centres, axes):
        M = np.eye(3) - np.outer(d, d)
        A += M
        b += M @ c
    w = np.linalg.eigvalsh(A)
    pair = np.clip(axes @ axes.T, -1.0, 1.0)[np.triu_indices(len(axes), 1)]
    spread = float(np.degrees(np.median(np.arccos(pair)))) if len(pair) else 0.0
    sel = track >= 3
    # the axes converge: a point of closest approach exists, and the views look at it from
    # directions apart (most of a street's views look the same way; a few turning at its
    # end make a point of closest approach of no meaning)
    if w[0] > 0.05 * w[-1] and spread > MIN_AXIS_SPREAD_DEG:
        sel = track >= need
        focus = np.linalg.solve(A, b)
        reach = 0.8 * float(np.median(np.linalg.norm(centres - focus, axis=1)))
        near = np.linalg.norm(pts - focus, axis=1) < reach
        if (sel & near).sum() >= 20:
            sel &= near
    else:  # the whole reconstruction: its own outskirts count too
        percentiles, margin = (1.0, 99.0), max(margin, 0.2)
    X = pts[sel]
    if len(X) < 20:
        return None
    mean = X.mean(axis=0)
    _, _, Vt = np.linalg.svd(X - mean, full_matrices=False)
    R = Vt * np.sign(np.linalg.det(Vt))  # a rotation (det +1)
    q = (X - mean) @ R.T
    lo, hi = np.percentile(q, percentiles, axis=0)
    grow = margin * (hi - lo)
    lo, hi = lo - grow, hi + grow
    if np.any(hi <= lo):
        return None
    return np.hstack([R, (-R @ mean).reshape(3, 1)]), lo, hi
