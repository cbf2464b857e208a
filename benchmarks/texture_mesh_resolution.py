"""Benchmark: MRF texture vs vertex colours at held-out views, per mesh depth and face count.

Usage (from the repository root)::

    .venv/bin/python benchmarks/texture_mesh_resolution.py          # temple, depths 7 8 9
    .venv/bin/python benchmarks/texture_mesh_resolution.py --depths 8 --faces 25000 50000 200000
    .venv/bin/python benchmarks/texture_mesh_resolution.py --experiment indoor --depths 9

Drives the pipeline as a user does: one Hydra sweep over ``mesh.depth`` x
``mesh.target_faces`` x ``texture=mrf,vertex`` (``python -m pipeline -m ...``) on the shared
cache (``outputs/cache``), so SfM, depth maps and fusion are computed once (or taken from the
cache), each mesh once for both textures, and each sweep point computes only its texture and
its held-out comparison.  The default is ``+experiment=temple`` (Middlebury templeRing, known
cameras, 5 of 47 views held out, plane sweep, ``fuse=depth``; its mesh settings are swept).

Per (depth, faces) it prints the held-out PSNR / SSIM of both textures on their textured
pixels (``heldout.psnr``, ``heldout.ssim``) and on every pixel the mesh covers
(``heldout.psnr_mesh``: the same pixels for both textures), the MRF's seam edges and the
seconds of the texture task.  Why it matters: texturing from single views needs a surface
smooth enough that every view's image lands on it alike; vertex colours average the views
per vertex and hide a bumpy surface by blurring, so they look better in PSNR on meshes finer
than the geometry is accurate, and worse everywhere else (SSIM shows the blur).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from _sweep import run_pipeline_sweep


def run_sweep(base: list[str], depths, faces, sweep_dir: Path, extra: list[str]) -> float:
    return run_pipeline_sweep(
        [
            *base,
            f"mesh.depth={','.join(str(d) for d in depths)}",
            f"mesh.target_faces={','.join(str(f) for f in faces)}",
            "texture=mrf,vertex",
            f"hydra.sweep.dir={sweep_dir}",
            *extra,
        ]
    )


def point(run_dir: Path) -> tuple[tuple[int, int], str, dict]:
    man = json.loads((run_dir / "run.json").read_text())
    met = json.loads((run_dir / "metrics.json").read_text())
    cfg = man["config"]
    mode = cfg["texture"]["impl"].rsplit("_", 1)[-1]  # tasks.surface.texture:plan_mrf / plan_vertex
    tex = [t for t in man["tasks"] if t["name"] == "texture.mesh"]
    secs = "cached"  # computed by an earlier run: its time is in that run's run.json
    if tex and tex[0].get("status") == "computed":
        secs = f"{float(tex[0].get('seconds') or 0.0):.1f}"
    out = {k: met.get(f"heldout.{k}") for k in ("psnr", "ssim", "psnr_mesh", "ssim_mesh")}
    out.update(faces=met.get("mesh.faces"), seams=met.get("texture.seam_edges"), seconds=secs)
    return (int(cfg["mesh"]["depth"]), int(cfg["mesh"]["target_faces"])), mode, out


def f2(v, digits=2):
    return "-" if v is None else f"{v:.{digits}f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--experiment", choices=["temple", "indoor"], default="temple")
    ap.add_argument("--depths", type=int, nargs="+", default=[7, 8, 9])
    ap.add_argument("--faces", type=int, nargs="+", default=[25000, 200000])
    ap.add_argument("--sweep-dir", default=None)
    ap.add_argument("extra", nargs="*", help="more overrides, e.g. cache.root=/tmp/cache")
    args = ap.parse_args()
    base = [f"+experiment={args.experiment}"]
    sweep_dir = Path(args.sweep_dir or f"/tmp/texture_mesh_resolution_{int(time.time())}")
    wall = run_sweep(base, args.depths, args.faces, sweep_dir, args.extra)
    table: dict = {}
    for p in sweep_dir.iterdir():
        if (p / "metrics.json").is_file() and (p / "run.json").is_file():
            key, mode, vals = point(p)
            table.setdefault(key, {})[mode] = vals
    head = ["depth", "faces", "MRF dB", "vertex dB", "MRF SSIM", "vertex SSIM"]
    head += ["MRF mesh dB", "vertex mesh dB", "diff mesh dB", "MRF seams", "MRF s", "vertex s"]
    print(f"\n{args.experiment}: held-out views, MRF texture vs vertex colours")
    print(" | ".join(f"{h:>14}" for h in head))
    for key in sorted(table):
        m, v = table[key].get("mrf", {}), table[key].get("vertex", {})
        diff = None
        if m.get("psnr_mesh") is not None and v.get("psnr_mesh") is not None:
            diff = m["psnr_mesh"] - v["psnr_mesh"]
        cells = [str(key[0]), str(m.get("faces", v.get("faces", "-")))]
        cells += [f2(m.get("psnr")), f2(v.get("psnr")), f2(m.get("ssim"), 3), f2(v.get("ssim"), 3)]
        cells += [f2(m.get("psnr_mesh")), f2(v.get("psnr_mesh")), f2(diff)]
        cells += [str(m.get("seams", "-")), m.get("seconds", "-"), v.get("seconds", "-")]
        print(" | ".join(f"{c:>14}" for c in cells))
    print(f"sweep wall time {wall:.0f} s; sweep folder {sweep_dir}")


if __name__ == "__main__":
    main()
