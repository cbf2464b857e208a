"""Dense stage ``densify=multibaseline``: depth maps of a rectified camera array.

Reads
    * the :class:`~tasks.core.artifacts.ViewSelection` of ``views`` (planning only: the used
      views, each view's depth range and the region of interest) and, also while planning,
      the :class:`~tasks.core.artifacts.SparseModel` of ``sfm`` (the poses, to find each view's
      neighbours in the array);
    * per reference view: its :class:`~tasks.core.artifacts.ImageArtifact`, those of its
      neighbours and the SparseModel (poses and intrinsics, model frame).

Writes, per used reference view ``<name>`` with neighbours
    * ``densify.multibaseline[<name>]``: a :class:`~tasks.core.artifacts.DepthMap` (z-depth
      ``depth_z_m`` in model units, "m" when the model is metric, NaN where unknown or
      unreliable; confidence in [0, 1]; normals in the camera frame);
    * ``densify.lrcheck[<name>]``: the same after the left-right check against the nearest
      neighbour on each side (the input of ``fuse``, like ``densify=planesweep``'s filtered
      maps); a few export pictures to ``depth/``;
    * with ground truth (the built-in scenes), ``densify.metrics``: ``densify.absrel``,
      ``densify.bad1``, ``densify.coverage`` (and ``densify.raw.*`` before the check, per view
      ``densify.<view>.*``) over the ground-truth pixels inside the region of interest, the
      disparity of bad1 taken with the baseline of one step of the whole grid (the views
      not used included, so that subsets of one array score alike).

The method: Okutomi and Kanade's multiple-baseline stereo (1993), the sum of matching costs
over several baselines in inverse depth, for a 2D array (METHODS.md "Adaptive view selection
for array cameras"):

1. The array.  Every used view must have the rotation of every other within
   ``max_rotation_deg`` (else InputError: the views are not rectified relative to each other;
   ``densify=planesweep``'s general homographies are the option for those, no fallback is
   taken silently).  A reference view's neighbours are the used views whose centre, in the
   reference camera frame, lies along its image rows (``left`` / ``right``: |b_y| <=
   ``max_off_axis`` |b|) or columns (``up`` / ``down``) within ``max_steps`` grid steps (the
   grid step: the median distance of a used view to its nearest other one), the nearest
   ``neighbours_per_side`` on each side: on the full 5 x 5 grid the views within two
   positions, on a subset of it (``views=array``) the nearest chosen views, however far.  A
   view on the row or column of fewer than ``min_neighbours`` others (a chosen view off every
   other's row and column) takes its nearest views in any direction up to that many: the
   warp below holds for any baseline b.
2. Hypotheses: inverse depths rho uniform between 1 / far and 1 / near of the view's range,
   spaced so that one grid step of the whole array moves ``hypothesis_step_px`` per step
   (0.5: 1 px at the full grid's largest baseline of 2 steps).  The spacing is the array's,
   not the used views': every subset samples the same depths, and a wide pair (the corners'
   4 steps) moves 2 px per step, its sub-step fit placing the minimum between ("Subsets"
   below: the 5 views' corners take 0.5 of the hypotheses and time they took at 1 px of
   their widest pair, the mesh within 0.02 dB).  For
   neighbour n with centre ``b`` (reference frame) and a fronto-parallel plane at inverse
   depth rho, a reference pixel p maps to ``K_n R_n R_r^T (I - rho K_r b e3^T) K_r^-1 p``
   in n's image; for an exactly rectified array (one R, one K, b_z = 0) that is the shift
   ``d = (fx b_x rho, fy b_y rho)`` = f b / z: rows shift horizontally, columns vertically,
   each by its own baseline.  Small residual rotations (an SfM pose) and off-plane offsets
   are thus warped exactly (``cv2.warpAffine``, ``cv2.warpPerspective`` when rotated), in
   one interpolation.
3. Cost of a neighbour: per pixel ``min(|dI|, truncate) + gradient_weight * (min(|dIx|,
   truncate) + min(|dIy|, truncate))`` (grey level I in [0, 1] and its Sobel gradients:
   METHODS.md's window cost D = sum_W |I_L - I_R| with the horizontal gradient it names, and
   the vertical one for the columns' vertical shifts), summed over a ``window`` x ``window``
   box (``cv2.boxFilter``; 0: :func:`auto_window`, 7 px at 640 x 480).  Samples outside a
   neighbour's image cost the truncation maximum.
4. Occlusion (``occlusion``).  A point near an occluding edge is hidden from the views on one
   side of it (a whole half-line of the array), while the views on the other side see it, so
   a sum over all neighbours mixes in wrong costs there.  Options:
   * ``best_half`` (the default): per pixel and hypothesis, the mean of the lowest half of
     the neighbours' window costs (Kang, Szeliski and Chai 2001's view selection);
   * ``sides``: the mean cost of each side's views (left, right, up, down), the better side
     of each axis, min(left, right) and min(up, down), averaged over the axes present;
   * ``all``: the plain SSSD-in-inverse-depth mean over all neighbours (no occlusion
     handling; Okutomi and Kanade's sum).
   Measured by ``benchmarks/array_depth.py`` on the built-in array at 640 x 480 (20
   reference views; bad1 / AbsRel after the left-right check, every pixel with ground
   truth; window 13): best_half 2.5 % / 0.0114, sides 3.2 % / 0.0120, all 3.7 % / 0.0148
   (best_half at the default window 7: 3.1 % / 0.0085).  best_half wins because it keeps
   every unoccluded view: where only the right-hand views are occluded it uses the left and
   both vertical sides, where ``sides`` drops a vertical side for nothing.
5. Winner-take-all over the hypotheses, sub-step position by the equiangular (V) fit that
   suits absolute-difference costs (Shimizu and Okutomi 2001) or a parabola (``subpixel``).
6. Confidence and validity: uniqueness ``(c2 - c1) / c2`` of the best cost c1 against the
   best c2 at least two hypotheses away; NaN where it is below ``min_uniqueness``, where the
   reference window's mean gradient magnitude is below ``min_texture`` (0, off, by default:
   the faces of the built-in "textureless" block still match by their smooth shading, and
   any threshold that removes them removes more good depths elsewhere), at the ends of the
   range, or outside the region of interest.
7. Left-right check (``densify.lrcheck``): the nearest neighbour on each side (up to four)
   holds its own map; a pixel's 3D point is projected into it, and its disparity (in pixels
   of that pair's baseline, ``f |b| |1/z_n - 1/D_n|``) must agree with the neighbour's map
   there within ``lr_max_diff_px``, for at least ``min_consistent`` of them (one: a point
   occluded in the right view is still seen, and checked, by the left one).
8. Normals: the least-squares plane of the valid inverse depths in a ``normal_window`` box
   (masked window sums with ``cv2.filter2D``), to camera-frame normals by
   :func:`tasks.dense.planesweep.normals_from_inverse_depth`.

Subsets (``views=array``).  A subset's views are far apart: the 4 corners and the centre are
2.8 to 4 grid steps from each other.  Three defaults are set for them.  ``min_neighbours=3``:
a corner matches its two axial corners and the centre on its diagonal, not the two alone,
whose lower cost (best_half of two) was noisy.  ``lr_max_diff_px=2``: the check allows 2 px
of the pair's disparity, 0.5 to 0.7 px at one grid step for the wide pairs.
``hypothesis_step_px`` is the array's (step 2).  The first and the last leave the full
grid's maps as they were (each of its views has 4 or more neighbours on its rows and
columns, 2 steps at most); the 2 px check changes them little (``benchmarks/array_depth.py``:
bad1 2.52 %, AbsRel 0.0114, as with 1 px).  Measured on the built-in array at 640 x 480,
the fixed 5 views' textured mesh at the held-out cameras over the 0.349 of the images every
run covers (window 13, the default then): 31.13 dB before, 31.45 with the 2 px check,
31.93 with the centre as third neighbour, 31.91 with the array's hypothesis spacing, against
all 25 views' 31.93 (31.92 with the 2 px check).  The array's spacing gave the 5 views'
checked maps AbsRel 0.0054 and coverage 0.83, against 0.0057 and 0.80 at 1 px of the widest
pair (a smooth synthetic texture loses more: tests/test_array.py).  The window then went from
13 to 7 px (:func:`tasks.core.multibaseline.auto_window`), which raised every subset's mesh
and all 25 views' more (README "Camera arrays").

Hand-written (numpy / OpenCV primitives): the neighbour search, the hypotheses and warps, the
cost and its aggregation, the sub-step fit and the uniqueness (steps 1-6) in
:mod:`tasks.core.multibaseline` (``views=array`` runs them too); here, the checks and the
plane fit.  Reused:
image inputs and depth pictures from :mod:`tasks.dense.planesweep`, the scores of
:func:`tasks.core.evaluation.depth_errors` and :func:`tasks.dense.stereo.disparity_metrics`.
Frames and pixels: :mod:`tasks.core.geometry` (``cam_from_world`` (3, 4), x right y down z
forward, OpenCV pixel centres, z-depth).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import cv2
import numpy as np

from pipeline.artifacts import Progress, export_metrics
from pipeline.taskdef import schema, task
from tasks.core.artifacts import (
    DepthMap,
    ImageArtifact,
    InputError,
    Metrics,
    SparseModel,
    ViewSelection,
)
from tasks.core.evaluation import depth_errors, model_to_world_similarity
from tasks.core.geometry import backproject_map, camera_center
from tasks.core.multibaseline import (
    MATCHING_DEFAULTS,
    array_inverse_depth,
    array_neighbours,
    check_neighbours,
    grid_step,
    nearest_per_side,
)
from tasks.core.outputs import DensifyOutput
from tasks.core.roi import roi_from_params, roi_params
from tasks.core.selection import held_out_of
from tasks.dense.planesweep import export_depth_images, normals_from_inverse_depth, view_inputs
from tasks.dense.stereo import disparity_metrics

log = logging.getLogger(__name__)

DEFAULT_PARAMS: dict = {
    # --- the array ------------------------------------------------------------------------
    "max_steps": 4,  # neighbours along the rows and columns up to this many grid steps away
    # of those, the nearest this many on each side (left, right, up, down) of the view: on the
    # full 5 x 5 grid the views within 2 steps; on a sparse subset (views=array) the nearest
    # chosen ones, however far
    "neighbours_per_side": 2,
    # a view with fewer neighbours on its rows and columns (a sparse subset: views=array) takes
    # its nearest other views in any direction up to this many
    "min_neighbours": 3,
    "max_rotation_deg": 0.5,  # views rotated more than this relative to each other: InputError
    "max_off_axis": 0.1,  # a neighbour is on a row (column) when |b_y| (|b_x|) <= this * |b|
    # --- matching and validity (their meaning: tasks.core.multibaseline) ---------------
    **MATCHING_DEFAULTS,
    # --- left-right check (densify.lrcheck) -----------------------------------------------
    "lr_max_diff_px": 2.0,  # disparity disagreement allowed, pixels of the pair's baseline
    "min_consistent": 1,  # neighbours (nearest per side) that must agree
    # --- normals --------------------------------------------------------------------------
    "normal_window": 7,  # box of the inverse-depth plane fit, pixels (odd)
    # --- misc -----------------------------------------------------------------------------
    "export_views": 3,  # colour pictures of depth / confidence of this many views in depth/
}


def plane_gradients(rho: np.ndarray, valid: np.ndarray, w: int) -> tuple[np.ndarray, ...]:
    """Least-squares plane ``rho ~ a + gu du + gv dv`` of the valid pixels in a ``w`` x ``w``
    box around each pixel: ``(a, gu, gv)`` (H, W) float64 (NaN where fewer than 3 are valid)."""
    r = w // 2
    o = np.arange(-r, r + 1, dtype=np.float64)
    ku = np.tile(o, (w, 1))
    kv = ku.T.copy()

    def corr(img, k):
        return cv2.filter2D(img, cv2.CV_64F, k, borderType=cv2.BORDER_CONSTANT)

    m = valid.astype(np.float64)
    z = np.where(valid, rho, 0.0).astype(np.float64)
    one = np.ones((w, w))
    # sums over the window of m, m du, m dv, m du^2, m dv^2, m du dv, m z, m z du, m z dv
    # (filter2D correlates: the sum at p of img(p + d) k(d))
    s0, su, sv = corr(m, one), corr(m, ku), corr(m, kv)
    suu, svv, suv = corr(m, ku * ku), corr(m, kv * kv), corr(m, ku * kv)
    sz, szu, szv = corr(z, one), corr(z, ku), corr(z, kv)
    # the symmetric 3 x 3 normal equations [[s0 su sv] [su suu suv] [sv suv svv]] x = [sz
    # szu szv] solved per pixel by the adjugate (np.linalg.solve over the pixels took 0.3 s
    # at 640 x 480)
    c00, c01, c02 = suu * svv - suv * suv, sv * suv - su * svv, su * suv - sv * suu
    c11, c12, c22 = s0 * svv - sv * sv, su * sv - s0 * suv, s0 * suu - su * su
    det = s0 * c00 + su * c01 + sv * c02
    ok = (s0 >= 3) & (np.abs(det) > 1e-9)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(ok, 1.0 / det, np.nan)
    a = (c00 * sz + c01 * szu + c02 * szv) * inv
    gu = (c01 * sz + c11 * szu + c12 * szv) * inv
    gv = (c02 * sz + c12 * szu + c22 * szv) * inv
    return a, gu, gv


def multibaseline_depth(
    ref_rgb: np.ndarray,
    K_ref: np.ndarray,
    pose_ref: np.ndarray,
    neighbours: Sequence[tuple],
    near: float,
    far: float,
    params,
    roi=None,
    progress: Progress = None,
    names: Sequence[str] | None = None,
    array_step: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth, confidence and normals of one reference view of a rectified array.

    ``ref_rgb``: (H, W, 3) uint8 (or (H, W) float grey in [0, 1]); ``K_ref`` (3, 3);
    ``pose_ref`` (3, 4) ``cam_from_world``; ``neighbours``: ``[(rgb, K, cam_from_world),
    ...]`` of the same size; ``near`` / ``far``: z-depth range (model units); ``roi``: None or
    ``(roi_from_model (3, 4), lo (3,), hi (3,))``; ``params``: the matching and validity
    values of :data:`DEFAULT_PARAMS` (all of them, e.g.
    ``pipeline.taskdef.defaults(MultibaselineDensifyConfig, window=9)``); ``names``: the
    reference's and the neighbours' names, for messages; ``array_step``: the whole array's
    grid step (model units), the baseline of ``hypothesis_step_px`` (None: the nearest
    neighbour's).  Returns ``(depth_z (H, W) float32,
    NaN unknown; confidence (H, W) float32 in [0, 1]; normals_cam (H, W, 3) float32)``.
    InputError for no neighbours, views that are not rectified, a bad range or option.
    The matching: :func:`tasks.core.multibaseline.array_inverse_depth`.
    """
    p = params
    if int(p["normal_window"]) % 2 != 1 or int(p["normal_window"]) < 3:
        raise InputError(f"densify.normal_window={p['normal_window']}: expected an odd size >= 3")
    depth, conf, rho_best, valid = array_inverse_depth(
        ref_rgb, K_ref, pose_ref, neighbours, near, far, p, roi, progress, names, array_step
    )
    a, gu, gv = plane_gradients(rho_best, valid, int(p["normal_window"]))
    fit = np.isfinite(a)
    normals = normals_from_inverse_depth(
        np.asarray(K_ref, np.float64),
        np.where(fit, a, 1.0),
        np.where(fit, gu, 0.0),
        np.where(fit, gv, 0.0),
    )
    return depth, conf, normals


