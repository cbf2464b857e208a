"""Training the learned MVS network (:mod:`tasks.core.mvsnet`) on generated scenes, with JAX on
the CPU, and exporting it to the three ONNX models that ``densify=mvsnet`` runs.

Plain functions over :class:`~tasks.core.artifacts.MvsTrainingScene` results (the
``training_data=mvsnet`` stage); ``training/train_mvsnet.py`` is the command that renders the set
through the pipeline's cache and calls :func:`train` and :func:`export_onnx`.

Why JAX: on PyPI it installs for the CPU in seconds (jax + jaxlib, ~120 MB unpacked), while
PyPI's torch for Linux brings the CUDA libraries (gigabytes), which CI would install for a tiny
training run; XLA's CPU convolutions are fast enough to train this network on two cores.  The
training extra (``pip install -e '.[train]'``) adds jax, optax and onnx; inference needs none
of them.

Hand-written here (no library has them for JAX): the bilinear homography warp of the feature
maps (the same sampling as OpenCV's ``warpPerspective`` used at inference, zero outside), the
2x2x2 transposed convolution (a reshape of an einsum, exactly ONNX's ``ConvTranspose`` with
kernel 2 and stride 2) and the ONNX graphs (``onnx.helper``).  A training sample is a crop of a
reference view (``crop`` pixels) with its nearest views on the camera arc as sources, each
source cropped to the region the reference crop sees (so the features are not computed for
pixels no plane reaches); the depth range is the crop's true 1st to 99th percentile, or for a
share ``view_range_fraction`` of the samples the whole view's (as at inference, where the
views stage gives one range per view), widened at random, as a views stage's SfM range is
wider than the truth.  A share ``fine_fraction`` of
the samples is for the second pass instead: per-pixel hypotheses in a band around a first
estimate (the truth plus a smooth error of about a plane;
:func:`tasks.core.mvsnet.fine_hypotheses`).
The loss is the mean absolute error of the plane index (scale-free: the same for a room and a
table top) of the 1/4-resolution map and of the refined full-resolution map, plus the
cross-entropy of the hypotheses' probabilities, over the pixels whose true depth lies in the
range.
"""

from __future__ import annotations

import json
import logging
import math
import time
from functools import partial

import numpy as np

from tasks.core import mvsnet as net

log = logging.getLogger(__name__)

DEFAULT_TRAIN: dict = {
    "seed": 0,
    "steps": 3000,
    "minutes": 0.0,  # > 0: stop after this many minutes (whichever comes first)
    "learning_rate": 1e-3,
    "num_depths": 64,
    "crop": [160, 224],  # reference crop, full-resolution pixels (multiples of 16)
    "source_margin": [64, 96],  # source crop = reference crop + this, full-resolution pixels
    "max_sources": 4,
    "fine_fraction": 0.0,  # share of samples for the second pass (a band around an estimate)
    "fine_planes": 32,
    "fine_span": 8.0,  # first-pass planes the second pass spans
    "view_range_fraction": 0.0,  # share of samples whose planes span the whole view's depth
    # range (as at inference, where the views stage gives one range per view) instead of the crop's
    "log_every": 25,
}


# --------------------------------------------------------------------------------------------
# parameters


def _layer_specs():
    for name, cin, cout, k, _s, _r in net.FEATURE_LAYERS:
        yield name, (cout, cin, k, k)
    for name, cin, cout, k, _s, _r, _skip in net.REGULARISER:
        if name.startswith("u"):
            yield name, (cin, cout, k, k, k)
        else:
            yield name, (cout, cin, k, k, k)
    for name, cin, cout, k, _s, _r in net.REFINE_LAYERS:
        yield name, (cout, cin, k, k)


