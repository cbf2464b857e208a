"""Benchmark of ``densify=pmvs``: speed (patches per second, 1 vs 2 workers, peak memory) and,
on the built-in indoor scene, accuracy / completeness / F-score against the ground truth.

Usage (from the repository root; reuse one cache so the scene and SfM are computed once)::

    .venv/bin/python benchmarks/densify_pmvs.py indoor [--views N] [--cache /tmp/pmvs_cache]
    .venv/bin/python benchmarks/densify_pmvs.py temple [--views N]

Steps: the pipeline plans (and computes or reads from the cache) dataset, ingest, SfM with
known poses and views; the per-view patch tasks are then run directly, first one process,
then a pool of 2 processes (the same tasks, so the same patches), then the global filter.
Prints patches per second for both, the peak resident memory of the processes and, for the
indoor scene, the measurement below.

Measurement (minimal, hand-written here because no ``tasks/core/evaluation.py`` existed when this
was written): the cloud is mapped to the ground-truth frame by the similarity that aligns
the SfM camera centres to the true ones (:func:`tasks.core.geometry.umeyama`; the identity for
``sfm=known_poses``) and cut to the scene's region of interest (table and objects).
Accuracy: distance of every point to the GT mesh (open3d ``RaycastingScene``), points whose
closest GT triangle belongs to a textureless object excluded.  Completeness: GT surface
samples (2 per mm^2 ... capped, area-weighted, textured triangles in the region of interest)
that are seen unoccluded and inside the image by at least 2 cameras; recall = share of them
within tau of a reconstructed point.  F-score = 2 P R / (P + R) at tau.  The project's own
measure, ``cloud_metrics`` of ``tasks/core/evaluation.py``, is printed too.

Measured on the 2-core machine (defaults, known poses, 2026-12-13, quiet moments; CPU time
is printed because other sessions share the cores):
    indoor, 24 views: 554k patches, 498k points after the global filter; patches 65.2 s with
    1 worker, 34.5 s with 2 (8.5k / 16.1k patches/s), global filter 6.9 s; peak RSS 388 MB
    per worker (1.3 GB in the parent, which holds every input and result).  Textured surfaces
    in the table region, tau = 5 mm: F 0.892 (here) / 0.908 (``cloud_metrics``), median
    accuracy 0.23 mm, precision 0.99, completeness 0.81 / 0.84.
    temple ring, 47 views: cell_size=2: 891k patches, 692k points in the box, 55 s with 2
    workers + 10 s filter; cell_size=4: 220k patches, 169k points, 46.4 s (1 worker) /
    24.6 s (2 workers) + 2.1 s filter.
"""

from __future__ import annotations

import argparse
import json
import logging
import resource
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.config import compose_config  # noqa: E402
from pipeline.graph import GraphBuilder  # noqa: E402
from pipeline.runner import run_graph  # noqa: E402
from pipeline.store import Store  # noqa: E402
from tasks.core.geometry import camera_center, umeyama  # noqa: E402
from tasks.core.o3d import import_open3d  # noqa: E402
from tasks.dense import pmvs as pm  # noqa: E402

TEMPLE_BOX = ([-0.023121, -0.038009, -0.091940], [0.078626, 0.121636, -0.017395])


def config(dataset: str, cache: str, n_views: int | None, dens: dict | None = None) -> dict:
    """Full run config (the Hydra defaults of each option): known poses, views, densify=pmvs."""
    if dataset == "indoor":
        overrides = ["dataset=indoor", "sfm=known_poses", "views=default", "densify=pmvs"]
        overrides += [f"dataset.n_views={n_views}"] if n_views else []
    else:
        overrides = ["+experiment=temple_known_poses", "densify=pmvs", "~fuse"]
    cfg = compose_config(overrides)
    if dataset != "indoor":
        data = Path(__file__).resolve().parents[2] / "shared" / "data"
        cfg["dataset"]["path"] = str(data / "temple_ring")
        cfg["dataset"]["limit"] = n_views
    cfg["densify"].update(dens or {})
    cfg["cache"]["root"] = cache
    cfg["cluster"] = {"kind": "threads", "workers": 2, "library_threads": 1}
    return cfg


def graph(cfg: dict) -> GraphBuilder:
    store = Store(cfg["cache"]["root"])
    holder = {}

    def executor(nodes):
        return run_graph(holder["g"], store, cfg["cluster"], nodes)

    g = GraphBuilder(config=cfg, executor=executor, store=store)
    holder["g"] = g
    return g


def load_inputs(g: GraphBuilder, node) -> dict:
    return {
        k: ([g.value(x) for x in v] if isinstance(v, list) else g.value(v))
        for k, v in node.inputs.items()
    }


_JOBS: list = []


