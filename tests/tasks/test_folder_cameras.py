"""Cameras as COLMAP groups them: EXIF reading, the focal formula, the camera groups of
``dataset=folder``, their place in the keys, and the priors reaching SfM."""

from __future__ import annotations

import dataclasses
import json
import logging
import time

import numpy as np
import pycolmap
import pytest
from PIL import Image
from PIL.TiffImagePlugin import IFDRational

from pipeline.graph import GraphBuilder
from pipeline.taskdef import Params, defaults
from tasks.core.artifacts import DatasetMeta, Features, ImageArtifact, InputError, Matches
from tasks.datasets import folder as folder_ds
from tasks.datasets.folder import (
    FolderDatasetConfig,
    calibration_groups,
    camera_groups,
    exif_camera_groups,
    read_folder_meta,
)
from tasks.io.images import CameraExif, exif_focal_px, oriented_size, read_camera_exif
from tasks.sparse import sfm
from tasks.sparse.ingest import IngestConfig, summarize
from tests.conftest import DATA, cli, metrics, needs_data
from tests.tasks.planning import run_node

INGEST = defaults(IngestConfig)
SFM = defaults(sfm.ColmapSfmConfig)
FOLDER = defaults(FolderDatasetConfig, path="unused")


def _exif(
    make=None,
    model=None,
    focal_mm=None,
    f35=None,
    plane_res=None,
    unit=2,
    orientation=None,
    pixel_dims=None,
    date=None,
) -> Image.Exif:
    """An EXIF block as a camera writes it: make, model, orientation in IFD0, the focal
    values in the Exif IFD (0x8769), rationals as rationals."""
    exif = Image.Exif()
    if make:
        exif[0x010F] = make
    if model:
        exif[0x0110] = model
    if orientation:
        exif[0x0112] = orientation
    if date:
        exif[0x0132] = date  # DateTime: a tag no camera group depends on
    ifd = exif.get_ifd(0x8769)
    if focal_mm:
        ifd[0x920A] = IFDRational(round(focal_mm * 100), 100)
    if f35:
        ifd[0xA405] = int(f35)
    if plane_res:
        ifd[0xA20E] = IFDRational(round(plane_res * 1000), 1000)
        ifd[0xA210] = unit
    if pixel_dims:
        ifd[0xA002], ifd[0xA003] = pixel_dims
    return exif


def _jpeg(path, w=96, h=64, exif=None, seed=0):
    rng = np.random.default_rng(seed)
    im = Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    im.save(path, quality=95, **({"exif": exif} if exif is not None else {}))
    return path


def _cam(w=300, h=200, **tags) -> CameraExif:
    return CameraExif(width=w, height=h, **tags)


# ------------------------------------------------------------------------------------------
# Reading EXIF (Pillow, IFD0 and the Exif IFD)
# ------------------------------------------------------------------------------------------


def test_read_camera_exif_reads_ifd0_and_the_exif_ifd(tmp_path):
    tags = _exif("Canon", "Canon EOS 5D", 24.5, 38, 3000.0, 2, 6, (300, 200))
    exif = read_camera_exif(_jpeg(tmp_path / "a.jpg", 300, 200, tags))
    assert exif == CameraExif(
        width=300,
        height=200,
        orientation=6,
        make="Canon",
        model="Canon EOS 5D",
        focal_length_mm=24.5,
        focal_length_35mm=38.0,
        focal_plane_x_resolution=3000.0,
        focal_plane_resolution_unit=2,
        pixel_x_dimension=300,
        pixel_y_dimension=200,
    )
    assert oriented_size(exif, True) == (200, 300) and oriented_size(exif, False) == (300, 200)
    # its values are plain data (the dataset task's params): a dict and back
    assert CameraExif(**json.loads(json.dumps(dataclasses.asdict(exif)))) == exif


