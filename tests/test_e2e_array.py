"""End to end: ``+experiment=array`` (the rectified 5 x 5 camera array, 11 views chosen
adaptively, multi-baseline depth, fusion, Poisson, MRF texture) with its 4 held-out cameras
synthesised from the chosen views' colour and depth (``synthesize=dibr``, then
``synthesize=mpi`` and the rendered depth, each recomputing only the synthesis) and a novel
camera path, at 160 x 120 so that CI can afford it.  At 640 x 480 the preset measured DIBR
31.36 dB / SSIM 0.965 (coverage 0.51), MPI 30.97 dB / 0.959, the textured mesh 31.00 dB;
with all 25 views DIBR 32.71 dB (README)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tasks.core.geometry import camera_center
from tasks.io.colmap_text import read_colmap_text_model
from tests.conftest import cli, manifest, metrics, shared_cache

pytestmark = pytest.mark.slow

SMALL = ["+experiment=array", "dataset.width=160", "dataset.height=120"]
HELD_OUT = ("between_0", "between_1", "outside_0", "outside_1")
SYNTHESIS_TASKS = {
    "synthesize.dibr",
    "synthesize.mpi",
    "synthesize.metrics",
    "synthesize.novel_dibr",
    "synthesize.novel_mpi",
    "synthesize.novel",
    "synthesize.novel_metrics",
}


def _run(tmp: Path, cache: Path, name: str, *args: str) -> Path:
    run_dir = tmp / name
    cli(*SMALL, *args, f"hydra.run.dir={run_dir}", f"cache.root={cache}")
    return run_dir


@pytest.fixture(scope="module")
def array_runs(tmp_path_factory):
    cache = shared_cache(tmp_path_factory)
    tmp = tmp_path_factory.mktemp("array")
    return tmp, cache, _run(tmp, cache, "dibr")


def test_dibr_of_the_held_out_cameras_beats_the_textured_mesh(array_runs):
    _, _, run_dir = array_runs
    m = metrics(run_dir)
    print(
        f"\narray 160x120, dibr: {m['synth.psnr_db']:.2f} dB SSIM {m['synth.ssim']:.3f} "
        f"coverage {m['synth.coverage']:.3f}, {m['synth.seconds']:.3f} s per view; mesh "
        f"{m['heldout.psnr_db']:.2f} dB SSIM {m['heldout.ssim']:.3f}"
    )
    assert m["synth.views"] == 4 and m["heldout.views"] == 4
    # the adaptive choice: the corners first, then 7 more of the 25
    chosen = json.loads((run_dir / "views" / "choice.json").read_text())["chosen"]
    corners = {"grid_r0_c0", "grid_r0_c4", "grid_r4_c0", "grid_r4_c4"}
    assert set(chosen[:4]) == corners and len(set(chosen)) == 11 == m["views.selected"]
    for v in HELD_OUT:
        assert (run_dir / "synthesize" / f"{v}.png").is_file()
        assert m[f"synth.{v}.psnr_db"] > 25.5  # measured 26.7 to 29.9
    # measured 28.23 dB, SSIM 0.942, coverage 0.543 (the depth is clipped to the table's box)
    assert m["synth.psnr_db"] >= 27.5 and m["synth.ssim"] >= 0.93
    assert 0.45 <= m["synth.coverage"] <= 0.7
    assert m["synth.psnr_db"] > m["heldout.psnr_db"] + 0.5  # the mesh: 26.86 dB


def test_mpi_and_rendered_depth_recompute_only_the_synthesis(array_runs):
    tmp, cache, _ = array_runs
    runs = {
        "mpi": _run(tmp, cache, "mpi", "synthesize=mpi"),
        "dibr_gt": _run(tmp, cache, "dibr_gt", "synthesize.depth=ground_truth"),
        "mpi_gt": _run(tmp, cache, "mpi_gt", "synthesize=mpi", "synthesize.depth=ground_truth"),
    }
    m = {k: metrics(d) for k, d in runs.items()}
    for k, d in runs.items():
        computed = {t["task"] for t in manifest(d)["tasks"] if t["status"] == "computed"}
        assert computed <= SYNTHESIS_TASKS, k
        print(
            f"\narray 160x120, {k}: {m[k]['synth.psnr_db']:.2f} dB SSIM {m[k]['synth.ssim']:.3f}"
            f" coverage {m[k]['synth.coverage']:.3f}"
        )
    # measured: mpi 28.06 dB / 0.940 / 0.552; rendered depth: dibr 32.99 dB / 0.971 / 0.979,
    # mpi 33.04 dB / 0.973 / 0.985
    assert m["mpi"]["synth.psnr_db"] >= 27.5 and m["mpi"]["synth.ssim"] >= 0.93
    for k in ("dibr_gt", "mpi_gt"):
        assert m[k]["synth.psnr_db"] >= 32.0 and m[k]["synth.ssim"] >= 0.95
        assert m[k]["synth.coverage"] >= 0.9


def test_the_novel_path_renders_cameras_no_view_was_taken_from(array_runs):
    """The preset's novel path (synthesize.novel_path): along the grid's diagonal, then 15 cm
    forward of the centre camera; 24 frames, their cameras on that path."""
    _, _, run_dir = array_runs
    m = metrics(run_dir)
    doc = json.loads((run_dir / "synthesize" / "novel.json").read_text())
    frames = doc["frames"]
    assert m["synth.novel.frames"] == len(frames) == 24
    with Image.open(run_dir / "synthesize" / "novel.gif") as gif:
        assert gif.n_frames == 24
    for f in frames:
        assert (run_dir / f["file"]).is_file()
    poses = {n: c[1] for n, c in read_colmap_text_model(run_dir / "sparse").items()}
    centre = [camera_center(np.asarray(f["cam_from_world"])) for f in frames]
    np.testing.assert_allclose(centre[0], camera_center(poses["grid_r0_c0"]), atol=1e-6)
    mid = poses["grid_r2_c2"]
    forward = camera_center(mid) + 0.15 * mid[2, :3]  # the optical axis: R's third row
    np.testing.assert_allclose(centre[-1], forward, atol=1e-6)
    # uniform in distance along the path: every step one 23rd of its length, but the one
    # that cuts the corner at grid_r4_c4
    corner = camera_center(poses["grid_r4_c4"])
    length = np.linalg.norm(corner - centre[0]) + np.linalg.norm(forward - corner)
    steps = np.linalg.norm(np.diff(centre, axis=0), axis=1)
    assert np.sum(np.isclose(steps, length / 23, rtol=1e-5)) == 22 and steps.max() < length / 22
    # measured at 160x120: coverage 0.56, at least 0.50 (the depth maps hold the table box)
    print(
        f"\narray 160x120, novel path: coverage {m['synth.novel.coverage']:.3f} (least "
        f"{m['synth.novel.min_coverage']:.3f}), {m['synth.novel.seconds']:.3f} s per frame"
    )
    assert m["synth.novel.min_coverage"] > 0.3
