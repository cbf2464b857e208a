"""Benchmark: what each of the photos preset's quality choices buys at held-out views.

Usage (from the repository root)::

    .venv/bin/python benchmarks/photos_quality.py                      # temple, 5 held out
    .venv/bin/python benchmarks/photos_quality.py --data ../shared/data/sceaux_castle --holdout 2
    .venv/bin/python benchmarks/photos_quality.py cache.root=/tmp/cache # more overrides

Runs ``python -m pipeline +experiment=photos dataset.path=DATA views.holdout=K`` as a user
does, then the same with one choice undone at a time, on one cache (each variant recomputes
only what its change touches).  The choices:

* ``texture.blend_views=1``: one view per face with per-patch seam levelling (Waechter et
  al.'s texture) instead of every allowed view's colour blended per texel;
* ``texture.exposure_compensation=false``: no per-view gains before blending;
* ``texture.fill_unseen=false``: faces no view sees in ``empty_color`` instead of their
  neighbours' colour;
* ``fuse.min_views=2 fuse.max_rel_depth=0.01``: the fusion's defaults instead of the
  preset's stricter agreement (4 maps within 0.5 %);
* ``sfm=known_poses`` (data sets with poses only): the given poses held fixed instead of SfM
  moved onto them (``sfm.given_poses=align``).

It prints per variant the held-out PSNR, SSIM and coverage over every pixel the mesh covers
(``heldout.psnr_mesh``, ``heldout.ssim_mesh``, ``heldout.mesh_coverage``: the same pixels
for every texture of one mesh), the PSNR over the textured pixels (``heldout.psnr``), the
mesh's faces and the run's wall seconds.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from _sweep import REPO, run_pipeline

VARIANTS = [
    ("photos preset", []),
    ("one view per face", ["texture.blend_views=1"]),
    ("no exposure gains", ["texture.exposure_compensation=false"]),
    ("unseen faces empty", ["texture.fill_unseen=false"]),
    ("fusion defaults", ["fuse.min_views=2", "fuse.max_rel_depth=0.01"]),
]
KNOWN_POSES = ("given poses held fixed", ["sfm=known_poses"])


def has_poses(folder: Path) -> bool:
    return any(folder.glob("*_par.txt")) or (folder / "sparse").is_dir()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=str(REPO.parent / "shared" / "data" / "temple_ring"))
    ap.add_argument("--holdout", type=int, default=5)
    ap.add_argument("--out", default=None, help="folder of the run folders")
    ap.add_argument("extra", nargs="*", help="more overrides, e.g. cache.root=/tmp/cache")
    args = ap.parse_args()
    data = Path(args.data).resolve()
    out = Path(args.out or f"/tmp/photos_quality_{int(time.time())}")
    base = ["+experiment=photos", f"dataset.path={data}", f"views.holdout={args.holdout}"]
    variants = VARIANTS + ([KNOWN_POSES] if has_poses(data) else [])
    rows = []
    for k, (name, overrides) in enumerate(variants):
        run_dir = out / f"{k}"
        seconds = run_pipeline([*base, *overrides, *args.extra, f"hydra.run.dir={run_dir}"])
        m = json.loads((run_dir / "metrics.json").read_text())
        rows.append((name, m, seconds))
    head = ["variant", "mesh dB", "mesh SSIM", "mesh cov", "textured dB", "faces", "run s"]
    print(f"\n{data.name}, {args.holdout} views held out, +experiment=photos")
    print(" | ".join(f"{h:>22}" if i == 0 else f"{h:>11}" for i, h in enumerate(head)))
    for name, m, seconds in rows:
        cells = [
            f"{m['heldout.psnr_mesh']:.2f}",
            f"{m['heldout.ssim_mesh']:.3f}",
            f"{m['heldout.mesh_coverage']:.3f}",
            f"{m['heldout.psnr']:.2f}",
            f"{m['mesh.faces']:.0f}",
            f"{seconds:.0f}",
        ]
        print(f"{name:>22} | " + " | ".join(f"{c:>11}" for c in cells))
    print(f"run folders: {out}")


if __name__ == "__main__":
    main()
