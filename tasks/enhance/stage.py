"""``enhance=all | dehaze | dof | refocus``: what depth makes possible on a photo.

Reads the ingested photos, each view's depth from the terrain stage
(:class:`~tasks.dense.terrain.TerrainDepth`, ``terrain=dem``) and, on the built-in outdoor
scene, its renders (haze-free image, the thin-lens reference and its lens).  Writes per view
an :class:`EnhancedView` (exported as ``enhance/<view>_<kind>.png``: input | depth | result |
baseline) and ``<kind>.metrics`` with the names of ``../shared/DESIGN.md`` where there is a
truth to score against:

* ``dehaze``: :func:`tasks.core.haze.dehaze_with_depth` (beta so that the farthest point
  keeps t = 0.75, or ``beta``; A from the sky's dark channel) against the dark channel prior
  (:func:`tasks.core.haze.dehaze_dark_channel`); ``dehaze.psnr_db``, ``dehaze.dcp.psnr_db``
  against the haze-free render over the ground pixels;
* ``dof``: :func:`tasks.enhance.lens.depth_of_field` of an all-in-focus image and its depth
  for a lens (``focal_mm``, ``f_number``, ``focus_m``, ``sensor_diagonal_mm``); on the built-in
  scene its 85 mm view with the rendered depth and the scene's lens, scored against the
  ray-traced thin-lens image (``dof.psnr_db``) as is the per-pixel Gaussian baseline
  (``dof.gaussian.psnr_db``);
* ``refocus``: :func:`tasks.enhance.lens.focus_distance` of a photo with its depth; on the
  built-in scene of the thin-lens image whose focus is known (``focus.rel_error``), then the
  image refocused at ``focus_m`` when given.

Images are converted to linear light for every operation and back to sRGB.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from pipeline.artifacts import Artifact, InputError, Metrics, export_metrics
from pipeline.artifacts import empty as _empty
from pipeline.taskdef import schema, task
from tasks.core.artifacts import ImageArtifact
from tasks.core.haze import dehaze_dark_channel, dehaze_with_depth
from tasks.core.image import depth_picture, linear_to_srgb_u8, srgb_to_linear
from tasks.enhance.lens import ThinLens, depth_of_field, focus_distance, gaussian_per_pixel

log = logging.getLogger(__name__)

DEHAZE_PARAMS: dict = {"beta": None, "t_min": 0.1, "patch": 15}
DOF_PARAMS: dict = {
    "focal_mm": 85.0,  # the lens (photos without the built-in scene's lens)
    "f_number": 1.4,
    "focus_m": 30.0,
    "sensor_diagonal_mm": 43.267,
    "layer_px": 1.0,
}
REFOCUS_PARAMS: dict = {
    "share": 0.02,  # the sharpest share of the pixels whose median depth is the focus
    "sigma_px": 1.0,  # Laplacian of Gaussian scale
    "refocus_m": None,  # a focus distance to render the photo at (null: estimate only)
    "refocus_f_number": 1.4,
}
ALL_PARAMS = {**DEHAZE_PARAMS, **DOF_PARAMS, **REFOCUS_PARAMS}
VERSION = {"dehaze": "1", "dof": "1", "refocus": "1", "metrics": "1"}


@dataclass
class EnhancedView(Artifact, stored_as="enhanced_view"):
    """One view enhanced: ``panel`` (input | depth | result | baseline, sRGB) and scores."""

    name: str
    kind: str = ""
    result: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)
    panel: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)
    values: dict = field(default_factory=dict)  # metric name (without the view) -> value


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2
    if mask is not None:
        d = d[mask]
    mse = float(d.mean())
    return 10.0 * math.log10(255.0**2 / mse) if mse > 0 else float("inf")


def dehaze_view(image: ImageArtifact, depth, render, p) -> EnhancedView:
    d = np.asarray(depth.depth_z_m, np.float64)
    lin = srgb_to_linear(image.rgb)
    J, info = dehaze_with_depth(lin, d, beta=p["beta"], t_min=float(p["t_min"]),
                                patch=int(p["patch"]))  # fmt: skip
    dcp, _, _ = dehaze_dark_channel(lin, patch=int(p["patch"]), t_min=float(p["t_min"]))
    out, base = linear_to_srgb_u8(J), linear_to_srgb_u8(dcp)
    values = {"beta": info["beta"]}
    if render is not None and getattr(render, "rgb_clear", np.zeros(0)).size:
        truth = np.asarray(render.depth_z_m, np.float64)
        ground = np.isfinite(truth)
        values["psnr_db"] = psnr(out, render.rgb_clear, ground)
        values["dcp.psnr_db"] = psnr(base, render.rgb_clear, ground)
        values["hazy.psnr_db"] = psnr(image.rgb, render.rgb_clear, ground)
    panel = np.hstack([image.rgb, depth_picture(d), out, base])
    return EnhancedView(name=image.name, kind="dehaze", result=out, panel=panel, values=values)


def _lens_of(render, p) -> tuple[ThinLens, np.ndarray, np.ndarray, np.ndarray | None]:
    """(lens, sharp image, depth, reference or None): the scene's DoF set when the render
    has one, else the photo with the config's lens (no reference)."""
    if render is not None and getattr(render, "dof_reference", np.zeros(0)).size:
        L = render.dof_lens
        lens = ThinLens(L["focal_mm"], L["f_number"], L["focus_m"], L["sensor_diagonal_mm"])
        return lens, render.dof_sharp, render.dof_depth_z_m, render.dof_reference
    lens = ThinLens(p["focal_mm"], p["f_number"], p["focus_m"], p["sensor_diagonal_mm"])
    return lens, None, None, None


