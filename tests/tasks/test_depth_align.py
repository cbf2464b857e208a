"""depth_align: relative (monocular) depth made metric by a per-image fit.

Known answers: synthetic relative maps that are exact affine maps of depth or of inverse
depth (plus noise), sparse samples of the true depth with a known share made wrong by a
factor of 2, tiny ONNX models built here whose outputs are known functions of their input,
and the built-in scene through the command line (the acceptance: AbsRel after alignment
at most 2 % with 20 % wrong samples, the plain least-squares fit beside it)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.taskdef import defaults
from tasks.core import depth_align as da
from tasks.core.artifacts import ImageArtifact, InputError, SparseModel
from tasks.core.geometry import backproject, intrinsics, project
from tasks.dense import depth_align as DA
from tests.conftest import cli, manifest, metrics

H, W = 120, 160
K = intrinsics(130.0, 130.0, (W - 1) / 2, (H - 1) / 2)
EYE = np.hstack([np.eye(3), np.zeros((3, 1))])


def _p(**overrides) -> dict:
    """The stage's defaults with ``overrides``: what a run passes to the tasks."""
    return defaults(DA.FitConfig, **overrides)


def _scene_depth() -> np.ndarray:
    """(H, W) metres: a floor receding from 1 to 4.5 m, a wavy wall, a near box at 0.8 m."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z = 1.0 + 3.0 * (1 - v / H) + 0.5 * np.sin(u / 20)
    z[30:60, 40:80] = 0.8
    return z


def _samples(z, n, rng, noise=0.002):
    """n random pixels: their flat indices and their depth with relative noise ``noise``."""
    idx = rng.choice(z.size, n, replace=False)
    return idx, z.ravel()[idx] * (1 + rng.normal(0.0, noise, n))


# ------------------------------------------------------------------------------ the fit


@pytest.mark.parametrize("factors", [(2.0, 0.5), (2.0,)], ids=["x2 or x0.5", "x2"])
def test_acceptance_robust_fit_within_2pct_with_20pct_wrong_samples(factors):
    """Relative depth = an unknown affine map of true inverse depth + noise; 20 % of the
    sparse metric samples wrong by a factor of 2: AbsRel after the robust fit <= 2 %, the
    plain least-squares fit of the same samples clearly worse."""
    z = _scene_depth()
    rows = []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        rel = da.synthetic_relative(z, 0.002, rng)
        idx, m = _samples(z, 2000, rng)
        m, wrong = da.corrupt(m, 0.2, rng, factors)
        assert wrong.sum() == 400
        r = rel.ravel()[idx]
        robust, plain = da.fit_binned(r, m), da.fit_lstsq(r, m)
        a_robust = da.absrel(da.apply_fit(robust, rel), z)
        a_plain = da.absrel(da.apply_fit(plain, rel), z)
        rows.append((a_robust, a_plain))
        assert robust.form == "inverse"
        assert robust.n_inliers <= 2000 - 380  # the wrong samples were set aside
    print("\nAbsRel robust / plain least squares:",
          ", ".join(f"{a:.4f} / {b:.4f}" for a, b in rows))  # fmt: skip
    for a_robust, a_plain in rows:
        assert a_robust <= 0.02
        assert a_plain > 2 * a_robust and a_plain > 0.02


def test_without_wrong_samples_both_fits_agree_and_reach_the_noise_floor():
    z = _scene_depth()
    rng = np.random.default_rng(5)
    rel = da.synthetic_relative(z, 0.0, rng)
    idx, m = _samples(z, 1000, rng, noise=0.0)
    robust, plain = da.fit_binned(rel.ravel()[idx], m), da.fit_lstsq(rel.ravel()[idx], m)
    assert da.absrel(da.apply_fit(robust, rel), z) < 1e-3
    assert da.absrel(da.apply_fit(plain, rel), z) < 1e-4  # exact data: the exact line
    assert robust.form == plain.form == "inverse"


def test_linear_form_recovered_when_relative_is_affine_in_depth():
    z = _scene_depth()
    rng = np.random.default_rng(1)
    rel = 0.25 * z - 0.1 + rng.normal(0, 1e-4, z.shape)  # d = 4 r + 0.4
    idx, m = _samples(z, 1500, rng, noise=0.0)
    m, _ = da.corrupt(m, 0.2, rng)
    fit = da.fit_binned(rel.ravel()[idx], m)
    assert fit.form == "linear"
    assert fit.a == pytest.approx(4.0, rel=2e-3) and fit.b == pytest.approx(0.4, abs=3e-3)
    assert da.absrel(da.apply_fit(fit, rel), z) < 1e-3


def test_the_form_is_chosen_by_the_residual():
    """Inverse-depth data: the inverse form's residual is the smaller and wins; forced to the
    linear form the same samples give a larger residual (and a worse map)."""
    z = _scene_depth()
    rng = np.random.default_rng(2)
    rel = da.synthetic_relative(z, 0.001, rng)
    idx, m = _samples(z, 1500, rng)
    r = rel.ravel()[idx]
    both = da.fit_binned(r, m)
    inv, lin = da.fit_binned(r, m, forms=("inverse",)), da.fit_binned(r, m, forms=("linear",))
    assert both == inv and inv.residual < lin.residual / 3
    assert da.absrel(da.apply_fit(lin, rel), z) > 3 * da.absrel(da.apply_fit(inv, rel), z)
    plain = da.fit_lstsq(r, m)
    assert plain.form == "inverse"
    assert da.fit_lstsq(r, m, forms=("linear",)).residual > plain.residual
    with pytest.raises(ValueError, match="forms"):
        da.fit_binned(r, m, forms=("cubic",))


def test_masked_nan_and_sky_pixels_stay_unknown():
    z = _scene_depth()
    rng = np.random.default_rng(3)
    rel = da.synthetic_relative(z, 0.0, rng).astype(np.float64)
    idx, m = _samples(z, 1000, rng, noise=0.0)
    fit = da.fit_binned(rel.ravel()[idx], m)
    rel[:5] = np.nan  # invalid network output
    sky = np.zeros_like(rel, bool)
    sky[10:20, :30] = True
    rel[sky] = fit.r_min - 0.5 * (fit.r_max - fit.r_min)  # far below any sample: "sky"
    d = da.apply_fit(fit, rel, range_margin=0.1)
    assert d.dtype == np.float32 and d.shape == (H, W)
    assert np.isnan(d[:5]).all() and np.isnan(d[sky]).all()
    # every other pixel within 10 % of the samples' span of their range has its depth; the
    # few nearer than any sample by more (the floor's nearest corner) are left unknown too
    pad = 0.1 * (fit.r_max - fit.r_min)
    with np.errstate(invalid="ignore"):
        inside = (rel >= fit.r_min - pad) & (rel <= fit.r_max + pad)
    rest = np.ones_like(sky)
    rest[:5], rest[sky] = False, False
    assert np.isfinite(d[rest & inside]).all() and np.isnan(d[rest & ~inside]).all()
    assert (rest & ~inside).sum() < 0.002 * rest.sum()
    # without the range limit the inverse form still refuses depths beyond infinity
    d_all = da.apply_fit(fit, rel)
    beyond = fit.a * rel + fit.b <= 0
    assert beyond[sky].all() and np.isnan(d_all[beyond]).all()
    # a depth limit
    capped = da.apply_fit(fit, rel, max_depth=3.0)
    assert np.isnan(capped[z > 3.01]).all() and np.isfinite(capped[rest & (z < 2.99)]).all()
    # AbsRel counts only pixels valid in both maps
    assert da.absrel(d, z) < 1e-3


def test_too_few_samples_or_a_constant_relative_map_is_refused():
    with pytest.raises(ValueError, match="valid samples"):
        da.fit_binned(np.arange(5.0), np.ones(5))
    with pytest.raises(ValueError, match="same at every sample"):
        da.fit_lstsq(np.ones(50), np.linspace(1, 2, 50))


def test_depth_camera_samples_land_on_the_colour_grid():
    """A half-resolution depth camera with the colour camera's centre and orientation."""
    K_d = intrinsics(65.0, 65.0, (W / 2 - 1) / 2, (H / 2 - 1) / 2)
    z_d = np.full((H // 2, W // 2), 2.0)
    z_d[:, :10] = np.nan
    uv, z = da.depth_camera_samples(z_d, K_d, K, 300, np.random.default_rng(0))
    assert len(z) == 300 and np.allclose(z, 2.0)
    # colour pixel = (depth pixel + 0.5) * 2 - 0.5 (the same rays through pixel corners)
    X = backproject(K, EYE, uv, z)
    uv_d, _ = project(K_d, EYE, X)
    assert np.allclose(uv, (uv_d + 0.5) * 2 - 0.5, atol=1e-9)
    assert (uv_d[:, 0] >= 9.5).all()


# ------------------------------------------------------------------------------ the stage


def _image(name="view_000", rgb=None) -> ImageArtifact:
    if rgb is None:
        rgb = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    return ImageArtifact(name=name, source="render", ok=True, rgb=rgb)


def test_sfm_samples_give_model_units_and_the_model_camera():
    """metric=sfm: the view's observations, their points' z in its camera; the map carries
    the model's K and pose and its units (``model`` unless the model is metric)."""
    z = _scene_depth()
    rng = np.random.default_rng(4)
    uv = np.stack([rng.uniform(0, W - 1, 600), rng.uniform(0, H - 1, 600)], 1)
    zi = z[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)]
    pose = np.hstack([np.eye(3), np.array([[0.1], [0.0], [0.0]])])
    X = backproject(K, pose, uv, zi)
    model = SparseModel(
        names=["view_000"], width=[W], height=[H], registered=np.array([True]),
        K=K[None], dist=np.zeros((1, 4)), cam_from_world=pose[None], points_xyz=X,
        obs_view=np.zeros(600, np.int32), obs_point=np.arange(600, dtype=np.int32),
        obs_uv=uv, metric=False,
    )  # fmt: skip
    rel = DA.RelativeDepth(name="view_000", relative=da.synthetic_relative(z, 0.0, rng))
    av = DA.align_view(_p(metric="sfm"), _image(), rel, model=model)
    assert av.units == "model" and av.method == "depth_align" and not av.problem
    assert np.allclose(av.K, K) and np.allclose(av.cam_from_world, pose)
    assert av.values["samples"] == 600
    # nearest-pixel depths at sub-pixel observations: a few per mille, not more
    assert da.absrel(av.depth_z_m, z) < 0.01
    assert "absrel" not in av.values  # no ground truth given
    other = SparseModel(names=["view_001"], width=[W], height=[H], registered=np.array([True]),
                        K=K[None], cam_from_world=pose[None])  # fmt: skip
    av = DA.align_view(_p(metric="sfm"), _image(), rel, model=other)
    assert "not registered" in av.problem and av.depth_z_m.size == 0


def test_relative_files_npy_and_16bit_png(tmp_path):
    import cv2

    rel = np.linspace(0, 1, 60 * 80, dtype=np.float32).reshape(60, 80)
    np.save(tmp_path / "view_000.npy", rel)
    cv2.imwrite(str(tmp_path / "view_001.png"), np.round(rel * 65535).astype(np.uint16))
    found = DA._relative_files({"relative_dir": str(tmp_path)}, ["view_000", "view_001"])
    assert found == {"view_000": str(tmp_path / "view_000.npy"),
                     "view_001": str(tmp_path / "view_001.png")}  # fmt: skip
    p = _p(relative="files")
    a = DA.relative_task(p, _image(), relative_file=found["view_000"])
    b = DA.relative_task(p, _image("view_001"), relative_file=found["view_001"])
    assert a.relative.shape == b.relative.shape == (H, W)  # resized to the image
    assert np.allclose(a.relative * 65535, b.relative, atol=1.0)
    with pytest.raises(InputError, match=r"view_002\.npy"):
        DA._relative_files({"relative_dir": str(tmp_path)}, ["view_002"])
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(InputError, match=r"rgb\.png: 3 channels"):
        DA.file_relative(tmp_path / "rgb.png")


# ------------------------------------------------------------------------------ ONNX


def _onnx_model(path, graph_nodes, inputs, outputs, initializers=()):
    import onnx
    from onnx import helper

    graph = helper.make_graph(graph_nodes, "depth", inputs, outputs, list(initializers))
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return str(path)


def channel_mean_model(path) -> str:
    """A model with a dynamic input size whose output is the mean over its input channels."""
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, "h", "w"])
    y = helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, "h", "w"])
    node = helper.make_node("ReduceMean", ["image"], ["depth"], axes=[1], keepdims=1)
    return _onnx_model(path, [node], [x], [y])


