"""Benchmark of ``texture=mrf`` (and ``texture=vertex``): a 200k-face mesh from 24 views.

Usage (from the repository root)::

    .venv/bin/python benchmarks/texture.py                  # 200k faces, 24 views 640x480
    .venv/bin/python benchmarks/texture.py --faces 50000 --views 12 --vertex

The mesh is the built-in indoor scene's ground-truth mesh (room, table and objects) with its
longest faces split into four until it has ``--faces`` faces
(:func:`tasks.surface.texture.split_long_faces`: large faces would otherwise leave the images, and
texture positions interpolated linearly over a face are exact only for faces small against
their depth); the views are the scene's own
renders (``tasks.datasets.indoor.render_view``, 640x480, known poses), one more view is kept out and
the textured mesh is rendered there and compared with it (PSNR, SSIM, coverage).  Printed: the
mesh and view counts, the seconds of every phase of :func:`tasks.surface.texture.texture_mrf`
(visibility / data term, photo-consistency, alpha-expansion, seam levelling, atlas), the total,
the texture.* figures (patches, seam edges, unseen faces, atlas size), the export time and the
held-out comparison.  ``--threads`` sets OMP / BLAS threads (default 2: the reference machine
has 2 cores; open3d's ray casting uses the cores it finds).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--faces", type=int, default=200_000)
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--vertex", action="store_true", help="also time texture=vertex")
    ap.add_argument("--smoothness", type=float, default=1.0)
    args = ap.parse_args()
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(args.threads))

    from pipeline.taskdef import defaults
    from tasks.analysis.heldout import compare, render_textured
    from tasks.datasets import indoor as S
    from tasks.datasets.render import render_view
    from tasks.surface import texture as tx
    from tasks.surface.exports import write_glb, write_obj
    from tasks.surface.meshops import split_long_faces

    t = time.perf_counter()
    params = S.resolve_params({"n_views": args.views + 1})
    scene = S.build_indoor_scene(params)
    views, held = [], None
    for i in range(args.views + 1):
        r = render_view(scene, i, params)
        if i == args.views // 2:  # one view kept out, for the re-render check
            held = r
            continue
        views.append(tx.TextureView(r.name, r.rgb, r.K, r.cam_from_world))
    t_render = time.perf_counter() - t

    V, F = split_long_faces(scene.gt_vertices, scene.gt_faces, args.faces)
    print(
        f"mesh: {len(V)} vertices, {len(F)} faces; {len(views)} views "
        f"{views[0].width}x{views[0].height}; scene + renders {t_render:.1f} s; "
        f"threads {args.threads}, {os.cpu_count()} cores"
    )

    t = time.perf_counter()
    times: dict = {}
    mrf = defaults(tx.MrfTextureConfig, smoothness=args.smoothness)
    tm = tx.texture_mrf(V, F, views, mrf, times=times)
    wall = time.perf_counter() - t
    s = tm.stats
    print("texture=mrf phases (s):")
    for k in ("visibility", "outliers", "labelling", "levelling", "atlas"):
        print(f"  {k:<11} {times[k]:7.2f}")
    print(f"  {'total':<11} {times['total']:7.2f}   (wall {wall:.2f})")
    print(
        f"  patches {s['texture.patches']}, seam edges {s['texture.seam_edges']}, unseen faces "
        f"{s['texture.faces_unseen']}, rejected observations {s['texture.rejected_observations']},"
        f" cycles {s['texture.expansion_cycles']}, atlas {s['texture.atlas_width']}x"
        f"{s['texture.atlas_height']}"
    )
    t = time.perf_counter()
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        write_obj(tm, Path(tmp))
        write_glb(tm, Path(tmp) / "mesh.glb")
    print(f"  export OBJ + glb {time.perf_counter() - t:.2f} s")
    w, h = held.rgb.shape[1], held.rgb.shape[0]
    rgb, cov, _ = render_textured(tm, held.K, held.cam_from_world, w, h)
    c = compare(rgb, held.rgb, cov)
    print(
        f"  re-render at unused view {held.name}: PSNR {c['psnr_db']:.2f} dB, SSIM "
        f"{c['ssim']:.3f}, coverage {c['coverage']:.3f}"
    )
    if args.vertex:
        t = time.perf_counter()
        tv = tx.texture_vertex(V, F, views, defaults(tx.VertexTextureConfig))
        wall = time.perf_counter() - t
        rgb, cov, _ = render_textured(tv, held.K, held.cam_from_world, w, h)
        c = compare(rgb, held.rgb, cov)
        print(
            f"texture=vertex: {wall:.2f} s; re-render PSNR {c['psnr_db']:.2f} dB, SSIM "
            f"{c['ssim']:.3f}"
        )


if __name__ == "__main__":
    main()
