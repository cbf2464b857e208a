"""End to end: ``+experiment=outdoor`` (issue 16) at 160 x 120.

The built-in landscape, its coarse elevation model, depth from it at the phones' poses,
aligned, scored over random pose distortions; haze removal, depth of field and focus
distance from that depth.  What holds already is asserted: the chain runs and writes the
DESIGN.md metric names, and the layered depth of field matches the ray-traced thin-lens image
better than one Gaussian per pixel and above 30 dB.  The alignment's and the focus
estimate's targets hold at 640 x 480 (the preset; ``tests/tasks/test_outdoor.py``), not at
this size: a pixel here is 4 times the angle, the orientation comes out 0.013 rad off and the
in-focus ground spans too few pixels to carry detail."""

from __future__ import annotations

import math

import pytest

from tests.conftest import cli, metrics, needs_data, shared_cache

pytestmark = pytest.mark.slow

SMALL = ["dataset.width=160", "dataset.height=120", "dataset.aperture_samples=16"]
NAMES = (
    "terrain.e_absr",
    "terrain.e_absr_norm",
    "terrain.unaligned.e_absr",
    "terrain.unaligned.e_absr_norm",
    "terrain.dcp.e_absr",
    "terrain.dcp.e_absr_norm",
    "terrain.rotation_error_rad",
    "dehaze.psnr_db",
    "dehaze.dcp.psnr_db",
    "dof.psnr_db",
    "dof.gaussian.psnr_db",
    "focus.rel_error",
)


def test_outdoor_chain_runs_and_its_depth_of_field_matches_the_thin_lens(tmp_path_factory):
    cache = shared_cache(tmp_path_factory)
    run_dir = tmp_path_factory.mktemp("outdoor") / "run"
    cli("+experiment=outdoor", *SMALL, "terrain.trials=6", f"hydra.run.dir={run_dir}",
        f"cache.root={cache}")  # fmt: skip
    m = metrics(run_dir)
    print("\n" + ", ".join(f"{k} {m[k]:.4g}" for k in NAMES))
    for k in NAMES:
        assert k in m and math.isfinite(m[k]), k
    assert m["terrain.trials"] == 6
    assert m["dof.psnr_db"] >= 30.0 and m["dof.psnr_db"] > m["dof.gaussian.psnr_db"]
    for view in ("view_000", "view_001", "view_002"):
        for kind in ("dehaze", "dof", "refocus"):
            assert (run_dir / "enhance" / f"{view}_{kind}.png").stat().st_size > 1000


@needs_data("gsi_dem")
def test_the_real_gsi_tile_through_the_chain(tmp_path_factory):
    cache = shared_cache(tmp_path_factory)
    run_dir = tmp_path_factory.mktemp("outdoor_gsi") / "run"
    size = ["dataset.width=320", "dataset.height=240", "dataset.aperture_samples=8"]
    cli("+experiment=outdoor_gsi", *size, "terrain.trials=9", f"hydra.run.dir={run_dir}",
        f"cache.root={cache}")  # fmt: skip
    m = metrics(run_dir)
    print("\n" + ", ".join(f"{k} {m[k]:.4g}" for k in NAMES[:7]))
    for k in NAMES[:7]:
        assert k in m and math.isfinite(m[k]), k
    # the tile's own relief, seen from 30 m: the model's depth at the given poses is already
    # close, and the alignment brings both E_absr down (measured: 0.046 -> 0.021 absolute,
    # 0.044 -> 0.025 normalised; before the warp kept away from smooth relief the normalised
    # one rose to 0.060)
    assert m["terrain.e_absr"] < 0.8 * m["terrain.unaligned.e_absr"]
    assert m["terrain.e_absr_norm"] < 0.8 * m["terrain.unaligned.e_absr_norm"]
    assert m["terrain.unaligned.e_absr"] < 0.2
