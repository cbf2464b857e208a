"""Seconds of one DIBR view (:func:`tasks.core.warp.dibr`) at 640 x 480, alone on the machine.

    .venv/bin/python benchmarks/dibr_speed.py [--width 640] [--repeats 15] [--sources 4]

The ``synthesize`` stage's own ``synth.seconds`` is measured inside a run, where the other
views' and the novel frames' tasks share the cores; this times the same function on one
thread of work.  Renders the built-in array (``dataset=array``, 5 x 5 grid, 4 cm) and its 4
held-out cameras, and synthesises each held-out camera from its ``--sources`` nearest grid
views (as ``synthesize`` chooses them) with two kinds of source depth:

* ``rendered``: the views' whole rendered depth (every pixel known: the most work);
* ``rendered, roi``: the same clipped to the scene's region of interest, as the dense stages
  clip theirs (about half the pixels: what ``+experiment=array`` synthesises from).

Prints the median seconds per view over ``--repeats`` calls (after one warm-up call) and the
median milliseconds of each step of one call: forward warps of the sources' depth, their
merge, the backward colour fetches, the view weights, the blend and the hole filling.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tasks.core import warp  # noqa: E402
from tasks.core.geometry import backproject_map, camera_center  # noqa: E402
from tasks.datasets import array  # noqa: E402
from tasks.datasets.indoor import build_indoor_scene  # noqa: E402

STEPS = ("forward_warp_depth", "merge_depths", "backward_colour_at", "view_weights", "blend")
STEPS += ("fill_holes",)


def _timed_steps() -> dict[str, list[float]]:
    """Wrap the DIBR steps of :mod:`tasks.core.warp` so that each call adds its seconds."""
    spent: dict[str, list[float]] = {s: [] for s in STEPS}
    for name in STEPS:
        fn = getattr(warp, name)

        def timed(*a, _fn=fn, _name=name, **k):
            t = time.perf_counter()
            out = _fn(*a, **k)
            spent[_name].append(time.perf_counter() - t)
            return out

        setattr(warp, name, timed)
    return spent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--sources", type=int, default=4)
    args = ap.parse_args()
    W, H = args.width, args.width * 3 // 4
    p = array.resolve_params({"width": W, "height": H})
    scene = build_indoor_scene(array.scene_params(p))
    rig = array.build_rig(p, scene)
    centres = {n: camera_center(rig.cam_from_world[i]) for i, n in enumerate(rig.names)}
    cases = []
    for target in rig.heldout_names:
        near = sorted(rig.grid_names, key=lambda n: np.linalg.norm(centres[n] - centres[target]))
        cases.append((target, near[: args.sources]))
    needed = sorted({target for target, _ in cases} | {n for _, s in cases for n in s})
    views = {n: array.render_rig_view(scene, rig, rig.names.index(n), p) for n in needed}
    lo, hi = np.asarray(rig.roi_min), np.asarray(rig.roi_max)

    def clipped(v):
        X = backproject_map(v.depth_z_m.astype(np.float64), v.K, v.cam_from_world)
        inside = np.all((X >= lo) & (X <= hi), axis=-1)
        return np.where(inside, v.depth_z_m, np.nan).astype(np.float32)

    print(f"DIBR at {W}x{H}, {args.sources} sources, median of {args.repeats} calls per view")
    header = f"{'source depth':<16} {'s / view':>9} {'coverage':>9}  " + "  ".join(
        f"{s.split('_')[0]:>8}" for s in STEPS
    )
    print(header + "   (ms per call of each step)")
    spent = _timed_steps()
    for label, depth_of in (("rendered", lambda v: v.depth_z_m), ("rendered, roi", clipped)):
        per_view, coverage = [], []
        for s in spent.values():
            s.clear()
        for target, names in cases:
            srcs = [
                warp.Source(n, views[n].rgb, views[n].K, np.asarray(depth_of(views[n]),
                            np.float32), views[n].K, views[n].cam_from_world)
                for n in names
            ]  # fmt: skip
            t = views[target]
            out = warp.dibr(srcs, t.K, t.cam_from_world, W, H)  # warm-up
            coverage.append(out.covered.mean())
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                warp.dibr(srcs, t.K, t.cam_from_world, W, H)
                times.append(time.perf_counter() - t0)
            per_view.append(np.median(times))
        calls = {k: 1000 * np.median(v) for k, v in spent.items()}
        print(
            f"{label:<16} {np.mean(per_view):>9.3f} {np.mean(coverage):>9.3f}  "
            + "  ".join(f"{calls[s]:>8.1f}" for s in STEPS)
        )


if __name__ == "__main__":
    main()
