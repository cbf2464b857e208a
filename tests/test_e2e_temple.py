"""End to end on real photos: the Middlebury temple ring with its known (metric) cameras.

One chain, ``+experiment=temple`` (the photos preset with the data set's bounding box): 5 of
the 47 views held out, plane-sweep depth maps of the other 42 inside the README's box,
fusion, Poisson at the depth and face count chosen from the cloud, measurement in metres,
blended MRF texture, and the held-out views rendered and compared with their photos; then
the texture alone varied (``texture=vertex``, ``texture.smoothness=0``), which recomputes
only the texture and the held-out comparison.  Issue 13's held-out figure (the photos
preset, SfM moved onto the given cameras) is checked on that chain; the preset with its
automatic region of interest is measured by benchmarks/photos_quality.py.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from tests.conftest import cli, manifest, metrics, needs_data, shared_cache
from tests.tasks.test_fuse import TEMPLE_BOX, _temple_cloud

pytestmark = [pytest.mark.slow, pytest.mark.full, needs_data("temple_ring")]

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


def test_photos_preset_with_the_readme_box_reaches_23_db_held_out(temple):
    """Issue 13's held-out figure.  ``+experiment=temple`` is the photos preset with the data
    set's box as the region of interest; the preset with its automatic region (``views.roi=
    auto``: 23.53 dB, benchmarks/photos_quality.py) is not rerun here, a second 42-view chain
    that would cost CI about five minutes."""
    _, _, run_dir = temple
    m = metrics(run_dir)
    print(
        f"\nphotos preset with the box, temple, 5 held out: {m['heldout.psnr_mesh']:.2f} dB "
        f"over the mesh's pixels (SSIM {m['heldout.ssim_mesh']:.3f}, coverage "
        f"{m['heldout.mesh_coverage']:.3f});"
        f" textured pixels {m['heldout.psnr']:.2f} dB; {m['mesh.faces']:.0f} faces"
    )
    assert m["heldout.views"] == 5 and m["sfm.registered_views"] == 47
    # issue 13: at least 23.0 dB over the mesh's pixels (machines differ by about 0.15 dB)
    assert m["heldout.psnr_mesh"] >= 22.85
    assert m["heldout.mesh_coverage"] > 0.2
    # SfM moved onto the given cameras (sfm.given_poses=align): their frame, metres
    assert m["sfm.camera_center_rmse_rel"] < 0.01
    meas = json.loads((run_dir / "measurements.json").read_text())
    assert meas["units"] == "m" and meas["metric"] is True
