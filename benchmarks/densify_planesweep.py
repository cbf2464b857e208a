"""Seconds per plane-sweep depth map (640x480, 64 hypotheses, 4 sources) and peak memory.

    .venv/bin/python benchmarks/densify_planesweep.py [--maps 4] [--refine 6]

Renders five views of the built-in indoor scene (reference view_000 and its four ring
neighbours, ground-truth poses), then times :func:`tasks.dense.planesweep.compute_depth_map`
with the stage's defaults: ``--maps`` maps one after the other (single worker), and the same
number on a pool of two threads and of two processes (the engine's ``cluster.kind=threads`` /
``processes``); seconds per depth map are wall seconds divided by the number of maps.  Peak
memory: tracemalloc's peak of one map (numpy buffers; OpenCV's own are not traced) and the
process's maximum resident set size (``resource.getrusage``).  Rendering and imports are
excluded from the timings.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import logging
import resource
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.taskdef import defaults  # noqa: E402
from tasks.datasets import indoor as scene  # noqa: E402
from tasks.datasets.render import render_view  # noqa: E402
from tasks.dense import planesweep as dp  # noqa: E402

REF, SOURCES = 0, (1, 23, 2, 22)
_INPUTS: dict = {}


def _inputs(num_depths: int, refine: int) -> dict:
    p = scene.resolve_params({"n_views": 24})
    sc = scene.build_indoor_scene(p)
    views = {i: render_view(sc, i, p) for i in (REF, *SOURCES)}
    ref = views[REF]
    gt = ref.depth_z_m[np.isfinite(ref.depth_z_m)]
    near, far = np.percentile(gt, [1, 60])  # the table and the objects, as views would give
    return {
        "ref": (ref.rgb, ref.K, ref.cam_from_world),
        "sources": [(views[i].rgb, views[i].K, views[i].cam_from_world) for i in SOURCES],
        "near": float(near) / 1.15,
        "far": float(far) * 1.15,
        "params": defaults(
            dp.PlanesweepDensifyConfig, num_depths=num_depths, refine_iterations=refine
        ),
        "gt": ref.depth_z_m,
    }


def _one(inp: dict) -> np.ndarray:
    rgb, K, pose = inp["ref"]
    depth, _, _ = dp.compute_depth_map(
        rgb, K, pose, inp["sources"], inp["near"], inp["far"], inp["params"]
    )
    return depth


def _init_worker(num_depths: int, refine: int) -> None:
    _INPUTS["inp"] = _inputs(num_depths, refine)


def _worker_map(_: int) -> float:
    t0 = time.perf_counter()
    _one(_INPUTS["inp"])
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", type=int, default=4, help="depth maps per configuration")
    ap.add_argument("--depths", type=int, default=64)
    ap.add_argument("--refine", type=int, default=dp.DEFAULT_PARAMS["refine_iterations"])
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    inp = _inputs(args.depths, args.refine)
    h, w = inp["ref"][0].shape[:2]
    print(
        f"depth map {w}x{h}, {args.depths} hypotheses, {len(inp['sources'])} sources, "
        f"{args.refine} refinement iterations, {args.maps} maps per row"
    )
    _one(inp)  # warm-up (imports, OpenCV's thread pool)
    tracemalloc.start()
    t0 = time.perf_counter()
    depth = _one(inp)
    one = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    gt = inp["gt"]
    with np.errstate(invalid="ignore"):
        in_range = (gt >= inp["near"]) & (gt <= inp["far"])  # the walls behind are not swept
    ok = np.isfinite(depth) & in_range
    rel = np.abs(depth[ok] - inp["gt"][ok]) / inp["gt"][ok]
    rows = []
    t0 = time.perf_counter()
    for _ in range(args.maps):
        _one(inp)
    rows.append(("single worker", (time.perf_counter() - t0) / args.maps))
    with cf.ThreadPoolExecutor(2) as pool:
        t0 = time.perf_counter()
        list(pool.map(lambda _: _one(inp), range(args.maps)))
        rows.append(("2 threads", (time.perf_counter() - t0) / args.maps))
    with cf.ProcessPoolExecutor(
        2, initializer=_init_worker, initargs=(args.depths, args.refine)
    ) as pool:
        list(pool.map(_worker_map, range(2)))  # start-up and rendering in the workers
        t0 = time.perf_counter()
        list(pool.map(_worker_map, range(args.maps)))
        rows.append(("2 processes", (time.perf_counter() - t0) / args.maps))
    print(f"{'':16}{'s / depth map':>14}")
    for name, sec in rows:
        print(f"{name:16}{sec:>14.2f}")
    print(f"one map (traced): {one:.2f} s, tracemalloc peak {peak / 2**20:.0f} MiB")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"max resident set size of this process: {rss:.0f} MiB")
    print(
        f"view_000 against ground truth, pixels whose true depth is in [near, far]: "
        f"{ok.sum() / max(in_range.sum(), 1):.1%} with depth, "
        f"AbsRel {rel.mean():.4f}, within 1 % {np.mean(rel < 0.01):.1%}"
    )
    print(f"24 views on 2 workers at this rate: {24 * rows[1][1]:.0f} s of depth maps")


if __name__ == "__main__":
    main()