def test_read_camera_exif_without_tags_and_of_unreadable_files(tmp_path):
    bare = read_camera_exif(_jpeg(tmp_path / "bare.jpg", 96, 64))
    assert bare == CameraExif(width=96, height=64)  # size, upright, no tag
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(tmp_path / "p.png")
    assert read_camera_exif(tmp_path / "p.png") == CameraExif(width=64, height=48)
    # a zero focal (some phones write one) is no focal
    zero = _exif("X", "Y", f35=None)
    zero.get_ifd(0x8769)[0x920A] = IFDRational(0, 1)
    assert read_camera_exif(_jpeg(tmp_path / "z.jpg", exif=zero)).focal_length_mm is None
    (tmp_path / "text.jpg").write_text("not an image")
    (tmp_path / "empty.jpg").write_bytes(b"")
    assert read_camera_exif(tmp_path / "text.jpg") is None  # ingest reports it, naming it
    assert read_camera_exif(tmp_path / "empty.jpg") is None
    assert read_camera_exif(tmp_path / "missing.jpg") is None


# ------------------------------------------------------------------------------------------
# The focal formula
# ------------------------------------------------------------------------------------------


def test_focal_from_the_35mm_equivalent_is_the_diagonal_rule():
    # 3:2, the 35 mm frame's own shape: f35 / 36 mm * the long side, exactly
    f, how = exif_focal_px(_cam(3000, 2000, focal_length_35mm=50.0))
    assert how == "35mm" and f == pytest.approx(50 / 36 * 3000, rel=1e-3)
    # and the same in portrait: orientation and side order do not matter
    assert exif_focal_px(_cam(2000, 3000, focal_length_35mm=50.0))[0] == pytest.approx(f)
    # 4:3: CIPA's diagonal rule, f35 / 43.27 mm * diagonal (4 % above f35 / 36 * long side)
    f43, _ = exif_focal_px(_cam(1024, 768, focal_length_35mm=35.0))
    assert f43 == pytest.approx(35 / 43.27 * 1280)
    assert f43 / (35 / 36 * 1024) == pytest.approx(1.040, abs=1e-3)
    # the 35 mm equivalent wins over focal length and sensor
    both = _cam(focal_length_35mm=35.0, focal_length_mm=5.0, focal_plane_x_resolution=1e4)
    assert exif_focal_px(both)[1] == "35mm"


def test_focal_from_the_focal_plane_resolution():
    def px(unit, res, **kw):
        return exif_focal_px(
            _cam(
                focal_length_mm=5.8,
                focal_plane_x_resolution=res,
                focal_plane_resolution_unit=unit,
                **kw,
            )
        )

    assert px(2, 2540.0) == (pytest.approx(5.8 * 100), "focal_plane")  # 2540 px/inch
    assert px(3, 1000.0)[0] == pytest.approx(5.8 * 100)  # px/cm
    assert px(4, 100.0)[0] == pytest.approx(5.8 * 100)  # px/mm
    assert px(5, 0.1)[0] == pytest.approx(5.8 * 100)  # px/micrometre
    assert px(1, 2540.0) is None  # unit "none": no sensor size
    # a copy resized to half with the camera's EXIF kept: the focal follows the pixels
    assert px(2, 2540.0, pixel_x_dimension=600, pixel_y_dimension=400)[0] == pytest.approx(290)
    # a focal length alone (no sensor size, no 35 mm equivalent): no prior (no sensor table)
    assert exif_focal_px(_cam(make="Canon", model="Canon EOS 5D", focal_length_mm=24.0)) is None
    assert exif_focal_px(_cam()) is None


@pytest.mark.parametrize(
    ("size", "tags"),
    [
        ((300, 200), {"f35": 50}),
        ((320, 240), {"f35": 35}),
        ((240, 320), {"f35": 28}),
        ((300, 200), {"focal_mm": 24.5, "plane_res": 3000.0, "unit": 2}),
        ((320, 240), {"focal_mm": 4.3, "plane_res": 1500.0, "unit": 3}),
    ],
)
def test_focal_formula_agrees_with_pycolmap(tmp_path, size, tags):
    """COLMAP's own EXIF focal (pycolmap.Bitmap.exif_focal_length) of the same file."""
    p = _jpeg(tmp_path / "a.jpg", *size, _exif("Make", "Model", **tags))
    ours, _ = exif_focal_px(read_camera_exif(p))
    theirs = pycolmap.Bitmap.read(str(p), True).exif_focal_length()
    assert ours == pytest.approx(theirs, rel=1e-6)


# ------------------------------------------------------------------------------------------
# Camera groups
# ------------------------------------------------------------------------------------------


