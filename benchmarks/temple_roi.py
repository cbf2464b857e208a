"""What the region of interest buys on the temple: fused points, points in the box, seconds.

    .venv/bin/python benchmarks/temple_roi.py [--cache DIR]

Runs ``+experiment=temple_known_poses views=default densify=planesweep fuse=depth`` twice
through the command line, with the preset's region of interest (the Middlebury bounding box)
and without it (``dataset.roi_min=null dataset.roi_max=null``: the depth range then comes
from the SfM points alone), on one cache, and prints side by side the fused points, how many
lie in the published bounding box (with 5 mm of slack), their fraction and the wall seconds
of each run.  Measured here (2 cores, 2026-12-17, beside other work):

    roi       points    in box  fraction   seconds
    True     1060933   1060933     1.000       199
    False    1378247   1113310     0.808       168

Without the roi, 1.1 million points still lie in the box (the suite asserted at least
300,000 until it had to fit in 30 minutes); the roi keeps the other 265,000 out.
Needs ``../shared/data/middlebury_mview/templeRing``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.store import Store  # noqa: E402
from tests.conftest import manifest  # noqa: E402
from tests.tasks.test_fuse import TEMPLE_BOX  # noqa: E402

DENSE = ["+experiment=temple_known_poses", "views=default", "densify=planesweep", "fuse=depth"]


def run(cache: Path, run_dir: Path, roi: bool) -> dict:
    args = list(DENSE)
    if not roi:
        args += ["dataset.roi_min=null", "dataset.roi_max=null"]
    t0 = time.perf_counter()
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline",
            *args,
            f"hydra.run.dir={run_dir}",
            f"cache.root={cache}",
        ],
        cwd=ROOT,
        check=True,
    )
    seconds = time.perf_counter() - t0
    man = manifest(run_dir)
    key = next(t["key"] for t in man["tasks"] if t["name"] == "fuse.points")
    X = Store(cache).read(key).points_xyz.astype(np.float64)
    lo, hi = TEMPLE_BOX
    inside = np.all((X >= lo - 0.005) & (X <= hi + 0.005), axis=1)
    return {"points": len(X), "in_box": int(inside.sum()), "seconds": seconds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, help="cache folder (default: a temporary one)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cache = a.cache or Path(tmp) / "cache"
        rows = {roi: run(cache, Path(tmp) / f"run_roi_{roi}", roi) for roi in (True, False)}
    print(f"\n{'roi':<6}{'points':>10}{'in box':>10}{'fraction':>10}{'seconds':>10}")
    for roi, r in rows.items():
        frac = r["in_box"] / max(r["points"], 1)
        print(f"{str(roi):<6}{r['points']:>10}{r['in_box']:>10}{frac:>10.3f}{r['seconds']:>10.0f}")


if __name__ == "__main__":
    main()
