"""Benchmark of ``fuse=tsdf`` on the two RGB-D data sets: faces, time, peak memory, caching.

Usage (from the repository root)::

    .venv/bin/python benchmarks/tsdf.py                 # both data sets, fresh caches
    .venv/bin/python benchmarks/tsdf.py --only redwood_rgbd5 --chunk 20 --voxel 0.01

Each data set runs in its own child process (``dataset=rgbd``, ingest, ``fuse=tsdf`` with the
depth_camera filter, no SfM: poses from ``trajectory.log`` / ``trajectory_estimated.log``) with
a fresh cache under ``/tmp``, so that its peak resident memory (``ru_maxrss`` of the child) and
wall time cover one cold run.  Printed per data set: frames, mesh vertices / faces, surface
points, wall time, the chunk tasks' integration and grid-restore time and the stored grid
size.  Then the append experiment on livingroom1_micro: the same cache, first the first 200
frames, then all 211; printed: which chunk tasks were computed again and the second run's time
(only the chunks from frame 200 on should integrate).
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
DATA = REPO.parent / "shared" / "data"

SETS = {
    "redwood_rgbd5": {},  # camera_primesense.json, trajectory.log
    "livingroom1_micro": {"fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5},
}


def config(name: str, cache: str, chunk: int, voxel: float, limit=None) -> dict:
    """The run config of ``dataset=rgbd ~sfm fuse=tsdf`` (every option's defaults), for one
    RGB-D folder with its intrinsics."""
    from pipeline.config import compose_config

    cfg = compose_config(["dataset=rgbd", "dataset.path=.", "~sfm", "fuse=tsdf"])
    cfg["dataset"].update(path=str(DATA / name), limit=limit, **SETS[name])
    cfg["ingest"]["min_images"] = 1
    cfg["fuse"].update(chunk_frames=chunk, voxel_size_m=voxel)
    cfg["cache"]["root"] = cache
    cfg["cluster"] = {"kind": "threads", "workers": 2, "library_threads": 1}
    return cfg


def child(args) -> None:
    """One pipeline run; prints one JSON line of measurements."""
    import logging

    logging.basicConfig(level=logging.WARNING)
    from pipeline.app import run
    from pipeline.store import Store

    cfg = config(args.only, args.cache, args.chunk, args.voxel, args.limit)
    t0 = time.perf_counter()
    man = run(cfg, Path(args.cache).parent / f"run_{args.only}_{args.limit}")
    wall = time.perf_counter() - t0
    store = Store(args.cache)
    tasks = man["tasks"]
    surf = next(t for t in tasks if t["task"] == "fuse.tsdf")
    s = store.read(surf["key"])
    chunks = [t for t in tasks if t["task"] == "fuse.tsdf_chunk"]
    states = [store.read(t["key"]) for t in chunks]
    last = states[-1]
    grid_mb = (last.tsdf.nbytes + last.weight.nbytes + last.color.nbytes + last.keys.nbytes) / 1e6
    out = {
        "data": args.only,
        "frames": s.frames,
        "vertices": int(len(s.vertices)),
        "faces": int(len(s.faces)),
        "points": int(len(s.points)),
        "wall_s": round(wall, 2),
        "integrate_s": round(sum(st.seconds_integrate for st in states), 2),
        "restore_s": round(sum(st.seconds_restore for st in states), 2),
        "chunks": len(chunks),
        "chunks_computed": [t["name"] for t in chunks if t["status"] == "computed"],
        "chunk_task_s": round(sum(t["seconds"] for t in chunks), 2),
        "blocks": int(len(last.keys)),
        "grid_mb": round(grid_mb, 1),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }
    print("RESULT " + json.dumps(out), flush=True)


def spawn(name: str, cache: str, chunk: int, voxel: float, limit=None) -> dict:
    cmd = [
        sys.executable,
        __file__,
        "--child",
        "--only",
        name,
        "--cache",
        cache,
        "--chunk",
        str(chunk),
        "--voxel",
        str(voxel),
    ]
    if limit:
        cmd += ["--limit", str(limit)]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise RuntimeError(f"{name} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=sorted(SETS))
    ap.add_argument("--cache", default=None)
    ap.add_argument("--chunk", type=int, default=20)
    ap.add_argument("--voxel", type=float, default=0.01)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--no-append", action="store_true", help="skip the append experiment")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return
    names = [args.only] if args.only else list(SETS)
    print(f"fuse=tsdf, voxel {args.voxel} m, {args.chunk} frames per chunk, 2 threads")
    for name in names:
        root = Path(f"/tmp/tsdf_bench_{name}")
        shutil.rmtree(root, ignore_errors=True)
        r = spawn(name, str(root / "cache"), args.chunk, args.voxel, args.limit)
        print(
            f"{name}: {r['frames']} frames, {r['faces']} faces, {r['vertices']} vertices, "
            f"{r['points']} points; {r['wall_s']} s wall (cold cache; chunk tasks "
            f"{r['chunk_task_s']} s: integration {r['integrate_s']} s, grid restore "
            f"{r['restore_s']} s, {r['chunks']} chunks); grid {r['blocks']} blocks = "
            f"{r['grid_mb']} MB; peak RSS {r['peak_rss_mb']} MB"
        )
    if not args.no_append and "livingroom1_micro" in names:
        name = "livingroom1_micro"
        root = Path("/tmp/tsdf_bench_append")
        shutil.rmtree(root, ignore_errors=True)
        cache = str(root / "cache")
        a = spawn(name, cache, args.chunk, args.voxel, 200)
        b = spawn(name, cache, args.chunk, args.voxel, None)
        print(
            f"append: 200 frames {a['wall_s']} s; then 211 frames on the same cache "
            f"{b['wall_s']} s, chunk tasks computed again: {b['chunks_computed']} of "
            f"{b['chunks']} ({b['chunk_task_s']} s)"
        )


if __name__ == "__main__":
    main()
