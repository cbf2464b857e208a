"""Peak memory of fusion and meshing at many views of the default image size.

    .venv/bin/python benchmarks/fusion_memory.py [--views 200] [--size 640x480] [--cache DIR]

The depth maps are the built-in scene's ground-truth depth (every pixel of every view holds
depth: more points than any densifier gives, so the worst case of the maps' size), with
normals from :func:`tasks.core.depth.depth_normals`, the renders' colours and poses, and the
scene's region of interest, as ``fuse.points`` gets them from ``densify``; the renders are
computed through the engine (``dataset.render``, cached in ``--cache``).  Each view count runs
in a fresh process: the resident set size (``/proc/self/statm``, sampled every 5 ms) with
the maps and images loaded, then its peak during :func:`tasks.fusion.depth.fuse_depth_maps`
(``fuse=depth`` defaults) and during :func:`tasks.surface.poisson.poisson_mesh` of that cloud
(``mesh=poisson`` defaults, depth 9), and their times.  The whole pipeline at 200 views of
640 x 480 (``benchmarks/scale.py --size 640x480``) spends most of an hour in SfM and plane
sweep on 2 cores before it reaches fusion; this measures the two stages that hold every
view at once.

Measured here (2 cores, 2026-12-17; one run):

    fusion and Poisson at 640x480, ground-truth depth maps (MiB of the process)
     views    depth px   loaded  fuse peak  fuse s     points  mesh peak  mesh s     faces
       200  61,440,000     1888       3129   391.2    775,888       2869    33.4 1,109,352

The maps, normals and images of 200 views take 1.9 GB; fusion adds 1.2 GB at its peak (its
first pass keeps a bit and a count per pixel, the second merges view by view into voxels;
the one-pass fusion before held every pixel's point, colour and normal at once: 2.2 GB at
200 views of 320 x 240, about four times that at 640 x 480); Poisson of the 0.78 M points
stays under 3 GB.  Both under 8 GB.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
MIB = 2**20


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class Peak:
    """Largest resident set size while the ``with`` block runs."""

    def __enter__(self):
        self.peak = self.start = _rss()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        self.t0 = time.perf_counter()
        return self

    def _run(self):
        while not self._stop.wait(0.005):
            self.peak = max(self.peak, _rss())

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self.t0
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, _rss())


def renders(n: int, size: str, cache: Path):
    """The scene's renders (through the engine, cached) and its dataset meta."""
    from scale import size_overrides

    from pipeline.config import compose_config
    from pipeline.graph import GraphBuilder
    from pipeline.runner import run_graph
    from pipeline.store import Store

    cfg = compose_config(
        [
            "+experiment=indoor_dense",
            *size_overrides(size),
            f"dataset.n_views={n}",
            f"cache.root={cache}",
            "cluster.kind=sync",
        ]
    )
    store = Store(cfg["cache"]["root"])
    g = GraphBuilder(config=cfg, executor=lambda nodes: {}, store=store)
    ds = g.stage("dataset")
    nodes = [*ds.renders.values(), ds.meta]
    done = set()
    todo = []
    stack = list(nodes)
    while stack:  # the renders and what they depend on
        node = stack.pop()
        if node.key in done:
            continue
        done.add(node.key)
        todo.append(node)
        stack.extend(node.upstream())
    run_graph(g, store, cfg["cluster"], todo, cache=cfg["cache"])
    return [store.read(v.key) for v in ds.renders.values()], store.read(ds.meta.key)


def one(n: int, size: str, cache: Path) -> dict:
    import numpy as np

    from pipeline.taskdef import defaults
    from tasks.core.artifacts import DepthMap
    from tasks.core.depth import depth_normals
    from tasks.fusion import depth as fuse
    from tasks.surface import mesh as M
    from tasks.surface.poisson import poisson_mesh

    views, meta = renders(n, size, cache)
    maps = [
        DepthMap(
            name=v.name,
            depth_z_m=v.depth_z_m,
            confidence=np.ones_like(v.depth_z_m),
            normals_cam=np.nan_to_num(depth_normals(v.depth_z_m, v.K)),
            K=v.K,
            cam_from_world=v.cam_from_world,
            units="m",
        )
        for v in views
    ]
    colours = [v.rgb for v in views]
    pixels = sum(int(np.isfinite(m.depth_z_m).sum()) for m in maps)
    del views
    roi = (
        np.hstack([np.eye(3), np.zeros((3, 1))]),
        np.asarray(meta.roi_min),
        np.asarray(meta.roi_max),
    )
    loaded = _rss()
    with Peak() as f:
        cloud = fuse.fuse_depth_maps(maps, colours, defaults(fuse.DepthFuseConfig), roi)
    del maps, colours
    with Peak() as m:
        mesh = poisson_mesh(cloud, defaults(M.PoissonMeshConfig), None, roi)
    return {
        "views": n,
        "size": size,
        "depth_pixels": pixels,
        "loaded_mib": loaded / MIB,
        "fuse_peak_mib": f.peak / MIB,
        "fuse_s": f.seconds,
        "points": int(len(cloud.points_xyz)),
        "mesh_start_mib": m.start / MIB,
        "mesh_peak_mib": m.peak / MIB,
        "mesh_s": m.seconds,
        "faces": int(len(mesh.faces)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, nargs="*", default=[200])
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--cache", type=Path, default=ROOT / "outputs" / "bench_fusion_memory")
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.one is not None:
        print("RESULT " + json.dumps(one(a.one, a.size, a.cache)), flush=True)
        return
    rows = []
    for n in a.views:
        cmd = [sys.executable, __file__, "--one", str(n), "--size", a.size, "--cache", str(a.cache)]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        rows.append(json.loads(out.split("RESULT ", 1)[1]))
    print(f"\nfusion and Poisson at {a.size}, ground-truth depth maps (MiB of the process)")
    print(
        f"{'views':>6}{'depth px':>12}{'loaded':>9}{'fuse peak':>11}{'fuse s':>8}{'points':>11}"
        f"{'mesh peak':>11}{'mesh s':>8}{'faces':>10}"
    )
    for r in rows:
        print(
            f"{r['views']:>6}{r['depth_pixels']:>12,}{r['loaded_mib']:>9.0f}"
            f"{r['fuse_peak_mib']:>11.0f}{r['fuse_s']:>8.1f}{r['points']:>11,}"
            f"{r['mesh_peak_mib']:>11.0f}{r['mesh_s']:>8.1f}{r['faces']:>10,}"
        )


if __name__ == "__main__":
    main()
