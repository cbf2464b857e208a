"""The learned MVS network (densify=mvsnet): its geometry with known answers, the JAX training
graph and the exported ONNX models computing the same thing, a tiny training run whose loss
falls and whose exported weights load and infer, and the shipped weights on a textured plane."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.taskdef import defaults
from tasks.core import mvsnet as net
from tasks.core.artifacts import DepthMap, ImageArtifact, SparseModel

jax = pytest.importorskip("jax", reason="the training extra: pip install -e '.[train]'")
pytest.importorskip("onnx")
jnp = jax.numpy
from tasks.learn import mvsnet_train as mt  # noqa: E402

K = np.array([[100.0, 0.0, 47.5], [0.0, 100.0, 31.5], [0.0, 0.0, 1.0]])


def _pose(tx: float = 0.0) -> np.ndarray:
    T = np.eye(4)[:3].copy()
    T[0, 3] = tx
    return T


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A random texture with detail at several scales (uint8 RGB)."""
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for s in (2, 4, 8, 16):
        n = rng.random((h // s + 2, w // s + 2)).astype(np.float32)
        img += cv2.resize(n, (w + 2 * s, h + 2 * s), interpolation=cv2.INTER_CUBIC)[s:-s, s:-s]
    img = (img - img.min()) / (img.max() - img.min())
    return np.repeat((img * 255).astype(np.uint8)[..., None], 3, axis=2)


def test_plane_homography_of_a_fronto_parallel_plane_is_the_disparity_shift():
    # source camera 0.1 m to the right (x_src = x_ref - 0.1): a plane at z maps u -> u - f b / z
    rho = net.inverse_depth_planes(0.5, 4.0, 5)
    H = net.plane_homographies(K, _pose(), K, _pose(-0.1), rho)
    for Hd, r in zip(H, rho, strict=True):
        q = Hd @ np.array([20.0, 10.0, 1.0])
        assert q[0] / q[2] == pytest.approx(20.0 - 100.0 * 0.1 * r, abs=1e-9)
        assert q[1] / q[2] == pytest.approx(10.0, abs=1e-9)


def test_index_and_depth_are_inverse_and_planes_uniform_in_inverse_depth():
    near, far, n = 0.6, 2.4, 64
    idx = np.array([0.0, 10.25, 63.0])
    d = net.index_to_depth(idx, near, far, n)
    assert d[0] == pytest.approx(near) and d[-1] == pytest.approx(far)
    np.testing.assert_allclose(net.depth_to_index(d, near, far, n), idx, atol=1e-9)
    rho = net.inverse_depth_planes(near, far, n)
    np.testing.assert_allclose(np.diff(rho), np.diff(rho)[0])
    np.testing.assert_allclose(1 / net.index_to_depth(np.arange(n), near, far, n), rho)


def test_variance_volume_is_zero_at_the_true_plane_of_a_shifted_copy():
    rng = np.random.default_rng(0)
    ref = rng.random((4, 30, 40)).astype(np.float32)
    # a source 0.1 m to the right sees ref pixel u at u - f_q b / z; f_q = 25 (K / 4), and
    # z = 1.25 makes that 2 feature pixels: src(x) = ref(x + 2)
    src = np.zeros_like(ref)
    src[:, :, :-2] = ref[:, :, 2:]
    z = 25.0 * 0.1 / 2.0
    rho = np.array([1 / (z * 0.8), 1 / z, 1 / (z * 1.25)])
    Kq = net.scaled_k(K, 1 / net.STRIDE)
    H = net.plane_homographies(Kq, _pose(), Kq, _pose(-0.1), rho)
    var = net.variance_volume(ref, [src], [H])
    inner = var[:, :, :, 4:-4].mean(axis=(0, 2, 3))
    assert inner[1] < 1e-10 and inner[0] > 1e-3 and inner[2] > 1e-3


def test_soft_argmin_and_confidence_of_a_peaked_distribution():
    D = 16
    logits = np.full((D, 2, 3), -50.0, np.float32)
    logits[5] = 0.0
    logits[6] = 0.0  # half at plane 5, half at 6: index 5.5
    idx, conf = net.soft_argmin(net.softmax_planes(logits))
    np.testing.assert_allclose(idx, 5.5, atol=1e-5)
    np.testing.assert_allclose(conf, 1.0, atol=1e-5)


def test_jax_graph_and_exported_onnx_compute_the_same(tmp_path):
    rng = np.random.default_rng(1)
    p = mt.init_params(0)
    for v in p.values():  # non-zero biases and a strong last layer: every path matters
        if isinstance(v, dict):
            v["b"] = rng.normal(0, 0.1, v["b"].shape).astype(np.float32)
    p["p"]["w"] *= 100
    p["e3"]["w"] *= 100
    mt.export_onnx(p, tmp_path, {"test": True})
    m = net.MvsnetModel.load(tmp_path)
    img = rng.normal(size=(3, 32, 48)).astype(np.float32)
    np.testing.assert_allclose(
        m.feature_map(img), np.asarray(mt.features(p, jnp.asarray(img[None]))[0]), atol=1e-4
    )
    var = rng.random((16, 8, 8, 12)).astype(np.float32)
    np.testing.assert_allclose(
        m.logits(var), np.asarray(mt.regularise(p, jnp.asarray(var[None]))[0]), atol=1e-3
    )
    x = rng.normal(size=(4, 32, 48)).astype(np.float32)
    got = m.refine.run(None, {"input": x[None]})[0][0, 0]
    np.testing.assert_allclose(got, np.asarray(mt.refine(p, jnp.asarray(x[None]))[0]), atol=1e-4)


def test_jax_sampling_matches_opencvs_and_the_plane_homography():
    rng = np.random.default_rng(2)
    feat = rng.random((3, 20, 30)).astype(np.float32)
    rho = net.inverse_depth_planes(0.5, 2.0, 4)
    Kq = net.scaled_k(K, 1 / net.STRIDE)
    T = _pose(-0.05)
    T[1, 3] = 0.02
    planes = np.broadcast_to(rho[:, None, None], (4, 16, 24))
    xy = net.sample_coords(Kq, _pose(), Kq, T, planes)
    # per-pixel sampling of constant planes is the plane-induced homography
    H = net.plane_homographies(Kq, _pose(), Kq, T, rho)
    q = H[2] @ np.array([5.0, 7.0, 1.0])
    assert xy[:, 2, 7, 5] == pytest.approx(q[:2] / q[2], abs=1e-4)
    got = np.asarray(mt.bilinear(jnp.asarray(feat), jnp.asarray(xy[0]), jnp.asarray(xy[1])))
    zero = np.zeros((3, 16, 24), np.float32)
    # with a zero reference and one source the variance is warped^2 / 4
    for cv in (
        np.sqrt(4 * net.variance_volume(zero, [feat], [H])),
        np.sqrt(4 * net.variance_volume_at(zero, Kq, _pose(), [(feat, Kq, T)], planes)),
    ):
        # OpenCV interpolates with 1/32-pixel weights: agreement to that precision
        assert np.abs(np.abs(got) - cv).max() < 0.04
        assert np.median(np.abs(np.abs(got) - cv)) < 0.005


def test_fine_hypotheses_span_the_band_around_the_estimate():
    rho = net.inverse_depth_planes(0.5, 2.0, 64)
    est = np.array([[10.0, 40.5]])
    hyp, base, scale = net.fine_hypotheses(est, rho, 32, 8.0)
    assert hyp.shape == (32, 1, 2) and scale == pytest.approx(8 / 31)
    step = rho[1] - rho[0]
    # first and last hypotheses 4 first-pass planes either side of the estimate
    np.testing.assert_allclose(hyp[0], rho[0] + step * (est - 4), rtol=1e-9)
    np.testing.assert_allclose(hyp[-1], rho[0] + step * (est + 4), rtol=1e-9)
    np.testing.assert_allclose(base + scale * 15.5, est, atol=1e-5)


K_PLANE = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]])