def test_views_are_grouped_by_make_model_focal_and_size():
    canon = {"make": "Canon", "model": "Canon EOS 5D", "focal_length_mm": 24.0}
    views = {
        "a": _cam(**canon),
        "b": _cam(**canon),
        "half": _cam(150, 100, **canon),  # another size
        "zoom": _cam(**{**canon, "focal_length_mm": 35.0}),  # another focal
        "nikon": _cam(**{**canon, "make": "NIKON CORPORATION", "model": "NIKON D700"}),
        "f35": _cam(**canon, focal_length_35mm=38.0),  # the same focal, another equivalent
        "portrait": _cam(**canon, orientation=6),  # stored 300 x 200, upright 200 x 300
        "bare1": _cam(),
        "bare2": _cam(),  # no EXIF: by size
        "kodak": _cam(make="EASTMAN KODAK COMPANY", model="KODAK Z612", focal_length_35mm=35.0),
        "broken": None,  # an unreadable header: its own group (ingest skips it)
    }
    names, exifs = list(views), list(views.values())
    groups = dict(zip(names, camera_groups(names, "exif", exifs)))
    assert groups["a"] == groups["b"] == "Canon EOS 5D 24mm 300x200"
    assert groups["half"] == "Canon EOS 5D 24mm 150x100"
    assert groups["zoom"] == "Canon EOS 5D 35mm 300x200"
    assert groups["nikon"] == "NIKON D700 24mm 300x200"  # the model names the make
    assert groups["f35"] == "Canon EOS 5D 24mm 300x200 #2"  # reads alike, another camera
    assert groups["portrait"] == "Canon EOS 5D 24mm 200x300"
    assert groups["bare1"] == groups["bare2"] == "300x200"
    assert groups["kodak"] == "KODAK Z612 35mm-equiv 300x200"  # a model word names the make
    assert groups["broken"] == "broken"
    assert len(set(groups.values())) == 9  # 11 views
    # as stored (a given calibration: no orientation applied) the portrait one is an "a"
    assert (
        exif_camera_groups(["a", "p"], [views["a"], views["portrait"]], upright=False)
        == ["Canon EOS 5D 24mm 300x200"] * 2
    )
    # the other modes: one camera, or one per image, whatever EXIF says
    assert camera_groups(names, "single", exifs) == ["default"] * len(names)
    assert camera_groups(names, "per_image", exifs) == names
    with pytest.raises(InputError, match="camera_mode='exifs': use exif .*single or per_image"):
        camera_groups(names, "exifs")


def test_views_with_one_given_k_share_a_camera():
    k1 = np.array([[500.0, 0, 149.5], [0, 500, 99.5], [0, 0, 1]])
    k2 = k1 * [[1.1], [1.1], [1]]
    assert calibration_groups(np.stack([k1, k1, k1])) == ["calibration"] * 3
    assert calibration_groups(np.stack([k1, k2, k1])) == [
        "calibration 1",
        "calibration 2",
        "calibration 1",
    ]


def _meta_params(names, cams, **values):
    cameras = None if cams is None else [None if c is None else dataclasses.asdict(c) for c in cams]
    return {"names": names, "cameras": cameras, **FOLDER, **values}


def test_exif_focal_priors_are_the_views_k_refined_not_fixed(tmp_path):
    a = _cam(make="A", model="One", focal_length_35mm=50.0)  # 3:2: 50 / 36 * 300 px
    b = _cam(320, 240, orientation=6, make="B", model="Two", focal_length_35mm=35.0)
    meta = read_folder_meta(_meta_params(["a", "b", "c"], [a, b, _cam()]))
    assert meta.camera_group == ["A One 50mm-equiv 300x200", "B Two 35mm-equiv 240x320", "300x200"]
    assert meta.camera_group[2] == "300x200"
    f_a = exif_focal_px(a)[0]
    np.testing.assert_allclose(meta.K[0], [[f_a, 0, 149.5], [0, f_a, 99.5], [0, 0, 1]])
    assert f_a == pytest.approx(50 / 36 * 300, rel=1e-3)  # 3:2
    f_b = exif_focal_px(b)[0]  # the principal point at the upright image's centre
    np.testing.assert_allclose(meta.K[1], [[f_b, 0, 119.5], [0, f_b, 159.5], [0, 0, 1]])
    assert np.isnan(meta.K[2]).all()  # no EXIF focal: SfM's 1.2 x the long side
    assert not meta.calibration_fixed  # a prior, refined
    # per_image: each view its own camera and its own prior
    per = read_folder_meta(_meta_params(["a", "b", "c"], [a, b, _cam()], camera_mode="per_image"))
    assert per.camera_group == ["a", "b", "c"]
    np.testing.assert_allclose(per.K[:2], meta.K[:2])
    # a given calibration wins over EXIF (the planner reads none then) and is held fixed
    k = tmp_path / "K.txt"
    k.write_text("2905.88 0 1416\n0 2905.88 1064\n0 0 1\n")
    given = read_folder_meta(_meta_params(["a", "b", "c"], None), calibration=str(k))
    assert given.calibration_fixed and given.camera_group == ["calibration"] * 3
    np.testing.assert_allclose(given.K[1, 0, 0], 2905.88)


