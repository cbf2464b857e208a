"""End to end: ``+experiment=array`` (the rectified 5 x 5 camera array, multi-baseline depth,
fusion, Poisson, MRF texture) with its 4 held-out cameras synthesised from the grid views'
colour and depth (``synthesize=dibr``, then ``synthesize=mpi`` and the rendered depth, each
recomputing only the synthesis), at 160 x 120 so that CI can afford it.  At 640 x 480 the
preset measured DIBR 31.2 dB / SSIM 0.959 (coverage 0.54), MPI 31.0 dB / 0.955, the
textured mesh 27.6 dB (README); here 30.3 dB, 30.3 dB and 27.5 dB."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.conftest import cli, manifest, metrics, shared_cache

pytestmark = pytest.mark.slow

SMALL = ["+experiment=array", "dataset.width=160", "dataset.height=120"]
HELD_OUT = ("between_0", "between_1", "outside_0", "outside_1")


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
    for v in HELD_OUT:
        assert (run_dir / "synthesize" / f"{v}.png").is_file()
        assert m[f"synth.{v}.psnr_db"] > 27.0
    # measured 30.34 dB, SSIM 0.966, coverage 0.535 (the depth is clipped to the table's box)
    assert m["synth.psnr_db"] >= 29.5 and m["synth.ssim"] >= 0.93
    assert 0.45 <= m["synth.coverage"] <= 0.7
    assert m["synth.psnr_db"] > m["heldout.psnr_db"] + 1.5  # the mesh: 27.50 dB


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
        assert computed <= {"synthesize.dibr", "synthesize.mpi", "synthesize.metrics"}, k
        print(
            f"\narray 160x120, {k}: {m[k]['synth.psnr_db']:.2f} dB SSIM {m[k]['synth.ssim']:.3f}"
            f" coverage {m[k]['synth.coverage']:.3f}"
        )
    # measured: mpi 30.33 dB / 0.964 / 0.566; rendered depth: dibr 33.26 dB / 0.972 / 0.960,
    # mpi 33.04 dB / 0.973 / 0.985
    assert m["mpi"]["synth.psnr_db"] >= 29.5 and m["mpi"]["synth.ssim"] >= 0.93
    for k in ("dibr_gt", "mpi_gt"):
        assert m[k]["synth.psnr_db"] >= 32.0 and m[k]["synth.ssim"] >= 0.95
        assert m[k]["synth.coverage"] >= 0.9
