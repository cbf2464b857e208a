"""``depth_align=fit``: relative (monocular) depth made metric by a per-image fit.

For every ingested view: a *relative* depth map (a monocular network's output, or any stored
map), sparse *metric* depth at some of its pixels (depth-camera pixels or SfM points), a fit
of the relative values to the metric ones, ``d = a r + b`` or ``1 / d = a r + b``
(:mod:`tasks.core.depth_align`: quantile bins of r, the median metric value per bin,
weighted least squares, trimming; the form with the smaller median relative error at the
samples), and the fit applied to the whole map.  Any stage that takes depth maps can take
its output (:class:`~tasks.core.outputs.DepthAlignOutput.depth_maps`).

Relative depth (``relative``)
    * ``onnx``: a user's ONNX model (``model``: the .onnx file; no weights are downloaded), run
      with onnxruntime on the CPU (one thread per task, like every library here).  The image
      (sRGB uint8) is resized to the model's input size (its static input shape when it has
      one; ``input_width`` x ``input_height`` when it is dynamic, or when given and equal to
      it) with OpenCV (area when shrinking, bilinear when enlarging), scaled to [0, 1],
      normalised per channel ``(x - mean) / std`` and fed as one float32 NCHW batch of 1
      (RGB order).  The first output, squeezed to (h, w), is resized back to the image size
      bilinearly (OpenCV); non-finite values are unknown.  No normalisation of the output:
      the fit is affine, so none is needed.
    * ``files``: ``relative_dir/<view>.npy`` (a 2-D float array) or ``<view>.png`` (one
      channel, 8 or 16 bit; a value of 0 is a value, e.g. the sky of an inverse-depth map),
      resized to the image size bilinearly when it differs.
    * ``synthetic`` (the built-in scenes, which have ground-truth depth): an unknown affine
      map of the true inverse depth, normalised into [0, 1], plus Gaussian noise of std
      ``synthetic_noise`` (:func:`tasks.core.depth_align.synthetic_relative`; the map drawn
      per view from ``seed`` and the view's name): the acceptance's input.

    ``output``: which fit forms are tried: ``inverse_depth`` (the output is affine in
    inverse depth: ``1 / d = a r + b`` only), ``depth`` (affine in depth: ``d = a r + b``
    only) or ``auto`` (both; the smaller residual wins).  The relative task itself does not
    read it: a network's output kind only restricts the fit.

Metric samples (``metric``)
    * ``depth_camera``: the dataset's depth frames (``DatasetOutput.depth_sources()``: the
      RGB-D frames, or the built-in scene's simulated depth camera), raw (unfiltered: the
      fit is robust), ``n_samples`` valid pixels drawn at random and mapped onto the colour
      image's grid (same camera centre and orientation, the two K); metres; the output
      DepthMaps carry the dataset's K and pose of the view (ingest metadata);
    * ``sfm``: the SfM model's observations in the view (up to ``n_samples``), their points'
      z in that camera; the output DepthMaps carry the model's K and pose and are in the
      model's units: metres only when the model is metric (``units`` says which);
    * ``auto``: ``depth_camera`` when the dataset has depth frames, else ``sfm``.

    ``outlier_fraction`` (default 0) makes that share of the samples wrong by a factor of 2
    (each times 2 or times 0.5, chosen at random from ``seed``): for measuring robustness.
    The relative value at a sample is bilinear over its 4 neighbouring pixels.

Writes
    * ``depth_align.relative[<view>]``: :class:`RelativeDepth`, the relative map on the
      image's grid (its own task, so a change of the fit's values reruns no network; it
      declares the values of every source, so a change to one of another source's values
      reruns it too);
    * ``depth_align.view[<view>]``: :class:`AlignedDepth`, a
      :class:`~tasks.core.artifacts.DepthMap` (``depth_z_m`` (H, W) float32, NaN unknown;
      ``confidence`` 1 where known (no per-pixel confidence); ``K``, ``cam_from_world``,
      ``units``, ``method="depth_align"``) with the fit, the plain least-squares fit and,
      where the dataset has ground truth, their AbsRel; exported as
      ``depth_align/<view>.png`` (relative | aligned depth) for ``export_views`` views;
    * ``depth_align.metrics``: ``depth_align.absrel`` (mean over views, after the robust
      alignment), ``depth_align.lstsq_absrel`` (the plain least-squares fit of the same
      samples), ``depth_align.floor_absrel`` (the robust fit made on the ground truth's
      pixels instead of the samples: the best an affine map of the relative map can do),
      ``depth_align.within_5pct``, ``depth_align.residual`` (median relative error at the
      samples), ``depth_align.views``, and per view ``depth_align.<view>.*`` (absrel,
      lstsq_absrel, floor_absrel, residual, inverse (1: inverse form), a, b, samples,
      inliers, wrong_samples, coverage).
      With an arbitrary-scale SfM model (``metric=sfm``) the maps are scored after the
      model-to-world scale of its cameras (Umeyama,
      :func:`tasks.core.evaluation.model_to_world_similarity`).

Masking (``range_margin``, ``max_depth_m``): :func:`tasks.core.depth_align.apply_fit`.  Bad
input raises :class:`~tasks.core.artifacts.InputError` naming the file or value: no model
file, a file that onnxruntime cannot load, an output that is not one map, a missing or
unreadable relative file, ``relative=synthetic`` without ground truth, no metric samples.

Hand-written: the binned robust fit, the sampling, the masking, the scoring (numpy).  From
libraries: onnxruntime (inference), OpenCV (resizing, PNG decoding).
"""