def init_params(seed: int) -> dict:
    """He-initialised weights (float32 numpy), biases zero; the regulariser's last layer and
    the refinement's start near zero, so that the untrained network is the variance sweep."""
    rng = np.random.default_rng(seed)
    params: dict = {}
    for name, shape in _layer_specs():
        if name.startswith("u"):
            fan_in = shape[0] * 8 // 8  # each output voxel sees cin inputs once
        else:
            fan_in = int(np.prod(shape[1:]))
        w = rng.normal(0.0, math.sqrt(2.0 / fan_in), shape).astype(np.float32)
        if name in ("p", "e3"):
            w *= 0.01
        cout = shape[1] if name.startswith("u") else shape[0]
        params[name] = {"w": w, "b": np.zeros(cout, np.float32)}
    # unit features: the channel-mean variance is in [0, 1 / C]; this scale makes a match
    # (variance ~ 0) and a mismatch (~ 1 / (2 C)) differ by ~6 in the logits at the start
    params["var_scale"] = np.array(-200.0, np.float32)
    return params


def params_from_onnx(folder) -> dict:
    """The parameters of exported models (:func:`export_onnx`), to train on from them."""
    from pathlib import Path

    import onnx
    from onnx import numpy_helper

    found = {}
    for part in ("features", "regulariser", "refine"):
        m = onnx.load(str(Path(folder) / f"mvsnet_{part}.onnx"))
        found.update({t.name: numpy_helper.to_array(t) for t in m.graph.initializer})
    params = {}
    for name, _shape in _layer_specs():
        params[name] = {"w": found[f"{name}.w"].copy(), "b": found[f"{name}.b"].copy()}
    params["var_scale"] = np.asarray(found["vs"], np.float32).reshape(())
    return params


# --------------------------------------------------------------------------------------------
# the network in JAX


def _jax():
    import jax
    import jax.numpy as jnp

    return jax, jnp


