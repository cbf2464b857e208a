"""Stereo stage: SGBM disparity + post-processing, depth, bad input, wiring, Middlebury."""

from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pytest

from pipeline.taskdef import defaults
from tasks.core.artifacts import InputError
from tasks.datasets import indoor as SC
from tasks.dense import stereo as S
from tasks.sparse.ingest import IngestConfig
from tests.conftest import DATA, needs_data
from tests.tasks.planning import stand_in

H, W = 240, 320


def _p(**overrides) -> dict:
    """The stage's defaults with ``overrides``: what a run passes to the functions."""
    return defaults(S.SgbmStereoConfig, **overrides)


def _texture(seed: int = 0, width: int = W + 200) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (H, width)).astype(np.float32), (0, 0), 1.2)
    return (tex - tex.min()) / (tex.max() - tex.min()) * 255.0


def _grey3(img: np.ndarray) -> np.ndarray:
    return np.repeat(np.clip(img + 0.5, 0, 255).astype(np.uint8)[:, :, None], 3, axis=2)


@pytest.fixture(scope="module")
def slanted():
    """A textured slanted plane, d(x, y) = 10 + 0.03 x + 0.01 y px at left pixel (x, y)."""
    a, b, c = 10.0, 0.03, 0.01
    tex = _texture()
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    left = cv2.remap(tex, xs + 100, ys, cv2.INTER_CUBIC)
    # right pixel x sees the left pixel x_l with x_l - d(x_l, y) = x
    x_left = (xs + a + c * ys) / (1 - b)
    right = cv2.remap(tex, x_left + 100, ys, cv2.INTER_CUBIC)
    return _grey3(left), _grey3(right), (a + b * xs + c * ys).astype(np.float32)


def test_slanted_plane_subpixel_and_depth(slanted):
    left, right, gt = slanted
    disp, conf = S.compute_disparity(left, right, _p())
    assert disp.shape == (H, W) and disp.dtype == np.float32 and conf.dtype == np.float32
    err = np.abs(disp - gt)
    assert np.mean(err <= 0.25) > 0.95, np.mean(err <= 0.25)
    assert 0.0 <= conf.min() and conf.max() <= 1.0
    K = np.array([[500.0, 0, (W - 1) / 2], [0, 500.0, (H - 1) / 2], [0, 0, 1]])
    sd = S.stereo_depth(left, right, K, 0.1, _p(), name="plane")
    valid = np.isfinite(sd.disparity_px)
    assert valid.mean() > 0.99
    np.testing.assert_allclose(sd.depth_z_m[valid], 0.1 * 500.0 / sd.disparity_px[valid], 1e-6)
    np.testing.assert_array_equal(sd.disparity_px, disp)  # same defaults, same map
    assert sd.K.shape == (3, 3) and np.isnan(sd.cam_from_world).all() and sd.baseline_m == 0.1


def test_constant_shift_is_exact():
    tex = _texture(1, W)
    left = _grey3(tex)
    right = np.roll(left, -7, axis=1)  # right(x) = left(x + 7): d = 7 everywhere
    disp, _ = S.compute_disparity(left, right, _p(), min_disparity=0, num_disparities=32)
    assert np.mean(np.abs(disp - 7.0) <= 0.25) > 0.98
    assert np.nanmedian(disp) == pytest.approx(7.0, abs=0.02)


def test_lr_check_marks_occlusion_and_confidence_is_lower_there():
    # background at d = 6, a square at d = 20: in the left view the 14 columns left of the
    # square are hidden in the right view
    bg, fg = _texture(2), _texture(3)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    left = cv2.remap(bg, xs + 100, ys, cv2.INTER_CUBIC)
    right = cv2.remap(bg, xs + 106, ys, cv2.INTER_CUBIC)
    y0, y1, x0, x1 = 70, 170, 150, 250
    left[y0:y1, x0:x1] = fg[y0:y1, x0:x1]
    right[y0:y1, x0 - 20 : x1 - 20] = fg[y0:y1, x0:x1]
    gt = np.full((H, W), 6.0, np.float32)
    gt[y0:y1, x0:x1] = 20.0
    out = S._compute(_grey3(left), _grey3(right), _p(), 0, 32)
    occ = np.zeros((H, W), bool)
    occ[y0 + 5 : y1 - 5, x0 - 12 : x0 - 2] = True  # inside the hidden strip (14 px)
    vis = np.zeros((H, W), bool)
    vis[y0 + 5 : y1 - 5, x0 + 5 : x1 - 5] = vis[20:50, 40:280] = True
    assert (~out["consistent"][occ]).mean() > 0.9  # rejected by the left-right check
    assert out["occluded"][occ].mean() > 0.8  # and classified as occlusion
    assert out["consistent"][vis].mean() > 0.95
    conf = out["confidence"]
    assert conf[occ].mean() < 0.5 * conf[vis].mean(), (conf[occ].mean(), conf[vis].mean())
    # filled from the background, not the square
    assert np.mean(np.abs(out["disparity_px"][occ] - 6.0) <= 1.0) > 0.9
    assert S.disparity_metrics(out["disparity_px"], gt)["bad1"] < 0.02


