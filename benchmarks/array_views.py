"""Benchmark: how few of the 5 x 5 array's views reproduce the result of all 25.

Usage (from the repository root)::

    .venv/bin/python benchmarks/array_views.py                        # 640 x 480
    .venv/bin/python benchmarks/array_views.py dataset.width=320 dataset.height=240
    .venv/bin/python benchmarks/array_views.py --out DIR --table-only    # a finished sweep
    .venv/bin/python benchmarks/array_views.py --out DIR --table-only --also RUN_DIR ...
    .venv/bin/python benchmarks/array_views.py --sweep MULTIRUN_DIR   # any finished sweep

Runs, as a user does, the sweep

    python -m pipeline -m +experiment=array views=array views.n=4,5,7,11,25 \\
        views.choice=fixed,adaptive

on one cache whose renders are made first (so that no job's time holds them): for each n the
fixed pattern of n views (4 corners; 5: the corners and the centre; 7: the corners, the
centre and the middle of the outer columns; 11; all 25) and the adaptive choice of at most n
views (``views=array``: a coarse pass of the views' depth at 160 px wide, then from the
corners the view whose addition lowers the mean DIBR error of the others most, until n
views or every other view within ``views.tol``).  Everything from the choice on
(depth maps, fusion, Poisson, MRF texture, the held-out renders and syntheses) is computed
for each job; what two jobs share is a cache hit, as in any sweep.

Prints per job the views used, its cost on an empty cache (the compute seconds of its tasks,
whichever job computed them, from the views stage on: the renders and the rig's SfM are the
same for every job; and the view-dependent part: the views and densify stages), the 4
held-out cameras' PSNR and SSIM of the textured mesh (``evaluate=heldout``) and of DIBR
from the chosen views' depth (``synthesize=dibr``): the table of METHODS.md's "Adaptive
view selection for array cameras" (n, seconds, PSNR; published 4 views 8.1 s 26.40 dB, 7:
26.8 s 26.93 dB, 11: 70.6 s 27.03 dB, 25: 373 s 26.97 dB).  And the textured mesh's PSNR
over the pixels every job covers ("common"; ``--also``: more finished runs of the array,
e.g. with another ``fuse.min_views``, whose covered pixels the common ones must be too): a
job's own figure is over its own covered pixels, and a mesh that keeps less is scored on
fewer, easier ones.  The sweep's own ``report.html`` holds the table without that column,
and its plots.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
from _sweep import run_pipeline, run_pipeline_sweep

from tasks.core.evaluation import UNCOVERED_RGB, psnr_db

VIEW_STAGES = ("views", "densify")


def is_view_task(t: dict) -> bool:
    """Whether a run.json task is of the method's view-dependent part: the views and densify
    stages, without the depth maps' scores against ground truth (densify.metrics)."""
    return t.get("stage") in VIEW_STAGES and t.get("task") != "densify.metrics"


# what every job shares whatever views it uses: the renders, the images and the calibrated
# rig's SfM (points triangulated from the given poses, for the depth ranges)
SHARED_STAGES = ("dataset", "ingest", "sfm")


def job_row(job: Path) -> dict:
    m = json.loads((job / "metrics.json").read_text())
    run = json.loads((job / "run.json").read_text())
    overrides = (job / ".hydra" / "overrides.yaml").read_text()
    # each task's own compute seconds, whichever job computed it (two jobs that choose the
    # same views share their depth maps): the job's cost on an empty cache, from the views on
    tasks = [t for t in run["tasks"] if t.get("stage") not in SHARED_STAGES]
    cost = [float(t.get("compute_seconds") or 0.0) for t in tasks]
    return {
        "choice": "adaptive" if "views.choice=adaptive" in overrides else "fixed",
        "n": next((o.split("=")[1] for o in overrides.split() if o.startswith("views.n=")), "-"),
        "views": m.get("views.selected"),
        "seconds": sum(cost),
        "view_seconds": sum(c for t, c in zip(tasks, cost) if is_view_task(t)),
        "mesh_db": m.get("heldout.psnr_db"),
        "mesh_ssim": m.get("heldout.ssim"),
        "synth_db": m.get("synth.psnr_db"),
        "synth_ssim": m.get("synth.ssim"),
        "coverage": m.get("synth.coverage"),
    }


def heldout_panels(job: Path) -> dict:
    """``{view: (render, photo, covered)}`` from the job's heldout/<view>.png (render | photo |
    error, uncovered pixels in the error third exactly UNCOVERED_RGB; a covered one grey)."""
    out = {}
    for png in sorted((job / "heldout").glob("*.png")):
        panel = cv2.cvtColor(cv2.imread(str(png)), cv2.COLOR_BGR2RGB)
        w = panel.shape[1] // 3
        err = panel[:, 2 * w :]
        covered = ~np.all(err == np.array(UNCOVERED_RGB, np.uint8), axis=2)
        out[png.stem] = (panel[:, :w].astype(np.float64), panel[:, w : 2 * w].astype(np.float64),
                         covered)  # fmt: skip
    return out


