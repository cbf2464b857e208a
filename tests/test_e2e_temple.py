"""End to end on real photos: the Middlebury temple ring with its known (metric) cameras.

One chain, ``+experiment=temple``: 5 of the 47 views held out, plane-sweep depth maps of the
other 42 inside the README's bounding box, fusion, Poisson (octree depth 8, decimated to 25k
faces), measurement in metres, MRF texture, and the held-out views rendered and compared with
their photos; then the texture alone varied (``texture=vertex``, ``texture.smoothness=0``),
which recomputes only the texture and the held-out comparison.  Why depth 8 and 25k faces:
conf/experiment/temple.yaml and benchmarks/texture_mesh_resolution.py.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from tests.conftest import cli, manifest, metrics, needs_data, shared_cache
from tests.tasks.test_fuse import TEMPLE_BOX, _temple_cloud

pytestmark = [pytest.mark.slow, needs_data("temple_ring")]

CHAIN = ["+experiment=temple"]  # conf/experiment/temple.yaml


def _run(tmp, cache, name, *args):
    run_dir = tmp / name
    t0 = time.perf_counter()
    cli(*CHAIN, *args, f"hydra.run.dir={run_dir}", f"cache.root={cache}", timeout=2400)
    return run_dir, time.perf_counter() - t0


@pytest.fixture(scope="module")
def temple(tmp_path_factory):
    cache = shared_cache(tmp_path_factory)
    tmp = tmp_path_factory.mktemp("temple")
    run_dir, seconds = _run(tmp, cache, "mrf")
    print(f"\ntemple chain: {seconds:.0f} s")
    return tmp, cache, run_dir


def test_points_lie_in_the_box_and_held_out_views_are_not_used(temple):
    _, _, run_dir = temple
    X = _temple_cloud(run_dir)
    lo, hi = TEMPLE_BOX
    assert np.all((X >= lo - 1e-6) & (X <= hi + 1e-6), axis=1).mean() >= 0.99
    names = [t["name"] for t in manifest(run_dir)["tasks"]]
    assert sum(n.startswith("densify.depth[") for n in names) == 42
    assert sum(n.startswith("heldout.view[") for n in names) == 5


def test_temple_extents_within_3_percent_of_the_readme_box(temple):
    _, _, run_dir = temple
    meas = json.loads((run_dir / "measurements.json").read_text())
    assert meas["units"] == "m" and meas["metric"] is True
    biggest = max(meas["objects"], key=lambda o: o["vertices"])
    extents = np.asarray(biggest["aabb_scene"], float)
    truth = TEMPLE_BOX[1] - TEMPLE_BOX[0]
    rel = np.abs(extents / truth - 1)
    print(f"\ntemple extents {np.round(extents, 4)} m vs {np.round(truth, 4)}: {np.round(rel, 4)}")
    assert np.all(rel <= 0.03), rel


def test_mrf_beats_vertex_colours_and_smoothness_shortens_seams(temple):
    tmp, cache, run_dir = temple
    mrf = metrics(run_dir)
    vertex_dir, _ = _run(tmp, cache, "vertex", "texture=vertex")
    flat_dir, _ = _run(tmp, cache, "flat", "texture.smoothness=0")
    for d in (vertex_dir, flat_dir):
        computed = {t["task"] for t in manifest(d)["tasks"] if t["status"] == "computed"}
        assert computed <= {"texture.mesh", "texture.metrics", "heldout.view", "heldout.metrics"}
    vertex, flat = metrics(vertex_dir), metrics(flat_dir)
    for name, m in (("mrf", mrf), ("vertex", vertex), ("smoothness 0", flat)):
        print(
            f"\ntemple 5 held out, {name}: {m['heldout.psnr']:.2f} dB SSIM {m['heldout.ssim']:.3f}"
            f" (coverage {m['heldout.coverage']:.3f}); all mesh pixels {m['heldout.psnr_mesh']:.2f}"
            f" dB SSIM {m['heldout.ssim_mesh']:.3f}; seams {m.get('texture.seam_edges', '-')}"
        )
    assert mrf["heldout.views"] == 5 and mrf["heldout.coverage"] > 0.02
    # MRF beats vertex colours, on its textured pixels and on the pixels both share (the mesh's)
    assert mrf["heldout.psnr"] > vertex["heldout.psnr"] + 0.3
    assert mrf["heldout.psnr_mesh"] > vertex["heldout.psnr_mesh"] + 0.3
    assert mrf["heldout.ssim"] > vertex["heldout.ssim"]
    # ... and the smoothness term shortens the seams at <= 0.3 dB PSNR
    assert mrf["texture.seam_edges"] < 0.5 * flat["texture.seam_edges"]
    assert mrf["heldout.psnr"] >= flat["heldout.psnr"] - 0.3
    assert mrf["heldout.psnr_mesh"] >= flat["heldout.psnr_mesh"] - 0.3
