"""End to end: the next frame predicted (issue 15), as a user runs it.

``+experiment=dynamic`` at its full size (640 x 480, 14 frames at 20 fps: a box slides, a ball
rolls, a cylinder turns, the camera moves): with ground-truth depth the prediction reaches the
published simulated-data figures (30.6 dB, SSIM 0.93) averaged over the sequence, and beats
the static warp by 3 dB on the moving objects' pixels.  The margins below are for machine
differences (float order, library builds), not for the method.  And the real static sequence
``livingroom1_micro`` with its depth camera and estimated trajectory: the prediction far ahead
of repeating the last frame, and ahead of the static warp on most frames: nothing there moves,
and f(n-2)'s colour, mixed in where both frames see one surface, averages resampling errors."""

from __future__ import annotations

import math

import pytest

from tests.conftest import DATA, cli, metrics, needs_data

pytestmark = pytest.mark.slow

NAMES = ["psnr_db", "ssim", "rmse"]


def test_the_dynamic_preset_predicts_the_next_frames_past_the_published_figures(tmp_path):
    run_dir = tmp_path / "run"
    cli("+experiment=dynamic", f"hydra.run.dir={run_dir}", f"cache.root={tmp_path / 'cache'}")
    m = metrics(run_dir)
    for prefix in ("future.", "future.moving.", "future.hold.", "future.static.",
                   "future.hold.moving.", "future.static.moving."):  # fmt: skip
        for k in NAMES:
            assert math.isfinite(m[prefix + k]), prefix + k
    print(
        f"\nprediction {m['future.psnr_db']:.2f} dB SSIM {m['future.ssim']:.3f}; moving pixels "
        f"{m['future.moving.psnr_db']:.2f} against the static warp's "
        f"{m['future.static.moving.psnr_db']:.2f}; hold {m['future.hold.psnr_db']:.2f}, static "
        f"{m['future.static.psnr_db']:.2f} dB; {m['future.segments']:.2f} segments per frame"
    )
    assert m["future.frames"] == 11  # frames 3..13, each from n - 2 and n
    assert m["future.psnr_db"] >= 30.45  # published 30.6 (measured here 31.45)
    assert m["future.ssim"] >= 0.925  # published 0.93 (measured 0.967)
    assert m["future.moving.psnr_db"] >= m["future.static.moving.psnr_db"] + 3.0
    assert m["future.psnr_db"] > m["future.static.psnr_db"] > m["future.hold.psnr_db"]
    # the three moving objects are found as about three segments per frame, not dozens
    assert 2.0 <= m["future.segments"] <= 4.5
    assert (run_dir / "future" / "psnr.png").stat().st_size > 10_000
    assert (run_dir / "future" / "frame_013.png").stat().st_size > 100_000


@needs_data("livingroom1_micro")
def test_livingroom_prediction_is_ahead_of_hold_and_of_the_static_warp(tmp_path):
    run_dir = tmp_path / "run"
    cli(
        "dataset=rgbd", f"dataset.path={DATA / 'livingroom1_micro'}", "~sfm", "future=mpi",
        "future.depth=depth_camera", "dataset.limit=12", "dataset.fx=525", "dataset.fy=525",
        "dataset.cx=319.5", "dataset.cy=239.5", f"hydra.run.dir={run_dir}",
        f"cache.root={tmp_path / 'cache'}",
    )  # fmt: skip
    m = metrics(run_dir)
    print(
        f"\nlivingroom: prediction {m['future.psnr_db']:.2f} dB, static warp "
        f"{m['future.static.psnr_db']:.2f}, hold {m['future.hold.psnr_db']:.2f}"
    )
    assert m["future.frames"] == 9
    assert "future.moving.psnr_db" not in m  # nothing is known to move there
    # nothing moves, and the prediction finds (almost) nothing moving: it is the static warp,
    # f(n-2) filling what f(n) does not see and mixed in where the two agree (future.blend;
    # measured: 1 false segment in 9 frames; 34.17 against 34.09 dB, hold 24.76; without the
    # blend 34.09 against 34.09)
    assert m["future.segments"] <= 0.25
    assert m["future.psnr_db"] > m["future.hold.psnr_db"] + 5.0
    assert m["future.psnr_db"] > m["future.static.psnr_db"] + 0.03
    frames = [k[: -len(".static.psnr_db")] for k in m if k.endswith(".static.psnr_db")]
    frames = [f for f in frames if f != "future"]
    ahead = sum(m[f"{f}.psnr_db"] > m[f"{f}.static.psnr_db"] for f in frames)
    assert len(frames) == 9 and ahead >= 7, ahead
