"""End to end on real photos from ../shared/data, and bad input in a folder of photos."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.conftest import DATA, cli, manifest, metrics, needs_data, shared_cache, statuses

pytestmark = pytest.mark.slow

TEMPLE_BOX = (
    np.array([-0.023121, -0.038009, -0.091940]),
    np.array([0.078626, 0.121636, -0.017395]),
)


def _points(run_dir: Path) -> np.ndarray:
    rows = [
        ln.split()[1:4]
        for ln in (run_dir / "sparse" / "points3D.txt").read_text().splitlines()
        if ln and not ln.startswith("#")
    ]
    return np.array(rows, dtype=np.float64)


@needs_data("sceaux_castle")
def test_sceaux_registers_all_11(tmp_path):
    run_dir = tmp_path / "run"
    cli("+experiment=sceaux", f"hydra.run.dir={run_dir}", f"cache.root={tmp_path / 'cache'}")
    m = metrics(run_dir)
    assert m["sfm.registered_views"] == 11 and m["sfm.total_views"] == 11
    assert m["sfm.mean_reprojection_error_px"] < 1.5
    # the calibration from K.txt was held fixed; the text model has COLMAP's +0.5 pixel centres
    cams = (run_dir / "sparse" / "cameras.txt").read_text().splitlines()
    cam = [ln.split() for ln in cams if ln and not ln.startswith("#")][0]
    assert cam[1] == "PINHOLE" and cam[2:4] == ["2832", "2128"]
    assert [float(v) for v in cam[4:8]] == pytest.approx([2905.88, 2905.88, 1416.5, 1064.5])


@needs_data("temple_ring")
def test_temple_known_poses_uses_all_views_and_a_moved_folder_stays_cached(
    tmp_path, tmp_path_factory
):
    """All 47 views registered, points in the README's box; then the data folder is moved
    and renamed: the same command on it computes nothing (keys hold contents, not paths).
    The cache is the e2e modules' shared one: SfM of ../shared/data/temple_ring computed there
    by other tests is this copy's too."""
    first = tmp_path / "a" / "temple_ring"
    shutil.copytree(DATA / "temple_ring", first)
    common = [
        "+experiment=temple_known_poses",
        "~views",  # SfM only: the dense stages have their own tests and take no paths
        "~densify",
        "~fuse",
        f"cache.root={shared_cache(tmp_path_factory)}",
    ]
    run_dir = tmp_path / "run"
    cli(*common, f"dataset.path={first}", f"hydra.run.dir={run_dir}")
    m = metrics(run_dir)
    assert m["sfm.registered_views"] == 47 and m["sfm.total_views"] == 47
    assert m["sfm.mean_reprojection_error_px"] < 1.0
    assert m["sfm.camera_center_rmse_rel"] < 1e-6  # the given poses, held as given
    pts = _points(run_dir)
    lo, hi = TEMPLE_BOX
    inside = np.all((pts >= lo - 0.01) & (pts <= hi + 0.01), axis=1).mean()
    assert len(pts) > 3000 and inside >= 0.95, (len(pts), inside)

    moved = tmp_path / "elsewhere" / "my temple copy"
    moved.parent.mkdir()
    first.rename(moved)
    cli(*common, f"dataset.path={moved}", f"hydra.run.dir={tmp_path / 'run2'}")
    st = statuses(manifest(tmp_path / "run2"))
    assert set(st.values()) == {"cached"}, {k: v for k, v in st.items() if v != "cached"}
    assert metrics(tmp_path / "run2") == m


def _temple_folder(tmp: Path, n: int = 5) -> Path:
    src = DATA / "temple_ring"
    folder = tmp / "photos"
    folder.mkdir()
    lines = (src / "templeR_par.txt").read_text().split("\n")[1 : n + 1]
    for ln in lines:
        shutil.copy(src / ln.split()[0], folder)
    (folder / "templeR_par.txt").write_text(f"{n}\n" + "\n".join(lines) + "\n")
    return folder