def _photos(folder, cams: dict):
    """JPEGs named by ``cams``: name -> (w, h, EXIF tags for :func:`_exif`)."""
    folder.mkdir(exist_ok=True)
    for k, (name, (w, h, tags)) in enumerate(cams.items()):
        _jpeg(folder / f"{name}.jpg", w, h, _exif(**tags) if tags else None, seed=k)
    return folder


MIXED = {
    "a0": (96, 64, {"make": "A", "model": "One", "f35": 50}),
    "a1": (96, 64, {"make": "A", "model": "One", "f35": 50}),
    "b0": (80, 60, {"make": "B", "model": "Two", "focal_mm": 4.0, "plane_res": 254.0}),
    "b1": (80, 60, {"make": "B", "model": "Two", "focal_mm": 4.0, "plane_res": 254.0}),
}


def _plan(data, stages=("dataset", "ingest"), **dataset):
    cfg = {
        "dataset": {
            "impl": "tasks.datasets.folder:plan_folder",
            **defaults(FolderDatasetConfig, path=str(data)),
            **dataset,
        },
        "ingest": {"impl": "tasks.sparse.ingest:plan_ingest", **INGEST},
        "sfm": {"impl": "tasks.sparse.sfm:plan_colmap", **SFM},
    }
    g = GraphBuilder(config=cfg)
    for stage in stages:
        g.stage(stage)
    return g


def test_a_mixed_folder_plans_two_cameras_and_ingest_takes_both_sizes(tmp_path, caplog):
    data = _photos(tmp_path / "photos", MIXED)
    with caplog.at_level(logging.INFO):
        g = _plan(data)
    ds, ing = g.stage("dataset"), g.stage("ingest")
    assert "2 camera(s): 'A One 50mm-equiv 96x64': 2 view(s), EXIF focal prior" in caplog.text
    assert "EXIF focal prior 40.0 px (focal plane resolution)" in caplog.text  # 4 mm x 10 px/mm
    groups = {nm: v.camera_group for nm, v in ds.views.items()}
    assert groups == {
        "a0": "A One 50mm-equiv 96x64",
        "a1": "A One 50mm-equiv 96x64",
        "b0": "B Two 4mm 80x60",
        "b1": "B Two 4mm 80x60",
    }
    cams = ds.meta.params["cameras"]  # the EXIF, as the task's data
    assert [c["make"] for c in cams] == ["A", "A", "B", "B"]
    meta = run_node(ds.meta)
    assert meta.camera_group == list(groups.values())  # the views' groups are the meta's
    images = [run_node(n) for n in ing.images.values()]
    out = run_node(ing.meta, meta=meta, images=images)  # no mixed-size refusal
    assert out.width == [96, 96, 80, 80]
    np.testing.assert_allclose(out.K[2, 0, 0], 4.0 * 254 / 25.4)
    # single mode reads no EXIF and refuses the two sizes, saying what to do
    single = _plan(data, camera_mode="single")
    assert single.stage("dataset").meta.params["cameras"] is None
    meta1 = run_node(single.stage("dataset").meta)
    assert np.isnan(meta1.K).all()
    names = {n: f"{n}.jpg" for n in MIXED}
    with pytest.raises(
        InputError,
        match=r"b0\.jpg is 80x60\. Resize them, or set dataset\.camera_mode=exif \(the default: "
        r"one camera per EXIF make, model, focal length and image size\) or "
        r"dataset\.camera_mode=per_image",
    ):
        summarize(Params({**INGEST, "file_names": names, "intrinsics_from": ""}), meta1, images)