def constant_map_model(path, C: np.ndarray, k: float, in_hw=(60, 80)) -> str:
    """A model with a static (1, 3, h, w) input whose output is ``C + k * mean(input)``:
    a fixed map (1, 1, H, W) shifted by a known function of the image."""
    from onnx import TensorProto, helper, numpy_helper

    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, *in_hw])
    y = helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, *C.shape])
    inits = [numpy_helper.from_array(C.astype(np.float32)[None, None], "C"),
             numpy_helper.from_array(np.array(k, np.float32), "k")]  # fmt: skip
    nodes = [helper.make_node("ReduceMean", ["image"], ["m"], axes=[1, 2, 3], keepdims=1),
             helper.make_node("Mul", ["m", "k"], ["km"]),
             helper.make_node("Add", ["C", "km"], ["depth"])]  # fmt: skip
    return _onnx_model(path, nodes, [x], [y], inits)


def test_onnx_preprocessing_and_output_resizing(tmp_path):
    """The channel-mean model at 40 x 30: the relative map is the mean over channels of the
    resized, normalised image, resized back bilinearly to the image size."""
    import cv2

    path = channel_mean_model(tmp_path / "mean.onnx")
    img = _image()
    p = _p(relative="onnx", input_width=40, input_height=30)
    rel = DA.relative_task(p, img, onnx_model=path)
    small = cv2.resize(img.rgb, (40, 30), interpolation=cv2.INTER_AREA) / 255.0
    norm = (small - np.array(p["mean"])) / np.array(p["std"])
    expect = cv2.resize(norm.mean(axis=2).astype(np.float32), (W, H),
                        interpolation=cv2.INTER_LINEAR)  # fmt: skip
    assert rel.relative.shape == (H, W) and rel.source == "onnx"
    assert np.allclose(rel.relative, expect, atol=1e-5)
    # a dynamic input needs a size
    with pytest.raises(InputError, match="dynamic"):
        DA.relative_task(_p(relative="onnx"), img, onnx_model=path)