@needs_data("temple_ring")
def test_bad_files_among_photos_are_skipped_with_a_warning(tmp_path):
    folder = _temple_folder(tmp_path)
    good = sorted(folder.glob("*.png"))[0]
    data = good.read_bytes()
    (folder / "cut.png").write_bytes(data[: len(data) // 3])  # a corrupt (truncated) image
    (folder / "empty.jpg").write_bytes(b"")  # a zero-byte file
    (folder / "notes.txt").write_text("camera: gantry\n")  # not an image at all
    # give the two broken files a pose line so that only their pixels are wrong
    par = (folder / "templeR_par.txt").read_text().splitlines()
    fake = [par[1].replace(good.name, name, 1) for name in ("cut.png", "empty.jpg")]
    (folder / "templeR_par.txt").write_text("\n".join([str(len(par) + 1), *par[1:], *fake]) + "\n")
    run_dir = tmp_path / "run"
    proc = cli(
        "dataset=folder",
        f"dataset.path={folder}",
        "sfm=known_poses",
        f"hydra.run.dir={run_dir}",
        f"cache.root={tmp_path / 'cache'}",
    )
    err = proc.stdout
    assert "notes.txt: not an image" in err
    assert "empty.jpg: empty file (0 bytes)" in err
    assert "cut.png: corrupt image" in err
    assert "Traceback" not in err
    assert metrics(run_dir)["sfm.registered_views"] == 5


@needs_data("temple_ring")
def test_too_few_images_and_mixed_sizes_fail_clearly_and_keep_the_cache(tmp_path):
    folder = _temple_folder(tmp_path, n=3)
    cache = tmp_path / "cache"
    cli(
        "dataset=folder",
        f"dataset.path={folder}",
        "sfm=known_poses",
        f"hydra.run.dir={tmp_path / 'ok'}",
        f"cache.root={cache}",
    )
    results_before = sorted(p.name for p in (cache / "results").rglob("*.zarr"))

    # one image of another size in the single camera group
    first = sorted(folder.glob("*.png"))[0]
    Image.open(first).resize((320, 240)).save(first)
    proc = cli(
        "dataset=folder",
        f"dataset.path={folder}",
        "sfm=known_poses",
        f"hydra.run.dir={tmp_path / 'sizes'}",
        f"cache.root={cache}",
        check=False,
    )
    assert proc.returncode == 1
    assert f"{first.name} is 320x240" in proc.stdout and "Traceback" not in proc.stdout
    # the poses file gives all views one camera: the message names it and what to do
    assert "templeR_par.txt gives them one camera" in proc.stdout
    assert "dataset.calibration=null and dataset.poses=null" in proc.stdout

    # two usable images: the third is emptied
    first.write_bytes(b"")
    proc = cli(
        "dataset=folder",
        f"dataset.path={folder}",
        "sfm=known_poses",
        f"hydra.run.dir={tmp_path / 'few'}",
        f"cache.root={cache}",
        check=False,
    )
    assert proc.returncode == 1
    assert "only 2 usable image(s), at least 3 are needed" in proc.stdout
    assert f"{first.name}: empty file" in proc.stdout

    # a folder with fewer than 3 image files at all is refused before any work
    (folder / "templeR0002.png").unlink()
    proc = cli(
        "dataset=folder",
        f"dataset.path={folder}",
        f"hydra.run.dir={tmp_path / 'two'}",
        f"cache.root={cache}",
        check=False,
    )
    assert proc.returncode == 1 and "2 image file(s) found, at least 3" in proc.stdout

    results_after = sorted(p.name for p in (cache / "results").rglob("*.zarr"))
    assert set(results_before) <= set(results_after), "a failed run lost cached results"
    assert not list((cache / "tmp").iterdir())
    assert set(statuses(manifest(tmp_path / "ok")).values()) == {"computed"}
