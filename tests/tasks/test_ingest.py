"""ingest and dataset=folder on tiny files with known problems."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from PIL import Image

from pipeline.graph import GraphBuilder
from pipeline.taskdef import Params, defaults
from tasks.core.artifacts import DatasetMeta, InputError
from tasks.datasets.folder import FolderDatasetConfig, read_folder_meta
from tasks.io.colmap_text import write_colmap_text
from tasks.io.images import list_images
from tasks.sparse.ingest import IngestConfig, decode_image, ingest_file, summarize

INGEST = defaults(IngestConfig)


def _image(name, path, **overrides):
    """ingest.image of one file, with the params a run passes."""
    return ingest_file(Params({"name": name, **INGEST, **overrides}), str(path))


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
        art = _image("bad", tmp_path / "bad.jpg")
    assert not art.ok and "corrupt image" in art.problem
    assert "bad.jpg" in caplog.text  # the warning names the file ...
    assert "bad.jpg" not in art.problem and art.source == "file"  # ... the stored result not


def test_downscale_scales_intrinsics_with_pixel_centres(tmp_path):
    names = []
    images = []
    for i in range(3):
        p = _photo(tmp_path / f"im{i}.png", w=200, h=100, seed=i)
        images.append(_image(f"im{i}", p, max_size=100))
        names.append(f"im{i}")
    meta = _meta(names)
    meta.K[:] = np.array([[200.0, 0, 99.5], [0, 200.0, 49.5], [0, 0, 1]])
    out = summarize(Params({**INGEST, "file_names": {}}), meta, images)
    assert out.width == [100] * 3 and out.height == [50] * 3
    # The image centre stays the image centre: (99.5 + 0.5) * 0.5 - 0.5 = 49.5.
    np.testing.assert_allclose(out.K[0], [[100.0, 0, 49.5], [0, 100.0, 24.5], [0, 0, 1]])


def test_summary_rejects_too_few_and_mixed_sizes(tmp_path):
    imgs = [_image(f"i{k}", _photo(tmp_path / f"i{k}.jpg")) for k in range(2)]
    (tmp_path / "z.jpg").write_bytes(b"")
    imgs.append(_image("z", tmp_path / "z.jpg"))
    # files are named by their file name (no folder: the summary's plan describes the folder)
    p = Params({**INGEST, "file_names": {"i0": "i0.jpg", "i1": "i1.jpg", "z": "z.jpg"}})
    with pytest.raises(InputError, match=r"only 2 usable image\(s\).*z\.jpg: empty file"):
        summarize(p, _meta(["i0", "i1", "z"]), imgs)
    imgs[2] = _image("z", _photo(tmp_path / "big.jpg", w=80, h=60))
    with pytest.raises(InputError, match=r"different sizes.*e\.g\. i0\.jpg\) but z\.jpg is 80x60"):
        summarize(p, _meta(["i0", "i1", "z"]), imgs)
    # One camera per image (the dataset's groups): sizes may differ.
    out = summarize(p, _meta(["i0", "i1", "z"], ["i0", "i1", "z"]), imgs)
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
    params = {"names": ["a", "b", "c"], **defaults(FolderDatasetConfig, path=str(tmp_path))}
    meta = read_folder_meta(params, calibration=str(k))
    assert meta.calibration_fixed and not meta.poses_known
    np.testing.assert_allclose(meta.K[2, 0, 2], 1416.0)
    assert meta.camera_group == ["default"] * 3 and meta.source == "folder of 3 images"
    per_image = read_folder_meta({**params, "camera_mode": "per_image"})
    assert per_image.camera_group == ["a", "b", "c"]


def _folder(tmp_path, n=3):
    data = tmp_path / "photos"
    data.mkdir()
    for i in range(n):
        _photo(data / f"v{i}.jpg", seed=i)
    return data


def _plan(data, tmp_path, **dataset):
    cfg = {
        "dataset": {
            "impl": "tasks.datasets.folder:plan_folder",
            **defaults(FolderDatasetConfig, path=str(data)),
            **dataset,
        },
        "ingest": {"impl": "tasks.sparse.ingest:plan_ingest", **INGEST},
    }
    g = GraphBuilder(config=cfg)
    return g.stage("dataset"), g.stage("ingest")


def test_folder_and_ingest_plans(tmp_path):
    data = _folder(tmp_path)
    ds, ing = _plan(data, tmp_path)
    assert list(ds.views) == ["v0", "v1", "v2"] and not ds.ground_truth
    assert ds.views["v1"].path == str(data / "v1.jpg") and ds.views["v1"].render is None
    assert list(ing.images) == ["v0", "v1", "v2"]
    node = ing.images["v1"]
    assert node.label == "ingest.image[v1]" and node.view == "v1"
    assert node.params == {"name": "v1", "max_size": None} and node.files["path"].endswith("v1.jpg")
    assert ing.meta.inputs["images"] == list(ing.images.values())
    assert str(data) in ing.meta.describes  # messages name the folder from the plan
    meta = read_folder_meta(Params(ds.meta.params), **ds.meta.files)
    assert meta.names == ["v0", "v1", "v2"] and meta.source == "folder of 3 images"


def test_moving_the_folder_keeps_every_key(tmp_path):
    """Only file contents and config values enter the keys, never the folder's path."""
    data = _folder(tmp_path)
    sparse = data / "sparse" / "0"  # a COLMAP text model beside the photos: its files are inputs
    from tests.tasks.test_sfm import _synthetic_model

    model = _synthetic_model(n_views=4)
    model.names = ["v0", "v1", "v2", "unused"]
    model.registered[:] = True
    model.cam_from_world[-1] = model.cam_from_world[0]
    write_colmap_text(model, sparse)
    before = _plan(data, tmp_path)
    assert set(before[0].meta.files) == {"colmap_cameras", "colmap_images"}
    meta = read_folder_meta(Params(before[0].meta.params), **before[0].meta.files)
    assert meta.poses_known
    np.testing.assert_allclose(meta.cam_from_world, model.cam_from_world[:3], atol=1e-9)
    moved = tmp_path / "elsewhere" / "photos"
    moved.parent.mkdir()
    data.rename(moved)
    after = _plan(moved, tmp_path)
    for b, a in zip(before, after):
        nodes_b = [b.meta, *getattr(b, "images", {}).values()]
        nodes_a = [a.meta, *getattr(a, "images", {}).values()]
        assert [n.key for n in nodes_b] == [n.key for n in nodes_a]
    assert str(moved) in after[1].meta.describes