def test_mixed_sizes_under_a_calibration_name_the_file(tmp_path):
    n = ["a", "b", "c"]
    meta = DatasetMeta(names=n, width=[None] * 3, height=[None] * 3, camera_group=["g"] * 3)
    images = [
        ImageArtifact(name=v, source="file", ok=True, rgb=np.zeros((h, 64, 3), np.uint8))
        for v, h in zip(n, (48, 48, 40))
    ]
    p = Params({**INGEST, "file_names": {}, "intrinsics_from": "K.txt"})
    with pytest.raises(InputError, match=r"c is 64x40\. K\.txt gives them one camera"):
        summarize(p, meta, images)


def test_upright_portraits_get_the_modes_in_the_hint(tmp_path):
    portrait = ImageArtifact(name="p", source="file", ok=True, rgb=np.zeros((64, 48, 3), np.uint8))
    land = [
        ImageArtifact(name=v, source="file", ok=True, rgb=np.zeros((48, 64, 3), np.uint8))
        for v in "ab"
    ]
    meta = DatasetMeta(
        names=["a", "b", "p"], width=[None] * 3, height=[None] * 3, camera_group=["default"] * 3
    )
    with pytest.raises(InputError, match=r"turned by 90 degrees .*camera_mode=exif"):
        summarize(
            Params({**INGEST, "file_names": {}, "intrinsics_from": ""}), meta, [*land, portrait]
        )


# ------------------------------------------------------------------------------------------
# Keys: the EXIF is the dataset task's data
# ------------------------------------------------------------------------------------------


def _keys(g) -> dict[str, str]:
    return {n.label: n.key for n in g.nodes.values()}


def test_a_changed_exif_focal_changes_the_keys_of_what_depends_on_it_and_nothing_else(
    tmp_path, monkeypatch
):
    data = _photos(tmp_path / "photos", MIXED)
    stages = ("dataset", "ingest", "sfm")
    base = _keys(_plan(data, stages))
    # the same files, the focal of one of them read differently: only the EXIF's route
    real = folder_ds.read_camera_exif

    def other_focal(path):
        exif = real(path)
        if path.stem == "a1":
            exif = dataclasses.replace(exif, focal_length_35mm=28.0)
        return exif

    monkeypatch.setattr(folder_ds, "read_camera_exif", other_focal)
    changed = {k for k, v in _keys(_plan(data, stages)).items() if base[k] != v}
    assert changed == {"dataset.folder", "ingest.summary", "sfm.match", "sfm.map", "sfm.metrics"}
    monkeypatch.setattr(folder_ds, "read_camera_exif", real)
    # the real file rewritten with another focal: its image too (its bytes changed)
    _jpeg(data / "a1.jpg", 96, 64, _exif(make="A", model="One", f35=28), seed=1)
    changed = {k for k, v in _keys(_plan(data, stages)).items() if base[k] != v}
    assert {"dataset.folder", "ingest.image[a1]", "sfm.extract[a1]"} <= changed
    assert not {"ingest.image[a0]", "sfm.extract[a0]"} & changed
    # a tag no camera depends on (the date) keeps the dataset's key
    before = _keys(_plan(data, stages))
    _jpeg(data / "a1.jpg", 96, 64, _exif(make="A", model="One", f35=28, date="2026:01:01"), 1)
    after = _keys(_plan(data, stages))
    assert after["dataset.folder"] == before["dataset.folder"]
    assert after["ingest.image[a1]"] != before["ingest.image[a1]"]


def test_exif_is_no_key_ingredient_where_a_calibration_is_given_or_in_single_mode(tmp_path):
    data = _photos(tmp_path / "photos", {k: v for k, v in MIXED.items() if k.startswith("a")})
    _jpeg(data / "a2.jpg", 96, 64, _exif(make="A", model="One", f35=50), seed=2)
    (data / "K.txt").write_text("80 0 47.5\n0 80 31.5\n0 0 1\n")
    key = _plan(data).stage("dataset").meta.key
    _jpeg(data / "a2.jpg", 96, 64, _exif(make="A", model="One", f35=24), seed=2)
    given = _plan(data).stage("dataset")
    assert given.meta.params["cameras"] is None and given.meta.key == key
    assert {v.camera_group for v in given.views.values()} == {"calibration"}
    (data / "K.txt").unlink()
    key = _plan(data, camera_mode="single").stage("dataset").meta.key
    _jpeg(data / "a2.jpg", 96, 64, _exif(make="A", model="One", f35=50), seed=2)
    assert _plan(data, camera_mode="single").stage("dataset").meta.key == key


