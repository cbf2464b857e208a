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