from __future__ import annotations

import functools
import logging
import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.artifacts import Artifact, export_metrics
from pipeline.artifacts import empty as _empty
from pipeline.taskdef import schema, task
from tasks.core import depth_align as da
from tasks.core.artifacts import DatasetMeta, DepthMap, ImageArtifact, InputError, Metrics
from tasks.core.depth import frame_inputs
from tasks.core.evaluation import depth_errors, model_to_world_similarity
from tasks.dense.depth_camera import bilinear_depth

log = logging.getLogger(__name__)
VERSION = {"relative": "1", "view": "1", "metrics": "1"}

RELATIVE_SOURCES = ("onnx", "files", "synthetic")
METRIC_SOURCES = ("auto", "depth_camera", "sfm")
OUTPUTS = {"auto": da.FORMS, "inverse_depth": ("inverse",), "depth": ("linear",)}

DEFAULT_PARAMS: dict = {
    # --- relative depth (task depth_align.relative) ---
    "relative": "onnx",  # onnx | files | synthetic
    "model": None,  # onnx: path of the .onnx file (its content enters the key, not its path)
    "input_width": None,  # onnx: model input size; null: the model's static input shape
    "input_height": None,
    "mean": [0.485, 0.456, 0.406],  # onnx: per-channel normalisation of RGB in [0, 1]
    "std": [0.229, 0.224, 0.225],
    "relative_dir": None,  # files: folder of <view>.npy / <view>.png relative maps
    "synthetic_noise": 0.002,  # synthetic: std of the noise, in the [0, 1] output's units
    # --- metric samples and fit (task depth_align.view) ---
    "metric": "auto",  # auto | depth_camera | sfm
    "n_samples": 2000,  # at most this many metric samples per view
    "outlier_fraction": 0.0,  # share of the samples made wrong by a factor of 2 (tests)
    "seed": 0,  # the synthetic map's draw, the samples' choice, the outliers
    "output": "auto",  # auto | inverse_depth | depth: the fit forms tried
    "bins": 32,  # quantile bins of the relative value (fewer with few samples)
    "trim_k": 3.0,  # samples beyond trim_k robust sigmas of log(d / m) are set aside
    "iterations": 5,  # trimming passes
    "range_margin": 0.1,  # relative values this share of the samples' span beyond: NaN; null
    "max_depth_m": None,  # aligned depths beyond: NaN (sky); null: no limit
    # --- pictures ---
    "export_views": 4,  # views exported as depth_align/<view>.png
}
RELATIVE_KEYS = ("relative", "input_width", "input_height", "mean", "std", "synthetic_noise",
                 "seed")  # fmt: skip
VIEW_KEYS = ("metric", "n_samples", "outlier_fraction", "seed", "output", "bins", "trim_k",
             "iterations", "range_margin", "max_depth_m")  # fmt: skip