def dof_view(image: ImageArtifact, depth, render, p) -> EnhancedView:
    lens, sharp, d, ref = _lens_of(render, p)
    if sharp is None:
        sharp, d = image.rgb, np.asarray(depth.depth_z_m, np.float64)
    out_lin, info = depth_of_field(srgb_to_linear(sharp), d, lens, float(p["layer_px"]))
    gauss = linear_to_srgb_u8(gaussian_per_pixel(srgb_to_linear(sharp), d, lens))
    out = linear_to_srgb_u8(out_lin)
    values = {"layers": info["layers"], "max_blur_px": info["max_blur_px"]}
    if ref is not None:
        values["psnr_db"] = psnr(out, ref)
        values["gaussian.psnr_db"] = psnr(gauss, ref)
        values["sharp.psnr_db"] = psnr(sharp, ref)
    panel = np.hstack([np.asarray(sharp), depth_picture(d), out, gauss])
    return EnhancedView(name=image.name, kind="dof", result=out, panel=panel, values=values)


def refocus_view(image: ImageArtifact, depth, render, p) -> EnhancedView:
    if render is not None and getattr(render, "dof_reference", np.zeros(0)).size:
        photo, d = render.dof_reference, np.asarray(render.dof_depth_z_m, np.float64)
        known = float(render.dof_lens["focus_m"])
    else:
        photo, d, known = image.rgb, np.asarray(depth.depth_z_m, np.float64), None
    est, info = focus_distance(srgb_to_linear(photo), d, float(p["share"]), float(p["sigma_px"]))
    values = {"focus_m": est, "pixels": info["pixels"]}
    if known is not None:
        values["rel_error"] = abs(est / known - 1.0)
    out = np.asarray(photo)
    if p["refocus_m"]:  # the photo as if focused there (its own blur stays: a sketch)
        lens0 = _lens_of(render, DOF_PARAMS)[0]
        lens = ThinLens(lens0.focal_mm, float(p["refocus_f_number"]), float(p["refocus_m"]),
                        lens0.sensor_diagonal_mm)  # fmt: skip
        out = linear_to_srgb_u8(depth_of_field(srgb_to_linear(photo), d, lens)[0])
    panel = np.hstack([np.asarray(photo), depth_picture(d), out])
    log.info("refocus %s: focus distance %.1f m%s", image.name, est,
             f" (known {known:.1f} m)" if known else "")  # fmt: skip
    return EnhancedView(name=image.name, kind="refocus", result=out, panel=panel, values=values)


METRIC_PREFIX = {"dehaze": "dehaze", "dof": "dof", "refocus": "focus"}


