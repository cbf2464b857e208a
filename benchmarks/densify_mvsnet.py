"""Benchmark: the learned MVS network (``densify=mvsnet``, shipped weights) against the plane
sweep, same views, same fusion (``fuse=depth``: MVS alone), on three scenes.

Usage (from the repository root)::

    .venv/bin/python benchmarks/densify_mvsnet.py                # all three
    .venv/bin/python benchmarks/densify_mvsnet.py --only indoor  # indoor | generated | temple

Runs, as a user does, ``python -m pipeline`` with each densifier on

* ``+experiment=indoor_dense``: the built-in indoor scene (SfM from the photos, 24 views); the
  network never saw it (its layout and textures are not in the training scenes);
* ``+experiment=generated_dense``: a generated scene of the training kind at an index far
  outside the training set (``dataset.index``), known poses;
* ``+experiment=temple_known_poses``: Middlebury's templeRing with its calibrated cameras
  (no ground-truth surface: the points inside the README box and the median distance of the
  network's cloud to the plane sweep's).

Three rows per scene: the plane sweep, ``densify=mvsnet`` as it runs by default (the network,
then the photometric refinement where NCC supports it) and the network alone
(``densify.refine_iterations=0``).  All compute in the benchmark's own cache
(``--out``/cache), one after the other on the same machine; a second call reuses what the
first computed (and its task times).

Prints one table: depth AbsRel, F-score at ``dense.tau_m`` (5 mm), median accuracy, the
completeness of the textureless object (indoor: the block; generated: the textureless
objects' mean), points, and seconds per 640x480 depth map: the mean task time (each task on
one core, two in parallel, as the pipeline runs them) and the stage's throughput on the 2
cores (the densify tasks' summed time / 2 / maps).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import numpy as np
from _sweep import REPO, run_pipeline

RUNS = {
    "indoor": ["+experiment=indoor_dense"],
    "generated": ["+experiment=generated_dense"],
    "temple": ["+experiment=temple_known_poses"],
}
# the rows: densify options per method, and the task whose time is a depth map's
METHODS = {
    "planesweep": ["densify=planesweep"],
    "mvsnet": ["densify=mvsnet"],  # the network, then the photometric refinement
    "mvsnet, network only": ["densify=mvsnet", "densify.refine_iterations=0"],
}
DEPTH_TASK = {"planesweep": "densify.depth", "mvsnet": "densify.mvsnet"}


def run(scene: str, method: str, out: Path) -> dict:
    run_dir = out / f"{scene}_{method.replace(', ', '_').replace(' ', '_')}"
    run_pipeline(
        [
            *RUNS[scene],
            *METHODS[method],
            f"hydra.run.dir={run_dir}",
            f"cache.root={out / 'cache'}",
        ]
    )
    metrics = json.loads((run_dir / "metrics.json").read_text())
    manifest = json.loads((run_dir / "run.json").read_text())
    # compute_seconds: also of a result cached by an earlier run of this benchmark
    task = DEPTH_TASK[method.split(",")[0]]
    secs = [t["compute_seconds"] for t in manifest["tasks"] if t["task"] == task]
    textureless = [
        metrics[k]
        for k in metrics
        if k.endswith(".completeness")
        and k.count(".") == 2
        and k.split(".")[1] in _textureless_names(run_dir)
    ]
    return {
        "dir": run_dir,
        "absrel": metrics.get("dense.depth_absrel"),
        "fscore": metrics.get("dense.fscore"),
        "acc_mm": 1000 * metrics["dense.accuracy_median_m"]
        if "dense.accuracy_median_m" in metrics
        else None,
        "textureless": float(np.mean(textureless)) if textureless else None,
        "points": metrics.get("dense.points"),
        "in_roi": metrics.get("dense.points_in_roi"),
        "s_task": statistics.mean(secs) if secs else None,
        "s_2cores": sum(secs) / 2 / len(secs) if secs else None,
    }


def _textureless_names(run_dir: Path) -> set:
    """Names of the textureless objects of the run's ground truth (ground_truth/*.json)."""
    names = set()
    for f in (run_dir / "ground_truth").glob("*.json"):
        try:
            data = json.loads(f.read_text())
        except ValueError:
            continue
        objs = data.get("objects", data) if isinstance(data, dict) else data
        for o in objs if isinstance(objs, list) else []:
            if isinstance(o, dict) and o.get("textureless"):
                names.add(o["name"])
    return names


def cloud_distance_mm(a: Path, b: Path) -> float:
    """Median distance (mm) from the points of cloud ``a`` to cloud ``b`` (PLY files)."""
    sys.path.insert(0, str(REPO))
    from tasks.core.o3d import import_open3d

    o3d = import_open3d()
    pa = o3d.io.read_point_cloud(str(a))
    pb = o3d.io.read_point_cloud(str(b))
    return 1000 * float(np.median(np.asarray(pa.compute_point_cloud_distance(pb))))


def fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", choices=list(RUNS), action="append")
    ap.add_argument(
        "--out",
        type=Path,
        default=REPO / "outputs" / "bench_mvsnet",
        help="run folders and the benchmark's own cache (both densifiers computed here)",
    )
    a = ap.parse_args()
    rows = []
    for scene in a.only or list(RUNS):
        res = {m: run(scene, m, a.out) for m in METHODS}
        if scene == "temple":
            for m in METHODS:
                if m != "planesweep":
                    res[m]["to_ps_mm"] = cloud_distance_mm(
                        res[m]["dir"] / "dense.ply", res["planesweep"]["dir"] / "dense.ply"
                    )
        for m, r in res.items():
            rows.append((scene, m, r))
    print()
    print(
        "| scene | densify | depth AbsRel | F-score 5 mm | median acc. mm | textureless compl. "
        "| points (in box) | s/map (task) | s/map on 2 cores | to plane sweep mm |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for scene, m, r in rows:
        print(
            f"| {scene} | {m} | {fmt(r['absrel'], '.4f')} | {fmt(r['fscore'], '.3f')} | "
            f"{fmt(r['acc_mm'], '.2f')} | {fmt(r['textureless'], '.3f')} | "
            f"{r['points']} ({r['in_roi']}) | {fmt(r['s_task'], '.2f')} | "
            f"{fmt(r['s_2cores'], '.2f')} | {fmt(r.get('to_ps_mm'), '.2f')} |"
        )


if __name__ == "__main__":
    main()
