"""The built-in dynamic scene at full size: seconds per frame and each moving object's motion
in pixels per frame.

    python benchmarks/dynamic_scene.py            # the default sequence (14 frames, 640x480)
    python benchmarks/dynamic_scene.py --fresh    # the texture atlas rebuilt for every frame,
                                                  # as the renderer did before it was shared

Per moving object: the median, over its visible pixels, of the ground-truth flow from frame
t to t + 1 (the pixel lifted by its depth, moved by the object's motion, projected with the
next camera) and of its own part (against the same point held still), and the step of its
mask's centroid.  For the static background: the median flow (the camera's motion alone).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from tasks.core import geometry as G
from tasks.datasets import dynamic as D
from tasks.datasets import indoor, render


def _lift(view, mask):
    vs, us = np.nonzero(mask)
    uv = np.stack([us, vs], 1).astype(np.float64)
    return uv, G.backproject(view.K, view.cam_from_world, uv, view.depth_z_m[mask])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fresh", action="store_true", help="rebuild the texture atlas per frame")
    args = ap.parse_args()
    p = D.resolve_params({})
    t0 = time.perf_counter()
    scene = indoor.build_indoor_scene(D.scene_params(p))
    print(f"indoor scene (frame 0): {time.perf_counter() - t0:.2f} s")
    dyn = D.build_dynamic_scene(p, scene)
    views, seconds = [], []
    for i in range(len(dyn.names)):
        if args.fresh:
            render._TEXTURES.clear()
        t0 = time.perf_counter()
        views.append(D.render_frame(scene, dyn, i, p))
        seconds.append(time.perf_counter() - t0)
    print("seconds per frame:", " ".join(f"{s:.2f}" for s in seconds))
    print(f"first {seconds[0]:.2f} s (builds the atlas), the others {np.mean(seconds[1:]):.3f} s")
    cam = dyn.camera_path
    print(f"camera: {100 * cam['step_m']:.2f} cm and {cam['turn_deg_per_frame']:.3f} deg per frame")
    for k in dyn.moving_objects:
        flow, own, step = [], [], []
        for t in range(len(views) - 1):
            a, b = views[t], views[t + 1]
            mask = a.object_id == k
            uv, X = _lift(a, mask)
            rel = D.object_pose(dyn, k, t + 1) @ np.linalg.inv(D.object_pose(dyn, k, t))
            uv_moved, _ = G.project(b.K, b.cam_from_world, X @ rel[:3, :3].T + rel[:3, 3])
            uv_still, _ = G.project(b.K, b.cam_from_world, X)
            flow.append(np.median(np.linalg.norm(uv_moved - uv, axis=1)))
            own.append(np.median(np.linalg.norm(uv_moved - uv_still, axis=1)))
            c0, c1 = (np.argwhere(v.object_id == k).mean(0) for v in (a, b))
            step.append(np.linalg.norm(c1 - c0))
        o = dyn.gt_objects[k]
        print(
            f"{o['name']} ({o['motion']}): {int((views[0].object_id == k).sum())} px at frame 0; "
            f"flow {min(flow):.1f}-{max(flow):.1f} px per frame, its own motion "
            f"{min(own):.1f}-{max(own):.1f} px, mask centroid {min(step):.1f}-{max(step):.1f} px"
        )
    flow = []
    for t in range(len(views) - 1):
        a, b = views[t], views[t + 1]
        uv, X = _lift(a, (a.object_id == -1) & np.isfinite(a.depth_z_m))
        uv1, _ = G.project(b.K, b.cam_from_world, X)
        flow.append(np.median(np.linalg.norm(uv1 - uv, axis=1)))
    print(f"static background: flow {min(flow):.1f}-{max(flow):.1f} px per frame")


if __name__ == "__main__":
    main()