# ------------------------------------------------------------------------------------------
# Left-right check
# ------------------------------------------------------------------------------------------


def lr_check(ref: DepthMap, partners: Sequence[DepthMap], params) -> DepthMap:
    """Keep the depths of ``ref`` that at least ``min_consistent`` of ``partners`` agree with.

    For a pixel at depth z: its point X is projected into partner n (pixel p', depth z_n),
    the partner's depth D_n at the nearest pixel to p' is read, and the disparity difference
    in pixels of that pair's baseline ``f_n |C_n - C_r| |1 / z_n - 1 / D_n|`` must be at most
    ``lr_max_diff_px`` (both maps in model units).  Returns a new DepthMap (method
    ``...+lrcheck``); without partners the map is returned unchanged.
    """
    p = params
    if not partners:
        return ref
    depth = np.asarray(ref.depth_z_m, np.float64)
    h, w = depth.shape
    K_r, pose_r = np.asarray(ref.K, np.float64), np.asarray(ref.cam_from_world, np.float64)
    vv, uu = np.nonzero(np.isfinite(depth))
    X = backproject_map(depth, K_r, pose_r)[vv, uu]
    count = np.zeros(len(vv), np.int32)
    tol = float(p["lr_max_diff_px"])
    C_r = camera_center(pose_r)
    for nb in partners:
        D = np.asarray(nb.depth_z_m, np.float64)
        K_n, pose_n = np.asarray(nb.K, np.float64), np.asarray(nb.cam_from_world, np.float64)
        Xc = X @ np.ascontiguousarray(pose_n[:, :3].T) + pose_n[:, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = Xc @ np.ascontiguousarray(K_n.T)
            ui = np.rint(uvw[:, 0] / uvw[:, 2])
            vi = np.rint(uvw[:, 1] / uvw[:, 2])
        hn, wn = D.shape
        ok = (Xc[:, 2] > 0) & (ui >= 0) & (ui < wn) & (vi >= 0) & (vi < hn)
        dn = D[np.where(ok, vi, 0).astype(np.int64), np.where(ok, ui, 0).astype(np.int64)]
        ok &= np.isfinite(dn) & (dn > 0)
        fb = 0.5 * (K_n[0, 0] + K_n[1, 1]) * float(np.linalg.norm(camera_center(pose_n) - C_r))
        with np.errstate(divide="ignore", invalid="ignore"):
            diff = fb * np.abs(1.0 / Xc[:, 2] - 1.0 / dn)
        count += ok & (diff <= tol)
    keep = count >= min(int(p["min_consistent"]), len(partners))
    out = np.full((h, w), np.nan, np.float32)
    out[vv[keep], uu[keep]] = depth[vv[keep], uu[keep]]
    conf = np.where(np.isfinite(out), ref.confidence, 0.0).astype(np.float32)
    return DepthMap(
        name=ref.name,
        depth_z_m=out,
        confidence=conf,
        normals_cam=ref.normals_cam,
        K=ref.K,
        cam_from_world=ref.cam_from_world,
        sources=list(ref.sources),
        units=ref.units,
        method=ref.method + "+lrcheck",
    )


# ------------------------------------------------------------------------------------------
# Scores against ground truth
# ------------------------------------------------------------------------------------------


def score_depth(
    depth_z: np.ndarray, gt_depth_z: np.ndarray, fx: float, baseline: float, mask=None
) -> dict:
    """``absrel`` (valid pixels), ``bad1`` / ``coverage`` / ``mae_px`` of the disparity
    ``fx * baseline / z`` (invalid counts as bad) over the pixels with ground truth (and
    ``mask``).  Depths in one unit (metres), ``fx`` in pixels."""
    z = np.asarray(depth_z, np.float64)
    gt = np.asarray(gt_depth_z, np.float64)
    known = np.isfinite(gt) & (gt > 0)
    if mask is not None:
        known &= np.asarray(mask, bool)
    zk = np.where(known, z, np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(zk > 0, fx * baseline / zk, np.nan)
        d_gt = np.where(known, fx * baseline / gt, np.nan)
    dm = disparity_metrics(d, d_gt)
    return {
        "absrel": depth_errors(zk, np.where(known, gt, np.nan))["absrel"],
        "bad1": dm["bad1"],
        "coverage": dm["coverage"],
        "mae_px": dm["mae_px"],
        "pixels": int(known.sum()),
    }


def _gt_roi_mask(view, meta) -> np.ndarray | None:
    if meta.roi_min is None or meta.roi_max is None:
        return None
    X = backproject_map(
        np.asarray(view.depth_z_m, np.float64),
        np.asarray(view.K, np.float64),
        np.asarray(view.cam_from_world, np.float64),
    )
    ok = np.isfinite(X).all(axis=-1)
    lo, hi = np.asarray(meta.roi_min, np.float64), np.asarray(meta.roi_max, np.float64)
    return ok & np.all((X >= lo) & (X <= hi), axis=-1)


def depth_map_metrics(
    depth_maps: Sequence[DepthMap],
    raw_maps: Sequence[DepthMap],
    renders: Sequence,
    model: SparseModel,
    meta,
) -> dict:
    """``densify.*`` of the checked maps and ``densify.raw.*`` of the raw ones against the
    renders' ground-truth depth, within the region of interest; the disparity of ``bad1``
    with one grid step (:func:`grid_step`) of the renders' cameras: give the whole array's
    renders (the views not used included) so that subsets of one array are scored alike.  A
    model that is not metric is scaled to the ground truth by the similarity of the camera
    centres."""
    s = 1.0
    if not model.metric:
        s = model_to_world_similarity(model, meta)[0]
    by_name = {r.name: r for r in renders}
    step = grid_step(camera_center(np.stack([np.asarray(r.cam_from_world) for r in renders])))
    out: dict = {"densify.step_m": step, "densify.scale_to_gt": float(s)}
    for prefix, maps in (("densify", depth_maps), ("densify.raw", raw_maps)):
        rows = []
        for dm in maps:
            view = by_name.get(dm.name)
            if view is None:
                continue
            fx = float(np.asarray(view.K)[0, 0])
            m = score_depth(
                np.asarray(dm.depth_z_m, np.float64) * s,
                view.depth_z_m,
                fx,
                step,
                _gt_roi_mask(view, meta),
            )
            if prefix == "densify":
                for k in ("absrel", "bad1", "coverage"):
                    out[f"densify.{dm.name}.{k}"] = m[k]
            rows.append(m)
        for k in ("absrel", "bad1", "coverage", "mae_px"):
            vals = [r[k] for r in rows if np.isfinite(r[k])]
            out[f"{prefix}.{k}"] = float(np.mean(vals)) if vals else float("nan")
        out[f"{prefix}.views"] = len(rows)
    log.info(
        "densify=multibaseline: %d views, AbsRel %.4f, bad1 %.1f %%, coverage %.1f %% "
        "(before the left-right check: %.4f, %.1f %%, %.1f %%)",
        out["densify.views"],
        out["densify.absrel"],
        100 * out["densify.bad1"],
        100 * out["densify.coverage"],
        out["densify.raw.absrel"],
        100 * out["densify.raw.bad1"],
        100 * out["densify.raw.coverage"],
    )
    return out


# ------------------------------------------------------------------------------------------
# Stage wiring
# ------------------------------------------------------------------------------------------

VERSION = {"depth": "3", "lrcheck": "1", "metrics": "2"}

DEPTH_KEYS = (
    "max_steps",
    "neighbours_per_side",
    "min_neighbours",
    "max_off_axis",
    "max_rotation_deg",
    "window",
    "gradient_weight",
    "truncate",
    "occlusion",
    "hypothesis_step_px",
    "max_hypotheses",
    "subpixel",
    "min_uniqueness",
    "min_texture",
    "normal_window",
)

# ``export_views`` only chooses which views write pictures to depth/ (the graph's exports).
# ``max_steps`` and ``max_off_axis`` choose the neighbours (planner data) and the depth task
# checks its neighbours with them.
MultibaselineDensifyConfig = schema(
    "MultibaselineDensifyConfig",
    "tasks.dense.multibaseline:plan_multibaseline",
    DEFAULT_PARAMS,
    inert=("export_views",),
)
CONFIGS = {("densify", "multibaseline"): MultibaselineDensifyConfig}


@task("densify.multibaseline", version=VERSION["depth"], reads=DEPTH_KEYS)
def _depth_task(
    params, ref: ImageArtifact, neighbours: list, model: SparseModel, progress=None
) -> DepthMap:
    """One reference view's depth map; planner data: ``ref``, ``neighbours`` (names),
    ``grid_step`` (the used views' grid step, model units: the unit of ``max_steps``),
    ``array_step`` (the whole array's: the baseline of ``hypothesis_step_px``),
    ``depth_min`` / ``depth_max`` (the view's z range) and the selection's roi, if any."""
    rgb, K, pose = view_inputs(model, ref)
    nbs = [view_inputs(model, im) for im in neighbours]
    check_neighbours(
        ref.name,
        pose,
        [(im.name, nb[2]) for im, nb in zip(neighbours, nbs)],
        float(params["grid_step"]),
        params,
    )
    roi = roi_from_params(params)
    depth, conf, normals = multibaseline_depth(
        rgb,
        K,
        pose,
        nbs,
        params["depth_min"],
        params["depth_max"],
        params,
        roi,
        progress,
        names=[ref.name] + [im.name for im in neighbours],
        array_step=float(params["array_step"]),
    )
    return DepthMap(
        name=ref.name,
        depth_z_m=depth,
        confidence=conf,
        normals_cam=normals,
        K=K,
        cam_from_world=pose,
        sources=[im.name for im in neighbours],
        units="m" if model.metric else "model",
        method="multibaseline",
    )


@task("densify.lrcheck", version=VERSION["lrcheck"], reads=("lr_max_diff_px", "min_consistent"))
def _lrcheck_task(params, depth: DepthMap, partners: list) -> DepthMap:
    return lr_check(depth, partners, params)


@task("densify.metrics", version=VERSION["metrics"])
def _metrics_task(params, depth_maps: list, raw: list, renders: list, model, meta) -> Metrics:
    """``renders``: those of the whole array (every registered view not held out), the grid
    step of ``bad1``'s disparity being the array's, whichever subset the maps are of."""
    return Metrics(values=depth_map_metrics(depth_maps, raw, renders, model, meta))


def plan_multibaseline(cfg: dict, g) -> DensifyOutput:
    """One depth-map task and one left-right check per used view with array neighbours, and
    the scores against ground truth where the dataset has some."""
    sel_node = g.stage("views").selection
    model_node = g.stage("sfm").model
    images = g.stage("ingest").images
    sel: ViewSelection = g.value(sel_node)
    model: SparseModel = g.value(model_node)
    used = np.asarray(sel.used, bool) & np.asarray(model.registered, bool)
    poses = np.asarray(model.cam_from_world, np.float64)
    found = array_neighbours(list(model.names), poses, used, cfg)
    step = grid_step(camera_center(poses[used]))
    # the whole array (every registered view not held out, the ones not used included): its
    # grid step spaces the hypotheses, and its renders score bad1, alike for every subset
    in_array = np.asarray(model.registered, bool) & ~held_out_of(sel)
    array = [n for n, a in zip(model.names, in_array) if a]
    array_step = grid_step(camera_center(poses[in_array])) if len(array) > 1 else step
    index = {n: i for i, n in enumerate(sel.names)}
    per_view: dict[str, dict] = {}
    for name, nbs in found.items():
        i = index[name]
        near, far = float(sel.depth_min_m[i]), float(sel.depth_max_m[i])
        if not nbs or not (np.isfinite(near) and np.isfinite(far)):
            log.warning(
                "densify: view %s has no neighbour within densify.max_steps=%s grid steps, "
                "or no depth range: skipped",
                name,
                cfg["max_steps"],
            )
            continue
        names = [n for n, _, _ in nbs]
        per_view[name] = {
            "params": {
                "ref": name,
                "neighbours": names,
                "grid_step": step,
                "array_step": array_step,
                "depth_min": near,
                "depth_max": far,
            },
            "inputs": {
                "ref": images[name],
                "neighbours": [images[n] for n in names],
                "model": model_node,
            },
            "describes": f"view {name} with neighbours {', '.join(names)}",
        }
    if len(per_view) < 2:
        raise InputError(
            f"densify=multibaseline: {len(per_view)} view(s) with array neighbours and a depth "
            "range; at least 2 are needed (check views.subset and densify.max_steps)"
        )
    depth_nodes = g.map(_depth_task, per_view, params=roi_params(sel))
    checked = g.map(
        _lrcheck_task,
        {
            name: {
                "inputs": {
                    "depth": node,
                    "partners": [
                        depth_nodes[n] for n in nearest_per_side(found[name]) if n in depth_nodes
                    ],
                },
                "describes": f"depth map of {name}",
            }
            for name, node in depth_nodes.items()
        },
        exports=export_depth_images,
        export_views=int(cfg["export_views"]),
    )
    metrics = None
    ds = g.stage("dataset")
    if ds.ground_truth and all(n in ds.renders for n in [*depth_nodes, *array]):
        metrics = g.task(
            _metrics_task,
            inputs={
                "depth_maps": list(checked.values()),
                "raw": list(depth_nodes.values()),
                "renders": [ds.renders[n] for n in array],
                "model": model_node,
                "meta": g.stage("ingest").meta,
            },
            exports=export_metrics,
            describes=f"{len(checked)} depth maps against ground truth",
        )
    return DensifyOutput(
        selection=sel_node,
        depth_maps=checked,
        raw_depth_maps=depth_nodes,
        metrics=metrics,
    )
