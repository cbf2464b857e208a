"""Benchmark: how few of the 5 x 5 array's views reproduce the result of all 25 (fixed patterns).

Usage (from the repository root)::

    .venv/bin/python benchmarks/array_views.py                        # 640 x 480
    .venv/bin/python benchmarks/array_views.py dataset.width=320 dataset.height=240

Runs ``python -m pipeline +experiment=array`` with ``views.subset`` set to fixed patterns of
the grid, on one cache (the renders are shared; everything from the depth maps on is computed
for each pattern):

* 4: the corners;
* 7: the corners, the centre and the middle of the left and right columns;
* 11: the 3 x 3 pattern of every other row and column, and the centre row's two others;
* 25: every view;

with ``densify.max_steps=4`` (the corners' row and column neighbours are 4 grid steps away).
Prints per pattern the run's wall seconds (renders cached), the synthesised held-out views'
PSNR, SSIM and coverage (``synthesize=dibr``: DIBR from the subset's depth maps), the
textured mesh's held-out PSNR and SSIM, and the fused cloud's F-score: the table of
METHODS.md's "Adaptive view selection for array cameras" (n, seconds, PSNR, SSIM; published
4 views 8.1 s 26.40 dB, 7: 26.8 s 26.93 dB, 11: 70.6 s 27.03 dB, 25: 373 s 26.97 dB).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from _sweep import run_pipeline


def grid(*rc) -> list[str]:
    return [f"grid_r{r}_c{c}" for r, c in rc]


CORNERS = [(0, 0), (0, 4), (4, 0), (4, 4)]
PATTERNS = {
    4: grid(*CORNERS),
    7: grid(*CORNERS, (2, 2), (2, 0), (2, 4)),
    11: grid(*[(r, c) for r in (0, 2, 4) for c in (0, 2, 4)], (2, 1), (2, 3)),
    25: None,
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=None, help="folder of the run folders")
    ap.add_argument("extra", nargs="*", help="more overrides, e.g. cache.root=/tmp/cache")
    args = ap.parse_args()
    out = Path(args.out or f"/tmp/array_views_{int(time.time())}")
    base = ["+experiment=array", "densify.max_steps=4"]
    # the renders first, so that every pattern's time leaves them out
    later = ["~densify", "~fuse", "~mesh", "~texture", "~evaluate", "~synthesize"]
    run_pipeline(["+experiment=array", *args.extra, *later, f"hydra.run.dir={out / 'renders'}"])
    rows = []
    for n, names in PATTERNS.items():
        subset = "all" if names is None else "[" + ",".join(names) + "]"
        run_dir = out / f"n{n}"
        seconds = run_pipeline(
            [*base, f"views.subset={subset}", *args.extra, f"hydra.run.dir={run_dir}"]
        )
        rows.append((n, seconds, json.loads((run_dir / "metrics.json").read_text())))
    head = ["views", "run s", "synth dB", "SSIM", "coverage", "mesh dB", "mesh SSIM", "F-score"]
    print("\n+experiment=array, 4 held-out cameras, fixed patterns (views.subset)")
    print(" | ".join(f"{h:>9}" for h in head))
    for n, seconds, m in rows:
        cells = [
            f"{n}",
            f"{seconds:.0f}",
            f"{m['synth.psnr_db']:.2f}",
            f"{m['synth.ssim']:.3f}",
            f"{m['synth.coverage']:.3f}",
            f"{m['heldout.psnr_db']:.2f}",
            f"{m['heldout.ssim']:.3f}",
            f"{m.get('dense.fscore', float('nan')):.3f}",
        ]
        print(" | ".join(f"{c:>9}" for c in cells))
    print(f"run folders: {out}")


if __name__ == "__main__":
    main()
