"""The learned multi-view stereo network (MVSNet-style): its architecture, its geometry and its
inference on the CPU with onnxruntime.

Shared by the densifier ``densify=mvsnet`` (:mod:`tasks.dense.mvsnet`, inference) and the
training code (:mod:`tasks.learn.mvsnet_train`, JAX), so that both build the same network from
one description (:data:`FEATURE_LAYERS`, :data:`REGULARISER`, :data:`REFINE_LAYERS`) and sample
the same hypotheses with the same homographies.

The network (METHODS.md "Learned multi-view stereo"; Yao et al., MVSNet, ECCV 2018), and what
is sized down from the published one for a CPU:

1. **Features**: a 2D CNN, shared by all views, to 1/4 resolution in two stride-2 layers; 8
   layers as published, 16 output channels (published 32) and 8/16/32 inside (published
   8/16/32), no batch normalisation (a plain bias: a batch of one view set trains it), and
   the output scaled to unit length per pixel (ours: the variance is then bounded and a
   matching cost from the first step, like normalised cross-correlation).
2. **Cost volume**: ``num_depths`` fronto-parallel planes uniform in *inverse* depth between the
   view's near and far (published: uniform in depth); each source's feature map is warped into
   the reference by the plane-induced homography ``H(d) = K_s (R + t n^T / d) K_r^-1`` at 1/4
   resolution (bilinear, zero outside), and the volume is the variance over the views of each
   feature channel (published).
3. **Regularisation**: a 3D U-Net of two levels (published: three), 8/16/32 channels (published
   8/16/32/64), upsampling by 2x2x2 transposed convolutions, plus one learned scalar that adds
   the channel-mean variance to the logits, so that the untrained network starts as a plain
   variance plane sweep and training has less to learn (this shortcut is ours).
4. **Depth**: softmax along the planes, soft argmin (the expected plane index, i.e. expected
   inverse depth, since the planes are uniform in it), confidence = probability mass within two
   planes of it (published: the four nearest).
5. **Refinement**: the coarse index map upsampled to full resolution and the reference image
   through four 3x3 layers of 16 channels predicting a residual (published: at 1/4 resolution
   with 32 channels); full resolution because the fusion and the 5 mm F-score want full-size
   depth maps.

Inference runs the three CNNs as ONNX models on onnxruntime (a dependency already, small and
fast on a CPU; torch is not needed) and the warping between them with OpenCV
(``cv2.warpPerspective`` of all 16 channels at once).  Conventions: :mod:`tasks.core.geometry`
(OpenCV pixel centres, ``cam_from_world``, z-depth).  A feature pixel ``(i, j)`` at 1/4
resolution is the full-resolution pixel ``(4 i, 4 j)``: the stride-2 layers are centred (kernel
5, padding 2), so the 1/4-resolution camera is ``diag(1/4, 1/4, 1) K``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from tasks.core.warp import relative_pose

# (name, in channels, out channels, kernel, stride, relu)
FEATURE_LAYERS = (
    ("f0", 3, 8, 3, 1, True),
    ("f1", 8, 8, 3, 1, True),
    ("f2", 8, 16, 5, 2, True),
    ("f3", 16, 16, 3, 1, True),
    ("f4", 16, 16, 3, 1, True),
    ("f5", 16, 32, 5, 2, True),
    ("f6", 32, 32, 3, 1, True),
    ("f7", 32, 16, 3, 1, False),
)
FEATURE_CHANNELS = 16
FEATURE_EPS = 1e-6  # features are divided by sqrt(sum of squares + this): unit length
STRIDE = 4  # full resolution / feature resolution

# The 3D U-Net: (name, in, out, kernel, stride, relu); "u*" are 2x2x2 transposed convolutions
# whose output is added to the skip named, before the ReLU.
REGULARISER = (
    ("r0", 16, 8, 3, 1, True, None),
    ("r1", 8, 16, 3, 2, True, None),
    ("r2", 16, 16, 3, 1, True, None),
    ("r3", 16, 32, 3, 2, True, None),
    ("r4", 32, 32, 3, 1, True, None),
    ("u1", 32, 16, 2, 2, True, "r2"),
    ("u0", 16, 8, 2, 2, True, "r0"),
    ("p", 8, 1, 3, 1, False, None),
)
REFINE_LAYERS = (
    ("e0", 4, 16, 3, 1, True),
    ("e1", 16, 16, 3, 1, True),
    ("e2", 16, 16, 3, 1, True),
    ("e3", 16, 1, 3, 1, False),
)
# The plane count and image size must be multiples of these (the U-Net halves twice; the
# features quarter the image and the U-Net halves that twice more).
DEPTH_MULTIPLE = 4
PIXEL_MULTIPLE = STRIDE * 4

IMAGE_MEAN = np.array([0.45, 0.45, 0.45], np.float32)
IMAGE_STD = np.array([0.25, 0.25, 0.25], np.float32)
CONFIDENCE_RADIUS = 2  # planes either side of the soft argmin

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "dense" / "weights"


def normalise_image(rgb_u8: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 sRGB -> (3, H, W) float32, the network's input."""
    x = (rgb_u8.astype(np.float32) / 255.0 - IMAGE_MEAN) / IMAGE_STD
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def inverse_depth_planes(near: float, far: float, n: int) -> np.ndarray:
    """(n,) inverse depths uniform from 1/near (plane 0) to 1/far (plane n - 1)."""
    if not (0 < near < far) or n < 2:
        raise ValueError(f"depth range ({near}, {far}) with {n} planes is not valid")
    return np.linspace(1.0 / near, 1.0 / far, n)