def _run_job(i: int):
    params, inputs = _JOBS[i]
    t = time.perf_counter()
    cloud = pm._patches_task(params, **inputs)
    return i, cloud, time.perf_counter() - t


def run_patches(jobs: list, workers: int):
    """Run the per-view tasks in a pool of ``workers`` processes (fork); returns clouds, s."""
    global _JOBS
    _JOBS = jobs
    t = time.perf_counter()
    out = [None] * len(jobs)
    import multiprocessing as mp

    # a pool also for 1 worker: both sizes run the same way, from the same parent state
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("fork")) as ex:
        for i, cloud, _ in ex.map(_run_job, range(len(jobs))):
            out[i] = cloud
    return out, time.perf_counter() - t


def measure(cloud, model, meta, taus=(0.002, 0.005, 0.01), max_samples=300_000) -> dict:
    """Accuracy / completeness / F-score of ``cloud`` against the GT mesh of ``meta``."""
    o3d = import_open3d()
    from scipy.spatial import cKDTree

    reg = np.asarray(model.registered, bool)
    c_model = camera_center(np.asarray(model.cam_from_world)[reg])
    c_true = camera_center(np.asarray(meta.cam_from_world)[reg])
    s, R, t = umeyama(c_model, c_true)
    pts = s * np.asarray(cloud.points_xyz, np.float64) @ R.T + t
    lo, hi = np.asarray(meta.roi_min), np.asarray(meta.roi_max)
    pts = pts[np.all((pts >= lo) & (pts <= hi), axis=1)]
    V = np.asarray(meta.gt_vertices, np.float64)
    F = np.asarray(meta.gt_faces, np.int64)
    fobj = np.asarray(meta.gt_face_object, np.int64)
    textureless = np.array([bool(o.get("textureless")) for o in meta.gt_objects] + [False])
    bad_face = textureless[fobj]  # index -1 -> the trailing False (room, table)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(V.astype(np.float32), F.astype(np.uint32))
    q = scene.compute_closest_points(o3d.core.Tensor(pts.astype(np.float32)))
    prim = q["primitive_ids"].numpy().astype(np.int64)
    dist = np.linalg.norm(q["points"].numpy() - pts, axis=1)
    keep = ~bad_face[prim]
    dist, pts_t = dist[keep], pts[keep]
    # GT samples on textured triangles inside the region of interest, seen by >= 2 cameras
    tri = V[F]
    cen = tri.mean(axis=1)
    face_in = np.all((cen >= lo) & (cen <= hi), axis=1) & ~bad_face
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    area = np.where(face_in, area, 0.0)
    rng = np.random.default_rng(0)
    m = int(min(max_samples, area.sum() * 2e6))
    fi = rng.choice(len(F), size=m, p=area / area.sum())
    a, b = rng.random(m), rng.random(m)
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    T = tri[fi]
    X = T[:, 0] + a[:, None] * (T[:, 1] - T[:, 0]) + b[:, None] * (T[:, 2] - T[:, 0])
    nrm = np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    seen = np.zeros(len(X), np.int64)
    for i in np.flatnonzero(reg):
        pose = np.asarray(meta.cam_from_world[i], np.float64)
        K = np.asarray(meta.K[i], np.float64)
        C = camera_center(pose)
        xc = X @ pose[:, :3].T + pose[:, 3]
        uv = xc[:, :2] / xc[:, 2:3] @ K[:2, :2].T + K[:2, 2]
        w, h = int(model.width[i]), int(model.height[i])
        inside = (xc[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1)
        inside &= (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
        facing = np.einsum("ij,ij->i", nrm, C - X) > 0
        dirs = X - C
        ln = np.linalg.norm(dirs, axis=1)
        rays = np.hstack([np.repeat(C[None], len(X), 0), dirs / ln[:, None]]).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        seen += inside & facing & (hit >= ln - 1e-3)
    X = X[seen >= 2]
    out = {"points_in_roi": int(len(pts)), "points_textured": int(len(pts_t))}
    out["accuracy_median_mm"] = float(np.median(dist) * 1e3) if len(dist) else float("nan")
    out["accuracy_mean_mm"] = float(np.mean(dist) * 1e3) if len(dist) else float("nan")
    out["gt_samples"] = int(len(X))
    dgt = cKDTree(pts).query(X)[0] if len(pts) else np.full(len(X), np.inf)
    out["completeness_median_mm"] = float(np.median(dgt) * 1e3)
    for tau in taus:
        P = float(np.mean(dist < tau)) if len(dist) else 0.0
        Rr = float(np.mean(dgt < tau))
        Fs = 2 * P * Rr / (P + Rr) if P + Rr > 0 else 0.0
        key = f"{tau * 1e3:g}mm"
        out[f"precision_{key}"], out[f"recall_{key}"], out[f"fscore_{key}"] = P, Rr, Fs
    return out


def _cpu_seconds() -> float:
    """User + system CPU time of this process and its finished children, seconds."""
    a = resource.getrusage(resource.RUSAGE_SELF)
    b = resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def measure_evaluate(cloud, model, meta, tau=0.005) -> dict:
    """The same with ``tasks.core.evaluation.cloud_metrics`` (the project's measurement)."""
    from tasks.core import evaluation as ev

    s, R, t = ev.similarity_from_cameras(model.cam_from_world, meta.cam_from_world)
    pts = ev.apply_similarity(cloud.points_xyz, s, R, t)
    cams = [
        (meta.K[i], meta.cam_from_world[i], int(model.width[i]), int(model.height[i]))
        for i in np.flatnonzero(np.asarray(model.registered, bool))
    ]
    names = [o["name"] for o in meta.gt_objects]
    textureless = [o["name"] for o in meta.gt_objects if o.get("textureless")]
    return ev.cloud_metrics(
        pts,
        meta.gt_vertices,
        meta.gt_faces,
        meta.gt_face_object,
        names,
        cams,
        tau=tau,
        roi=(np.asarray(meta.roi_min), np.asarray(meta.roi_max)),
        textureless=textureless,
    )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", choices=["indoor", "temple"])
    ap.add_argument("--views", type=int, default=None, help="indoor n_views / temple limit")
    ap.add_argument("--cache", default="/tmp/pmvs_cache")
    ap.add_argument("--workers", default="1,2", help="pool sizes to time, e.g. 1,2 or 2")
    ap.add_argument(
        "--cv-threads", type=int, default=1, help="cv2.setNumThreads in every process (0: auto)"
    )
    ap.add_argument("--save", default=None, help="pickle the per-view clouds to this file")
    ap.add_argument("--set", action="append", default=[], help="densify param key=value")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if args.cv_threads > 0:
        import cv2

        cv2.setNumThreads(args.cv_threads)  # inherited by the forked workers
    dens = {}
    for kv in args.set:
        k, v = kv.split("=", 1)
        dens[k] = json.loads(v)
    cfg = config(args.dataset, args.cache, args.views, dens)
    g = graph(cfg)
    t0 = time.perf_counter()
    out = g.stage("densify")
    nodes = list(out.patches.values())
    jobs = [(n.params, load_inputs(g, n)) for n in nodes]
    model = jobs[0][1]["model"]
    print(
        f"{args.dataset}: {len(nodes)} reference views; inputs ready in "
        f"{time.perf_counter() - t0:.1f} s"
    )
    clouds = None
    for w in [int(x) for x in args.workers.split(",")]:
        cpu0 = _cpu_seconds()
        clouds, sec = run_patches(jobs, w)
        cpu = _cpu_seconds() - cpu0
        n = sum(len(c.points_xyz) for c in clouds)
        print(
            f"workers={w}: {n} patches in {sec:.1f} s = {n / sec:.0f} patches/s "
            f"(CPU {cpu:.1f} s: {cpu / sec:.2f} cores busy on average)"
        )
    if args.save:
        import pickle

        with open(args.save, "wb") as f:
            pickle.dump(clouds, f)
    t = time.perf_counter()
    gnode = out.cloud
    cloud = pm._pmvs_task(gnode.params, clouds, model)
    tg = time.perf_counter() - t
    print(f"global filter: {len(cloud.points_xyz)} points in {tg:.1f} s")
    self_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    child_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(f"peak memory: main process {self_mb:.0f} MB, largest worker {child_mb:.0f} MB")
    pm.export_patches(cloud, Path("/tmp") / f"pmvs_{args.dataset}")
    if args.dataset == "indoor":
        meta = g.value(g.stage("dataset").meta)
        res = measure(cloud, model, meta)
        for k, v in res.items():
            print(f"  {k}: {v:.4f}" if isinstance(v, float) else f"  {k}: {v}")
        try:
            ev = measure_evaluate(cloud, model, meta)
        except ImportError:  # no tasks/core/evaluation.py in this checkout
            ev = {}
        if ev:
            print("tasks.core.evaluation.cloud_metrics (tau = 5 mm):")
        for k, v in ev.items():
            print(f"  {k}: {v:.4f}" if isinstance(v, float) else f"  {k}: {v}")
    else:
        lo, hi = np.asarray(TEMPLE_BOX[0]), np.asarray(TEMPLE_BOX[1])
        inb = np.all((cloud.points_xyz >= lo) & (cloud.points_xyz <= hi), axis=1).sum()
        print(f"  points in the bounding box: {int(inb)} of {len(cloud.points_xyz)}")


if __name__ == "__main__":
    main()
