"""Engine overhead on a fully cached graph: planning, key checks and scheduling.

    .venv/bin/python benchmarks/engine_overhead.py [--tasks 200] [--repeat 5]

Builds a graph of N tiny tasks (N-1 per-item tasks feeding one sum), runs it once to fill a
fresh cache, then times cached re-runs: graph build (planning + keys), and the Dask pass
that checks every key and finds it in the cache, on the threads scheduler.  Python start-up
and imports are excluded.  Target: <= 1 s for 200 tasks.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.graph import build_graph  # noqa: E402
from pipeline.runner import run_graph  # noqa: E402
from pipeline.store import Store  # noqa: E402
from tests.engine import toy  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)  # no per-task log lines in the timing
    with tempfile.TemporaryDirectory() as tmp:
        cfg = toy.config(Path(tmp) / "cache", dataset__n=args.tasks - 1)
        store = Store(cfg["cache"]["root"])
        t0 = time.perf_counter()
        g = build_graph(cfg)
        run_graph(g, store, cfg["cluster"])
        first = time.perf_counter() - t0
        plans, runs = [], []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            g = build_graph(cfg)
            t1 = time.perf_counter()
            records = run_graph(g, store, cfg["cluster"])
            t2 = time.perf_counter()
            assert all(r["status"] == "cached" for r in records.values())
            plans.append(t1 - t0)
            runs.append(t2 - t1)
    total = [p + r for p, r in zip(plans, runs)]
    print(f"graph of {len(g.nodes)} tasks, threads scheduler, local Zarr cache")
    print(f"{'':24}{'median s':>10}{'max s':>10}")
    print(f"{'first run (compute)':24}{first:>10.3f}{first:>10.3f}")
    print(f"{'build graph + keys':24}{statistics.median(plans):>10.3f}{max(plans):>10.3f}")
    print(f"{'cached pass (Dask)':24}{statistics.median(runs):>10.3f}{max(runs):>10.3f}")
    print(f"{'engine overhead total':24}{statistics.median(total):>10.3f}{max(total):>10.3f}")
    print(f"target <= 1.0 s: {'met' if max(total) <= 1.0 else 'NOT met'}")


if __name__ == "__main__":
    main()