def _plane_views(z: float = 1.0, n: int = 3, baseline: float = 0.05, flat=None):
    """A textured fronto-parallel plane at depth z, seen by n cameras along x (320 x 240);
    ``flat``: (rows, columns) slices of the plane's texture (the first view's pixels) painted
    one grey, a textureless patch."""
    W, H = 320, 240
    margin = 60
    tex = _texture(H, W + margin, seed=3)
    if flat is not None:
        tex[flat] = 128
    views = []
    for i in range(n):
        tx = -baseline * i  # camera i at x = baseline * i (cam_from_world t = -C)
        shift = 300.0 * baseline * i / z  # the plane moves left in the image by f b / z
        u = np.arange(W) + shift
        img = np.stack([np.interp(u, np.arange(W + margin), tex[r, :, 0]) for r in range(H)])
        rgb = np.repeat(img.astype(np.uint8)[..., None], 3, axis=2)
        views.append((rgb, K_PLANE, _pose(tx)))
    return views


def test_tiny_training_run_loss_falls_and_exported_weights_load_and_infer(tmp_path):
    from tasks.datasets import mvs_scenes as M

    params = M.resolve_params(
        {
            "width": 192,
            "height": 128,
            "fx_range_px": [135.0, 180.0],
            "views_per_scene": 3,
            "texture_size": 64,
            "sphere_segments": 32,
            "cylinder_segments": 24,
        }
    )
    scenes = [M.render_training_scene(params, i) for i in range(2)]
    cfg = {"steps": 40, "num_depths": 16, "crop": [64, 96], "source_margin": [32, 32],
           "max_sources": 2, "learning_rate": 3e-3, "log_every": 10, "seed": 0}  # fmt: skip
    p, history = mt.train(scenes, cfg)
    assert [h["step"] for h in history] == [10, 20, 30, 40]
    assert history[-1]["loss"] < 0.8 * history[0]["loss"]
    mt.export_onnx(p, tmp_path, {"log": history})
    model = net.MvsnetModel.load(tmp_path)
    assert model.record["log"][-1]["step"] == 40
    sc = scenes[0]
    srcs = [(sc.images[v], sc.K[v], sc.cam_from_world[v][:3]) for v in (1, 2)]
    near, far = float(sc.near_m[0]), float(sc.far_m[0])
    depth, conf, _ = net.infer_depth(
        model, sc.images[0], sc.K[0], sc.cam_from_world[0][:3], srcs, near, far, 16
    )
    assert depth.shape == sc.depth_z_m[0].shape
    assert np.isfinite(depth).mean() > 0.9 and ((conf >= 0) & (conf <= 1)).all()


