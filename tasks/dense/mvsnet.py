"""Dense stage ``densify=mvsnet``: one depth map per reference view by the learned multi-view
stereo network, on the CPU.

Reads what ``densify=planesweep`` reads (the :class:`~tasks.core.artifacts.ViewSelection` of
``views``: which views, each view's source views and depth range; the views' images and the
:class:`~tasks.core.artifacts.SparseModel`), plus the network's three ONNX files (``weights``:
a folder; default the weights shipped in ``tasks/dense/weights/``, trained by
``training/train_mvsnet.py`` on generated scenes that do not include the built-in indoor
scene).  The files' contents enter the keys, not their path.

Writes, per used reference view ``<name>``, like the plane sweep:

* ``densify.mvsnet[<name>]``: a :class:`~tasks.core.artifacts.DepthMap` (z-depth in model units,
  NaN where unknown or below ``min_network_confidence``), the network's confidence
  (probability mass within two planes of its soft argmin) and normals from the depth map's
  gradients;
* ``densify.filter[<name>]``: the same after the plane sweep's geometric-consistency filter
  (the same task, :func:`tasks.dense.planesweep.consistency_filter`, with the same values),
  the input of ``fuse``.

Then, as R-MVSNet (Yao et al. 2019) refines its network's depth photometrically, the plane
sweep's refinement (:func:`tasks.dense.planesweep.refine_depth_map`: propagation of local
planes and a shrinking local search on the NCC of the source views, ``refine_iterations``
from ``+- refine_step`` network planes) starts from the network's depth instead of the
sweep's winners.  The refined depth is kept where it is photometrically supported (NCC at
least ``min_ncc`` in a window of grey std at least ``min_texture_std``); elsewhere the
network's depth stays: in textureless parts NCC says nothing, and that is where the network's
learned prior is what the plane sweep lacks.  The network gives the depth to 1/4-resolution
features (median error about 2 % of the depth on the indoor scene); the refinement gives it
the sub-pixel precision of full-resolution matching (``refine_iterations=0``: the network's
depth as it is; README, benchmarks/densify_mvsnet.py).

The network and its inference: :mod:`tasks.core.mvsnet` (onnxruntime, one intra-op thread per
task: the engine runs the views in parallel, and one thread makes a result bit-identical
whatever runs beside it).  Training: :mod:`tasks.learn.mvsnet_train`.
"""

from __future__ import annotations

import functools
import logging
import os
from pathlib import Path

import numpy as np

from pipeline.taskdef import schema, task
from tasks.core import mvsnet as net
from tasks.core.artifacts import DepthMap, ImageArtifact, InputError, SparseModel
from tasks.core.outputs import DensifyOutput
from tasks.core.roi import roi_from_params
from tasks.dense.planesweep import (
    REFINE_READS,
    _inside_roi,
    normals_from_inverse_depth,
    plan_depth_maps,
    refine_depth_map,
    view_inputs,
)

log = logging.getLogger(__name__)

DEFAULT_PARAMS: dict = {
    "weights": None,  # folder with mvsnet_{features,regulariser,refine}.onnx; None: shipped
    "num_depths": 64,  # planes uniform in inverse depth over the view's range (multiple of 4)
    "fine_planes": 0,  # > 0: a second pass over this many per-pixel hypotheses around the
    # first estimate (trained for 32; on the indoor scene it gained nothing: README)
    "fine_span": 8.0,  # ... spanning this many first-pass planes
    "max_sources": 4,  # the views stage's best source views used, at most
    "min_network_confidence": 0.3,  # network confidence below this: no depth
    # --- photometric refinement of the network's depth (densify=planesweep's, from the
    # network's depth instead of the sweep's; 0 iterations: the network's depth as it is) ---
    "refine_iterations": 6,
    "refine_window": 7,  # NCC window, pixels (odd)
    "propagation_distances": [1, 4, 16],
    "gradient_window": 5,
    "refine_step": 2.0,  # first +-h in network planes (inverse depth); halves per iteration
    "refine_min_step": 0.125,
    "best_k": 2,  # NCC = mean of the best_k sources'
    "min_ncc": 0.5,  # refined depth kept where its NCC reaches this and the window has
    "min_texture_std": 0.004,  # ... this grey std (0..1); elsewhere the network's depth
    # --- geometric consistency filter (densify=planesweep's task and values) -------------
    "min_consistent": 1,  # views (besides the reference) that must agree
    "max_reproj_px": 1.0,  # forward-backward reprojection error, pixels
    "max_rel_depth": 0.01,  # |z' - z| / z
    "min_confidence": 0.0,  # drop depths of lower confidence
    "average_consistent": True,  # filtered depth = mean of the consistent depths
    "export_views": 3,  # colour images of depth / confidence of this many views in depth/
}

VERSION = "2"  # 2: photometric refinement
PARTS = ("features", "regulariser", "refine")

# ``weights`` names input files, whose contents enter the keys (not the path, as for
# ``dataset.path``); ``export_views`` only chooses which views write pictures.
MvsnetDensifyConfig = schema(
    "MvsnetDensifyConfig",
    "tasks.dense.mvsnet:plan_mvsnet",
    DEFAULT_PARAMS,
    inert=("export_views",),
    untyped=("weights",),
)
CONFIGS = {("densify", "mvsnet"): MvsnetDensifyConfig}