def index_to_depth(index: np.ndarray, near: float, far: float, n: int) -> np.ndarray:
    """Continuous plane index (any shape) -> z-depth; the planes are uniform in inverse depth."""
    rho0, rho1 = 1.0 / near, 1.0 / far
    rho = rho0 + (rho1 - rho0) * np.asarray(index, np.float64) / (n - 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(rho > 0, 1.0 / rho, np.nan)


def depth_to_index(depth: np.ndarray, near: float, far: float, n: int) -> np.ndarray:
    """z-depth (any shape) -> continuous plane index (the inverse of :func:`index_to_depth`)."""
    rho0, rho1 = 1.0 / near, 1.0 / far
    with np.errstate(divide="ignore", invalid="ignore"):
        return (1.0 / np.asarray(depth, np.float64) - rho0) / (rho1 - rho0) * (n - 1)


def scaled_k(K: np.ndarray, s: float) -> np.ndarray:
    """K of the grid whose pixel (i, j) is pixel (i / s, j / s) of K's (s = 1/4: features)."""
    return np.diag([s, s, 1.0]) @ np.asarray(K, np.float64)


def plane_homographies(
    K_ref: np.ndarray,
    ref_from_world: np.ndarray,
    K_src: np.ndarray,
    src_from_world: np.ndarray,
    inverse_depths: np.ndarray,
) -> np.ndarray:
    """(D, 3, 3) homographies mapping reference pixels to source pixels, one per plane.

    Plane ``z = 1 / rho`` in the reference camera (normal (0, 0, 1)):
    ``H = K_s (R + t n^T rho) K_r^-1`` with ``[R | t] = src_from_world ref_from_world^-1``.
    """
    R, t = relative_pose(ref_from_world, src_from_world)  # source from reference
    n = np.array([0.0, 0.0, 1.0])
    Kr_inv = np.linalg.inv(np.asarray(K_ref, np.float64))
    rho = np.asarray(inverse_depths, np.float64)
    M = R[None] + rho[:, None, None] * np.outer(t, n)[None]
    return np.asarray(K_src, np.float64)[None] @ M @ Kr_inv[None]


def _variance(ref_feat: np.ndarray, n_hyp: int, sources, warp) -> np.ndarray:
    """(C, D, h, w) float32 variance over the views of each channel, per hypothesis, where
    ``warp(source, d)`` gives a source's (h, w[, C]) samples of hypothesis d."""
    C, h, w = ref_feat.shape
    ref_hwc = np.ascontiguousarray(ref_feat.transpose(1, 2, 0))
    s1 = np.empty((n_hyp, h, w, C), np.float32)
    s2 = np.empty((n_hyp, h, w, C), np.float32)
    s1[:] = ref_hwc
    s2[:] = ref_hwc * ref_hwc
    for src in sources:
        for d in range(n_hyp):
            wp = warp(src, d)
            if wp.ndim == 2:
                wp = wp[..., None]
            s1[d] += wp
            s2[d] += wp * wp
    n = 1 + len(sources)
    s1 /= n
    var = s2 / n - s1 * s1
    return np.ascontiguousarray(var.transpose(3, 0, 1, 2), dtype=np.float32)


def _hwc(feat: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(feat.transpose(1, 2, 0))


def variance_volume(ref_feat: np.ndarray, src_feats: list, homographies: list) -> np.ndarray:
    """(C, D, h, w) float32 variance over the views of each feature channel, per plane.

    ``ref_feat`` (C, h, w); ``src_feats`` [(C, hs, ws)]; ``homographies`` [(D, 3, 3)] mapping
    reference feature pixels to each source's.  Bilinear warps, zero outside a source.
    """
    _, h, w = ref_feat.shape
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    sources = [(_hwc(f), H) for f, H in zip(src_feats, homographies, strict=True)]

    def warp(source, d):
        src, Hs = source
        return cv2.warpPerspective(
            src, Hs[d], (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )

    return _variance(ref_feat, homographies[0].shape[0], sources, warp)


def sample_coords(
    K_ref: np.ndarray,
    ref_from_world: np.ndarray,
    K_src: np.ndarray,
    src_from_world: np.ndarray,
    inverse_depths: np.ndarray,
) -> np.ndarray:
    """(2, D, h, w) float32 source pixel (x, y) of each reference pixel's hypotheses.

    ``inverse_depths`` (D, h, w): hypothesis d of pixel p is the point at z = 1 / rho on p's
    ray (``K_ref`` and ``K_src`` of the grids sampled).  With the same rho at every pixel this
    is the plane-induced homography (:func:`plane_homographies`).
    """
    D, h, w = inverse_depths.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K_ref).T  # (h, w, 3), z = 1
    R, t = relative_pose(ref_from_world, src_from_world)
    Ks = np.asarray(K_src, np.float64)
    ar = rays @ (Ks @ R).T  # K_s (R X + t) rho with X = ray / rho: K_s R ray + K_s t rho
    b = Ks @ t
    q = ar[None] + b[None, None, None] * inverse_depths[..., None]
    z = np.where(np.abs(q[..., 2]) < 1e-12, 1e-12, q[..., 2])
    return np.stack([q[..., 0] / z, q[..., 1] / z]).astype(np.float32)


def fine_hypotheses(
    index_q: np.ndarray, rho: np.ndarray, fine_planes: int, fine_span: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """The second pass's per-pixel hypotheses around a first-pass index map.

    ``index_q`` (h, w) in first-pass planes ``rho`` (D,); ``fine_planes`` hypotheses spanning
    ``fine_span`` first-pass planes, centred on the estimate.  Returns the inverse depths
    (fine_planes, h, w) and the map back to first-pass planes: index = base + scale * j.
    """
    D = len(rho)
    step = (rho[-1] - rho[0]) / (D - 1)
    scale = float(fine_span) / (fine_planes - 1)
    base = np.asarray(index_q, np.float64) - scale * (fine_planes - 1) / 2
    j = np.arange(fine_planes, dtype=np.float64)[:, None, None]
    hyp = rho[0] + step * (base[None] + scale * j)
    hyp = np.maximum(hyp, 0.5 * min(rho[0], rho[-1]))  # stay in front of the camera
    return hyp, base.astype(np.float32), scale


def variance_volume_at(
    ref_feat: np.ndarray,
    K_ref: np.ndarray,
    ref_from_world: np.ndarray,
    sources: list,
    inverse_depths: np.ndarray,
) -> np.ndarray:
    """(C, D, h, w) variance volume over per-pixel hypotheses ``inverse_depths`` (D, h, w).

    ``K_ref`` is the feature grid's camera; ``sources`` [(feat (C, hs, ws), K_src of its feature
    grid, src_from_world)]; sampling by :func:`sample_coords` (``cv2.remap``, bilinear, zero
    outside).
    """
    prepared = [
        (_hwc(feat), sample_coords(K_ref, ref_from_world, K_s, pose, inverse_depths))
        for feat, K_s, pose in sources
    ]

    def warp(source, d):
        src, xy = source
        return cv2.remap(src, xy[0, d], xy[1, d], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT)  # fmt: skip

    return _variance(ref_feat, inverse_depths.shape[0], prepared, warp)


def softmax_planes(logits: np.ndarray) -> np.ndarray:
    """(D, h, w) logits -> probabilities along the planes."""
    z = logits - logits.max(axis=0, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=0, keepdims=True)


def soft_argmin(prob: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Expected plane index (h, w) and confidence: probability within
    :data:`CONFIDENCE_RADIUS` planes of it."""
    D = prob.shape[0]
    idx = np.tensordot(np.arange(D, dtype=np.float32), prob, axes=(0, 0))
    planes = np.arange(D, dtype=np.float32)[:, None, None]
    near = np.abs(planes - np.round(idx)[None]) <= CONFIDENCE_RADIUS
    conf = (prob * near).sum(axis=0)
    return idx.astype(np.float32), conf.astype(np.float32)


def upsample_index(index_q: np.ndarray, height: int, width: int) -> np.ndarray:
    """(h, w) 1/4-resolution map -> (height, width): full pixel (u, v) samples (u / 4, v / 4)
    bilinearly (the feature grid's pixel (i, j) is full-resolution pixel (4 i, 4 j)); edges
    clamped."""
    u = np.arange(width, dtype=np.float32) / STRIDE
    v = np.arange(height, dtype=np.float32) / STRIDE
    mu, mv = np.meshgrid(u, v)
    return cv2.remap(
        index_q.astype(np.float32), mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )


@dataclass
class MvsnetModel:
    """The three ONNX sessions of a trained network and its training record."""

    features: object
    regulariser: object
    refine: object
    record: dict

    @classmethod
    def load(cls, folder: str | Path | None = None, threads: int = 1) -> MvsnetModel:
        """``mvsnet_{features,regulariser,refine}.onnx`` of ``folder`` (default: the shipped
        weights, :data:`WEIGHTS_DIR`)."""
        folder = Path(folder) if folder else WEIGHTS_DIR
        paths = [folder / f"mvsnet_{p}.onnx" for p in ("features", "regulariser", "refine")]
        for p in paths:
            if not p.is_file():
                raise FileNotFoundError(f"{p}: the network's model file is missing")
        return cls.from_files(*paths, threads=threads)

    @classmethod
    def from_files(
        cls, features: str, regulariser: str, refine: str, threads: int = 1
    ) -> MvsnetModel:
        """The three sessions from their files (``threads``: onnxruntime intra-op threads)."""
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        sessions = []
        for path in (features, regulariser, refine):
            try:
                sessions.append(
                    ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
                )
            except Exception as exc:  # onnxruntime raises its own classes
                raise ValueError(f"{path}: not a model onnxruntime can load ({exc})") from exc
        rec = Path(features).with_name("mvsnet_training.json")
        return cls(*sessions, json.loads(rec.read_text()) if rec.is_file() else {})

    def feature_map(self, image: np.ndarray) -> np.ndarray:
        """(3, H, W) normalised image -> (C, H / 4, W / 4) features."""
        return self.features.run(None, {"image": image[None]})[0][0]

    def logits(self, variance: np.ndarray) -> np.ndarray:
        """(C, D, h, w) variance volume -> (D, h, w) logits."""
        return self.regulariser.run(None, {"variance": variance[None]})[0][0, 0]

    def refined_index(self, image: np.ndarray, coarse_up: np.ndarray, n_planes: int) -> np.ndarray:
        """Full-resolution index: the upsampled coarse index plus the refinement's residual."""
        x = np.concatenate([image, (coarse_up / n_planes)[None].astype(np.float32)])[None]
        return coarse_up + self.refine.run(None, {"input": x})[0][0, 0]


def pad_to_multiple(rgb: np.ndarray, multiple: int = PIXEL_MULTIPLE) -> np.ndarray:
    """Pad (H, W, 3) at the bottom and right (edge values) to multiples of ``multiple``."""
    h, w = rgb.shape[:2]
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph == 0 and pw == 0:
        return rgb
    return np.pad(rgb, ((0, ph), (0, pw), (0, 0)), mode="edge")


def infer_depth(
    net: MvsnetModel,
    ref_rgb: np.ndarray,
    K_ref: np.ndarray,
    ref_from_world: np.ndarray,
    sources: list,
    near: float,
    far: float,
    num_depths: int,
    progress=None,
    fine_planes: int = 0,
    fine_span: float = 4.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One reference view's depth by the network.

    ``ref_rgb`` (H, W, 3) uint8; ``sources`` [(rgb, K, cam_from_world)] with the same
    conventions (any sizes).  ``fine_planes`` > 0: a second pass of the same network over that
    many per-pixel hypotheses spanning ``fine_span`` planes of the first around its estimate
    (uniform in inverse depth; a cascade, as later MVS networks do, with one network).
    Returns z-depth (H, W) float32 (same units as the poses), confidence (H, W) in [0, 1]
    (of the first pass) and the 1/4-resolution plane index (h, w) in first-pass planes.
    """
    if num_depths % DEPTH_MULTIPLE or (fine_planes and fine_planes % DEPTH_MULTIPLE):
        raise ValueError(
            f"num_depths={num_depths}, fine_planes={fine_planes} but expected multiples of "
            f"{DEPTH_MULTIPLE}"
        )
    H, W = ref_rgb.shape[:2]
    ref_img = normalise_image(pad_to_multiple(ref_rgb))
    ref_feat = net.feature_map(ref_img)
    Kq = scaled_k(K_ref, 1.0 / STRIDE)
    rho = inverse_depth_planes(near, far, num_depths)
    src_feats, homs, src_q = [], [], []
    for rgb, K, pose in sources:
        f = net.feature_map(normalise_image(pad_to_multiple(rgb)))
        Ks = scaled_k(K, 1.0 / STRIDE)
        src_feats.append(f)
        src_q.append((f, Ks, pose))
        homs.append(plane_homographies(Kq, ref_from_world, Ks, pose, rho))
    if progress:
        progress("features done, building the cost volume")
    var = variance_volume(ref_feat, src_feats, homs)
    prob = softmax_planes(net.logits(var))
    del var
    idx_q, conf_q = soft_argmin(prob)
    del prob
    if fine_planes:
        hyp, base, scale = fine_hypotheses(idx_q, rho, fine_planes, fine_span)
        if progress:
            progress("second pass around the first estimate")
        var = variance_volume_at(ref_feat, Kq, ref_from_world, src_q, hyp)
        fine_idx, _ = soft_argmin(softmax_planes(net.logits(var)))
        del var
        idx_q = (base + scale * fine_idx).astype(np.float32)
    Hp, Wp = ref_img.shape[1:]
    up = upsample_index(idx_q, Hp, Wp)
    idx = net.refined_index(ref_img, up, num_depths)[:H, :W]
    conf = upsample_index(conf_q, Hp, Wp)[:H, :W]
    depth = index_to_depth(np.clip(idx, 0, num_depths - 1), near, far, num_depths)
    outside = (idx < -0.5) | (idx > num_depths - 0.5)
    depth[outside] = np.nan
    return depth.astype(np.float32), np.clip(conf, 0, 1).astype(np.float32), idx_q