# ``model`` and ``relative_dir`` name input files, whose contents enter the keys (not their
# paths, as for ``dataset.path``); ``export_views`` only chooses which views write pictures.
FitConfig = schema(
    "DepthAlignFitConfig", "tasks.dense.depth_align:plan_fit", DEFAULT_PARAMS,
    inert=("export_views",), untyped=("input_width", "input_height", "max_depth_m",
                                      "range_margin"),
)  # fmt: skip
CONFIGS = {("depth_align", "fit"): FitConfig}


@dataclass
class RelativeDepth(Artifact, stored_as="relative_depth"):
    """One view's relative depth on its ingested image's pixel grid."""

    name: str
    relative: np.ndarray = _empty(0, 0, dtype=np.float32)  # (H, W) unitless, NaN unknown
    source: str = ""  # onnx | files | synthetic (never a path)
    notes: list = field(default_factory=list)


@dataclass
class AlignedDepth(DepthMap, stored_as="aligned_depth"):
    """A :class:`~tasks.core.artifacts.DepthMap` made by aligning relative depth, with its fits.

    ``fit`` / ``lstsq``: :meth:`tasks.core.depth_align.DepthFit.to_dict` of the robust and of
    the plain least-squares fit ({} when there was none); ``values``: per-view metrics
    (without the ``depth_align.<view>.`` prefix); ``relative``: the (H, W) relative map the
    depth came from; ``problem``: why there is no depth ("" when there is)."""

    fit: dict = field(default_factory=dict)
    lstsq: dict = field(default_factory=dict)
    values: dict = field(default_factory=dict)
    relative: np.ndarray = _empty(0, 0, dtype=np.float32)
    problem: str = ""


def _rng(seed: int, name: str, stream: int) -> np.random.Generator:
    """A generator per (seed, view, use): the same draws whatever other views there are."""
    return np.random.default_rng([int(seed), zlib.crc32(name.encode()), int(stream)])


def _resize(a: np.ndarray, width: int, height: int) -> np.ndarray:
    import cv2

    a = np.asarray(a, np.float32)
    if a.shape == (height, width):
        return a
    return cv2.resize(a, (int(width), int(height)), interpolation=cv2.INTER_LINEAR)


# ------------------------------------------------------------------------------ relative


def preprocess(rgb: np.ndarray, width: int, height: int, mean, std) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (1, 3, height, width) float32: resized (OpenCV: area when
    shrinking, bilinear otherwise), [0, 1], ``(x - mean) / std`` per channel."""
    import cv2

    rgb = np.asarray(rgb, np.uint8)
    h0, w0 = rgb.shape[:2]
    if (w0, h0) != (width, height):
        shrink = width < w0 and height < h0
        rgb = cv2.resize(rgb, (int(width), int(height)),
                         interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)  # fmt: skip
    x = rgb.astype(np.float32) / np.float32(255.0)
    x = (x - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def _static(dim) -> int | None:
    return int(dim) if isinstance(dim, int) and dim > 0 else None


@functools.lru_cache(maxsize=2)
def _session(path: str, stamp: tuple):
    """An onnxruntime CPU session of the model file (one thread: tasks run in parallel), kept
    for the next view of the same file (``stamp``: its size and mtime)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    return ort.InferenceSession(path, sess_options=so, providers=["CPUExecutionProvider"])