def weight_files(folder: str | os.PathLike | None) -> dict:
    """``{"<part>_onnx": path}`` of the network's three ONNX files (InputError if missing)."""
    base = Path(folder).expanduser() if folder else net.WEIGHTS_DIR
    files = {f"{p}_onnx": base / f"mvsnet_{p}.onnx" for p in PARTS}
    missing = [str(f) for f in files.values() if not f.is_file()]
    if missing:
        raise InputError(
            f"densify.weights={base}: {', '.join(missing)} missing (train the network with "
            "training/train_mvsnet.py --out DIR, or leave weights unset for the shipped ones)"
        )
    return {k: str(v) for k, v in files.items()}


@functools.lru_cache(maxsize=4)
def _model(features: str, regulariser: str, refine: str, stamp: tuple) -> net.MvsnetModel:
    return net.MvsnetModel.from_files(features, regulariser, refine, threads=1)


def _load(files: dict) -> net.MvsnetModel:
    paths = [files[f"{p}_onnx"] for p in PARTS]
    stamp = tuple((os.stat(p).st_size, os.stat(p).st_mtime_ns) for p in paths)
    return _model(*paths, stamp)


@task(
    "densify.mvsnet",
    version=VERSION,
    reads=(
        "num_depths",
        "fine_planes",
        "fine_span",
        "max_sources",
        "min_network_confidence",
        *REFINE_READS,
    ),
)
def _depth_task(
    params,
    ref: ImageArtifact,
    sources: list,
    model: SparseModel,
    features_onnx: str,
    regulariser_onnx: str,
    refine_onnx: str,
    progress=None,
) -> DepthMap:
    """One reference view's depth map; planner data: ``ref``, ``sources`` (names),
    ``depth_min`` / ``depth_max`` (the view's z range) and the selection's roi, if any."""
    rgb, K, pose = view_inputs(model, ref)
    # the planner hands the best max_sources already; a direct call may hand more
    srcs = [view_inputs(model, im) for im in sources[: int(params["max_sources"])]]
    files = {"features_onnx": features_onnx, "regulariser_onnx": regulariser_onnx,
             "refine_onnx": refine_onnx}  # fmt: skip
    network = _load(files)
    D = int(params["num_depths"])
    near, far = float(params["depth_min"]), float(params["depth_max"])
    depth, conf, _ = net.infer_depth(
        network, rgb, K, pose, srcs, near, far, D, progress,
        fine_planes=int(params["fine_planes"]), fine_span=float(params["fine_span"]),
    )  # fmt: skip
    bad = ~np.isfinite(depth) | (conf < float(params["min_network_confidence"]))
    if int(params["refine_iterations"]) > 0:
        if progress:
            progress("photometric refinement")
        step = (1.0 / near - 1.0 / far) / (D - 1)
        refined, ncc, texture = refine_depth_map(
            rgb, K, pose, srcs, np.where(bad, np.nan, depth), near, far, step, params
        )
        trust = (ncc >= float(params["min_ncc"])) & (texture >= float(params["min_texture_std"]))
        trust &= np.isfinite(refined)
        depth = np.where(trust, refined, depth)
        bad &= ~trust
    roi = roi_from_params(params)
    if roi is not None:
        bad |= ~_inside_roi(depth, K, pose, roi)
    rho = np.where(np.isfinite(depth), 1.0 / np.where(depth > 0, depth, np.nan), np.nan)
    rho_f = np.where(np.isfinite(rho), rho, np.nanmedian(rho) if np.isfinite(rho).any() else 1.0)
    gv, gu = np.gradient(rho_f)
    normals = normals_from_inverse_depth(K, rho_f, gu, gv)
    depth = np.where(bad, np.nan, depth).astype(np.float32)
    conf = np.where(bad, 0.0, conf).astype(np.float32)
    return DepthMap(
        name=ref.name,
        depth_z_m=depth,
        confidence=conf,
        normals_cam=normals,
        K=K,
        cam_from_world=pose,
        sources=[im.name for im in sources[: int(params["max_sources"])]],
        units="m" if model.metric else "model",
        method="mvsnet",
    )


def plan_mvsnet(cfg: dict, g) -> DensifyOutput:
    """One network task and one filter task per used reference view with sources."""
    files = weight_files(cfg["weights"])
    for key, lo in (("num_depths", 8), ("fine_planes", 0)):
        n = int(cfg[key])
        if n % net.DEPTH_MULTIPLE or n < lo:
            raise InputError(
                f"densify.{key}={cfg[key]} but expected a multiple of {net.DEPTH_MULTIPLE}, "
                f"at least {lo}"
            )
    if int(cfg["fine_planes"]) and not float(cfg["fine_span"]) > 0:
        raise InputError(f"densify.fine_span={cfg['fine_span']} but expected > 0")
    return plan_depth_maps(cfg, g, _depth_task, files=files, max_sources=int(cfg["max_sources"]))