# ------------------------------------------------------------------------------------------
# SfM: one camera per group, the prior its starting focal, trusted where the pairs agree
# ------------------------------------------------------------------------------------------


def _feature(name, w, h):
    return Features(name=name, width=w, height=h)


def test_each_group_gets_one_camera_starting_at_its_prior():
    names = ["a0", "a1", "b0", "c0"]
    feats = [
        _feature("a0", 96, 64),
        _feature("a1", 96, 64),
        _feature("b0", 80, 60),
        _feature("c0", 80, 60),
    ]
    K = np.full((4, 3, 3), np.nan)
    K[0] = K[1] = [[133.3, 0, 47.5], [0, 133.3, 31.5], [0, 0, 1]]
    K[2] = [[40.0, 0, 39.5], [0, 40.0, 29.5], [0, 0, 1]]
    meta = DatasetMeta(
        names=names, width=[None] * 4, height=[None] * 4, camera_group=["A", "A", "B", "C"], K=K
    )
    cams, view_camera, notes = sfm._group_cameras(feats, meta, SFM, fixed=False)
    assert view_camera == [0, 0, 1, 2] and len(cams) == 3
    assert [c.model.name for c in cams] == ["SIMPLE_RADIAL"] * 3
    assert [c.params[0] for c in cams] == pytest.approx([133.3, 40.0, 1.2 * 80])
    assert [c.has_prior_focal_length for c in cams] == [True, True, False]
    assert [tuple(c.params[1:3]) for c in cams[:2]] == [(48.0, 32.0), (40.0, 30.0)]  # centres
    assert len(notes) == 1 and "'C': no known K" in notes[0]


def _matches(pairs_configs, n):
    pairs = np.array([p for p, _ in pairs_configs], np.int32).reshape(-1, 2)
    return Matches(
        names=[f"v{i}" for i in range(n)],
        pair_ids=pairs,
        offsets=np.arange(len(pairs) + 1, dtype=np.int64) * 20,
        inliers=np.zeros((20 * len(pairs), 2), np.uint32),
        num_putative=np.full(len(pairs), 40, np.int32),
        config=np.array([c for _, c in pairs_configs], np.int32),
    )


def test_a_prior_the_pairs_disagree_with_is_not_trusted():
    cal, unc = 2, 3  # COLMAP: E at the prior keeps F's inliers, or not
    cams = [
        pycolmap.Camera(
            model="SIMPLE_RADIAL", width=96, height=64, params=[f, 48, 32, 0], camera_id=i + 1
        )
        for i, f in enumerate((100.0, 200.0, 300.0))
    ]
    for c in cams:
        c.has_prior_focal_length = True
    # views 0-3 camera 0 (agrees: 5 of 6), 4-7 camera 1 (1 of 6), 8 camera 2 (held fixed)
    view_camera = [0] * 4 + [1] * 4 + [2]
    agree = [
        ((0, 1), cal),
        ((0, 2), cal),
        ((0, 3), cal),
        ((1, 2), cal),
        ((1, 3), cal),
        ((2, 3), unc),
    ]
    bad = [((4, 5), unc), ((4, 6), unc), ((4, 7), unc), ((5, 6), cal), ((5, 7), unc), ((6, 7), unc)]
    fixed = [((7, 8), unc), ((6, 8), unc), ((5, 8), unc)]
    notes = sfm.check_focal_priors(
        cams, view_camera, _matches(agree + bad + fixed, 9), {3}, ["A", "B", "K"]
    )
    assert [c.has_prior_focal_length for c in cams] == [True, False, True]
    assert notes == [
        "camera group 'B': its focal prior 200.0 px disagrees with the photos (only 1 of 9 "
        "verified pairs fit it): the focal is estimated from the matches instead"
    ]
    # too few pairs to tell: trusted
    lone = pycolmap.Camera(
        model="SIMPLE_RADIAL", width=96, height=64, params=[1, 48, 32, 0], camera_id=1
    )
    lone.has_prior_focal_length = True
    assert sfm.check_focal_priors([lone], [0, 0], _matches([((0, 1), unc)], 2), set()) == []
    assert lone.has_prior_focal_length