def test_onnx_static_size_wins_and_a_conflicting_size_is_refused(tmp_path):
    path = constant_map_model(tmp_path / "c.onnx", np.ones((H, W)), 0.0)
    out = DA.relative_task(_p(relative="onnx"), _image(), onnx_model=path)
    assert np.allclose(out.relative, 1.0)
    with pytest.raises(InputError, match="input_width=64 but the model"):
        DA.relative_task(_p(relative="onnx", input_width=64), _image(), onnx_model=path)


def test_an_unreadable_model_file_is_named(tmp_path):
    bad = tmp_path / "not_a_model.onnx"
    bad.write_bytes(b"these are not protobuf bytes")
    with pytest.raises(InputError, match=r"not_a_model\.onnx: not a model onnxruntime"):
        DA.relative_task(_p(relative="onnx"), _image(), onnx_model=str(bad))


SMALL = ["dataset=indoor", "~sfm", "dataset.n_views=3", "dataset.width=160",
         "dataset.height=120", "dataset.fx=131.25", "dataset.fy=131.25",
         "dataset.texture_size=256", "depth_align=fit"]  # fmt: skip


def test_a_missing_model_file_is_named_before_any_work(tmp_path):
    from pipeline.config import compose_config
    from pipeline.graph import build_graph

    missing = tmp_path / "nowhere" / "depth.onnx"
    cfg = compose_config([*SMALL, f"depth_align.model={missing}"])
    with pytest.raises(InputError, match=rf"depth_align.model={missing}: no such file"):
        build_graph(cfg)
    cfg = compose_config(SMALL)
    with pytest.raises(InputError, match="needs depth_align.model=PATH"):
        build_graph(cfg)


