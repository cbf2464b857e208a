"""Benchmark: relative depth made metric (``depth_align=fit``), robust binned fit against plain
least squares, over the share of wrong metric samples and the relative map's noise.

Usage (from the repository root)::

    .venv/bin/python benchmarks/depth_align.py                    # 8 views at 640 x 480
    .venv/bin/python benchmarks/depth_align.py --views 24 cache.root=/tmp/cache

One Hydra multirun of ``python -m pipeline dataset=indoor ~sfm depth_align=fit
depth_align.relative=synthetic`` (the built-in room, its simulated depth camera's pixels as
the metric samples, 2000 per view; relative depth an unknown affine map of the true inverse
depth in [0, 1] plus Gaussian noise of std ``synthetic_noise``) over
``depth_align.outlier_fraction`` (that share of the samples times 2 or times 0.5) and
``depth_align.synthetic_noise``, on one cache (the renders are shared).  Prints one table,
the means over the views of: AbsRel after the robust fit (``depth_align.absrel``), of the
plain least-squares fit of the same samples (``depth_align.lstsq_absrel``), and the floor
(``depth_align.floor_absrel``: the robust fit made on every ground-truth pixel instead of
the samples, the best an affine map of that noisy relative map can do).

Measured here (2 cores, 2026-12-23, 16 jobs in about 8 minutes, most of it each job's own
start and report; the table as the script prints it)::

    dataset=indoor (8 views), depth-camera samples, relative=synthetic;
    AbsRel (mean over the views) robust | plain least squares, their ratio, the floor
       noise |    wrong |   robust |    lstsq |    ratio |    floor |   <= 2 %
           0 |      0 % |   0.0003 |   0.0010 |     3.0x |   0.0000 |      yes
           0 |     10 % |   0.0004 |   0.0242 |    61.3x |   0.0000 |      yes
           0 |     20 % |   0.0003 |   0.0458 |   138.2x |   0.0000 |      yes
           0 |     30 % |   0.0003 |   0.0720 |   210.5x |   0.0000 |      yes
       0.002 |      0 % |   0.0064 |   0.0065 |     1.0x |   0.0064 |      yes
       0.002 |     10 % |   0.0064 |   0.0246 |     3.8x |   0.0064 |      yes
       0.002 |     20 % |   0.0064 |   0.0458 |     7.2x |   0.0064 |      yes
       0.002 |     30 % |   0.0064 |   0.0719 |    11.2x |   0.0064 |      yes
       0.005 |      0 % |   0.0160 |   0.0161 |     1.0x |   0.0160 |      yes
       0.005 |     10 % |   0.0160 |   0.0287 |     1.8x |   0.0160 |      yes
       0.005 |     20 % |   0.0160 |   0.0468 |     2.9x |   0.0160 |      yes
       0.005 |     30 % |   0.0160 |   0.0717 |     4.5x |   0.0160 |      yes
        0.01 |      0 % |   0.0321 |   0.0322 |     1.0x |   0.0319 |       no
        0.01 |     10 % |   0.0321 |   0.0401 |     1.3x |   0.0319 |       no
        0.01 |     20 % |   0.0321 |   0.0531 |     1.7x |   0.0319 |       no
        0.01 |     30 % |   0.0320 |   0.0735 |     2.3x |   0.0319 |       no

The robust fit stays at the floor for every share of wrong samples; plain least squares
gains about 2.4 % AbsRel per 10 % of wrong samples.  Above noise 0.005 the floor itself
passes 2 %: that is the relative map's own noise (0.01 of its range: 3.2 % AbsRel with the
best affine map), which no alignment can remove.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from _sweep import run_pipeline_sweep

FRACTIONS = (0.0, 0.1, 0.2, 0.3)
NOISES = (0.0, 0.002, 0.005, 0.01)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--out", default=None, help="the sweep folder")
    ap.add_argument("--table-only", action="store_true", help="print the table of --out")
    ap.add_argument("extra", nargs="*", help="more overrides, e.g. cache.root=/tmp/cache")
    args = ap.parse_args()
    sweep = Path(args.out or f"/tmp/depth_align_{int(time.time())}")
    if not args.table_only:
        run_pipeline_sweep([
            "dataset=indoor", "~sfm", f"dataset.n_views={args.views}", "depth_align=fit",
            "depth_align.relative=synthetic",
            "depth_align.outlier_fraction=" + ",".join(map(str, FRACTIONS)),
            "depth_align.synthetic_noise=" + ",".join(map(str, NOISES)),
            *args.extra, f"hydra.sweep.dir={sweep}",
        ])  # fmt: skip
    rows = []
    for job in sorted((d for d in sweep.iterdir() if (d / "metrics.json").is_file()),
                      key=lambda d: int(d.name) if d.name.isdigit() else -1):  # fmt: skip
        cfg = json.loads((job / "run.json").read_text())["config"]["depth_align"]
        m = json.loads((job / "metrics.json").read_text())
        rows.append((cfg["synthetic_noise"], cfg["outlier_fraction"], m["depth_align.absrel"],
                     m["depth_align.lstsq_absrel"], m["depth_align.floor_absrel"],
                     m["depth_align.views"]))  # fmt: skip
    rows.sort()
    print(f"\ndataset=indoor ({rows[0][5]:.0f} views), depth-camera samples, relative=synthetic;")
    print("AbsRel (mean over the views) robust | plain least squares, their ratio, the floor")
    head = ["noise", "wrong", "robust", "lstsq", "ratio", "floor", "<= 2 %"]
    print(" | ".join(f"{h:>8}" for h in head))
    for noise, frac, robust, plain, floor, _ in rows:
        ok = "yes" if robust <= 0.02 else "no"
        cells = [f"{noise:g}", f"{100 * frac:.0f} %", f"{robust:.4f}", f"{plain:.4f}",
                 f"{plain / robust:.1f}x", f"{floor:.4f}", ok]  # fmt: skip
        print(" | ".join(f"{c:>8}" for c in cells))
    print(f"sweep: {sweep}")


if __name__ == "__main__":
    main()
