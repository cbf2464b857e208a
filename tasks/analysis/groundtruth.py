"""The measure stage against the ground truth (built-in scenes): the model-to-world
similarity, matching measured objects to the true ones, and the ``measure.*.rel_error``
metrics."""

from __future__ import annotations

import logging

import numpy as np

from tasks.analysis.document import Measurements
from tasks.core.artifacts import DatasetMeta, SparseModel
from tasks.core.evaluation import model_to_world_similarity

log = logging.getLogger(__name__)


def gt_transform(meta: DatasetMeta | None, model: SparseModel | None):
    """Model frame -> ground-truth world frame similarity ``(s, R, t)`` or None."""
    if meta is None or not meta.gt_objects:
        return None
    if model is None:
        return (1.0, np.eye(3), np.zeros(3)) if meta.metric else None
    if model.metric:
        return 1.0, np.eye(3), np.zeros(3)
    if not meta.poses_known:
        return None
    try:
        return model_to_world_similarity(model, meta)
    except ValueError as exc:
        log.warning("measure: no ground-truth matching: %s", exc)
        return None


def match_ground_truth(objects: list[dict], gt: list[dict], sim, max_rel: float) -> None:
    """Set ``gt_name`` and ``gt_axes`` (world axis of length / width) on matched objects."""
    s, R, t = sim
    cands = []
    for i, o in enumerate(objects):
        c = s * R @ np.asarray(o["_bbox_center_model"]) + t
        for j, g in enumerate(gt):
            dist = float(np.linalg.norm(c - np.asarray(g["center_m"])))
            if dist <= max_rel * float(np.linalg.norm(g["dims_m"])):
                cands.append((dist, i, j))
    used_i, used_j = set(), set()
    for dist, i, j in sorted(cands):
        if i in used_i or j in used_j:
            continue
        used_i.add(i)
        used_j.add(j)
        o = objects[i]
        o["gt_name"] = gt[j]["name"]
        o["gt_distance_m"] = dist
        world_long = R @ np.asarray(o["_axis_long"])
        # world axis (0: x, 1: y) closest to the object's long side
        ax = int(np.argmax(np.abs(world_long[:2])))
        o["_gt_axes"] = {"length": ax, "width": 1 - ax, "height": 2}


def gt_metrics(meas: Measurements, meta: DatasetMeta) -> dict:
    """``measure.<object>.<quantity>.rel_error`` against ``meta.gt_objects`` (metric only)."""
    doc = meas.document
    out = {"measure.objects": len(doc.get("objects", []))}
    if not doc.get("metric"):
        return out  # arbitrary units: no metric claim, nothing to compare
    gt = {g["name"]: g for g in meta.gt_objects}
    matched = 0
    for o in doc.get("objects", []):
        g = gt.get(o.get("gt_name"))
        if g is None or "_gt_axes" not in o:
            continue
        matched += 1
        name = g["name"]
        for dim, axis in o["_gt_axes"].items():
            true = float(g["dims_m"][axis])
            out[f"measure.{name}.dim_{'xyz'[axis]}.rel_error"] = abs(
                o["dimensions"][dim] / true - 1
            )
        out[f"measure.{name}.area.rel_error"] = abs(o["area"] / float(g["area_m2"]) - 1)
        if o["volume"] is not None:
            out[f"measure.{name}.volume.rel_error"] = abs(o["volume"] / g["volume_m3"] - 1)
    out["measure.matched"] = matched
    return out
