"""Benchmark: the time of the array's view-dependent stages, n views against all 25, repeated.

Usage (from the repository root)::

    .venv/bin/python benchmarks/array_timing.py                     # adaptive 5 and 7, 3 times
    .venv/bin/python benchmarks/array_timing.py --repeats 5 --jobs adaptive:7 fixed:7
    .venv/bin/python benchmarks/array_timing.py dataset.width=320 dataset.height=240

The time that the number of views decides is that of the ``views`` stage (the adaptive
choice with its coarse pass) and of ``densify`` (one multi-baseline depth map and one
left-right check per used view); fusion, meshing, texture and evaluation are left out (their
cost depends on the scene's extent more than on the views: ``benchmarks/array_views.py``
gives each job's whole cost).  One sweep measures each job once, and this VM's speed drifts
by a third within minutes, enough to move a ratio of 0.2 by 0.05; so here the jobs run
interleaved (all 25, then each other job, then all 25 again, ...), ``--repeats`` times, each
on a fresh copy of one cache that holds the renders and the rig's SfM, and each job's time
is compared with the all-25 runs just before and after it.

Prints per run the views used and its seconds (the compute seconds of its views and densify
tasks, without the scores against ground truth: ``densify.metrics``; and the wall seconds of
the whole ``python -m pipeline`` process, start-up included), then per job the median of its
ratios to all 25 views and their range.  The acceptance of the camera-array issue asks for an
adaptive choice within 0.1 dB of all 25 views (``array_views.py``) at no more than a fifth of
their time.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from _sweep import run_pipeline
from array_views import VIEW_STAGES, is_view_task

LATER = ["~fuse", "~mesh", "~texture", "~evaluate", "~synthesize"]


def stage_seconds(run_dir: Path) -> tuple[float, int]:
    """(compute seconds of the run's views and densify tasks without densify.metrics, the
    number of depth maps)."""
    run = json.loads((run_dir / "run.json").read_text())
    tasks = [t for t in run["tasks"] if t.get("stage") in VIEW_STAGES]
    seconds = sum(float(t.get("compute_seconds") or 0.0) for t in tasks if is_view_task(t))
    if any(t.get("status") != "computed" for t in tasks):
        raise SystemExit(f"{run_dir}: a views or densify task was not computed (cache hit)")
    return seconds, sum(t.get("task") == "densify.multibaseline" for t in tasks)


def job_overrides(job: str) -> list[str]:
    """``adaptive:7`` -> views.choice=adaptive views.n=7; ``all`` -> the fixed pattern of 25."""
    if job == "all":
        return ["views.choice=fixed", "views.n=25"]
    choice, _, n = job.partition(":")
    if choice not in ("adaptive", "fixed") or not n.isdigit():
        raise SystemExit(f"--jobs {job!r}: expected adaptive:N or fixed:N")
    return [f"views.choice={choice}", f"views.n={n}"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--jobs", nargs="+", default=["adaptive:5", "adaptive:7"])
    ap.add_argument("--out", default=None, help="folder of the run folders")
    ap.add_argument("extra", nargs="*", help="more overrides, e.g. dataset.width=320")
    args = ap.parse_args()
    out = Path(args.out or f"/tmp/array_timing_{int(time.time())}")
    base = out / "cache_base"
    # the renders and the rig's SfM, which every job shares
    run_pipeline(["+experiment=array", *args.extra, "~views", "~densify", *LATER,
                  f"cache.root={base}", f"hydra.run.dir={out / 'base'}"])  # fmt: skip
    order = []
    for _ in range(args.repeats):
        for job in args.jobs:
            order += ["all", job]
    order.append("all")
    runs: list[tuple[str, float, int, float]] = []
    for k, job in enumerate(order):
        with tempfile.TemporaryDirectory(dir=out) as tmp:
            cache = Path(tmp) / "cache"
            shutil.copytree(base, cache)
            run_dir = out / f"{k:02d}_{job.replace(':', '_')}"
            wall = run_pipeline(["+experiment=array", *args.extra, *job_overrides(job), *LATER,
                                 f"cache.root={cache}", f"hydra.run.dir={run_dir}"])  # fmt: skip
        seconds, views = stage_seconds(run_dir)
        runs.append((job, seconds, views, wall))
        print(f"  {k:2d} {job:>11}: {views:2d} views, views + densify {seconds:6.2f} s "
              f"(process {wall:5.1f} s)", flush=True)  # fmt: skip
    print("\nviews + densify compute seconds against all 25 views, each run against the mean of")
    print("the all-25 runs just before and after it (interleaved; median and range)")
    print(f"{'job':>11} | {'views':>5} | {'seconds':>7} | {'all 25 s':>8} | {'ratio':>5} | range")
    all_s = [s for j, s, _, _ in runs if j == "all"]
    print(f"{'all':>11} | {runs[0][2]:>5} | {statistics.median(all_s):7.2f} | {'':>8} | "
          f"{'1':>5} | {min(all_s):.2f}-{max(all_s):.2f} s")  # fmt: skip
    for job in args.jobs:
        ratios, secs, refs, views = [], [], [], 0
        for k, (j, s, v, _) in enumerate(runs):
            if j != job:
                continue
            ref = 0.5 * (runs[k - 1][1] + runs[k + 1][1])
            ratios.append(s / ref)
            secs.append(s)
            refs.append(ref)
            views = v
        print(f"{job:>11} | {views:>5} | {statistics.median(secs):7.2f} | "
              f"{statistics.median(refs):8.2f} | {statistics.median(ratios):5.3f} | "
              f"{min(ratios):.3f}-{max(ratios):.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
