"""ingest and dataset=folder on tiny files with known problems."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from PIL import Image

from tasks.artifacts import DatasetMeta, InputError
from tasks.dataset import list_images, read_folder_meta
from tasks.ingest import decode_image, ingest_file, summarize


def _photo(path, w=64, h=48, seed=0):
    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(path, quality=95)
    return path


def _meta(names, groups=None):
    n = len(names)
    return DatasetMeta(
        names=names,
        width=[None] * n,
        height=[None] * n,
        camera_group=groups or ["default"] * n,
        K=np.full((n, 3, 3), np.nan),
        cam_from_world=np.full((n, 3, 4), np.nan),
        source="photos",
    )


def test_decode_good_and_bad_files(tmp_path):
    good = _photo(tmp_path / "a.jpg")
    assert decode_image(good).shape == (48, 64, 3)
    (tmp_path / "empty.jpg").write_bytes(b"")
    with pytest.raises(InputError, match=r"empty.jpg: empty file \(0 bytes\)"):
        decode_image(tmp_path / "empty.jpg")
    (tmp_path / "text.jpg").write_text("not an image at all")
    with pytest.raises(InputError, match="text.jpg: not a decodable image"):
        decode_image(tmp_path / "text.jpg")
    data = good.read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="cut.jpg: corrupt image"):
        decode_image(tmp_path / "cut.jpg")


def test_ingest_file_skips_unusable_with_warning(tmp_path, caplog):
    (tmp_path / "bad.jpg").write_bytes(b"\xff\xd8\xff\xe0garbage")
    with caplog.at_level(logging.WARNING):
        art = ingest_file({"name": "bad", "camera_group": "default"}, str(tmp_path / "bad.jpg"))
    assert not art.ok and "bad.jpg" in art.problem
    assert "bad.jpg" in caplog.text


def test_downscale_scales_intrinsics_with_pixel_centres(tmp_path):
    names = []
    images = []
    for i in range(3):
        p = _photo(tmp_path / f"im{i}.png", w=200, h=100, seed=i)
        images.append(
            ingest_file({"name": f"im{i}", "camera_group": "default", "max_size": 100}, str(p))
        )
        names.append(f"im{i}")
    meta = _meta(names)
    meta.K[:] = np.array([[200.0, 0, 99.5], [0, 200.0, 49.5], [0, 0, 1]])
    out = summarize({"min_images": 3}, meta, images)
    assert out.width == [100] * 3 and out.height == [50] * 3
    # The image centre stays the image centre: (99.5 + 0.5) * 0.5 - 0.5 = 49.5.
    np.testing.assert_allclose(out.K[0], [[100.0, 0, 49.5], [0, 100.0, 24.5], [0, 0, 1]])


def test_summary_rejects_too_few_and_mixed_sizes(tmp_path):
    imgs = [
        ingest_file(
            {"name": f"i{k}", "camera_group": "default"}, str(_photo(tmp_path / f"i{k}.jpg"))
        )
        for k in range(2)
    ]
    (tmp_path / "z.jpg").write_bytes(b"")
    imgs.append(ingest_file({"name": "z", "camera_group": "default"}, str(tmp_path / "z.jpg")))
    with pytest.raises(InputError, match=r"only 2 usable image\(s\).*z.jpg: empty file"):
        summarize({"min_images": 3}, _meta(["i0", "i1", "z"]), imgs)
    imgs[2] = ingest_file(
        {"name": "z", "camera_group": "default"}, str(_photo(tmp_path / "big.jpg", w=80, h=60))
    )
    with pytest.raises(InputError, match=r"different sizes.*big.jpg is 80x60"):
        summarize({"min_images": 3}, _meta(["i0", "i1", "z"]), imgs)
    # One camera per image: sizes may differ.
    for im in imgs:
        im.camera_group = im.name
    out = summarize({"min_images": 3}, _meta(["i0", "i1", "z"], ["i0", "i1", "z"]), imgs)
    assert out.width == [64, 64, 80]


def test_list_images_skips_other_files_with_warning(tmp_path, caplog):
    for n in ("b.JPG", "a.png"):
        _photo(tmp_path / n)
    (tmp_path / "notes.txt").write_text("shot on a cloudy day")
    (tmp_path / "K.txt").write_text("1 0 0\n0 1 0\n0 0 1\n")
    with caplog.at_level(logging.WARNING):
        found = list_images(tmp_path, [".jpg", ".png"])
    assert [p.name for p in found] == ["a.png", "b.JPG"]
    assert "notes.txt" in caplog.text and "K.txt" not in caplog.text
    with pytest.raises(InputError, match="no such folder"):
        list_images(tmp_path / "nope", [".jpg"])


def test_folder_meta_reads_calibration(tmp_path):
    k = tmp_path / "K.txt"
    k.write_text("2905.88 0 1416\n0 2905.88 1064\n0 0 1\n")
    params = {
        "names": ["a", "b", "c"],
        "camera_group": ["default"] * 3,
        "calibration_fixed": True,
        "poses_metric": True,
        "folder": str(tmp_path),
    }
    meta = read_folder_meta(params, calibration=str(k))
    assert meta.calibration_fixed and not meta.poses_known
    np.testing.assert_allclose(meta.K[2, 0, 2], 1416.0)
