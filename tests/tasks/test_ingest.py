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
from tasks.sparse.ingest import MIN_IMAGE_SIDE, IngestConfig, decode_image, ingest_file, summarize
from tests.tasks.planning import run_node

INGEST = defaults(IngestConfig)


def _image(name, path, exif_orientation=True, **overrides):
    """ingest.image of one file, with the params a run passes (a folder without calibration:
    EXIF orientation applied)."""
    params = {"name": name, "exif_orientation": exif_orientation, **INGEST, **overrides}
    return ingest_file(Params(params), str(path))


def _summary_params(file_names=None, intrinsics_from=""):
    """ingest.summary's params as the planner passes them."""
    return Params({**INGEST, "file_names": file_names or {}, "intrinsics_from": intrinsics_from})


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
    out = summarize(_summary_params(), meta, images)
    assert out.width == [100] * 3 and out.height == [50] * 3
    # The image centre stays the image centre: (99.5 + 0.5) * 0.5 - 0.5 = 49.5.
    np.testing.assert_allclose(out.K[0], [[100.0, 0, 49.5], [0, 100.0, 24.5], [0, 0, 1]])


def test_summary_rejects_too_few_and_mixed_sizes(tmp_path):
    imgs = [_image(f"i{k}", _photo(tmp_path / f"i{k}.jpg")) for k in range(2)]
    (tmp_path / "z.jpg").write_bytes(b"")
    imgs.append(_image("z", tmp_path / "z.jpg"))
    # files are named by their file name (no folder: the summary's plan describes the folder)
    p = _summary_params({"i0": "i0.jpg", "i1": "i1.jpg", "z": "z.jpg"})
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
    params = {
        "names": ["a", "b", "c"],
        "cameras": None,  # a given calibration: the planner reads no EXIF
        **defaults(FolderDatasetConfig, path=str(tmp_path)),
    }
    meta = read_folder_meta(params, calibration=str(k))
    assert meta.calibration_fixed and not meta.poses_known
    np.testing.assert_allclose(meta.K[2, 0, 2], 1416.0)
    # the default camera mode (exif): the views of one given K share its camera
    assert meta.camera_group == ["calibration"] * 3 and meta.source == "folder of 3 images"
    single = read_folder_meta({**params, "camera_mode": "single"}, calibration=str(k))
    assert single.camera_group == ["default"] * 3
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
    assert node.params == {
        "name": "v1",
        "exif_orientation": True,  # no calibration in the folder: photos are turned upright
        "max_size": None,
        "max_pixels": 250_000_000,
    }
    assert node.files["path"].endswith("v1.jpg")
    assert ing.meta.inputs["images"] == list(ing.images.values())
    assert str(data) in ing.meta.describes  # messages name the folder from the plan
    meta = read_folder_meta(Params(ds.meta.params), **ds.meta.files)
    assert meta.names == ["v0", "v1", "v2"] and meta.source == "folder of 3 images"


def test_photos_in_an_images_subfolder_as_colmap_lays_them_out(tmp_path, caplog):
    data = tmp_path / "set"
    data.mkdir()
    (data / "LICENSE").write_text("CC BY 4.0")
    photos = _folder(data)
    photos.rename(data / "images")
    with caplog.at_level(logging.WARNING):
        ds, ing = _plan(data, tmp_path)
    assert list(ds.views) == ["v0", "v1", "v2"]
    assert ds.views["v0"].path == str(data / "images" / "v0.jpg")
    assert not [r for r in caplog.records if "LICENSE" in r.getMessage()]  # not "not an image"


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


# ------------------------------------------------------------------------------------------
# Bad input: EXIF orientation, decompression bombs, broken links, tiny images, a K.txt for
# another image size
# ------------------------------------------------------------------------------------------