def test_disparity_metrics_counts_invalid_as_bad():
    gt = np.array([[1.0, 2.0, np.nan, 4.0, 5.0]])
    d = np.array([[1.5, 3.5, 9.0, np.nan, 7.5]])
    m = S.disparity_metrics(d, gt)
    assert m["n_known"] == 4
    assert m["bad1"] == pytest.approx(3 / 4)  # 3.5 (1.5 px off), NaN, 7.5
    assert m["bad2"] == pytest.approx(2 / 4)  # NaN, 7.5
    assert m["coverage"] == pytest.approx(3 / 4)
    assert m["mae_px"] == pytest.approx((0.5 + 1.5 + 2.5) / 3)
    dm = S.depth_metrics(np.array([1.1, np.nan, 2.0]), np.array([1.0, 2.0, 2.0]))
    assert dm["absrel"] == pytest.approx(0.05) and dm["coverage"] == pytest.approx(2 / 3)


def test_disparity_range():
    assert S.disparity_range(450, _p()) == (0, 64)
    assert S.disparity_range(384, _p()) == (0, 48)
    p = _p(depth_range_m=[0.5, 5.0])
    lo, num = S.disparity_range(640, p, fx=525.0, baseline_m=0.1)
    assert num % 16 == 0 and lo <= 525 * 0.1 / 5.0 and lo + num > 525 * 0.1 / 0.5
    assert S.disparity_range(640, dict(p, num_disparities=40, min_disparity=3)) == (3, 48)


def test_bad_input_names_the_file(tmp_path):
    tex = _grey3(_texture(4, W))
    cv2.imwrite(str(tmp_path / "im2.png"), tex)
    cv2.imwrite(str(tmp_path / "im6.png"), tex[:, :-10])
    with pytest.raises(InputError, match=r"different sizes.*im2\.png.*320x240.*im6\.png.*310x240"):
        S.read_middlebury_pair(tmp_path)
    (tmp_path / "im6.png").write_text("this is not an image")
    with pytest.raises(InputError, match=r"im6\.png: not a decodable image"):
        S.read_middlebury_pair(tmp_path)
    with pytest.raises(InputError, match="missing: not a folder"):
        S.read_middlebury_pair(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="empty: no stereo pair found"):
        S.read_middlebury_pair(tmp_path / "empty")
    K = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])
    for b in (0.0, -0.1):
        with pytest.raises(InputError, match=rf"view_007: stereo baseline_m={b} must be > 0"):
            S.stereo_depth(tex, tex, K, b, _p(), name="view_007")
    with pytest.raises(InputError, match=r"different sizes: view_007 left is 320x240.*310x240"):
        S.stereo_depth(tex, tex[:, :-10], K, 0.1, _p(), name="view_007")
    with pytest.raises(KeyError, match="blocksize"):
        _p(blocksize=5)
    with pytest.raises(ValueError, match="stereo mode 'magic'"):
        S.compute_disparity(tex, tex, _p(mode="magic"))


# Stand-in upstream stages for planning tests: two rendered views of a scene with ground truth
# (the tasks are declared, never run).


_fake_scene = stand_in("test.scene")


_fake_render = stand_in("test.render")


_fake_right = stand_in("test.render_right")


def plan_fake_scene(cfg: dict, g):
    from tasks.core.outputs import DatasetOutput, ViewInput

    scene = g.task(_fake_scene)
    renders = g.map(_fake_render, {f"view_{i:03d}": {"inputs": {"scene": scene}} for i in (0, 1)})
    partners = g.map(_fake_right, {n: {"inputs": {"scene": scene}} for n in renders})
    views = {n: ViewInput(name=n, render=r) for n, r in renders.items()}
    return DatasetOutput(
        meta=scene, views=views, ground_truth=True, renders=renders, stereo_partners=partners
    )


def plan_fake_ingest(cfg: dict, g):
    from tasks.core.outputs import IngestOutput

    ds = g.stage("dataset")
    return IngestOutput(images={}, meta=ds.meta)


def plan_no_pairs(cfg: dict, g):
    from tasks.core.outputs import DatasetOutput

    return DatasetOutput(meta=g.task(_fake_scene), views={})


def _graph(dataset_planner: str, **stereo):
    from pipeline.graph import GraphBuilder

    here = "tests.tasks.test_stereo"
    return GraphBuilder(
        config={
            "dataset": {"impl": f"{here}:{dataset_planner}"},
            "ingest": {"impl": f"{here}:plan_fake_ingest"},
            "stereo": {"impl": "tasks.dense.stereo:plan_sgbm", **_p(**stereo)},
        }
    )


def test_planner_needs_stereo_pairs():
    with pytest.raises(InputError, match="stereo needs stereo pairs"):
        _graph("plan_no_pairs").stage("stereo")