def onnx_relative(path, rgb: np.ndarray, params) -> np.ndarray:
    """(H, W) float32 relative map of an image by the ONNX model at ``path`` (module
    docstring); InputError naming the file when it cannot be loaded or used."""
    try:
        st = Path(path).stat()
        sess = _session(str(path), (st.st_size, st.st_mtime_ns))
    except Exception as exc:  # onnxruntime raises its own exception types
        raise InputError(f"{path}: not a model onnxruntime can load ({exc})") from exc
    inputs = sess.get_inputs()
    if len(inputs) != 1 or len(inputs[0].shape) != 4:
        shapes = [i.shape for i in inputs]
        raise InputError(f"{path}: the model takes {shapes}; depth_align needs one image "
                         "input (N, 3, H, W)")  # fmt: skip
    inp = inputs[0]
    if inp.type not in ("tensor(float)", "tensor(float16)"):
        raise InputError(f"{path}: the model's input is {inp.type}; depth_align feeds float")
    if _static(inp.shape[1]) not in (None, 3):
        raise InputError(f"{path}: the model's input has {inp.shape[1]} channels, not 3 (RGB)")
    size = {}
    for axis, key in ((2, "input_height"), (3, "input_width")):
        static, given = _static(inp.shape[axis]), params[key]
        if static is not None and given is not None and int(given) != static:
            raise InputError(f"depth_align.{key}={given} but the model {path} takes {static}")
        if static is None and given is None:
            raise InputError(f"{path}: the model's input size is dynamic: set "
                             "depth_align.input_width and depth_align.input_height")  # fmt: skip
        size[key] = static if static is not None else int(given)
    x = preprocess(rgb, size["input_width"], size["input_height"], params["mean"], params["std"])
    if inp.type == "tensor(float16)":
        x = x.astype(np.float16)
    try:
        out = sess.run(None, {inp.name: x})[0]
    except Exception as exc:
        raise InputError(f"{path}: the model failed on a {x.shape} input ({exc})") from exc
    out = np.asarray(out, np.float32)
    while out.ndim > 2 and out.shape[0] == 1:
        out = out[0]
    if out.ndim != 2:
        raise InputError(f"{path}: the model's first output is {np.shape(out)}, not one map")
    out = np.where(np.isfinite(out), out, np.nan).astype(np.float32)
    h, w = np.asarray(rgb).shape[:2]
    return _resize(out, w, h)