def _oriented_jpeg(path, orientation, w=64, h=48, seed=0):
    """A JPEG of (h, w) stored pixels whose EXIF Orientation tag is ``orientation``; returns
    the original pixels (smooth ramps, which JPEG keeps within a few levels)."""
    y, x = np.mgrid[0:h, 0:w]
    rgb = np.stack([x * 255 // (w - 1), y * 255 // (h - 1), np.full_like(x, 40 * seed)], -1)
    rgb = rgb.astype(np.uint8)
    exif = Image.Exif()
    exif[0x0112] = orientation
    Image.fromarray(rgb).save(path, quality=95, subsampling=0, exif=exif)
    return rgb


# EXIF orientation -> np.rot90's k that turns the stored pixels upright (k=-1: clockwise)
UPRIGHT_TURNS = {3: 2, 6: -1, 8: 1}


@pytest.mark.parametrize("orientation", sorted(UPRIGHT_TURNS))
def test_exif_orientation_turns_the_pixels_upright(tmp_path, orientation):
    p = tmp_path / "phone.jpg"
    original = _oriented_jpeg(p, orientation)
    stored = decode_image(p)  # as stored, the tag not applied
    assert stored.shape == (48, 64, 3)
    art = _image("phone", p)
    k = UPRIGHT_TURNS[orientation]
    assert art.ok and art.rgb.shape == ((64, 48, 3) if k in (1, -1) else (48, 64, 3))
    np.testing.assert_array_equal(art.rgb, np.rot90(stored, k))
    # and the pixels are the original's turned (up to the JPEG's loss)
    diff = np.abs(art.rgb.astype(int) - np.rot90(original, k).astype(int))
    assert diff.max() <= 8


def test_upright_sizes_reach_the_summary_and_mixed_orientations_get_a_hint(tmp_path):
    """Portrait photos stored as landscape with orientation 6 are portrait images for the
    camera groups; with a landscape photo of the same camera the message says what to do."""
    imgs = []
    for k in range(3):
        _oriented_jpeg(tmp_path / f"p{k}.jpg", 6, seed=k)  # stored 64 x 48
        imgs.append(_image(f"p{k}", tmp_path / f"p{k}.jpg"))
    out = summarize(_summary_params(), _meta(["p0", "p1", "p2"]), imgs)
    assert out.width == [48] * 3 and out.height == [64] * 3
    imgs[2] = _image("p2", _photo(tmp_path / "land.jpg"))  # 64 x 48, no tag
    names = {"p0": "p0.jpg", "p1": "p1.jpg", "p2": "land.jpg"}
    with pytest.raises(InputError, match=r"land\.jpg is 64x48\. They are one size turned by 90"):
        summarize(_summary_params(names), _meta(["p0", "p1", "p2"]), imgs)


def test_exif_orientation_is_not_applied_where_the_folder_gives_calibration(tmp_path, caplog):
    data = _folder(tmp_path)
    _oriented_jpeg(data / "v1.jpg", 6, seed=1)  # stored 64 x 48, like the others
    (data / "K.txt").write_text("60 0 31.5\n0 60 23.5\n0 0 1\n")
    ds, ing = _plan(data, tmp_path)
    assert ds.intrinsics_from == "K.txt" and not ds.views["v1"].exif_orientation
    with caplog.at_level(logging.WARNING):
        art = run_node(ing.images["v1"])
    assert art.rgb.shape == (48, 64, 3)  # the grid K.txt was measured on
    assert "v1.jpg: EXIF orientation 6 (rotated 90 degrees clockwise) not applied" in caplog.text


def _png_claiming(path, width, height):
    """A valid 8 x 8 PNG whose header (IHDR, CRC fixed) then claims ``width`` x ``height``."""
    import struct
    import zlib

    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(path)
    data = bytearray(path.read_bytes())
    assert data[12:16] == b"IHDR"
    data[16:24] = struct.pack(">II", width, height)
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    path.write_bytes(bytes(data))
    return path


def test_decompression_bomb_is_skipped_with_a_warning_not_decoded(tmp_path, caplog):
    bomb = _png_claiming(tmp_path / "bomb.png", 100_000, 100_000)  # 10 Gpx, 30 GB as RGB
    with caplog.at_level(logging.WARNING):
        art = _image("bomb", bomb)
    assert not art.ok
    assert art.problem.startswith("image too large: 100000x100000 is 10000 Mpx")
    assert f"more than ingest.max_pixels={INGEST['max_pixels']}" in art.problem
    assert "bomb.png: image too large" in caplog.text  # the warning names the file
    # the limit is the config value: a 64 x 48 photo is skipped below 3072 pixels ...
    small = _photo(tmp_path / "a.jpg")
    assert "image too large: 64x48" in _image("a", small, max_pixels=3071).problem
    assert _image("a", small, max_pixels=3072).ok
    # ... and the default is above real cameras (200 Mpx phone modes, 150 Mpx medium format),
    # which Pillow's own limit (an error above 179 Mpx) would refuse
    assert INGEST["max_pixels"] >= 200_000_000


def test_broken_link_among_the_photos_is_skipped_with_a_warning(tmp_path, caplog):
    data = _folder(tmp_path)  # v0, v1, v2
    (data / "x.jpg").symlink_to(tmp_path / "gone" / "x.jpg")
    with caplog.at_level(logging.WARNING):
        found = list_images(data, [".jpg"])
        ds, ing = _plan(data, tmp_path)  # planning hashes every image: the link is not one
    assert [p.name for p in found] == ["v0.jpg", "v1.jpg", "v2.jpg"]
    assert f"{data / 'x.jpg'}: a broken link to {tmp_path / 'gone' / 'x.jpg'}, skipped" in (
        caplog.text
    )
    assert list(ds.views) == ["v0", "v1", "v2"] and list(ing.images) == ["v0", "v1", "v2"]


def test_images_too_small_for_features_are_refused(tmp_path):
    names = ["a", "b", "c"]
    imgs = [
        _image(n, _photo(tmp_path / f"{n}.png", w=20, h=20, seed=k)) for k, n in enumerate(names)
    ]
    files = {n: f"{n}.png" for n in names}
    with pytest.raises(
        InputError,
        match=rf"3 image\(s\) too small to reconstruct from: a\.png is 20x20, b\.png is 20x20, "
        rf"c\.png is 20x20; an image needs at least {MIN_IMAGE_SIDE} pixels on its short side",
    ):
        summarize(_summary_params(files), _meta(names), imgs)
    # the smallest images the tests ingest (64 x 48) pass
    ok = [_image(n, _photo(tmp_path / f"{n}.jpg", seed=k)) for k, n in enumerate(names)]
    assert summarize(_summary_params(files), _meta(names), ok).width == [64] * 3


def test_principal_point_outside_the_image_names_k_txt(tmp_path):
    """A K.txt of the full-resolution photos beside 64 x 48 copies: refused, naming K.txt,
    the principal point and the image size."""
    data = _folder(tmp_path)
    (data / "K.txt").write_text("2905.88 0 1416\n0 2905.88 1064\n0 0 1\n")
    ds, ing = _plan(data, tmp_path)
    meta = run_node(ds.meta)
    images = [run_node(n) for n in ing.images.values()]
    with pytest.raises(
        InputError,
        match=r"^K\.txt: principal point \(1416, 1064\) lies outside the image v0\.jpg, which "
        r"is 64x48 pixels: the intrinsics are for another image size",
    ):
        run_node(ing.meta, meta=meta, images=images)
    (data / "K.txt").write_text("60 0 31.5\n0 60 23.5\n0 0 1\n")  # inside: accepted
    ds, ing = _plan(data, tmp_path)
    out = run_node(ing.meta, meta=run_node(ds.meta), images=images)
    np.testing.assert_allclose(out.K[0, :2, 2], [31.5, 23.5])
