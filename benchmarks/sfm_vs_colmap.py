"""SfM stage by stage against the COLMAP command line, on the same photos and settings.

    apt-get install colmap           # Debian's COLMAP 3.8 (CPU): a benchmark peer only
    .venv/bin/python benchmarks/sfm_vs_colmap.py [--photos ../shared/data/sceaux_castle]
        [--size 1600] [--repeat 1]

Both sides get the same photos, SIFT on the CPU at ``--size`` pixels on the long side,
exhaustive matching, one PINHOLE camera with the K of the folder's ``K.txt`` held fixed,
and both cores.  COLMAP: ``feature_extractor``, ``exhaustive_matcher``, ``mapper`` (wall
seconds of each command) on a fresh database.  Ours: the same job as
``python -m pipeline +experiment=sceaux`` (``dataset=folder``, ``sfm=colmap``,
``sfm.max_image_size``), planned in this process and run through the engine on a fresh
cache with the threads scheduler, one stage at a time: *extraction* is planning, reading and
checking the photos (``ingest``, as COLMAP's extractor also reads them) and ``sfm.extract``,
then ``sfm.match``, then ``sfm.map``; wall seconds of each.  Accuracy:
registered views and mean reprojection error (COLMAP's ``model_analyzer``; ours from the
model).  Printed side by side.

Measured here (2 cores, 2026-12-17; Sceaux, 11 photos of 2832x2128, SIFT at 1600 px), seconds.
Earlier, separate runs:

    stage            COLMAP 3.8   ours: SIFT in threads   ours: SIFT in processes
    extraction        23.5-25.9          44.1                  26.9, 28.5
    matching          41.6-50.7          13.0                  13.6, 15.5
    mapping           16.6-20.4          10.3                  11.9, 11.4
    registered               11            11                  11
    reproj. (px)    1.107-1.111         1.093                  1.093

pycolmap's SIFT holds the GIL, so in the engine's threads two extractions ran one after the
other; in worker processes (:mod:`tasks.core.procpool`) they run side by side.  Then the
store wrote each 18 MB photo in zarr's automatic chunks with zstd's default level (0.75 s a
photo, read back 0.17 s); in slabs of 8 MiB with zstd level 1 it is 0.17 s and 0.04 s.  Three
runs of this script after that (both sides in each run, on the same quiet machine):

    stage            COLMAP 3.8           ours
    extraction       35.2, 30.8, 26.2     29.5, 27.5, 27.6
    matching         52.1, 47.1, 48.4     19.1, 15.7, 14.1
    mapping          18.1, 21.2, 21.4     15.6, 12.8, 12.8
    registered       11                   11
    reproj. (px)     1.099, 1.110, 1.097  1.093

Matching and mapping are faster than COLMAP's in every run at equal accuracy; extraction is
at COLMAP's time within the spread of its runs (faster in two of the three, 5 % slower in the
third; medians 27.6 against 30.8 s).
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _k(photos: Path) -> tuple[float, float, float, float]:
    K = np.loadtxt(photos / "K.txt")
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])


def _timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def run_colmap(photos: Path, size: int, work: Path) -> dict:
    images = work / "images"
    images.mkdir(parents=True)
    for p in sorted(photos.iterdir()):
        if p.suffix.lower() in (".jpg", ".jpeg", ".png"):
            (images / p.name).symlink_to(p.resolve())
    db, sparse = work / "db.db", work / "sparse"
    sparse.mkdir()
    fx, fy, cx, cy = _k(photos)
    out = {}
    out["extraction"] = _timed(
        [
            "colmap", "feature_extractor", "--database_path", str(db),
            "--image_path", str(images),
            "--ImageReader.camera_model", "PINHOLE", "--ImageReader.single_camera", "1",
            "--ImageReader.camera_params", f"{fx},{fy},{cx},{cy}",
            "--SiftExtraction.max_image_size", str(size), "--SiftExtraction.use_gpu", "0",
        ]
    )  # fmt: skip
    out["matching"] = _timed(
        ["colmap", "exhaustive_matcher", "--database_path", str(db),
         "--SiftMatching.use_gpu", "0"]
    )  # fmt: skip
    out["mapping"] = _timed(
        [
            "colmap", "mapper", "--database_path", str(db), "--image_path", str(images),
            "--output_path", str(sparse),
            "--Mapper.ba_refine_focal_length", "0", "--Mapper.ba_refine_principal_point", "0",
            "--Mapper.ba_refine_extra_params", "0",
        ]
    )  # fmt: skip
    models = sorted(p for p in sparse.iterdir() if p.is_dir())
    best = {"registered": 0, "reprojection_px": float("nan")}
    for m in models:
        text = subprocess.run(
            ["colmap", "model_analyzer", "--path", str(m)], capture_output=True, text=True
        )
        log = text.stdout + text.stderr
        reg = int(re.search(r"Registered images: (\d+)", log).group(1))
        err = float(re.search(r"Mean reprojection error: ([\d.]+)px", log).group(1))
        if reg > best["registered"]:
            best = {"registered": reg, "reprojection_px": err}
    out.update(best)
    return out


def run_ours(photos: Path, size: int, work: Path) -> dict:
    from pipeline.config import compose_config
    from pipeline.graph import GraphBuilder
    from pipeline.runner import run_graph
    from pipeline.store import Store

    config = compose_config(
        [
            "dataset=folder",
            f"dataset.path={photos}",
            "dataset.calibration=auto",
            "sfm=colmap",
            f"sfm.max_image_size={size}",
            f"cache.root={work / 'cache'}",
        ]
    )
    store = Store(config["cache"]["root"])
    holder: dict = {}

    def executor(nodes):
        return run_graph(holder["g"], store, config["cluster"], nodes, cache=config["cache"])

    t0 = time.perf_counter()
    g = GraphBuilder(config=config, executor=executor, store=store)
    holder["g"] = g
    g.plan_all()
    nodes = list(g.nodes.values())
    order = {n.key: i for i, n in enumerate(nodes)}
    done: set[str] = set()

    def closure(targets) -> list:
        """``targets`` and every upstream task not run yet, in plan order."""
        need, stack = {n.key: n for n in targets}, list(targets)
        while stack:
            for u in stack.pop().upstream():
                if u.key not in need and u.key not in done:
                    need[u.key] = u
                    stack.append(u)
        done.update(need)
        return sorted(need.values(), key=lambda n: order[n.key])

    out = {}
    first = [n for n in nodes if n.name == "sfm.extract" or n.stage in ("dataset", "ingest")]
    run_graph(g, store, config["cluster"], closure(first))
    out["extraction"] = time.perf_counter() - t0
    for stage, name in (("matching", "sfm.match"), ("mapping", "sfm.map")):
        t0 = time.perf_counter()
        run_graph(g, store, config["cluster"], closure([n for n in nodes if n.name == name]))
        out[stage] = time.perf_counter() - t0
    model = store.read(next(n.key for n in nodes if n.name == "sfm.map"))
    out["registered"] = int(np.sum(model.registered))
    out["reprojection_px"] = float(model.mean_reprojection_error_px)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photos", type=Path, default=ROOT.parent / "shared/data/sceaux_castle")
    ap.add_argument("--size", type=int, default=1600)
    a = ap.parse_args()
    if shutil.which("colmap") is None:
        sys.exit("colmap is not installed (Debian: apt-get install colmap)")
    with tempfile.TemporaryDirectory() as tmp:
        ours = run_ours(a.photos.resolve(), a.size, Path(tmp) / "ours")
        colmap = run_colmap(a.photos.resolve(), a.size, Path(tmp) / "colmap")
    n = len([p for p in a.photos.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png")])
    print(f"\n{n} photos of {a.photos.name}, SIFT at {a.size} px, K fixed, 2 cores")
    print(f"{'stage':<16}{'COLMAP 3.8':>12}{'ours':>12}")
    for stage in ("extraction", "matching", "mapping"):
        print(f"{stage + ' (s)':<16}{colmap[stage]:>12.1f}{ours[stage]:>12.1f}")
    tot = {k: sum(v[s] for s in ("extraction", "matching", "mapping")) for k, v in
           (("colmap", colmap), ("ours", ours))}  # fmt: skip
    print(f"{'total (s)':<16}{tot['colmap']:>12.1f}{tot['ours']:>12.1f}")
    print(f"{'registered':<16}{colmap['registered']:>12d}{ours['registered']:>12d}")
    print(f"{'reproj. (px)':<16}{colmap['reprojection_px']:>12.3f}{ours['reprojection_px']:>12.3f}")


if __name__ == "__main__":
    main()
