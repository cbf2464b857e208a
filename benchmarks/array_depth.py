"""Depth of the built-in camera array: multi-baseline stereo against SGBM on the same pairs.

    .venv/bin/python benchmarks/array_depth.py [--width 640] [--refs all|centre|r2_c1,...]
        [--set occlusion=best_half --set window=9 ...] [--threads 2]

Renders the ``dataset=array`` grid (its defaults: 5 x 5 cameras 4 cm apart, 640 x 480 unless
``--width`` says otherwise, the height 3/4 of it and fx following the width) and, for every
reference view with a right neighbour (the same horizontal pairs for all), scores against the
renders' ground-truth depth:

* ``multibaseline``: :func:`tasks.dense.multibaseline.multibaseline_depth` with the stage's
  defaults (``--set key=value`` changes one) over the view's neighbours along its row and
  column (up to 2 steps), then :func:`~tasks.dense.multibaseline.lr_check` against the
  nearest neighbour on each side (their maps computed the same way), as the stage runs them;
  ``multibaseline raw`` is the map before the left-right check;
* ``multibaseline 1 pair``: the same matcher with the right neighbour alone (the pair SGBM
  sees; no side to choose, no check) - what the other baselines add;
* ``plain SGBM``: ``cv2.StereoSGBM_create`` on the pair (reference, right neighbour), textbook
  settings (block 5, P1 = 8 * 3 * 5^2, P2 = 32 * 3 * 5^2, colour, OpenCV's own left-right
  check ``disp12MaxDiff=1``, uniqueness 10, speckle filter), no post-processing;
* ``stage SGBM raw``: OpenCV SGBM with ``stereo=sgbm``'s matcher settings (grey, 8 paths,
  block 3 up to 800 px, P1 = 16 bs^2, P2 = 32 bs^2, uniqueness 10, speckles), no
  post-processing;
* ``stage SGBM``: :func:`tasks.dense.stereo.stereo_depth` with the stage's defaults (its
  left-right check, hole filling, weighted median: every pixel gets a disparity).

Every method searches the same depth range, the ground truth's over the reference views
(-5 % / +5 %), as disparities of one grid step for SGBM.  Scores, per region (``all``: every
pixel with ground truth; ``roi``: those whose ground-truth point lies in the scene's region of
interest, the table and its objects; ``objects``: the four objects; ``textured``: the box,
the cylinder and the sphere; ``block``: the textureless block alone), as means over the
reference views: ``bad1`` the share of pixels
whose disparity (one grid step of baseline, fx b / z) is off by more than 1 px, an invalid
pixel counted as bad; ``cov`` the share with a depth; ``AbsRel`` the mean |z - z_gt| / z_gt
over the valid pixels; ``bad1 valid`` bad1 over the valid pixels only; seconds per view.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.taskdef import defaults  # noqa: E402
from tasks.core.artifacts import DepthMap  # noqa: E402
from tasks.core.geometry import backproject_map  # noqa: E402
from tasks.datasets import array  # noqa: E402
from tasks.datasets.indoor import build_indoor_scene  # noqa: E402
from tasks.dense import multibaseline as mb  # noqa: E402
from tasks.dense import stereo  # noqa: E402

REGIONS = ("all", "roi", "objects", "textured", "block")


def _disparity_range(fx_b: float, near: float, far: float) -> tuple[int, int]:
    lo = max(0, int(math.floor(fx_b / far)))
    return lo, 16 * max(1, math.ceil((fx_b / near - lo + 2) / 16))


def _sgbm(left, right, matcher, lo: int, num: int) -> np.ndarray:
    """OpenCV SGBM's left disparity, left border padded so that every pixel has the full
    range (as tasks.dense.stereo does); NaN invalid."""
    pad = lo + num
    L = cv2.copyMakeBorder(left, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    R = cv2.copyMakeBorder(right, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    raw = matcher.compute(L, R)[:, pad:]
    d = raw.astype(np.float32) / 16.0
    d[raw < lo * 16] = np.nan
    return d


def plain_sgbm(left_rgb, right_rgb, lo: int, num: int) -> np.ndarray:
    bs = 5
    m = cv2.StereoSGBM_create(
        lo,
        num,
        bs,
        P1=8 * 3 * bs * bs,
        P2=32 * 3 * bs * bs,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
    )
    return _sgbm(left_rgb[:, :, ::-1].copy(), right_rgb[:, :, ::-1].copy(), m, lo, num)


def stage_sgbm_raw(left_rgb, right_rgb, lo: int, num: int) -> np.ndarray:
    p = defaults(stereo.SgbmStereoConfig)
    h, w = left_rgb.shape[:2]
    bs = stereo.auto_block_size(w, h)
    m = cv2.StereoSGBM_create(
        minDisparity=lo,
        numDisparities=num,
        blockSize=bs,
        P1=int(p["p1_factor"] * bs * bs),
        P2=int(p["p2_factor"] * bs * bs),
        disp12MaxDiff=1,
        preFilterCap=int(p["pre_filter_cap"]),
        uniquenessRatio=int(p["uniqueness_ratio"]),
        speckleWindowSize=int(round(h * w / 2000)),
        speckleRange=int(p["speckle_range_px"]),
        mode=stereo.MODES[p["mode"]],
    )
    g = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in (left_rgb, right_rgb)]
    return _sgbm(g[0], g[1], m, lo, num)


def _masks(view, rig) -> dict:
    known = np.isfinite(view.depth_z_m)
    X = backproject_map(view.depth_z_m.astype(np.float64), view.K, view.cam_from_world)
    lo, hi = np.asarray(rig.roi_min), np.asarray(rig.roi_max)
    roi = known & np.all((X >= lo) & (X <= hi), axis=-1)
    block = [o["index"] for o in rig.gt_objects if o["textureless"]]
    objects = view.object_id >= 0
    return {
        "all": known,
        "roi": roi,
        "objects": objects,
        "textured": objects & ~np.isin(view.object_id, block),
        "block": np.isin(view.object_id, block),
    }


def _score(depth, view, masks, fx_b) -> dict:
    out = {}
    for region, mask in masks.items():
        m = mb.score_depth(depth, view.depth_z_m, 1.0, fx_b, mask)
        valid = mask & np.isfinite(depth)
        mv = mb.score_depth(depth, view.depth_z_m, 1.0, fx_b, valid)
        out[region] = (m["bad1"], m["coverage"], m["absrel"], mv["bad1"])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--refs", default="all", help="all | centre | r2_c1,r0_c3,...")
    ap.add_argument("--set", action="append", default=[], help="multibaseline key=value")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    t_start = time.perf_counter()
    W = args.width
    p_scene = array.resolve_params({"width": W, "height": W * 3 // 4})
    scene = build_indoor_scene(array.scene_params(p_scene))
    rig = array.build_rig(p_scene, scene)
    grid = list(rig.grid_names)
    pool = ThreadPoolExecutor(args.threads)
    t0 = time.perf_counter()
    views = dict(
        zip(
            grid,
            pool.map(
                lambda n: array.render_rig_view(scene, rig, rig.names.index(n), p_scene), grid
            ),
        )
    )
    t_render = time.perf_counter() - t0
    cols = rig.cols
    with_right = [n for n in grid if int(n.rsplit("_c", 1)[1]) < cols - 1]
    if args.refs == "all":
        refs = with_right
    elif args.refs == "centre":
        refs = [f"grid_r{rig.rows // 2}_c{min(cols // 2, cols - 2)}"]
    else:
        refs = [f"grid_{r}" for r in args.refs.split(",")]
    bad = [r for r in refs if r not in with_right]
    if bad:
        sys.exit(f"--refs {bad}: not grid views with a right neighbour")
    right = {r: r.rsplit("_c", 1)[0] + f"_c{int(r.rsplit('_c', 1)[1]) + 1}" for r in refs}

    p = defaults(mb.MultibaselineDensifyConfig)
    for kv in args.set:
        k, _, v = kv.partition("=")
        if k not in p:
            sys.exit(f"--set {kv}: multibaseline has no value {k!r}")
        p[k] = v if isinstance(p[k], str) else type(p[k])(v)
    fx = float(rig.K[0][0, 0])
    fx_b = fx * rig.baseline_m
    gt = np.concatenate([views[r].depth_z_m[np.isfinite(views[r].depth_z_m)] for r in refs])
    near, far = float(gt.min()) * 0.95, float(gt.max()) * 1.05
    lo, num = _disparity_range(fx_b, near, far)
    poses = np.stack([views[n].cam_from_world for n in grid])
    found = mb.array_neighbours(grid, poses, np.ones(len(grid), bool), p)
    partners = {r: mb.nearest_per_side(found[r]) for r in refs}
    needed = sorted(set(refs) | {n for r in refs for n in partners[r]}, key=grid.index)

    def mb_raw(name):
        v = views[name]
        nbs = [(views[n].rgb, views[n].K, views[n].cam_from_world) for n, _, _ in found[name]]
        t = time.perf_counter()
        d, c, nrm = mb.multibaseline_depth(v.rgb, v.K, v.cam_from_world, nbs, near, far, p)
        dm = DepthMap(
            name=name, depth_z_m=d, confidence=c, normals_cam=nrm, K=v.K,
            cam_from_world=v.cam_from_world, units="m", method="multibaseline",
        )  # fmt: skip
        return dm, time.perf_counter() - t

    raw = dict(zip(needed, pool.map(mb_raw, needed)))
    results: dict[str, list] = {}
    seconds: dict[str, list] = {}

    def add(method, depth, view, dt):
        results.setdefault(method, []).append(_score(depth, view, _masks(view, rig), fx_b))
        seconds.setdefault(method, []).append(dt)

    for r in refs:
        v, vr = views[r], views[right[r]]
        t = time.perf_counter()
        checked = mb.lr_check(raw[r][0], [raw[n][0] for n in partners[r]], p)
        add("multibaseline", checked.depth_z_m, v, raw[r][1] + time.perf_counter() - t)
        add("multibaseline raw", raw[r][0].depth_z_m, v, raw[r][1])
        t = time.perf_counter()
        d1, _, _ = mb.multibaseline_depth(
            v.rgb, v.K, v.cam_from_world, [(vr.rgb, vr.K, vr.cam_from_world)], near, far, p
        )
        add("multibaseline 1 pair", d1, v, time.perf_counter() - t)
        for method, fn in (("plain SGBM", plain_sgbm), ("stage SGBM raw", stage_sgbm_raw)):
            t = time.perf_counter()
            d = fn(v.rgb, vr.rgb, lo, num)
            with np.errstate(divide="ignore", invalid="ignore"):
                z = np.where(d > 0, fx_b / d, np.nan)
            add(method, z, v, time.perf_counter() - t)
        t = time.perf_counter()
        sp = defaults(stereo.SgbmStereoConfig, num_disparities=num, min_disparity=lo)
        sd = stereo.stereo_depth(v.rgb, vr.rgb, v.K, rig.baseline_m, sp)
        add("stage SGBM", sd.depth_z_m, v, time.perf_counter() - t)

    print(
        f"array {rig.rows} x {rig.cols}, {rig.baseline_m * 100:g} cm, {W}x{W * 3 // 4}, "
        f"fx {fx:g} px; {len(refs)} reference views with a right neighbour; depth range "
        f"{near:.2f} .. {far:.2f} m (disparity {lo} .. {lo + num - 1} px at one step); "
        f"multibaseline: occlusion={p['occlusion']}, window={p['window']}, "
        f"max_steps={p['max_steps']}" + (f", {', '.join(args.set)}" if args.set else "")
    )
    header = f"{'region':<9} {'method':<21} {'bad1':>7} {'cov':>6} {'AbsRel':>7} {'bad1 v':>7}"
    header += f" {'s/view':>7}"
    print(header)
    for reg in REGIONS:
        print("-" * len(header))
        for method, rows in results.items():
            vals = np.array([row[reg] for row in rows], np.float64)
            b1, cov, ar, b1v = (float(np.nanmean(vals[:, k])) for k in range(4))
            print(
                f"{reg:<9} {method:<21} {100 * b1:>6.2f}% {100 * cov:>5.1f}% {ar:>7.4f} "
                f"{100 * b1v:>6.2f}% {np.mean(seconds[method]):>7.2f}"
            )
    print(
        f"(render {t_render:.1f} s for {len(grid)} views; total {time.perf_counter() - t_start:.0f}"
        f" s, {args.threads} threads)"
    )


if __name__ == "__main__":
    main()
