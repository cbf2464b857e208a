"""Benchmark: how the Poisson depth of the scene mesh changes the measured objects.

Usage (from the repository root)::

    .venv/bin/python benchmarks/mesh_depth_sweep.py                      # depths 7 8 9 10
    .venv/bin/python benchmarks/mesh_depth_sweep.py --experiment indoor_hybrid --depths 8 9

Drives the pipeline as a user does: one Hydra sweep ``python -m pipeline -m
+experiment=<experiment> mesh=poisson measure=default mesh.depth=7,8,9,10``
(for ``indoor``, the whole job, also ``~texture ~evaluate``) on the shared cache
(``outputs/cache``), so everything upstream of the mesh is computed once (or taken from the
cache) and each sweep point computes only ``mesh.*`` and ``measure.*``.  Then, per depth, it
reads the sweep point's ``run.json``, ``metrics.json`` and ``measurements.json`` and prints one
row per depth: the relative volume error of each ground-truth object (``-`` where the volume
is absent: open mesh), the worst dimension and area errors over box / cylinder / sphere, the
mesh's faces and the seconds of the ``mesh.*`` and ``measure.*`` tasks of that point.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from _sweep import run_pipeline_sweep

OBJECTS = ("box", "cylinder", "sphere", "block")
MAIN = ("box", "cylinder", "sphere")


def run_sweep(experiment: str, depths: list[int], sweep_dir: Path, extra: list[str]) -> float:
    overrides = [
        f"+experiment={experiment}",
        "mesh=poisson",
        "measure=default",
        f"mesh.depth={','.join(str(d) for d in depths)}",
        f"hydra.sweep.dir={sweep_dir}",
        *extra,
    ]
    if experiment == "indoor":  # the whole job: leave out what does not read the mesh depth's
        overrides[1:1] = ["~texture", "~evaluate"]  # effect on the measurements (texture, ...)
    return run_pipeline_sweep(overrides)


def row(point: Path) -> dict:
    man = json.loads((point / "run.json").read_text())
    met = json.loads((point / "metrics.json").read_text())
    doc = json.loads((point / "measurements.json").read_text())
    depth = man["config"]["mesh"]["depth"]
    secs = {"mesh": 0.0, "measure": 0.0}
    for t in man["tasks"]:
        for stage in secs:
            if t.get("stage") == stage and t.get("status") == "computed":
                secs[stage] += float(t.get("seconds", 0.0))
    out = {"depth": depth, "faces": doc["mesh"]["faces"], "units": doc["units"], **secs}
    for name in OBJECTS:
        out[name] = met.get(f"measure.{name}.volume.rel_error")
    dims = [
        met[k] for k in met if k.startswith("measure.") and ".dim_" in k and k.split(".")[1] in MAIN
    ]
    areas = [met.get(f"measure.{n}.area.rel_error") for n in MAIN]
    out["worst_dim"] = max(dims) if dims else None
    out["worst_area"] = max(a for a in areas if a is not None) if any(areas) else None
    return out


def fmt(v, pct=True):
    if v is None:
        return "-"
    return f"{100 * v:.2f} %" if pct else f"{v:.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--experiment", default="indoor")
    ap.add_argument("--depths", type=int, nargs="+", default=[7, 8, 9, 10])
    ap.add_argument("--sweep-dir", default=None)
    ap.add_argument("extra", nargs="*", help="more overrides, e.g. measure.base=vertical")
    args = ap.parse_args()
    sweep_dir = Path(args.sweep_dir or f"/tmp/mesh_depth_sweep_{int(time.time())}")
    wall = run_sweep(args.experiment, args.depths, sweep_dir, args.extra)
    rows = sorted(
        (row(p) for p in sweep_dir.iterdir() if (p / "measurements.json").is_file()),
        key=lambda r: r["depth"],
    )
    head = ["depth", "faces", *[f"V err {n}" for n in OBJECTS], "worst dim", "worst area"]
    head += ["mesh s", "measure s"]
    print(f"\n{args.experiment}: relative errors against the ground truth ({rows[0]['units']})")
    print(" | ".join(f"{h:>12}" for h in head))
    for r in rows:
        cells = [str(r["depth"]), str(r["faces"]), *[fmt(r[n]) for n in OBJECTS]]
        cells += [fmt(r["worst_dim"]), fmt(r["worst_area"])]
        cells += [fmt(r["mesh"], False), fmt(r["measure"], False)]
        print(" | ".join(f"{c:>12}" for c in cells))
    print(f"sweep wall time {wall:.0f} s; sweep folder {sweep_dir}")


if __name__ == "__main__":
    main()