def common_pixel_psnr(jobs: list[Path]) -> tuple[list[float], float]:
    """Each job's textured-mesh PSNR (mean over the held-out views, as heldout.psnr_db) over
    the pixels that every job covers, and that common share of the images.  Each job's own
    figure is over its own covered pixels, and a mesh that keeps less (fewer views, a
    stricter fusion) is scored on fewer, easier pixels; on common pixels jobs compare alike."""
    panels = [heldout_panels(j) for j in jobs]
    views = sorted(set.intersection(*(set(p) for p in panels)))
    if not views:
        return [float("nan")] * len(jobs), float("nan")
    common = {v: np.logical_and.reduce([p[v][2] for p in panels]) for v in views}
    out = [float(np.mean([psnr_db(p[v][0], p[v][1], common[v]) for v in views])) for p in panels]
    return out, float(np.mean([common[v].mean() for v in views]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=None, help="folder of the run folders")
    ap.add_argument("--table-only", action="store_true",
                    help="print the table of the finished sweep in --out, run nothing")  # fmt: skip
    ap.add_argument("--also", nargs="*", default=[], type=Path,
                    help="more finished run folders of the array (e.g. other fuse.min_views) "
                         "for the common-pixel column")  # fmt: skip
    ap.add_argument("--sweep", type=Path, default=None,
                    help="a finished sweep's folder (its jobs 0, 1, ...: any python -m "
                         "pipeline -m +experiment=array run): its table, run nothing")  # fmt: skip
    ap.add_argument("extra", nargs="*", help="more overrides, e.g. cache.root=/tmp/cache")
    args = ap.parse_args()
    out = Path(args.out or f"/tmp/array_views_{int(time.time())}")
    sweep = args.sweep if args.sweep is not None else out / "sweep"
    if not args.table_only and args.sweep is None:
        # the renders and SfM first, so that no job's time holds them
        later = ["~densify", "~fuse", "~mesh", "~texture", "~evaluate", "~synthesize"]
        run_pipeline(["+experiment=array", *args.extra, *later, f"hydra.run.dir={out / 'renders'}"])
        run_pipeline_sweep(
            [
                "+experiment=array",
                "views=array",
                "views.n=4,5,7,11,25",
                "views.choice=fixed,adaptive",
                *args.extra,
                f"hydra.sweep.dir={sweep}",
            ]
        )
    jobs = sorted(
        (d for d in sweep.iterdir() if d.name.isdigit() and (d / "run.json").is_file()),
        key=lambda d: int(d.name),
    )
    rows = [job_row(j) for j in jobs]
    common, share = common_pixel_psnr(jobs + list(args.also))
    for r, c in zip(rows, common):
        r["common_db"] = c
    # each job against all views over the pixels the two cover (the mask of the whole sweep
    # moves with the jobs in it: these do not)
    full = max(
        range(len(rows)), key=lambda k: (rows[k]["views"] or 0, rows[k]["choice"] == "fixed")
    )
    for k, r in enumerate(rows):
        (own, ref), _ = common_pixel_psnr([jobs[k], jobs[full]])
        r["vs_all"] = own - ref
    head = ["choice", "n", "views", "run s", "depth s", "mesh dB", "SSIM", "common", "vs all",
            "synth dB", "SSIM", "coverage"]  # fmt: skip
    print("\n+experiment=array views=array, 4 held-out cameras (run s: the compute seconds of")
    print("the job's tasks from the views on, its cost alone on an empty cache; depth s: the")
    print("views and densify stages without their scores against ground truth; the renders and")
    print("the rig's SfM are shared by every job)")
    print(" | ".join(f"{h:>8}" for h in head))
    for r in rows:
        cells = [
            r["choice"],
            r["n"],
            f"{r['views']}",
            f"{r['seconds']:.0f}",
            f"{r['view_seconds']:.0f}",
            f"{r['mesh_db']:.2f}",
            f"{r['mesh_ssim']:.3f}",
            f"{r['common_db']:.2f}",
            f"{r['vs_all']:+.2f}",
            f"{r['synth_db']:.2f}",
            f"{r['synth_ssim']:.3f}",
            f"{r['coverage']:.3f}",
        ]
        print(" | ".join(f"{c:>8}" for c in cells))
    print(f"common: the textured mesh's dB over the {share:.3f} of the held-out images that every")
    print("job (and each --also run) covers; vs all: the job's dB minus all views' over the")
    print(f"pixels the two cover (all views: job {jobs[full].name})")
    for run, c in zip(args.also, common[len(jobs) :]):
        overrides = (run / ".hydra" / "overrides.yaml").read_text().split()
        print(f"  {' '.join(o for o in overrides if o != '-')}: common {c:.2f}")
    print(f"sweep report: {sweep / 'report.html'}")


if __name__ == "__main__":
    main()