def test_evaluation_keys_do_not_touch_the_matching_tasks():
    out = _graph("plan_fake_scene", tau_m=0.01).stage("stereo")
    assert list(out.depths) == ["view_000", "view_001"]
    assert out.depths["view_000"].label == "stereo.sgbm[view_000]"
    inputs = out.depths["view_000"].inputs
    assert inputs["view"].label == "test.render[view_000]"
    assert inputs["right"].label == "test.render_right[view_000]"
    eval_keys = {"tau_m", "eval_spacing_m", "eval_stride", "eval_min_confidence"}
    sgbm = out.depths["view_000"].params
    assert not eval_keys & set(sgbm) and set(sgbm) == set(S.DEFAULT_PARAMS) - eval_keys
    assert out.cloud_metrics.params["tau_m"] == 0.01
    # changing an evaluation value changes the evaluation's key only
    other = _graph("plan_fake_scene", tau_m=0.02).stage("stereo")
    assert [n.key for n in other.depths.values()] == [n.key for n in out.depths.values()]
    assert other.metrics.key == out.metrics.key
    assert other.cloud_metrics.key != out.cloud_metrics.key
    # and a matching value the matching tasks' keys
    bs = _graph("plan_fake_scene", block_size=5).stage("stereo")
    assert all(bs.depths[n].key != out.depths[n].key for n in out.depths)


def test_pipeline_on_the_indoor_scene(tmp_path):
    from pipeline.app import run

    small = {"n_views": 2, "width": 160, "height": 120, "fx": 131.25, "fy": 131.25}
    config = {
        "dataset": {
            "impl": "tasks.datasets.indoor:plan_indoor",
            **{**SC.DEFAULT_PARAMS, **small, "texture_size": 128},
        },
        "ingest": {
            "impl": "tasks.sparse.ingest:plan_ingest",
            **defaults(IngestConfig, min_images=1),
        },
        "stereo": {"impl": "tasks.dense.stereo:plan_sgbm", **S.DEFAULT_PARAMS},
        "cache": {"root": str(tmp_path / "cache")},
        "cluster": {"kind": "threads", "workers": 2},
    }
    t0 = time.perf_counter()
    man = run(config, tmp_path / "run")
    labels = {t["name"]: t["status"] for t in man["tasks"]}
    assert {"stereo.sgbm[view_000]", "stereo.sgbm[view_001]", "stereo.metrics"} <= set(labels)
    assert {"dataset.render_right[view_000]", "dataset.render_right[view_001]"} <= set(labels)
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    for key in ("stereo.view_000.bad1", "stereo.view_001.coverage", "stereo.bad1"):
        assert key in m, sorted(m)
    assert m["stereo.views"] == 2
    # a small, blurry 160x120 rendering: looser than the full-size scene (about 5 %)
    assert m["stereo.bad1"] < 0.25 and m["stereo.coverage"] > 0.95
    assert m["stereo.absrel"] < 0.08
    # the maps' points against the ground-truth mesh, split by object (no alignment: the
    # renders' poses are the true ones)
    assert "stereo.cloud_metrics" in labels
    for obj in ("block", "box", "sphere", "textured"):
        assert f"stereo.cloud.{obj}.completeness" in m, sorted(m)
    assert m["stereo.cloud.points"] > 0 and m["stereo.cloud.accuracy_median_m"] < 0.01
    assert (tmp_path / "run" / "stereo" / "view_000_disparity.png").is_file()
    depth_mm = cv2.imread(str(tmp_path / "run" / "stereo" / "view_000_depth_mm.png"), -1)
    assert depth_mm.dtype == np.uint16 and depth_mm.shape == (120, 160)
    assert time.perf_counter() - t0 < 60


# Reached with DEFAULT_PARAMS (bad1, all pixels with known ground truth, invalid = bad);
# targets of the issue: tsukuba 4.0 %, venus 3.0 %, teddy 14 %, cones 11 %.
MIDDLEBURY_BAD1 = {"tsukuba": 0.040, "venus": 0.030, "teddy": 0.14, "cones": 0.11}


@needs_data("middlebury_stereo")
def test_middlebury_bad_pixel_rates():
    rows = {}
    for name, target in MIDDLEBURY_BAD1.items():
        left, right, gt, meta = S.read_middlebury_pair(DATA / "middlebury_stereo" / name)
        assert gt is not None and left.shape[:2] == gt.shape, meta
        disp, conf = S.compute_disparity(left, right, _p())
        m = S.disparity_metrics(disp, gt)
        rows[name] = m
        assert m["bad1"] <= target, (name, m)
        assert m["coverage"] > 0.99, (name, m)
    # the scales and the unknown (0) pixels are read right: tsukuba's GT is 0..14 px at 1/16
    # with an unknown border, venus is known everywhere
    gt = S.read_middlebury_pair(DATA / "middlebury_stereo" / "tsukuba")[2]
    assert np.isnan(gt[:10]).all() and np.nanmax(gt) == 14.0
    assert rows["venus"]["n_known"] == 383 * 434
