"""Benchmark: held-out views synthesised from depth maps (DIBR, MPI) against the textured mesh.

Usage (from the repository root)::

    .venv/bin/python benchmarks/synthesis.py                        # +experiment=indoor
    .venv/bin/python benchmarks/synthesis.py cache.root=/tmp/cache  # more overrides

Runs ``python -m pipeline +experiment=indoor`` (4 views held out; MRF textured mesh scored by
``evaluate=heldout``) with ``synthesize=dibr`` and ``synthesize=mpi``, each with the plane
sweep's depth maps (``synthesize.depth=densify``) and with the scene's rendered depth
(``synthesize.depth=ground_truth``), on one cache (the variants share everything up to the
synthesis).  Prints one table: PSNR, SSIM and coverage over each method's covered pixels
(for the mesh: its textured pixels, ``heldout.psnr``), PSNR over every pixel with the holes
filled (the mesh: over the pixels it covers, ``heldout.psnr_mesh``), and the seconds of the
synthesis per view (the synthesis itself, inputs read).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from _sweep import run_pipeline

VARIANTS = [
    ("dibr, plane-sweep depth", ["synthesize=dibr"]),
    ("mpi, plane-sweep depth", ["synthesize=mpi"]),
    ("dibr, rendered depth", ["synthesize=dibr", "synthesize.depth=ground_truth"]),
    ("mpi, rendered depth", ["synthesize=mpi", "synthesize.depth=ground_truth"]),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--experiment", default="indoor")
    ap.add_argument("--out", default=None, help="folder of the run folders")
    ap.add_argument("extra", nargs="*", help="more overrides, e.g. cache.root=/tmp/cache")
    args = ap.parse_args()
    out = Path(args.out or f"/tmp/synthesis_{int(time.time())}")
    rows = []
    for k, (name, overrides) in enumerate(VARIANTS):
        run_dir = out / f"{k}"
        seconds = run_pipeline(
            [f"+experiment={args.experiment}", *overrides, *args.extra, f"hydra.run.dir={run_dir}"]
        )
        m = json.loads((run_dir / "metrics.json").read_text())
        if k == 0 and "heldout.psnr" in m:
            mesh = ("heldout.psnr", "heldout.ssim", "heldout.coverage", "heldout.psnr_mesh")
            rows.append(("textured mesh (mrf)", *(m[key] for key in mesh), float("nan"), None))
        rows.append((name, m["synth.psnr_db"], m["synth.ssim"], m["synth.coverage"],
                     m["synth.psnr_filled_db"], m["synth.seconds"], seconds))  # fmt: skip
    head = ["method", "dB covered", "SSIM", "coverage", "dB all", "s / view", "run s"]
    print(f"\n+experiment={args.experiment}: held-out views ({m.get('synth.views', 0):.0f})")
    print(" | ".join(f"{h:>24}" if i == 0 else f"{h:>10}" for i, h in enumerate(head)))
    for name, psnr, ssim, cov, psnr_all, sec, run_s in rows:
        cells = [f"{psnr:.2f}", f"{ssim:.3f}", f"{cov:.3f}", f"{psnr_all:.2f}",
                 f"{sec:.3f}", "" if run_s is None else f"{run_s:.0f}"]  # fmt: skip
        print(f"{name:>24} | " + " | ".join(f"{c:>10}" for c in cells))
    print(f"run folders: {out}")


if __name__ == "__main__":
    main()
