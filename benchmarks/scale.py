"""Scaling with the number of views: seconds per view and peak memory per task, and the
engine's planning time for large graphs.

    .venv/bin/python benchmarks/scale.py [--views 25 50 100 200] [--planning 1000 5000 10000]

Pipeline part: for each view count, the built-in scene through ``pipeline.app.run`` with the
config of ``python -m pipeline +experiment=indoor_dense mesh=poisson dataset.n_views=N
dataset.width=320 dataset.height=240 dataset.fx=262.5 dataset.fy=262.5 cluster.kind=sync``
(render, ingest, SfM with the default ``sfm.method=auto``, view selection, plane-sweep depth
maps and their filter, depth fusion and its evaluation, screened Poisson, its evaluation and
pictures; images at half the default size, with the default field of view, everything else
at its defaults, the same at every view count), each view count in a fresh process on a
fresh cache.  Seconds: the summed ``seconds`` of each task in ``run.json`` (all computed),
and per view.  Memory: ``cluster.kind=sync`` runs one task at a time in the calling thread;
a sampler thread reads the process's resident set size (``/proc/self/statm``) every 5 ms,
and a Dask callback keeps, for each task, the largest value seen between its start and its
end; a row's peak is the largest over its tasks.  It is the whole process (Python, the
libraries, what earlier tasks left allocated: the process starts at the ``baseline``), not
the task's own allocations; ``RECON_NO_PROCESS_POOL=1`` keeps the SIFT extraction in this
process too (:mod:`tasks.core.procpool`).  ``plan warm``: planning the same run again on the
filled cache (what ``python -m pipeline`` does before it starts, the view selection read
from the cache).

Planning part: the toy graph of ``benchmarks/engine_overhead.py`` (N - 1 tiny tasks and one
sum over them) with N = 1,000 / 5,000 / 10,000, filled once, then the median of 3 warm
repeats of planning (graph and keys, as ``pipeline.app.run`` plans: with the store) and of
the cached pass (Dask finds every key in the store).  Target: planning under 2 s at 10,000.

Measured here (2 cores shared with other work, 2026-12-17, about 25 minutes in all; the figures
of that run, printed as the script prints them now):

    summed task seconds (run.json), seconds per view, and the ratio of seconds per view
    views                25     50    100    200       25     50    100    200  200/25
    dataset.scene       1.6    1.1    1.3    1.3    0.063  0.023  0.013  0.006   0.10x
    dataset.render     12.3   22.5   45.1  111.1    0.491  0.450  0.451  0.555   1.13x  *
    ingest.image        0.4    0.8    1.6    4.2    0.018  0.016  0.016  0.021   1.18x  *
    ingest.summary      0.2    0.3    0.5    1.1    0.009  0.005  0.005  0.005   0.56x
    sfm.extract         3.3    6.2   12.6   32.0    0.131  0.123  0.126  0.160   1.22x  *
    sfm.match           4.5   16.3   17.2   36.4    0.181  0.326  0.172  0.182   1.00x
    sfm.map             1.5    6.2   19.7   75.3    0.059  0.124  0.197  0.377   6.35x
    sfm.metrics         0.0    0.0    0.0    0.1    0.001  0.001  0.000  0.000   0.26x
    views.select        0.1    0.3    0.9    3.9    0.004  0.007  0.009  0.020   4.70x
    densify.depth      16.2   33.0   66.3  145.0    0.648  0.660  0.663  0.725   1.12x  *
    densify.filter      2.2    4.1    8.9   18.5    0.088  0.083  0.089  0.092   1.05x  *
    fuse.points         2.0    5.9   23.7   84.2    0.080  0.117  0.237  0.421   5.29x
    dense.metrics       4.1    7.4   14.5   33.3    0.163  0.149  0.145  0.166   1.02x
    mesh.poisson       11.3   16.8   28.9   27.0    0.454  0.337  0.289  0.135   0.30x
    mesh.metrics        5.8    9.2   18.6   27.4    0.233  0.184  0.186  0.137   0.59x
    mesh.views          1.1    1.5    2.9    2.2    0.044  0.030  0.029  0.011   0.26x
    all tasks          66.7  131.7  262.8  602.9    2.667  2.634  2.628  3.014   1.13x
    * per-view tasks   34.4   66.6  134.6  310.7    1.375  1.331  1.346  1.554   1.13x

    peak resident set size of the process while the task ran, and its rise over the size
    at the task's start (MiB; largest over the row's tasks)
    views                 25            50           100           200
                        peak  rise    peak  rise    peak  rise    peak  rise
    dataset.scene        333   193     332   191     329   188     338   196
    dataset.render       602   318     605   318     606   316     609   320
    ingest.image         566     0     569     0     570     0     573     0
    ingest.summary       602    36     605    37     617    47     644    71
    sfm.extract          566     4     569     4     581     4     608     4
    sfm.match            613    47     653    84     655    74     684    76
    sfm.map              619     5     672    19     732    77     920   236
    sfm.metrics          882     0    1209     0    1669     0    2397     0
    views.select         619     1     667     1     715     1     744     4
    densify.depth        662     3     729    22     773    18     812    27
    densify.filter       662     0     729     0     773     0     812     0
    fuse.points          874   212    1224   496    1830  1057    2989  2177
    dense.metrics        881     7    1177    10    1663    13    2391    48
    mesh.poisson        1026   145    1279   102    1694    31    2396     5
    mesh.metrics         978    96    1209     0    1669     0    2397     0
    mesh.views           882     0    1209     0    1669     0    2397     0
    at the start         136           136           136           136
    ru_maxrss           1026          1279          1830          2989

     views  tasks  wall s plan warm s  SfM (camera-centre rmse / extent), F-scores
        25    136      76        0.02  registered 25, rmse 6.9e-04, dense F 0.857, mesh F 0.863
                                       exhaustive (sfm.method=auto), 300 pairs in 0.0 s
                                       158 pairs, 151 verified, 19375 inlier matches in 4.4 s
        50    261     145        0.03  registered 50, rmse 7.4e-04, dense F 0.873, mesh F 0.853
                                       exhaustive (sfm.method=auto), 1225 pairs in 0.0 s
                                       666 pairs, 639 verified, 96895 inlier matches in 16.1 s
       100    511     289        0.05  registered 100, rmse 5.0e-04, dense F 0.827, mesh F 0.795
                                       retrieval (sfm.method=auto), 1200 pairs in 1.2 s
                                       1155 pairs, 1155 verified, 364629 inlier matches in 16.7 s
       200   1011     653        0.07  registered 200, rmse 6.6e-04, dense F 0.778, mesh F 0.729
                                       retrieval (sfm.method=auto), 2336 pairs in 1.7 s
                                       2334 pairs, 2334 verified, 1185570 inlier matches in 35.3 s

    engine, toy graph (N - 1 tiny tasks + one sum), warm: every result cached
       tasks   fill s   plan s  cached pass s  plan < 2 s
        1000     11.0     0.04           0.15         met
        5000     51.1     0.15           0.64         met
       10000     99.5     0.28           1.56         met

Per-view tasks (render, decode, SIFT, depth map, filter) stay linear: their seconds per view
at 200 views are 1.05x (filter) to 1.22x (SIFT) those at 25, 1.13x together (target: within
1.3x).  Matching stays linear above the threshold (``sfm.method=auto``: exhaustive up to 50
views, retrieval above; 0.18 s per view at 25, 100 and 200 views).  Not linear: incremental
mapping (0.06 -> 0.38 s per view, bundle adjustment over all views), the view selection
(quadratic, 4 s at 200 views) and fusion (0.08 -> 0.42 s per view: ``fuse=depth``
projects each view's points into every other depth map facing the same way, half of them on
the orbit, so its time is quadratic in the views).
Peak memory at 200 views: fusion 2,989 MiB of process (its own rise 2,177 MiB, about 11 MiB
per 320x240 view: it holds every view's points at once), meshing 2,396 MiB of process (what
fusion left, its own rise 5 MiB; 145 MiB at 25 views): under 8 GB (the one-pass fusion of
that run; fusion now works in two passes, and at the default 640x480 with 200 views it
peaks at 3.1 GB: ``benchmarks/fusion_memory.py``; ``--size 640x480`` runs this script at
that size, where SfM and plane sweep take most of an hour on 2 cores: 200 views registered,
matching 613 s and mapping 1,295 s on a loaded machine, not run to the end).  The
F-scores fall with the view count (dense precision 0.93 at 25 views, 0.74 at 100) with
``fuse.min_views=2`` held fixed: with more, closer views, more stray depths find a second
map that agrees.  Planning 10,000 cached tasks: 0.28 s (target: under 2 s), and the whole
warm pass 1.84 s.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

REPO = Path(__file__).resolve().parents[1]
OVERRIDES = ["+experiment=indoor_dense", "mesh=poisson", "cluster.kind=sync"]


def size_overrides(size: str) -> list[str]:
    """``WxH`` as dataset overrides, the focal scaled to keep the default field of view
    (525 px at the default 640x480)."""
    w, h = (int(x) for x in size.lower().split("x"))
    f = 525.0 * w / 640.0
    return [f"dataset.width={w}", f"dataset.height={h}", f"dataset.fx={f:g}", f"dataset.fy={f:g}"]


# Rows in pipeline order; a task the run has but this list lacks is appended.
ORDER = [
    "dataset.scene",
    "dataset.render",
    "ingest.image",
    "ingest.summary",
    "sfm.extract",
    "sfm.match",
    "sfm.map",
    "sfm.metrics",
    "views.select",
    "densify.depth",
    "densify.filter",
    "fuse.points",
    "dense.metrics",
    "mesh.poisson",
    "mesh.metrics",
    "mesh.views",
]
PER_VIEW = ("dataset.render", "ingest.image", "sfm.extract", "densify.depth", "densify.filter")
MIB = 2**20


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class _RssByTask:
    """Largest resident set size seen while each task runs (sync scheduler: one at a time)."""

    def __init__(self, interval: float = 0.005):
        from dask.callbacks import Callback

        self.peak: dict[str, int] = {}
        self.rise: dict[str, int] = {}  # peak - resident size at the task's start
        self._lock = threading.Lock()
        self._current: str | None = None
        self._max = self._start = 0
        self._stop = threading.Event()
        self._interval = interval
        outer = self

        class _Hook(Callback):
            def _pretask(self, key, dsk, state):
                r = _rss()
                with outer._lock:
                    outer._current, outer._max, outer._start = key, r, r

            def _posttask(self, key, result, dsk, state, worker_id):
                r = _rss()
                with outer._lock:
                    if (result or {}).get("status") == "computed":  # not a cache look-up
                        outer.peak[key] = max(outer._max, r)
                        outer.rise[key] = outer.peak[key] - outer._start
                    outer._current = None

        self._hook = _Hook()
        self._thread = threading.Thread(target=self._sample, daemon=True)

    def _sample(self) -> None:
        while not self._stop.wait(self._interval):
            r = _rss()
            with self._lock:
                if self._current is not None and r > self._max:
                    self._max = r

    def __enter__(self):
        self._thread.start()
        self._hook.__enter__()
        return self

    def __exit__(self, *exc):
        self._hook.__exit__(*exc)
        self._stop.set()
        self._thread.join()


class _MatchLog(logging.Handler):
    """Keeps the SfM matching line (method and pairs)."""

    def __init__(self):
        super().__init__()
        self.lines: list[str] = []

    def emit(self, record):
        msg = record.getMessage()
        if msg.startswith("matching") and "pairs" in msg:
            self.lines.append(msg)


def run_one(n: int, work: Path, out: Path, size: str = "320x240") -> None:
    """One view count, in this (fresh) process; writes its figures to ``out`` (JSON)."""
    # Every task in this process, where its memory is measured (no worker pool of
    # tasks.core.procpool for the SIFT extraction: under the sync scheduler it would run
    # one call at a time anyway).
    os.environ["RECON_NO_PROCESS_POOL"] = "1"
    from pipeline.app import run
    from pipeline.config import compose_config
    from pipeline.graph import GraphBuilder
    from pipeline.store import Store

    logging.basicConfig(level=logging.WARNING)
    match_log = _MatchLog()
    sfm_log = logging.getLogger("tasks.sparse.sfm")
    sfm_log.setLevel(logging.INFO)
    sfm_log.addHandler(match_log)
    cfg = compose_config(
        [
            *OVERRIDES,
            *size_overrides(size),
            f"dataset.n_views={n}",
            f"cache.root={work / 'cache'}",
        ]
    )
    baseline = _rss()
    t0 = time.perf_counter()
    with _RssByTask() as rss:
        manifest = run(cfg, work / "run")
    wall = time.perf_counter() - t0
    store = Store(cfg["cache"]["root"])
    t1 = time.perf_counter()
    GraphBuilder(config=cfg, executor=lambda nodes: {}, store=store).plan_all()
    plan_warm = time.perf_counter() - t1
    metrics = json.loads((work / "run" / "metrics.json").read_text())
    keep = (
        "sfm.registered_views",
        "sfm.camera_center_rmse_rel",
        "sfm.rotation_error_deg",
        "dense.points",
        "dense.fscore",
        "mesh.fscore",
    )
    out.write_text(
        json.dumps(
            {
                "views": n,
                "wall_s": wall,
                "plan_warm_s": plan_warm,
                "baseline_rss": baseline,
                "max_rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
                "tasks": [
                    {**t, "peak_rss": rss.peak.get(t["key"], 0), "rise": rss.rise.get(t["key"], 0)}
                    for t in manifest["tasks"]
                ],
                "metrics": {k: metrics.get(k) for k in keep},
                "matching": match_log.lines,
            }
        )
    )


def _pipeline_rows(results: list[dict]) -> list[str]:
    names = [t for t in ORDER if any(t == r["task"] for res in results for r in res["tasks"])]
    names += sorted({r["task"] for res in results for r in res["tasks"]} - set(names))
    views = [res["views"] for res in results]

    def seconds(res, keep) -> float:
        return sum(t["seconds"] for t in res["tasks"] if keep(t["task"]))

    def row(label, keep) -> str:
        sec = [seconds(res, keep) for res in results]
        per = [x / n for x, n in zip(sec, views)]
        ratio = f"{per[-1] / per[0]:>7.2f}x" if per[0] > 0 else ""
        return (
            f"{label:16}"
            + "".join(f"{x:>7.1f}" for x in sec)
            + "  "
            + "".join(f"{x:>7.3f}" for x in per)
            + ratio
        )

    lines = [
        "summed task seconds (run.json), seconds per view, and the ratio of seconds per view",
        f"{'views':16}"
        + "".join(f"{n:>7}" for n in views)
        + "  "
        + "".join(f"{n:>7}" for n in views)
        + f"{str(views[-1]) + '/' + str(views[0]):>8}",
    ]
    for name in names:
        lines.append(
            row(name, lambda t, name=name: t == name) + ("  *" if name in PER_VIEW else "")
        )
    lines.append(row("all tasks", lambda t: True))
    lines.append(row("* per-view tasks", lambda t: t in PER_VIEW))
    lines += [
        "",
        "peak resident set size of the process while the task ran, and its rise over the size",
        "at the task's start (MiB; largest over the row's tasks)",
        f"{'views':16}" + "".join(f"{n:>8}{'':6}" for n in views),
        f"{'':16}" + f"{'peak':>8}{'rise':>6}" * len(views),
    ]
    for name in names:
        line = f"{name:16}"
        for res in results:
            mine = [t for t in res["tasks"] if t["task"] == name]
            peak = max((t["peak_rss"] for t in mine), default=0)
            rise = max((t["rise"] for t in mine), default=0)
            line += f"{peak / MIB:>8.0f}{rise / MIB:>6.0f}"
        lines.append(line)
    lines.append(
        f"{'at the start':16}" + "".join(f"{r['baseline_rss'] / MIB:>8.0f}{'':6}" for r in results)
    )
    lines.append(
        f"{'ru_maxrss':16}" + "".join(f"{r['max_rss'] / MIB:>8.0f}{'':6}" for r in results)
    )
    lines += [
        "",
        f"{'views':>6}{'tasks':>7}{'wall s':>8}{'plan warm s':>12}  SfM (camera-centre rmse "
        "/ extent), F-scores",
    ]
    for res in results:
        m = res["metrics"]
        lines.append(
            f"{res['views']:>6}{len(res['tasks']):>7}{res['wall_s']:>8.0f}"
            f"{res['plan_warm_s']:>12.2f}  registered {m['sfm.registered_views']}, rmse "
            f"{m['sfm.camera_center_rmse_rel']:.1e}, dense F {m['dense.fscore']:.3f}, "
            f"mesh F {m['mesh.fscore']:.3f}"
        )
        for line in res["matching"]:
            lines.append(f"{'':35}{line.split(': ', 1)[-1]}")
    return lines


def planning(sizes: list[int], repeat: int = 3) -> list[str]:
    from pipeline.graph import GraphBuilder
    from pipeline.runner import run_graph
    from pipeline.store import Store
    from tests.engine import toy

    logging.getLogger("pipeline").setLevel(logging.WARNING)
    lines = [
        "engine, toy graph (N - 1 tiny tasks + one sum), warm: every result cached",
        f"{'tasks':>8}{'fill s':>9}{'plan s':>9}{'cached pass s':>15}{'plan < 2 s':>12}",
    ]
    for n in sizes:
        with tempfile.TemporaryDirectory() as tmp:
            cfg = toy.config(Path(tmp) / "cache", dataset__n=n - 1)
            store = Store(cfg["cache"]["root"])
            t0 = time.perf_counter()
            g = GraphBuilder(config=cfg, store=store)
            g.plan_all()
            run_graph(g, store, cfg["cluster"])
            fill = time.perf_counter() - t0
            plans, passes = [], []
            for _ in range(repeat):
                t0 = time.perf_counter()
                g = GraphBuilder(config=cfg, store=store)
                g.plan_all()
                t1 = time.perf_counter()
                records = run_graph(g, store, cfg["cluster"])
                passes.append(time.perf_counter() - t1)
                plans.append(t1 - t0)
                assert len(g.nodes) == n
                assert all(r["status"] == "cached" for r in records.values())
        plan = statistics.median(plans)
        lines.append(
            f"{n:>8}{fill:>9.1f}{plan:>9.2f}{statistics.median(passes):>15.2f}"
            f"{'met' if plan < 2.0 else 'NOT met':>12}"
        )
        print(lines[-1], flush=True)
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, nargs="*", default=[25, 50, 100, 200])
    ap.add_argument("--planning", type=int, nargs="*", default=[1000, 5000, 10000])
    ap.add_argument("--size", default="320x240", help="image size WxH (default 320x240)")
    ap.add_argument("--work", help="keep caches and run folders here (default: a temp folder)")
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)  # internal: one view count
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one is not None:
        run_one(args.one, Path(args.work), Path(args.out), args.size)
        return
    with tempfile.TemporaryDirectory(prefix="scale_") as tmp:
        work = Path(args.work) if args.work else Path(tmp)
        results = []
        for n in args.views:
            folder = work / f"views_{n}"
            if folder.exists():
                raise SystemExit(f"{folder} exists: the benchmark needs a fresh cache")
            folder.mkdir(parents=True)
            out = folder / "figures.json"
            cmd = [sys.executable, __file__, "--one", str(n), "--work", str(folder)]
            cmd += ["--size", args.size]
            print(f"{n} views ...", flush=True)
            subprocess.run([*cmd, "--out", str(out)], cwd=REPO, check=True)
            results.append(json.loads(out.read_text()))
            print("\n".join(_pipeline_rows(results)), flush=True)
        lines = _pipeline_rows(results) if results else []
        if args.planning:
            lines += ["", *planning(args.planning)]
    print("\n" + "\n".join(lines))


if __name__ == "__main__":
    main()
