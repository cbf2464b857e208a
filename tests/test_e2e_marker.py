"""End to end: the built-in scene with a printed ChArUco board on the table and no depth camera,
``+experiment=indoor_marker`` (SfM in arbitrary units, plane sweep, fusion, Poisson, measure):
the objects are measured in metres, the scale taken from the marker.  Issue 13's acceptance:
box, cylinder and sphere dimensions within 1 %, area and volume within 2 %, ``units: m``, scale
source "marker"."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from tests.conftest import cli, manifest, metrics, object_errors, shared_cache

pytestmark = [pytest.mark.slow, pytest.mark.full]

OBJECTS = ("box", "cylinder", "sphere")


def _run(tmp: Path, cache: Path, name: str, *args: str):
    run_dir = tmp / name
    t0 = time.perf_counter()
    cli("+experiment=indoor_marker", *args, f"hydra.run.dir={run_dir}", f"cache.root={cache}")
    return run_dir, time.perf_counter() - t0


@pytest.fixture(scope="module")
def marker_run(tmp_path_factory):
    cache = shared_cache(tmp_path_factory)  # the marker scene shares no task with the others
    tmp = tmp_path_factory.mktemp("marker")
    run_dir, seconds = _run(tmp, cache, "first")
    print(
        f"\n+experiment=indoor_marker: {len(manifest(run_dir)['tasks'])} tasks in {seconds:.0f} s"
    )
    return tmp, cache, run_dir


def test_the_scale_comes_from_the_marker(marker_run):
    _, _, run_dir = marker_run
    m = metrics(run_dir)
    meas = json.loads((run_dir / "measurements.json").read_text())
    print(
        f"\nmarker: {m['marker.metres_per_unit']:.6g} m per unit +- "
        f"{100 * m['marker.rel_uncertainty']:.3f} %, error {100 * m['marker.scale_rel_error']:.3f}"
        f" %, {m['marker.points']} corners in {m['marker.views_used']} views, "
        f"{m['marker.reprojection_error_px']:.3f} px"
    )
    assert m["sfm.metric_scale"] == 0  # SfM in arbitrary units, no depth camera
    assert not any(k.startswith(("depth_camera.", "scale.")) for k in m)
    assert meas["units"] == "m" and meas["metric"] is True
    assert meas["scale"]["kind"] == "marker" and "DICT_4X4_50" in meas["scale"]["source"]
    assert m["measure.scale_source.marker"] == 1
    assert m["measure.metres_per_unit"] == m["marker.metres_per_unit"]
    assert m["marker.markers_seen"] == 8 and m["marker.views_used"] >= 6
    assert m["marker.scale_rel_error"] <= 0.002
    assert 0 < m["marker.rel_uncertainty"] <= 0.002
    doc = json.loads((run_dir / "measure" / "marker.json").read_text())
    assert doc["board"]["kind"] == "charuco" and len(doc["points"]) == m["marker.points"]
    assert (run_dir / "ground_truth" / "marker.json").is_file()


def test_objects_are_measured_in_metres_within_tolerance(marker_run):
    m = metrics(marker_run[2])
    rows = object_errors(m, OBJECTS)
    for obj, errs in rows:
        for q in ("dim_x", "dim_y", "dim_z"):
            assert errs[q] <= 0.01, (obj, q, errs[q])
        assert errs["area"] <= 0.02, (obj, errs["area"])
        assert errs["volume"] <= 0.02, (obj, errs["volume"])  # NaN (no volume) fails too


def test_a_marker_value_reruns_the_triangulation_not_the_detections(marker_run):
    tmp, cache, _ = marker_run
    run_dir, _ = _run(tmp, cache, "max_error", "measure.marker_max_error_px=1.0")
    computed = {t["task"] for t in manifest(run_dir)["tasks"] if t["status"] == "computed"}
    assert computed == {"measure.marker", "measure.objects", "measure.metrics"}
