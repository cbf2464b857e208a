"""Stereo on the Middlebury pairs: plain OpenCV SGBM against ``tasks.dense.stereo``, side by side.

    .venv/bin/python benchmarks/stereo_middlebury.py [--data ../shared/data] [--sets teddy,...]

For each of tsukuba, venus (Middlebury 2001), teddy and cones (2003) in
``<data>/middlebury_stereo``: bad1 (share of the pixels with known ground truth whose error
exceeds 1 px, an invalid output counted as bad), coverage (share with a valid output) and
seconds.  Baselines, computed in the same run:

* ``plain`` - ``cv2.StereoSGBM`` with P1 = 8 * 3 * 5^2, P2 = 32 * 3 * 5^2, block 5, colour,
  everything else OpenCV's default, over the same disparity range as ours (0 .. width / 8);
* ``plain (GT range)`` - the same over 0 .. the ground truth's maximum rounded up to 16 (a
  range a user could not know; it spares tsukuba and venus OpenCV's invalid left band).

``ours`` is :func:`tasks.dense.stereo.compute_disparity` with ``DEFAULT_PARAMS``.  Targets of the
issue (bad1): tsukuba 4.0 %, venus 3.0 %, teddy 14 %, cones 11 %.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.taskdef import defaults  # noqa: E402
from tasks.dense import stereo  # noqa: E402

SGBM = defaults(stereo.SgbmStereoConfig)  # the stage's defaults, as a run passes them

SETS = ["tsukuba", "venus", "teddy", "cones"]
TARGET = {"tsukuba": 0.040, "venus": 0.030, "teddy": 0.14, "cones": 0.11}


def plain_sgbm(left: np.ndarray, right: np.ndarray, num_disparities: int) -> np.ndarray:
    """OpenCV SGBM, textbook P1 / P2, no post-processing: (H, W) float32 px, NaN invalid."""
    bs = 5
    m = cv2.StereoSGBM_create(0, num_disparities, bs, P1=8 * 3 * bs * bs, P2=32 * 3 * bs * bs)
    raw = m.compute(np.ascontiguousarray(left[:, :, ::-1]), np.ascontiguousarray(right[:, :, ::-1]))
    d = raw.astype(np.float32) / 16.0
    d[raw < 0] = np.nan
    return d


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--sets", default=",".join(SETS))
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    root = args.data / "middlebury_stereo"
    if not root.is_dir():
        sys.exit(f"{root}: not found (pass --data)")
    header = (
        f"{'set':<8} {'size':>8} {'range':>6} | {'plain bad1':>10} {'cov':>6} {'s':>5} | "
        f"{'plain(GT rng)':>13} | {'ours bad1':>9} {'bad2':>6} {'cov':>6} {'s':>5} | "
        f"{'target':>6}"
    )
    print(header)
    print("-" * len(header))
    ours_all, plain_all = [], []
    for name in args.sets.split(","):
        left, right, gt, _ = stereo.read_middlebury_pair(root / name)
        h, w = gt.shape
        _, num = stereo.disparity_range(w, SGBM)
        t0 = time.perf_counter()
        plain = stereo.disparity_metrics(plain_sgbm(left, right, num), gt)
        t_plain = time.perf_counter() - t0
        gt_num = 16 * math.ceil(float(np.nanmax(gt)) / 16)
        plain_gt = stereo.disparity_metrics(plain_sgbm(left, right, gt_num), gt)
        t0 = time.perf_counter()
        disp, _ = stereo.compute_disparity(left, right, SGBM)
        t_ours = time.perf_counter() - t0
        ours = stereo.disparity_metrics(disp, gt)
        ours_all.append(ours["bad1"])
        plain_all.append(plain["bad1"])
        ok = "ok" if ours["bad1"] <= TARGET.get(name, 1.0) else "MISS"
        print(
            f"{name:<8} {w:>4}x{h:<3} {num:>6} | {100 * plain['bad1']:>9.2f}% "
            f"{100 * plain['coverage']:>5.1f}% {t_plain:>5.2f} | "
            f"{100 * plain_gt['bad1']:>12.2f}% | {100 * ours['bad1']:>8.2f}% "
            f"{100 * ours['bad2']:>5.2f}% {100 * ours['coverage']:>5.1f}% {t_ours:>5.2f} | "
            f"{100 * TARGET.get(name, float('nan')):>5.1f}% {ok}"
        )
    print(
        f"{'mean':<8} {'':>8} {'':>6} | {100 * np.mean(plain_all):>9.2f}% {'':>6} {'':>5} | "
        f"{'':>13} | {100 * np.mean(ours_all):>8.2f}%"
    )


if __name__ == "__main__":
    main()