def file_relative(path) -> np.ndarray:
    """(h, w) float32 relative map of a ``.npy`` (2-D float) or ``.png`` (one channel, 8 or
    16 bit) file; InputError naming the file otherwise."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        try:
            a = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputError(f"{path}: not a readable .npy array ({exc})") from exc
        a = np.squeeze(np.asarray(a))
        if a.ndim != 2 or not np.issubdtype(a.dtype, np.number):
            raise InputError(f"{path}: a {a.dtype} array of shape {a.shape}, not one 2-D map")
    else:
        import cv2

        a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if a is None:
            raise InputError(f"{path}: not a decodable PNG")
        if a.ndim != 2:
            raise InputError(f"{path}: {a.shape[2]} channels; a relative depth PNG has one")
    a = np.asarray(a, np.float32)
    return np.where(np.isfinite(a), a, np.nan).astype(np.float32)


@task("depth_align.relative", version=VERSION["relative"], reads=RELATIVE_KEYS)
def relative_task(params, image: ImageArtifact, render=None, onnx_model=None,
                  relative_file=None) -> RelativeDepth:  # fmt: skip
    """Task ``depth_align.relative``: one view's relative map on its image's grid."""
    source = params["relative"]
    if not image.ok:
        return RelativeDepth(name=image.name, source=source, notes=[image.problem])
    w, h = image.size
    if source == "onnx":
        rel = onnx_relative(onnx_model, image.rgb, params)
    elif source == "files":
        rel = _resize(file_relative(relative_file), w, h)
    else:
        z = np.asarray(render.depth_z_m, np.float64)
        rel = da.synthetic_relative(z, float(params["synthetic_noise"]),
                                    _rng(params["seed"], image.name, 0))  # fmt: skip
        rel = _resize(rel, w, h)
    return RelativeDepth(name=image.name, relative=rel, source=source)


# ------------------------------------------------------------------------------ fit


def _meta_index(meta: DatasetMeta, name: str) -> int:
    names = list(meta.names)
    if name not in names:
        raise InputError(f"depth_align: view {name} is not in the dataset's metadata")
    return names.index(name)


def _samples(params, name, meta, frame, model):
    """``(uv (N, 2), z (N,), K, cam_from_world, units, problem)`` of one view."""
    rng = _rng(params["seed"], name, 1)
    n = int(params["n_samples"])
    if frame is not None:  # depth_camera
        i = _meta_index(meta, name)
        K = np.asarray(meta.K[i], np.float64)
        if not np.isfinite(K).all():
            raise InputError(f"depth_align.metric=depth_camera: view {name} has no known "
                             "intrinsics to map the depth frame onto its image")  # fmt: skip
        _, z_d, K_d, _ = frame_inputs(frame)
        uv, z = da.depth_camera_samples(z_d, K_d, K, n, rng)
        pose = (np.asarray(meta.cam_from_world[i], np.float64) if np.size(meta.cam_from_world)
                else np.full((3, 4), np.nan))  # fmt: skip
        return uv, z, K, pose, "m", ""
    units = "m" if model.metric else "model"
    names = list(model.names)
    if name not in names or not bool(np.asarray(model.registered)[names.index(name)]):
        nan_k, nan_pose = np.full((3, 3), np.nan), np.full((3, 4), np.nan)
        return None, None, nan_k, nan_pose, units, "view not registered in the SfM model"
    i = names.index(name)
    uv, z = da.sfm_samples(model, i, n, rng)
    K, pose = np.asarray(model.K[i], np.float64), np.asarray(model.cam_from_world[i], np.float64)
    return uv, z, K, pose, units, ""


def align_view(params, image: ImageArtifact, relative: RelativeDepth, meta=None, frame=None,
               model=None, render=None) -> AlignedDepth:  # fmt: skip
    """The aligned depth of one view (module docstring); ``frame`` (depth_camera) or
    ``model`` (sfm) gives the samples, ``render`` the ground truth when there is one."""
    name = image.name
    uv, z, K, pose, units, problem = _samples(params, name, meta, frame, model)
    rel = np.asarray(relative.relative, np.float32)
    base = dict(name=name, K=K, cam_from_world=pose, units=units, relative=rel,
                method="depth_align", sources=[name])  # fmt: skip
    if not image.ok or rel.size == 0:
        return AlignedDepth(**base, problem=image.problem or "no relative depth")
    if problem:
        log.warning("depth_align: %s: %s", name, problem)
        return AlignedDepth(**base, problem=problem)
    r = bilinear_depth(rel.astype(np.float64), uv)
    ok = np.isfinite(r) & np.isfinite(z) & (z > 0)
    r, z = r[ok], z[ok]
    m, wrong = da.corrupt(z, float(params["outlier_fraction"]), _rng(params["seed"], name, 2))
    forms = OUTPUTS[params["output"]]
    try:
        fit = da.fit_binned(r, m, forms, int(params["bins"]), float(params["trim_k"]),
                            int(params["iterations"]))  # fmt: skip
        ls = da.fit_lstsq(r, m, forms)
    except ValueError as exc:
        log.warning("depth_align: %s: no fit (%s)", name, exc)
        return AlignedDepth(**base, problem=f"no fit: {exc}")
    margin = params["range_margin"]
    margin = None if margin is None else float(margin)
    cap = params["max_depth_m"]
    cap = None if cap is None else float(cap)
    depth = da.apply_fit(fit, rel, margin, cap)
    known = np.isfinite(depth)
    values = {"residual": fit.residual, "inverse": float(fit.form == "inverse"), "a": fit.a,
              "b": fit.b, "samples": fit.n_samples, "inliers": fit.n_inliers,
              "wrong_samples": int(wrong.sum()), "coverage": float(known.mean()),
              "lstsq_residual": ls.residual}  # fmt: skip
    if render is not None and np.size(render.depth_z_m):
        gt = _resize_nearest(np.asarray(render.depth_z_m, np.float32), rel.shape)
        scale, why = _gt_scale(units, model, meta)
        if scale is not None:
            e = depth_errors(depth * scale, gt)
            values["absrel"] = e["absrel"]
            values["within_5pct"] = e["within_5pct"]
            values["lstsq_absrel"] = da.absrel(da.apply_fit(ls, rel, margin, cap) * scale, gt)
            values["floor_absrel"] = _floor_absrel(rel, gt, scale, forms, params, margin, cap)
        else:
            log.warning("depth_align: %s: not scored (%s)", name, why)
    log.info("depth_align %s: %s fit a=%.4g b=%.4g, residual %.2g %%, %d/%d samples kept%s",
             name, fit.form, fit.a, fit.b, 100 * fit.residual, fit.n_inliers, fit.n_samples,
             f", AbsRel {values['absrel']:.4f} (plain least squares {values['lstsq_absrel']:.4f})"
             if "absrel" in values else "")  # fmt: skip
    return AlignedDepth(**base, depth_z_m=depth, confidence=known.astype(np.float32),
                        fit=fit.to_dict(), lstsq=ls.to_dict(), values=values)  # fmt: skip


def _floor_absrel(rel, gt, scale, forms, params, margin, cap) -> float:
    """AbsRel of the same robust fit made on (up to 20,000 of) the ground truth's pixels
    instead of the samples: the best an affine map of this relative map can do, for reading
    the other AbsRels against (noise in the relative map is its floor)."""
    both = np.flatnonzero(np.isfinite(rel.ravel()) & np.isfinite(gt.ravel()) & (gt.ravel() > 0))
    both = both[:: max(1, len(both) // 20000)]
    try:
        fit = da.fit_binned(rel.ravel()[both], gt.ravel()[both] / scale, forms,
                            int(params["bins"]), float(params["trim_k"]),
                            int(params["iterations"]))  # fmt: skip
    except ValueError:
        return float("nan")
    return da.absrel(da.apply_fit(fit, rel, margin, cap) * scale, gt)


def _resize_nearest(a: np.ndarray, shape) -> np.ndarray:
    import cv2

    if a.shape == tuple(shape):
        return a
    return cv2.resize(a, (int(shape[1]), int(shape[0])), interpolation=cv2.INTER_NEAREST)


def _gt_scale(units, model, meta) -> tuple[float | None, str]:
    """Metres per unit of the aligned depth for scoring it against ground truth."""
    if units == "m":
        return 1.0, ""
    if model is None or meta is None or not (meta.poses_known and meta.metric):
        return None, "the depth is in model units and there are no metric poses to scale it"
    try:
        s, _, _ = model_to_world_similarity(model, meta)
    except ValueError as exc:
        return None, str(exc)
    return float(s), ""


@task("depth_align.view", version=VERSION["view"], reads=VIEW_KEYS)
def view_task(params, image, relative, meta=None, frame=None, model=None, render=None):
    """Task ``depth_align.view``: one view's relative depth aligned to its metric samples."""
    return align_view(params, image, relative, meta, frame, model, render)