@task("enhance.dehaze", version=VERSION["dehaze"], reads=tuple(DEHAZE_PARAMS))
def _dehaze_task(params, image, depth, render=None) -> EnhancedView:
    return dehaze_view(image, depth, render, params)


@task("enhance.dof", version=VERSION["dof"], reads=tuple(DOF_PARAMS))
def _dof_task(params, image, depth, render=None) -> EnhancedView:
    return dof_view(image, depth, render, params)


@task("enhance.refocus", version=VERSION["refocus"], reads=tuple(REFOCUS_PARAMS))
def _refocus_task(params, image, depth, render=None) -> EnhancedView:
    return refocus_view(image, depth, render, params)


@task("enhance.metrics", version=VERSION["metrics"])
def _metrics_task(params, views: list) -> Metrics:
    v: dict = {}
    by_name: dict = {}
    for ev in views:
        prefix = METRIC_PREFIX[ev.kind]
        for k, x in ev.values.items():
            if isinstance(x, (int, float)):
                v[f"{prefix}.{ev.name}.{k}"] = float(x)
                by_name.setdefault(f"{prefix}.{k}", []).append(float(x))
    for k, xs in by_name.items():
        v[k] = float(np.mean(xs))
    return Metrics(values=v)


def export_view(ev: EnhancedView, run_dir) -> dict:
    from pathlib import Path

    import cv2

    out = Path(run_dir) / "enhance"
    out.mkdir(parents=True, exist_ok=True)
    name = f"{ev.name}_{ev.kind}.png"
    cv2.imwrite(str(out / name), np.asarray(ev.panel)[..., ::-1])
    return {f"enhance_{ev.name}_{ev.kind}": f"enhance/{name}"}


AllConfig = schema("AllEnhanceConfig", "tasks.enhance.stage:plan_all", ALL_PARAMS)
DehazeConfig = schema("DehazeConfig", "tasks.enhance.stage:plan_dehaze", DEHAZE_PARAMS)
DofConfig = schema("DofConfig", "tasks.enhance.stage:plan_dof", DOF_PARAMS)
RefocusConfig = schema("RefocusConfig", "tasks.enhance.stage:plan_refocus", REFOCUS_PARAMS)
CONFIGS = {
    ("enhance", "all"): AllConfig,
    ("enhance", "dehaze"): DehazeConfig,
    ("enhance", "dof"): DofConfig,
    ("enhance", "refocus"): RefocusConfig,
}


def _plan(g, kinds):
    from tasks.core.outputs import EnhanceOutput

    if not g.config.get("terrain"):
        raise InputError(f"enhance needs each photo's depth: set terrain=dem ({kinds})")
    ds, ing, ter = g.stage("dataset"), g.stage("ingest"), g.stage("terrain")
    tasks = {"dehaze": _dehaze_task, "dof": _dof_task, "refocus": _refocus_task}
    views = {}
    for kind in kinds:
        per_view = {}
        for n, im in ing.images.items():
            inputs = {"image": im, "depth": ter.depth[n]}
            if ds.ground_truth and n in ds.renders:
                inputs["render"] = ds.renders[n]
            per_view[n] = {"inputs": inputs, "describes": f"{kind} of {n}"}
        views[kind] = g.map(tasks[kind], per_view, exports=export_view)
    every = [node for by_view in views.values() for node in by_view.values()]
    metrics = g.task(_metrics_task, inputs={"views": every}, exports=export_metrics,
                     describes=f"{', '.join(kinds)} of {len(ing.images)} views")  # fmt: skip
    return EnhanceOutput(views=views, metrics=metrics)


def plan_all(cfg: dict, g):
    """``enhance.dehaze``, ``enhance.dof`` and ``enhance.refocus`` per view; the metrics."""
    return _plan(g, ("dehaze", "dof", "refocus"))


def plan_dehaze(cfg: dict, g):
    """One ``enhance.dehaze`` task per view and ``enhance.metrics``."""
    return _plan(g, ("dehaze",))


def plan_dof(cfg: dict, g):
    """One ``enhance.dof`` task per view and ``enhance.metrics``."""
    return _plan(g, ("dof",))


def plan_refocus(cfg: dict, g):
    """One ``enhance.refocus`` task per view and ``enhance.metrics``."""
    return _plan(g, ("refocus",))