def _conv3d(x, p, stride: int):
    """3D convolution (kernel k, centred, zero padding) as one 2D convolution over the depth
    slices with k x Cout outputs, shifted and summed along depth: the same result as
    ``lax.conv_general_dilated`` in 3D, and several times faster (XLA's CPU 3D convolutions
    are slow, its 2D ones are not)."""
    jax, jnp = _jax()
    w, b = p["w"], p["b"]
    co, ci, k = w.shape[0], w.shape[1], w.shape[2]
    n, _, d, h, wd = x.shape
    x2 = x.transpose(0, 2, 1, 3, 4).reshape(n * d, ci, h, wd)
    w2 = w.transpose(2, 0, 1, 3, 4).reshape(k * co, ci, k, k)  # (k co, ci, kh, kw)
    pad = [(k // 2, k // 2)] * 2
    y = jax.lax.conv_general_dilated(
        x2, w2, (stride, stride), pad, dimension_numbers=("NCHW", "OIHW", "NCHW")
    )
    ho, wo = y.shape[2], y.shape[3]
    y = y.reshape(n, d, k, co, ho, wo)
    r = k // 2
    y = jnp.pad(y, ((0, 0), (r, r), (0, 0), (0, 0), (0, 0), (0, 0)))
    # out[z] = sum_j y[z + j - r, offset j] (in padded indices: y[z + j, j])
    out = sum(y[:, j : j + d, j] for j in range(k))
    out = out[:, ::stride]
    return out.transpose(0, 2, 1, 3, 4) + b.reshape(1, -1, 1, 1, 1)


def _conv(x, p, stride: int, ndim: int):
    jax, jnp = _jax()
    if ndim == 3:
        return _conv3d(x, p, stride)
    k = p["w"].shape[-1]
    pad = [(k // 2, k // 2)] * ndim
    dn = ("NCHW", "OIHW", "NCHW") if ndim == 2 else ("NCDHW", "OIDHW", "NCDHW")
    y = jax.lax.conv_general_dilated(x, p["w"], (stride,) * ndim, pad, dimension_numbers=dn)
    return y + p["b"].reshape((1, -1) + (1,) * ndim)


def _up2(x, p):
    """2x2x2 transposed convolution, stride 2: (N, Ci, D, H, W) -> (N, Co, 2D, 2H, 2W)."""
    _, jnp = _jax()
    n, _, d, h, w = x.shape
    y = jnp.einsum("ncdhw,coijk->nodihjwk", x, p["w"])
    y = y.reshape(n, p["w"].shape[1], 2 * d, 2 * h, 2 * w)
    return y + p["b"].reshape(1, -1, 1, 1, 1)


def _conv2d_stack(params, x, layers):
    """The 2D convolutions of ``layers`` (:data:`tasks.core.mvsnet.FEATURE_LAYERS` rows) in turn."""
    _, jnp = _jax()
    for name, _ci, _co, _k, s, relu in layers:
        x = _conv(x, params[name], s, 2)
        if relu:
            x = jnp.maximum(x, 0.0)
    return x


def features(params, x):
    """(N, 3, H, W) -> (N, C, H / 4, W / 4), unit length per pixel."""
    _, jnp = _jax()
    x = _conv2d_stack(params, x, net.FEATURE_LAYERS)
    return x / jnp.sqrt(jnp.sum(x * x, axis=1, keepdims=True) + net.FEATURE_EPS)


def regularise(params, var):
    """(N, C, D, h, w) variance -> (N, D, h, w) logits."""
    _, jnp = _jax()
    out = {}
    x = var
    for name, _ci, _co, _k, s, relu, skip in net.REGULARISER:
        x = _up2(x, params[name]) if name.startswith("u") else _conv(x, params[name], s, 3)
        if skip:
            x = x + out[skip]
        if relu:
            x = jnp.maximum(x, 0.0)
        out[name] = x
    return x[:, 0] + params["var_scale"] * var.mean(axis=1)


def refine(params, x):
    """(N, 4, H, W) [image, coarse index / D] -> (N, H, W) residual index."""
    return _conv2d_stack(params, x, net.REFINE_LAYERS)[:, 0]


def bilinear(feat, xs, ys):
    """Sample (C, H, W) at float pixel coordinates xs, ys (any shape S) -> (C, *S); pixel
    centres at integers, corners outside the map count as zero (OpenCV's BORDER_CONSTANT)."""
    _, jnp = _jax()
    C, H, W = feat.shape
    x0 = jnp.floor(xs)
    y0 = jnp.floor(ys)
    fx, fy = xs - x0, ys - y0
    flat = feat.reshape(C, H * W)
    out = 0.0
    for dx, dy, wgt in (
        (0, 0, (1 - fx) * (1 - fy)),
        (1, 0, fx * (1 - fy)),
        (0, 1, (1 - fx) * fy),
        (1, 1, fx * fy),
    ):
        xi = (x0 + dx).astype(jnp.int32)
        yi = (y0 + dy).astype(jnp.int32)
        inside = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
        idx = jnp.clip(yi, 0, H - 1) * W + jnp.clip(xi, 0, W - 1)
        vals = flat[:, idx.reshape(-1)].reshape((C,) + xs.shape)
        out = out + vals * (wgt * inside)[None]
    return out


def forward(params, ref_img, src_imgs, coords, idx_base, idx_scale, num_depths: int):
    """One view set: ``ref_img`` (3, H, W), ``src_imgs`` [(3, Hs, Ws)], ``coords``
    [(2, P, h, w)]: each source's feature pixel of each reference feature pixel's hypotheses
    (:func:`tasks.core.mvsnet.sample_coords`).  Hypothesis j of pixel p is first-pass plane
    ``idx_base[p] + idx_scale * j`` (a plane sweep: base 0, scale 1; the second pass: a band
    around an estimate).  Returns the soft-argmin index (h, w) and the refined
    full-resolution index (H, W), both in first-pass planes of ``num_depths``, and the log
    probabilities (P, h, w)."""
    jax, jnp = _jax()
    ref_f = features(params, ref_img[None])[0]
    C, h, w = ref_f.shape
    P = coords[0].shape[1]
    s1 = jnp.broadcast_to(ref_f[:, None], (C, P, h, w))
    s2 = s1 * s1
    for img, xy in zip(src_imgs, coords, strict=True):
        f = features(params, img[None])[0]
        wp = bilinear(f, xy[0], xy[1])
        s1 = s1 + wp
        s2 = s2 + wp * wp
    n = 1 + len(src_imgs)
    mean = s1 / n
    var = s2 / n - mean * mean
    logits = regularise(params, var[None])[0]
    log_prob = jax.nn.log_softmax(logits, axis=0)
    prob = jnp.exp(log_prob)
    j = jnp.tensordot(jnp.arange(P, dtype=jnp.float32), prob, axes=(0, 0))
    idx_q = idx_base + idx_scale * j
    Hf, Wf = ref_img.shape[1:]
    uu, vv = jnp.meshgrid(
        jnp.arange(Wf, dtype=jnp.float32) / net.STRIDE,
        jnp.arange(Hf, dtype=jnp.float32) / net.STRIDE,
    )
    # edge-clamped bilinear upsampling (as net.upsample_index)
    up = bilinear(idx_q[None], jnp.clip(uu, 0, w - 1), jnp.clip(vv, 0, h - 1))[0]
    x = jnp.concatenate([ref_img, (up / num_depths)[None]], 0)
    return idx_q, up + refine(params, x[None])[0], log_prob


def loss_fn(params, sample, num_depths: int):
    """L1 of the plane index (first-pass planes), at 1/4 resolution and refined, plus the
    cross-entropy of the hypotheses' probabilities against the true index split between its
    two nearest hypotheses (it gives the regulariser a gradient while the distribution is
    still flat, where the soft argmin's L1 hardly has one)."""
    _, jnp = _jax()
    idx_q, idx, log_prob = forward(
        params,
        sample["ref"],
        sample["srcs"],
        sample["coords"],
        sample["idx_base"],
        sample["idx_scale"],
        num_depths,
    )
    gq, mq = sample["gt_index_q"], sample["mask_q"]
    gf, mf = sample["gt_index"], sample["mask"]
    nq = jnp.maximum(mq.sum(), 1.0)
    lq = jnp.sum(jnp.abs(idx_q - gq) * mq) / nq
    lf = jnp.sum(jnp.abs(idx - gf) * mf) / jnp.maximum(mf.sum(), 1.0)
    P = log_prob.shape[0]
    gj = (gq - sample["idx_base"]) / sample["idx_scale"]  # the truth in hypothesis units
    inside = mq * (gj >= 0) * (gj <= P - 1)
    lo = jnp.clip(jnp.floor(gj), 0, P - 1)
    w_hi = jnp.clip(gj - lo, 0, 1)
    hyp = jnp.arange(P, dtype=jnp.float32)[:, None, None]
    target = (hyp == lo[None]) * (1 - w_hi)[None] + (hyp == lo[None] + 1) * w_hi[None]
    ce = -jnp.sum(jnp.sum(target * log_prob, axis=0) * inside) / jnp.maximum(inside.sum(), 1.0)
    return lq + lf + ce, (lq, lf)


# --------------------------------------------------------------------------------------------
# samples


def _crop_k(K: np.ndarray, x0: int, y0: int) -> np.ndarray:
    K = np.array(K, np.float64)
    K[0, 2] -= x0
    K[1, 2] -= y0
    return K


def make_sample(scene, ref: int, rng: np.random.Generator, cfg: dict) -> dict | None:
    """A training sample from one :class:`MvsTrainingScene` view (numpy arrays), or None when
    the crop has too few pixels of known depth."""
    V, H, W = scene.depth_z_m.shape
    ch, cw = (int(x) for x in cfg["crop"])
    mh, mw = (int(x) for x in cfg["source_margin"])
    D = int(cfg["num_depths"])
    y0 = int(rng.integers(0, H - ch + 1)) // 4 * 4
    x0 = int(rng.integers(0, W - cw + 1)) // 4 * 4
    depth = scene.depth_z_m[ref, y0 : y0 + ch, x0 : x0 + cw]
    ok = np.isfinite(depth) & (depth > 0)
    if ok.mean() < 0.5:
        return None
    if rng.random() < float(cfg.get("view_range_fraction", 0.0)):
        whole = scene.depth_z_m[ref]
        lo, hi = np.percentile(whole[np.isfinite(whole) & (whole > 0)], [1, 99])
    else:
        lo, hi = np.percentile(depth[ok], [1, 99])
    near = float(lo) * float(rng.uniform(0.8, 1.0))
    far = float(hi) * float(rng.uniform(1.0, 1.25))
    order = sorted((abs(v - ref), v) for v in range(V) if v != ref)
    n_src = int(rng.integers(2, min(cfg["max_sources"], V - 1) + 1))
    srcs = [v for _, v in order[:n_src]]
    K_ref = _crop_k(scene.K[ref], x0, y0)
    T_ref = scene.cam_from_world[ref][:3]
    Kq = net.scaled_k(K_ref, 1.0 / net.STRIDE)
    rho = net.inverse_depth_planes(near, far, D)
    # the crop centre at its median depth, in each source
    z_mid = float(np.median(depth[ok]))
    centre = np.linalg.inv(K_ref) @ np.array([cw / 2, ch / 2, 1.0]) * z_mid
    T_r = np.eye(4)
    T_r[:3] = T_ref[:3]
    world = np.linalg.inv(T_r) @ np.append(centre, 1.0)
    gt_index = net.depth_to_index(depth, near, far, D).astype(np.float32)
    mask = ok & (gt_index >= 0) & (gt_index <= D - 1)
    gt_index = np.where(mask, gt_index, 0).astype(np.float32)
    gq = gt_index[:: net.STRIDE, :: net.STRIDE]
    h, w = gq.shape
    fine = rng.random() < float(cfg["fine_fraction"])
    if fine:  # the second pass: a band around a first estimate that is off by ~1 plane
        est = gq + _smooth_noise(rng, h, w, float(rng.uniform(0.3, 1.5)))
        est = np.clip(est + rng.normal(0, 0.5), 0, D - 1)
        hyp, base, scale = net.fine_hypotheses(
            est, rho, int(cfg["fine_planes"]), float(cfg["fine_span"])
        )
    else:
        hyp = np.broadcast_to(rho[:, None, None], (D, h, w))
        base, scale = np.zeros((h, w), np.float32), 1.0
    s_imgs, s_coords = [], []
    sh, sw = ch + mh, cw + mw
    for v in srcs:
        T_s = scene.cam_from_world[v][:3]
        pc = T_s[:3, :3] @ world[:3] + T_s[:3, 3]
        uv = scene.K[v] @ pc
        cx, cy = uv[0] / uv[2], uv[1] / uv[2]
        sx0 = int(np.clip(round(cx - sw / 2), 0, W - sw)) // 4 * 4
        sy0 = int(np.clip(round(cy - sh / 2), 0, H - sh)) // 4 * 4
        K_s = _crop_k(scene.K[v], sx0, sy0)
        img = scene.images[v, sy0 : sy0 + sh, sx0 : sx0 + sw]
        s_imgs.append(net.normalise_image(_jitter(img, rng)))
        s_coords.append(net.sample_coords(Kq, T_ref, net.scaled_k(K_s, 1 / net.STRIDE), T_s, hyp))
    return {
        "ref": net.normalise_image(_jitter(scene.images[ref, y0 : y0 + ch, x0 : x0 + cw], rng)),
        "srcs": s_imgs,
        "coords": s_coords,
        "idx_base": base.astype(np.float32),
        "idx_scale": np.float32(scale),
        "gt_index": gt_index,
        "mask": mask.astype(np.float32),
        "gt_index_q": gq,
        "mask_q": mask[:: net.STRIDE, :: net.STRIDE].astype(np.float32),
    }


def _smooth_noise(rng: np.random.Generator, h: int, w: int, sigma: float) -> np.ndarray:
    """(h, w) smooth random field of standard deviation ~``sigma`` (a first pass's error)."""
    import cv2

    cells = rng.normal(0, sigma, (max(h // 8, 2), max(w // 8, 2))).astype(np.float32)
    return cv2.resize(cells, (w, h), interpolation=cv2.INTER_CUBIC)


def _jitter(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Photometric augmentation per view: gain and offset (exposure differences)."""
    g = rng.uniform(0.85, 1.15)
    o = rng.uniform(-12, 12)
    return np.clip(img.astype(np.float32) * g + o, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# training


def train(scenes: list, cfg: dict | None = None, params: dict | None = None, on_log=None):
    """Train on ``scenes`` (:class:`MvsTrainingScene` list); returns (params as numpy, log).

    ``log``: a list of ``{"step", "seconds", "loss", "loss_coarse", "loss_refined"}`` (running
    means over ``log_every`` steps).  Deterministic in ``cfg["seed"]`` and the scenes (up to
    float order).
    """
    jax, jnp = _jax()
    import optax

    c = {**DEFAULT_TRAIN, **(cfg or {})}
    D = int(c["num_depths"])
    if D % net.DEPTH_MULTIPLE:
        raise ValueError(f"num_depths={D} but expected a multiple of {net.DEPTH_MULTIPLE}")
    rng = np.random.default_rng(c["seed"])
    p = jax.tree_util.tree_map(jnp.asarray, params or init_params(c["seed"]))
    opt = optax.adam(optax.cosine_decay_schedule(c["learning_rate"], int(c["steps"]), 0.05))
    state = opt.init(p)

    @partial(jax.jit, static_argnums=(3,))
    def step(p, state, sample, n_src):
        (loss, parts), grads = jax.value_and_grad(loss_fn, has_aux=True)(p, sample, D)
        updates, state = opt.update(grads, state, p)
        return optax.apply_updates(p, updates), state, loss, parts

    history, acc = [], []
    t0 = time.perf_counter()
    limit = float(c["minutes"]) * 60.0
    for it in range(int(c["steps"])):
        sample = None
        while sample is None:
            sc = scenes[int(rng.integers(len(scenes)))]
            sample = make_sample(sc, int(rng.integers(sc.depth_z_m.shape[0])), rng, c)
        n_src = len(sample["srcs"])
        p, state, loss, (lq, lf) = step(p, state, sample, n_src)
        acc.append((float(loss), float(lq), float(lf)))
        if (it + 1) % int(c["log_every"]) == 0:
            m = np.mean(acc, axis=0)
            acc = []
            row = {
                "step": it + 1,
                "seconds": round(time.perf_counter() - t0, 1),
                "loss": round(float(m[0]), 4),
                "loss_coarse": round(float(m[1]), 4),
                "loss_refined": round(float(m[2]), 4),
            }
            history.append(row)
            log.info("step %(step)d  %(seconds).0f s  loss %(loss).3f", row)
            if on_log:
                on_log(row, p)
        if limit and time.perf_counter() - t0 > limit:
            log.info("time limit of %.1f min reached at step %d", c["minutes"], it + 1)
            break
    return jax.tree_util.tree_map(np.asarray, p), history


# --------------------------------------------------------------------------------------------
# export


def export_onnx(params: dict, folder, record: dict) -> dict:
    """Write ``mvsnet_{features,regulariser,refine}.onnx`` and ``mvsnet_training.json`` into
    ``folder``; returns their sizes in bytes."""
    from pathlib import Path

    import onnx
    from onnx import TensorProto, helper, numpy_helper

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)

    def weights(name, p, inits):
        inits += [
            numpy_helper.from_array(np.asarray(p["w"], np.float32), f"{name}.w"),
            numpy_helper.from_array(np.asarray(p["b"], np.float32), f"{name}.b"),
        ]

    def conv_nodes(x, name, p, stride, ndim, inits, nodes):
        k = p["w"].shape[-1]
        weights(name, p, inits)
        nodes.append(
            helper.make_node(
                "Conv",
                [x, f"{name}.w", f"{name}.b"],
                [f"{name}.y"],
                kernel_shape=[k] * ndim,
                strides=[stride] * ndim,
                pads=[k // 2] * (2 * ndim),
            )
        )
        return f"{name}.y"

    def model(nodes, inits, inp, out, ndim):
        dims = ["n", "c"] + [f"s{i}" for i in range(ndim)]
        g = helper.make_graph(
            nodes,
            "mvsnet",
            [helper.make_tensor_value_info(inp, TensorProto.FLOAT, dims)],
            [
                helper.make_tensor_value_info(
                    out, TensorProto.FLOAT, [f"o{i}" for i in range(ndim + 2)]
                )
            ],
            inits,
        )
        m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
        m.ir_version = 8
        onnx.checker.check_model(m)
        return m

    def chain(layers, inp, ndim):
        nodes, inits, x = [], [], inp
        for name, _ci, _co, _k, s, relu in layers:
            x = conv_nodes(x, name, params[name], s, ndim, inits, nodes)
            if relu:
                nodes.append(helper.make_node("Relu", [x], [f"{name}.r"]))
                x = f"{name}.r"
        return nodes, inits, x

    sizes = {}
    nodes, inits, x = chain(net.FEATURE_LAYERS, "image", 2)
    inits.append(numpy_helper.from_array(np.array([net.FEATURE_EPS], np.float32), "eps"))
    nodes += [
        helper.make_node("Mul", [x, x], ["sq"]),
        helper.make_node("ReduceSum", ["sq", "axes1"], ["ss"], keepdims=1),
        helper.make_node("Add", ["ss", "eps"], ["sse"]),
        helper.make_node("Sqrt", ["sse"], ["norm"]),
        helper.make_node("Div", [x, "norm"], ["features"]),
    ]
    inits.append(numpy_helper.from_array(np.array([1], np.int64), "axes1"))
    parts = {"features": model(nodes, inits, "image", "features", 2)}

    nodes, inits, x, outs = [], [], "variance", {}
    for name, _ci, _co, _k, s, relu, skip in net.REGULARISER:
        p = params[name]
        if name.startswith("u"):
            weights(name, p, inits)
            nodes.append(
                helper.make_node(
                    "ConvTranspose",
                    [x, f"{name}.w", f"{name}.b"],
                    [f"{name}.y"],
                    kernel_shape=[2, 2, 2],
                    strides=[2, 2, 2],
                )
            )
            x = f"{name}.y"
        else:
            x = conv_nodes(x, name, p, s, 3, inits, nodes)
        if skip:
            nodes.append(helper.make_node("Add", [x, outs[skip]], [f"{name}.s"]))
            x = f"{name}.s"
        if relu:
            nodes.append(helper.make_node("Relu", [x], [f"{name}.r"]))
            x = f"{name}.r"
        outs[name] = x
    inits.append(
        numpy_helper.from_array(np.asarray(params["var_scale"], np.float32).reshape(1), "vs")
    )
    nodes += [
        helper.make_node("ReduceMean", ["variance"], ["vmean"], axes=[1], keepdims=1),
        helper.make_node("Mul", ["vmean", "vs"], ["vterm"]),
        helper.make_node("Add", [x, "vterm"], ["logits"]),
    ]
    parts["regulariser"] = model(nodes, inits, "variance", "logits", 3)

    nodes, inits, x = chain(net.REFINE_LAYERS, "input", 2)
    nodes.append(helper.make_node("Identity", [x], ["residual"]))
    parts["refine"] = model(nodes, inits, "input", "residual", 2)

    for part, m in parts.items():
        path = folder / f"mvsnet_{part}.onnx"
        onnx.save(m, str(path))
        sizes[part] = path.stat().st_size
    (folder / "mvsnet_training.json").write_text(json.dumps(record, indent=1) + "\n")
    return sizes