@task("depth_align.metrics", version=VERSION["metrics"])
def metrics_task(params, views: list) -> Metrics:
    """Task ``depth_align.metrics``: per view and mean values (module docstring)."""
    v: dict = {}
    by_name: dict = {}
    fitted = 0
    for av in views:
        if av.problem:
            continue
        fitted += 1
        for k, x in av.values.items():
            if isinstance(x, (int, float)) and not isinstance(x, bool):
                v[f"depth_align.{av.name}.{k}"] = float(x)
                by_name.setdefault(k, []).append(float(x))
    for k in ("absrel", "lstsq_absrel", "floor_absrel", "within_5pct", "residual", "coverage",
              "inliers"):  # fmt: skip
        xs = [x for x in by_name.get(k, []) if math.isfinite(x)]
        if xs:
            v[f"depth_align.{k}"] = float(np.mean(xs))
    v["depth_align.views"] = fitted
    v["depth_align.views_total"] = len(views)
    if "depth_align.absrel" in v:
        log.info("depth_align: AbsRel %.4f after alignment, %.4f by plain least squares "
                 "(%d views)", v["depth_align.absrel"], v.get("depth_align.lstsq_absrel",
                 float("nan")), fitted)  # fmt: skip
    return Metrics(values=v)


def export_view(av: AlignedDepth, run_dir) -> dict:
    """``depth_align/<view>.png``: the relative map | the aligned depth (log, turbo)."""
    from tasks.core.image import colourise, depth_picture, write_picture

    if av.relative.size == 0:
        return {}
    rel = colourise(av.relative)[..., ::-1]  # BGR -> RGB
    depth = depth_picture(np.asarray(av.depth_z_m)) if av.depth_z_m.size else np.zeros_like(rel)
    path = write_picture(np.hstack([rel, depth]), run_dir, f"depth_align/{av.name}.png")
    return {f"depth_align_{av.name}": path}


# ------------------------------------------------------------------------------ planner


def _check(cfg: dict) -> None:
    for key, allowed in (("relative", RELATIVE_SOURCES), ("metric", METRIC_SOURCES),
                         ("output", tuple(OUTPUTS))):  # fmt: skip
        if cfg[key] not in allowed:
            raise InputError(f"depth_align.{key}={cfg[key]!r}: one of {', '.join(allowed)}")
    if not 0.0 <= float(cfg["outlier_fraction"]) <= 1.0:
        raise InputError(f"depth_align.outlier_fraction={cfg['outlier_fraction']}: in [0, 1]")
    for key in ("mean", "std"):
        if len(cfg[key]) != 3:
            raise InputError(f"depth_align.{key}={cfg[key]}: three values (R, G, B)")


