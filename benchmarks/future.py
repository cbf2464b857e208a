"""Benchmark: next-frame prediction (``future``) against its two baselines, by depth source.

Usage (from the repository root)::

    .venv/bin/python benchmarks/future.py                    # everything below, one cache
    .venv/bin/python benchmarks/future.py --only dynamic     # the built-in scene only
    .venv/bin/python benchmarks/future.py --frames 40        # livingroom: the first 40

Runs, as a user does, ``python -m pipeline`` on:

* the built-in moving scene (``+experiment=dynamic``: a box slides, a ball rolls, a cylinder
  turns, the camera moves; 20 fps) with the prediction's depth from the ground truth
  (``future=mpi`` and ``future=dibr``; ``future.motion=false``: the same layers without
  motion; ``future.extrapolation=twist``: a constant screw motion instead of the centroid's
  constant velocity; the same scene at 10 fps, twice the motion per frame), from the
  simulated depth camera, from the plane sweep over neighbouring frames
  (``sfm=known_poses densify=planesweep``: the moving objects break its multi-view
  consistency there, which is the point of stating it), and from a simulated monocular
  network's relative depth made metric on the depth camera's samples (``depth_align=fit
  depth_align.relative=synthetic``);
* ``../shared/data/livingroom1_micro`` (a static scene, Open3D's estimated trajectory,
  PrimeSense intrinsics) with the depth camera's frames.

Prints one row per run: the means over the predicted frames of PSNR / SSIM / RMSE of the
prediction, of ``hold`` (repeat f(n)) and of ``static`` (f(n) warped to the next pose
without motion), over the whole frame and over the moving objects' pixels (built-in scene),
the moving segments found per frame and the seconds per predicted frame.  Published: 30.6 dB
and SSIM 0.93 on simulated data with true depth; 16.0 dB and 0.48 in the field with estimated
depth.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from _sweep import REPO, run_pipeline

LIVINGROOM = REPO.parent / "shared" / "data" / "livingroom1_micro"
PRIMESENSE = ["dataset.fx=525", "dataset.fy=525", "dataset.cx=319.5", "dataset.cy=239.5"]


def runs(frames: int) -> dict:
    dyn = ["+experiment=dynamic"]
    out = {
        "dynamic, true depth, mpi": [*dyn],
        "dynamic, true depth, dibr": [*dyn, "future=dibr"],
        "dynamic, true depth, no motion": [*dyn, "future.motion=false"],
        "dynamic, true depth, twist": [*dyn, "future.extrapolation=twist"],
        "dynamic at 10 fps, true depth": [*dyn, "dataset.fps=10"],
        "dynamic, depth camera, mpi": [*dyn, "future.depth=depth_camera"],
        "dynamic, plane sweep, mpi": [
            *dyn,
            "sfm=known_poses",
            "views=default",
            "densify=planesweep",
            "future.depth=densify",
        ],  # fmt: skip
        "dynamic, aligned relative depth": [
            *dyn,
            "depth_align=fit",
            "depth_align.relative=synthetic",
            "future.depth=depth_align",
        ],  # fmt: skip
    }
    if LIVINGROOM.is_dir():
        lr = ["dataset=rgbd", f"dataset.path={LIVINGROOM}", "~sfm", "future=mpi",
              "future.depth=depth_camera", *PRIMESENSE]  # fmt: skip
        if frames:
            lr.append(f"dataset.limit={frames}")
        out["livingroom1_micro, depth camera, mpi"] = lr
    return out


COLUMNS = [
    ("psnr_db", "dB"), ("ssim", "SSIM"), ("rmse", "RMSE"), ("moving.psnr_db", "mov dB"),
    ("hold.psnr_db", "hold dB"), ("hold.moving.psnr_db", "hold mov"),
    ("static.psnr_db", "static dB"), ("static.ssim", "st SSIM"),
    ("static.moving.psnr_db", "st mov"), ("segments", "segs"), ("seconds", "s/frame"),
]  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=REPO / "outputs" / "bench_future")
    ap.add_argument("--frames", type=int, default=0, help="livingroom frames (0: all 211)")
    ap.add_argument("--only", default="", help="run only the rows whose name contains this")
    args = ap.parse_args()
    cache = args.out / "cache"
    rows = {}
    for i, (name, overrides) in enumerate(runs(args.frames).items()):
        if args.only and args.only not in name:
            continue
        run_dir = args.out / f"run_{i}"
        wall = run_pipeline([*overrides, f"cache.root={cache}", f"hydra.run.dir={run_dir}"])
        m = json.loads((run_dir / "metrics.json").read_text())
        rows[name] = (m, wall)
    width = max(len(n) for n in rows) + 2
    print()
    print("".ljust(width) + "".join(f"{h:>10}" for _, h in COLUMNS) + f"{'frames':>8}")
    for name, (m, _) in rows.items():
        cells = []
        for key, _ in COLUMNS:
            v = m.get(f"future.{key}")
            if isinstance(v, (int, float)):
                cells.append(f"{v:>10.3f}" if "ssim" in key else f"{v:>10.2f}")
            else:
                cells.append(f"{'-':>10}")
        print(name.ljust(width) + "".join(cells) + f"{m.get('future.frames', 0):>8}")


if __name__ == "__main__":
    main()