# ------------------------------------------------------------------------------------------
# Acceptance: a folder of two cameras, no option, two camera groups with their EXIF priors
# ------------------------------------------------------------------------------------------

SCEAUX_FX = 2905.88  # K.txt, 2832 x 2128


def _two_camera_sceaux(folder):
    """Sceaux's 11 photos (without its K.txt): the even ones at 1/6 size with the Kodak's own
    EXIF (its 35 mm equivalent), the odd ones at 1/8 size re-saved as another camera (make,
    model, focal length and focal plane resolution: the calibrated focal at that size).
    About 26 s on 2 shared cores, pipeline start included."""
    folder.mkdir()
    sizes = {}
    for k, p in enumerate(sorted((DATA / "sceaux_castle").glob("*.JPG"))):
        im = Image.open(p)
        if k % 2 == 0:
            w, h, exif = 472, 354, im.getexif()
        else:
            w, h = 354, 266
            f_px = SCEAUX_FX * w / 2832
            exif = _exif("Other", "Cam B", focal_mm=5.8, plane_res=f_px / 5.8 * 25.4)
        im.resize((w, h), Image.LANCZOS).save(folder / p.name, quality=92, exif=exif)
        sizes[p.stem] = (w, h)
    return sizes


@needs_data("sceaux_castle")
@pytest.mark.data
@pytest.mark.slow
def test_two_cameras_in_one_folder_give_two_groups_with_their_exif_priors(tmp_path):
    from pipeline.store import Store

    sizes = _two_camera_sceaux(tmp_path / "photos")
    run_dir, cache = tmp_path / "run", tmp_path / "cache"
    t0 = time.perf_counter()
    cli(
        "dataset=folder",
        f"dataset.path={tmp_path / 'photos'}",
        f"hydra.run.dir={run_dir}",
        f"cache.root={cache}",
    )
    seconds = time.perf_counter() - t0
    m = metrics(run_dir)
    assert m["sfm.registered_views"] == 11, m
    store = Store(str(cache))
    tasks = {t["name"]: t["key"] for t in json.loads((run_dir / "run.json").read_text())["tasks"]}
    meta = store.read(tasks["ingest.summary"])
    model = store.read(tasks["sfm.map"])
    features = [store.read(tasks[f"sfm.extract[{n}]"]) for n in meta.names]
    groups = list(dict.fromkeys(meta.camera_group))
    assert groups == [
        "KODAK Z612 ZOOM DIGITAL CAMERA 5.85mm 472x354",
        "Other Cam B 5.8mm 354x266",
    ]
    # the EXIF focal of each photo, as COLMAP itself reads it
    exif_px = {
        n: pycolmap.Bitmap.read(str(tmp_path / "photos" / f"{n}.JPG"), True).exif_focal_length()
        for n in meta.names
    }
    # SfM's cameras, one per group, start at the group's EXIF focal and trust it
    cams, view_camera, _ = sfm._group_cameras(features, meta, SFM, fixed=False)
    assert len(cams) == 2
    for i, n in enumerate(meta.names):
        cam = cams[view_camera[i]]
        assert (cam.width, cam.height) == sizes[n]
        assert cam.params[0] == pytest.approx(exif_px[n], rel=1e-6)
        assert cam.has_prior_focal_length
    assert not any("disagrees" in note for note in model.notes)
    # the refined focal stays near the prior (and the calibrated focal)
    for g in groups:
        views = [i for i, grp in enumerate(meta.camera_group) if grp == g]
        prior = exif_px[meta.names[views[0]]]
        refined = float(model.K[views[0], 0, 0])
        truth = SCEAUX_FX * model.width[views[0]] / 2832
        print(f"\n{g}: prior {prior:.1f} px, refined {refined:.1f} px, K.txt {truth:.1f} px")
        assert abs(refined / prior - 1) < 0.05
        np.testing.assert_allclose(model.K[views, 0, 0], refined)  # one camera per group
    cameras_txt = (run_dir / "sparse" / "cameras.txt").read_text()
    assert "# Number of cameras: 2" in cameras_txt
    print(f"two-camera Sceaux, 11 views: {seconds:.0f} s")