def _relative_files(cfg: dict, names) -> dict:
    """``{view: path}`` of the stored relative maps; InputError naming a missing one."""
    if not cfg["relative_dir"]:
        raise InputError("depth_align.relative=files needs depth_align.relative_dir=DIR "
                         "(<view>.npy or <view>.png per view)")  # fmt: skip
    folder = Path(cfg["relative_dir"])
    if not folder.is_dir():
        raise InputError(f"depth_align.relative_dir={folder}: no such folder")
    out = {}
    for n in names:
        found = [folder / f"{n}{e}" for e in (".npy", ".png") if (folder / f"{n}{e}").is_file()]
        if not found:
            raise InputError(f"{folder / (n + '.npy')} (or .png): no relative depth for view {n}")
        out[n] = str(found[0])
    return out


def plan_fit(cfg: dict, g):
    """Per view ``depth_align.relative`` and ``depth_align.view``; ``depth_align.metrics``."""
    from tasks.core.outputs import DepthAlignOutput

    _check(cfg)
    ds, ing = g.stage("dataset"), g.stage("ingest")
    names = list(ing.images)
    metric = cfg["metric"]
    frames = ds.depth_sources()
    if metric == "auto":
        metric = "depth_camera" if frames else "sfm"
    samples: dict = {}
    if metric == "depth_camera":
        if not frames:
            raise InputError("depth_align.metric=depth_camera: the dataset has no depth frames "
                             "(dataset=rgbd or a built-in scene); use metric=sfm")  # fmt: skip
        names = [n for n in names if n in frames]
        samples = {n: {"frame": frames[n]} for n in names}
    else:
        if not g.configured("sfm"):
            raise InputError("depth_align.metric=sfm needs an sfm stage (sfm=colmap or "
                             "known_poses), or metric=depth_camera with depth frames")  # fmt: skip
        model = g.stage("sfm").model
        samples = {n: {"model": model} for n in names}
    if not names:
        raise InputError("depth_align: no view has metric samples (no depth frame matches an "
                         "image)")  # fmt: skip
    files: dict = {n: {} for n in names}
    renders = {n: ds.renders[n] for n in names if ds.ground_truth and n in ds.renders}
    if cfg["relative"] == "onnx":
        if not cfg["model"]:
            raise InputError(
                "depth_align.relative=onnx needs depth_align.model=PATH (an .onnx file; on "
                "the built-in scenes relative=synthetic simulates one)"
            )
        if not Path(cfg["model"]).is_file():
            raise InputError(f"depth_align.model={cfg['model']}: no such file")
        files = {n: {"onnx_model": cfg["model"]} for n in names}
    elif cfg["relative"] == "files":
        files = {n: {"relative_file": p} for n, p in _relative_files(cfg, names).items()}
    elif len(renders) < len(names):
        raise InputError(
            "depth_align.relative=synthetic simulates a network from ground-truth depth: only "
            "the built-in scenes have it (use relative=onnx or files)"
        )
    relative = g.map(
        relative_task,
        {
            n: {
                "inputs": {"image": ing.images[n],
                           **({"render": renders[n]} if cfg["relative"] == "synthetic" else {})},
                "files": files[n],
                "describes": f"relative depth of {n}"
                + (f" ({next(iter(files[n].values()))})" if files[n] else ""),
            }
            for n in names
        },
    )  # fmt: skip
    meta = g.stage("ingest").meta
    views = g.map(
        view_task,
        {
            n: {
                "inputs": {"image": ing.images[n], "relative": relative[n], "meta": meta,
                           **samples[n], **({"render": renders[n]} if n in renders else {})},
                "describes": f"depth of {n} aligned to its {metric} samples",
            }
            for n in names
        },
        exports=export_view,
        export_views=int(cfg["export_views"]),
    )  # fmt: skip
    metrics = g.task(
        metrics_task,
        inputs={"views": list(views.values())},
        exports=export_metrics,
        describes=f"depth alignment of {len(views)} views",
    )
    return DepthAlignOutput(depth_maps=views, metrics=metrics)
