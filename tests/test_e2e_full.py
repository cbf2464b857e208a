"""End to end: the README's main job, ``+experiment=indoor``, through every stage.

One run of the preset (SfM in arbitrary units, 4 views held out, plane sweep, depth camera,
hybrid fusion, Poisson, measurement, MRF texture, held-out evaluation) on a cache shared with
the other end-to-end modules, then small variations of it that must recompute only what they
touch.  The acceptance numbers of issues 4, 5 and 6 on the built-in scene are checked here.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from tests.conftest import cli, manifest, metrics, object_errors, shared_cache, statuses
from tests.engine.test_report import assert_page_ok, resolved_images

pytestmark = pytest.mark.slow

OBJECTS = ("box", "cylinder", "sphere")


def _run(tmp: Path, cache: Path, name: str, *args: str):
    run_dir = tmp / name
    t0 = time.perf_counter()
    proc = cli("+experiment=indoor", *args, f"hydra.run.dir={run_dir}", f"cache.root={cache}")
    return run_dir, proc, time.perf_counter() - t0


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    cache = shared_cache(tmp_path_factory)  # shared with the other e2e modules
    tmp = tmp_path_factory.mktemp("full")
    run_dir, proc, seconds = _run(tmp, cache, "first")
    print(f"\n+experiment=indoor: {len(manifest(run_dir)['tasks'])} tasks in {seconds:.0f} s")
    return tmp, cache, run_dir


def _computed(run_dir: Path) -> set[str]:
    return {t["task"] for t in manifest(run_dir)["tasks"] if t["status"] == "computed"}


def test_run_folder_has_every_stage_output(full):
    _, _, run_dir = full
    man = manifest(run_dir)
    for rel in (
        "dense.ply",
        "mesh.ply",
        "measurements.json",
        "measure/objects.png",
        "textured/mesh.obj",
        "textured/mesh.mtl",
        "textured/mesh.glb",
        "report.html",
        "metrics.json",
    ):
        assert (run_dir / rel).is_file(), rel
    assert man["exports"]["report"] == "report.html"
    assert len(list((run_dir / "heldout").glob("*.png"))) == 4
    st = statuses(man)
    assert sum(n.startswith("heldout.view[") for n in st) == 4


def test_hybrid_fills_the_textureless_block_without_hurting_the_textured_objects(full):
    m = metrics(full[2])
    print(
        f"\nblock completeness {m['dense.block.completeness']:.3f} "
        f"(MVS alone {m['dense.mvs_only.block.completeness']:.3f}); textured accuracy "
        f"{1000 * m['dense.textured.accuracy_median_m']:.3f} mm "
        f"(MVS alone {1000 * m['dense.mvs_only.textured.accuracy_median_m']:.3f} mm)"
    )
    assert m["dense.block.completeness"] >= 0.9
    assert m["dense.mvs_only.block.completeness"] < 0.7  # what the depth camera adds
    acc, acc_mvs = (
        m["dense.textured.accuracy_median_m"],
        m["dense.mvs_only.textured.accuracy_median_m"],
    )
    assert acc <= 1.1 * acc_mvs
    assert m["dense.mvs_only.textured.fscore"] >= 0.85
    assert 0 < m["dense.source.depth_camera"] < 0.2


def test_depth_camera_gives_the_arbitrary_sfm_its_metric_scale(full):
    m = metrics(full[2])
    assert m["sfm.metric_scale"] == 0
    assert m["scale.rel_error"] <= 0.01


def test_objects_are_measured_in_metres_within_tolerance(full):
    _, _, run_dir = full
    m = metrics(run_dir)
    meas = json.loads((run_dir / "measurements.json").read_text())
    assert meas["units"] == "m" and meas["metric"] is True
    rows = object_errors(m, (*OBJECTS, "block"))
    for obj, errs in rows:
        dim_tol, tol = (0.03, 0.03) if obj == "block" else (0.01, 0.02)
        for q in ("dim_x", "dim_y", "dim_z"):
            assert errs[q] <= dim_tol, (obj, q, errs[q])
        assert errs["area"] <= tol, (obj, errs["area"])
        assert errs["volume"] <= tol, (obj, errs["volume"])  # NaN (no volume) fails too


def test_mrf_texture_at_held_out_views(full):
    tmp, cache, run_dir = full
    m = metrics(run_dir)
    vertex_dir, _, _ = _run(tmp, cache, "vertex", "texture=vertex")
    assert _computed(vertex_dir) <= {
        "texture.mesh",
        "texture.metrics",
        "heldout.view",
        "heldout.metrics",
    }
    v = metrics(vertex_dir)
    print(
        f"\nheld out: MRF {m['heldout.psnr']:.2f} dB SSIM {m['heldout.ssim']:.3f}, vertex "
        f"{v['heldout.psnr']:.2f} dB SSIM {v['heldout.ssim']:.3f}, coverage "
        f"{m['heldout.coverage']:.3f}; all mesh pixels MRF {m['heldout.psnr_mesh']:.2f} dB, "
        f"vertex {v['heldout.psnr_mesh']:.2f} dB"
    )
    assert m["heldout.views"] == 4 and m["heldout.coverage"] > 0.3
    assert m["heldout.psnr"] >= 28.0
    assert m["heldout.psnr"] >= v["heldout.psnr"] + 1.5
    assert m["heldout.psnr_mesh"] >= v["heldout.psnr_mesh"] + 1.5  # the same pixels for both
    assert m["heldout.ssim"] > v["heldout.ssim"]


def test_textured_mesh_opens_in_trimesh_and_meshlab_with_its_texture(full):
    import pymeshlab
    import trimesh

    run_dir = full[2]
    scene = trimesh.load(str(run_dir / "textured" / "mesh.glb"))
    (geom,) = scene.geometry.values()
    assert isinstance(geom.visual, trimesh.visual.TextureVisuals)
    assert geom.visual.material.baseColorTexture.size[0] > 64
    assert len(geom.faces) == metrics(run_dir)["mesh.faces"]
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(run_dir / "textured" / "mesh.obj"))
    assert ms.current_mesh().texture_number() == 1
    assert ms.current_mesh().has_wedge_tex_coord()


def test_report_opens_in_headless_chromium(full, browser):
    run_dir = full[2]
    images = resolved_images(run_dir / "report.html")
    for rel in ("measure/objects.png", "sparse_points.png"):
        assert (run_dir / rel).resolve() in images, rel
    assert any(p.parent.name == "heldout" for p in images)
    assert any(p.parent.name == "mesh_views" for p in images)
    assert_page_ok(browser, run_dir / "report.html", len(images))


def test_measure_value_reruns_only_measure(full):
    tmp, cache, _ = full
    run_dir, _, _ = _run(tmp, cache, "measure_change", "measure.extent_trim=0.006")
    assert _computed(run_dir) == {"measure.objects", "measure.metrics"}


def test_mesh_value_reruns_mesh_and_what_follows(full):
    tmp, cache, _ = full
    run_dir, _, _ = _run(tmp, cache, "mesh_change", "mesh.depth=8")
    computed = _computed(run_dir)
    assert {"mesh.poisson", "measure.objects", "texture.mesh", "heldout.metrics"} <= computed
    assert not any(t.startswith(("sfm.", "densify.", "fuse.", "depth_camera.")) for t in computed)


def test_without_a_scale_source_measurements_make_no_metric_claim(full):
    tmp, cache, _ = full
    run_dir, _, _ = _run(
        tmp, cache, "arbitrary", "~depth_camera", "fuse=depth", "~texture", "~evaluate"
    )
    meas = json.loads((run_dir / "measurements.json").read_text())
    assert meas["units"] == "arbitrary units" and meas["metric"] is False
    assert meas.get("how_to_fix")
    assert not any(k.endswith(".rel_error") for k in metrics(run_dir) if k.startswith("measure."))