def test_shipped_weights_recover_a_textured_plane():
    views = _plane_views(z=1.0)
    model = net.MvsnetModel.load()
    (rgb, Kr, Tr), srcs = views[0], views[1:]
    depth, conf, _ = net.infer_depth(model, rgb, Kr, Tr, srcs, 0.6, 2.0, 64)
    inner = depth[16:-16, 16:-48]  # the sources see the plane's right part only partly
    absrel = np.nanmedian(np.abs(inner - 1.0))
    assert absrel < 0.04, absrel  # measured 0.029 (the plane sweep's is below 0.005)


def _plane_task(views, **values):
    from tasks.dense import mvsnet as dm

    names = [f"v{i}" for i in range(len(views))]
    imgs = [
        ImageArtifact(name=n, source="render", ok=True, rgb=v[0])
        for n, v in zip(names, views, strict=True)
    ]
    model = SparseModel(
        names=names,
        width=[320] * len(views),
        height=[240] * len(views),
        K=np.stack([K_PLANE] * len(views)),
        dist=np.zeros((len(views), 4)),
        cam_from_world=np.stack([v[2] for v in views]),
        registered=np.ones(len(views), bool),
        metric=True,
    )
    params = {
        **defaults(dm.MvsnetDensifyConfig, **values),
        "ref": "v0",
        "sources": names[1:],
        "depth_min": 0.6,
        "depth_max": 2.0,
    }
    return dm._depth_task(params, imgs[0], imgs[1:], model, **dm.weight_files(None))


def test_densify_task_writes_a_depth_map_in_the_model_frame():
    out = _plane_task(_plane_views(z=1.0))  # a run's values and the planner's data
    assert isinstance(out, DepthMap) and out.method == "mvsnet" and out.units == "m"
    assert out.depth_z_m.shape == (240, 320) and out.sources == ["v1", "v2"]
    inner = out.depth_z_m[16:-16, 16:-48]
    assert np.isfinite(inner).mean() > 0.8
    assert np.nanmedian(np.abs(inner - 1.0)) < 0.003  # measured 0.0005


def test_photometric_refinement_sharpens_texture_and_keeps_the_networks_flat_depth():
    """On a textured plane the refinement brings the network's depth (error 3 %) to the
    plane sweep's precision; in a textureless patch, where NCC says nothing, the network's
    depth stays (the plane sweep has none there)."""
    rows, cols = slice(80, 160), slice(100, 180)
    views = _plane_views(z=1.0, flat=(rows, cols))
    raw = _plane_task(views, refine_iterations=0).depth_z_m
    refined = _plane_task(views).depth_z_m
    textured = np.zeros((240, 320), bool)
    textured[16:-16, 16:-48] = True
    textured[70:170, 90:190] = False
    err = lambda d, m: float(np.nanmedian(np.abs(d[m] - 1.0)))  # noqa: E731
    print(f"\ntextured: network {err(raw, textured):.4f}, refined {err(refined, textured):.4f}")
    assert err(raw, textured) > 0.01  # measured 0.029
    assert err(refined, textured) < 0.003
    inner = np.zeros((240, 320), bool)
    inner[rows.start + 10 : rows.stop - 10, cols.start + 10 : cols.stop - 10] = True
    assert np.isfinite(raw[inner]).mean() > 0.5  # measured 0.60: the network's confidence
    np.testing.assert_array_equal(refined[inner], raw[inner])


@pytest.mark.slow
def test_indoor_end_to_end_with_the_shipped_weights(tmp_path):
    """The built-in scene (never seen in training), small, known poses: MVSNet depth maps
    through the plane sweep's filter and fusion, scored against the ground truth."""
    from tests.conftest import cli, manifest, metrics, statuses
    from tests.tasks.test_densify_planesweep import UPSTREAM  # 12 views at 320x240, known poses

    run = tmp_path / "run"
    cli(
        *UPSTREAM,
        "densify=mvsnet",
        "views.num_sources=3",
        f"cache.root={tmp_path / 'cache'}",
        f"hydra.run.dir={run}",
    )
    st = statuses(manifest(run))
    assert sum(k.startswith("densify.mvsnet[") for k in st) == 12
    m = metrics(run)
    print(f"\nAbsRel {m['dense.depth_absrel']:.4f}, F-score {m['dense.fscore']:.3f}")
    # measured: AbsRel 0.026, F-score 0.751 (half the resolution and twice the view spacing the
    # network was trained for; the full-size figures are benchmarks/densify_mvsnet.py's)
    assert m["dense.depth_absrel"] < 0.04, m["dense.depth_absrel"]
    assert m["dense.fscore"] > 0.65, m["dense.fscore"]