def _read(run_dir, label):
    from pipeline.store import Store

    man = manifest(run_dir)
    key = next(t["key"] for t in man["tasks"] if t["name"] == label)
    return Store(man["config"]["cache"]["root"]).read(key)


@pytest.mark.slow
def test_the_stage_end_to_end_synthetic_then_a_generated_onnx_model(tmp_path):
    """The command line on the built-in scene (3 views at 160 x 120, no SfM, the simulated
    depth camera's samples):

    1. ``relative=synthetic`` with 20 % of the samples wrong by a factor of 2: the
       acceptance through the stage (AbsRel <= 2 %, plain least squares worse);
    2. ``relative=onnx``: a generated model whose output is view_000's true inverse depth
       plus ``k`` x the mean of its (normalised, resized) input.  Its relative map is that,
       exactly; aligned, view_000 scores AbsRel < 1 %, the other views (whose depth the
       model does not know) far worse; metrics.json has the stage's names, finite.
    """
    cache = tmp_path / "cache"
    run1 = tmp_path / "synthetic"
    cli(*SMALL, "depth_align.relative=synthetic", "depth_align.outlier_fraction=0.2",
        f"hydra.run.dir={run1}", f"cache.root={cache}")  # fmt: skip
    m = metrics(run1)
    print(f"\nsynthetic: AbsRel {m['depth_align.absrel']:.4f}, plain least squares "
          f"{m['depth_align.lstsq_absrel']:.4f}")  # fmt: skip
    assert m["depth_align.views"] == 3
    assert m["depth_align.absrel"] <= 0.02
    assert m["depth_align.lstsq_absrel"] > 2 * m["depth_align.absrel"]
    assert m["depth_align.view_000.wrong_samples"] == 0.2 * m["depth_align.view_000.samples"]
    assert (run1 / "depth_align" / "view_000.png").stat().st_size > 1000

    truth = np.asarray(_read(run1, "dataset.render[view_000]").depth_z_m, np.float64)
    assert truth.shape == (H, W) and np.isfinite(truth).all()
    k = 0.01
    path = constant_map_model(tmp_path / "model.onnx", 1.0 / truth, k)
    run2 = tmp_path / "onnx"
    cli(*SMALL, "depth_align.relative=onnx", f"depth_align.model={path}",
        f"hydra.run.dir={run2}", f"cache.root={cache}")  # fmt: skip
    m = metrics(run2)
    for name in ("depth_align.absrel", "depth_align.lstsq_absrel", "depth_align.view_000.absrel"):
        assert math.isfinite(m[name]), name
    print(f"onnx: view_000 AbsRel {m['depth_align.view_000.absrel']:.5f}, view_001 "
          f"{m['depth_align.view_001.absrel']:.3f}")  # fmt: skip
    assert m["depth_align.view_000.absrel"] < 0.01
    assert m["depth_align.view_000.inverse"] == 1.0
    assert min(m["depth_align.view_001.absrel"], m["depth_align.view_002.absrel"]) > 0.05

    import cv2

    image = _read(run2, "ingest.image[view_000]")
    rel = _read(run2, "depth_align.relative[view_000]")
    p = _p()
    small = cv2.resize(image.rgb, (80, 60), interpolation=cv2.INTER_AREA) / 255.0
    shift = k * float(((small - np.array(p["mean"])) / np.array(p["std"])).mean())
    assert np.allclose(rel.relative, 1.0 / truth + shift, atol=1e-5)
    aligned = _read(run2, "depth_align.view[view_000]")
    assert aligned.units == "m" and aligned.method == "depth_align"
    assert da.absrel(aligned.depth_z_m, truth) == pytest.approx(m["depth_align.view_000.absrel"])
    # the relative maps are cached apart from the fit: a fit value reruns no network
    run3 = tmp_path / "onnx_bins"
    cli(*SMALL, "depth_align.relative=onnx", f"depth_align.model={path}",
        "depth_align.bins=16", f"hydra.run.dir={run3}", f"cache.root={cache}")  # fmt: skip
    status = {t["name"]: t["status"] for t in manifest(run3)["tasks"]}
    assert status["depth_align.relative[view_000]"] == "cached"
    assert status["depth_align.view[view_000]"] == "computed"
