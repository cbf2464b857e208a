"""``synthesize=dibr | mpi``: held-out views rendered from the other views' colour and depth.

No mesh: each held-out view of ``views.holdout`` is synthesised from its ``n_sources`` nearest
views (camera centres; optical axes within 90 degrees) by :func:`tasks.core.warp.dibr`
(depth-image-based rendering: depth forward-warped with a z-buffer, colours fetched back
from the sources that see each point, blended by angle and distance, holes filled) or
:func:`tasks.core.warp.mpi` (multi-plane images: ``n_planes`` planes uniform in inverse depth,
each warped by its homography and composited with "over"), then scored against the photo
as ``evaluate=heldout`` scores the textured mesh (PSNR and SSIM over the covered pixels,
:func:`tasks.core.evaluation.compare_images`).

Depth (``depth``):
    * ``densify``: the densify stage's filtered depth maps (``densify=planesweep``, or any
      densifier that writes per-view :class:`~tasks.core.artifacts.DepthMap`), in the SfM
      model's frame, with the SfM cameras (photos undistorted with them);
    * ``ground_truth``: the built-in scenes' rendered depth, images and cameras (world frame):
      what synthesis gives with perfect depth.

Writes per held-out view a :class:`SynthView` (exported as ``synthesize/<view>.png``:
synthesised | photo | error, uncovered pixels blue in the error) and ``synthesize.metrics``
with ``synth.psnr_db``, ``synth.ssim``, ``synth.coverage`` (means over the views; covered:
pixels some source sees, before the holes are filled), ``synth.psnr_filled_db`` (every pixel,
holes filled), ``synth.seconds`` (mean seconds of the synthesis itself per view, without
reading the inputs) and the same per view ``synth.<view>.*``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.artifacts import Artifact, Metrics, export_metrics
from pipeline.artifacts import empty as _empty
from pipeline.graph import PlanError
from pipeline.taskdef import schema, task
from tasks.core.evaluation import compare_images, side_by_side
from tasks.core.geometry import camera_center
from tasks.core.image import undistort_rgb, write_picture
from tasks.core.outputs import SynthesizeOutput
from tasks.core.selection import held_out_of
from tasks.core.warp import Source, dibr, mpi

log = logging.getLogger(__name__)

COMMON_PARAMS: dict = {
    "depth": "densify",  # densify (the densify stage's depth maps) | ground_truth (renders)
    "n_sources": 4,  # nearest views each target is synthesised from
    "depth_tol": 0.02,  # relative depth agreement (visibility and merging)
    "ssim_window": 7,  # skimage structural_similarity win_size (odd, >= 3)
    "error_gain": 4.0,  # the error picture shows |synth - photo| times this
    # no view held out: "error" (a plan error saying to set views.holdout) | "skip"
    "without_holdout": "error",
}
DIBR_PARAMS: dict = dict(COMMON_PARAMS)
MPI_PARAMS: dict = {**COMMON_PARAMS, "n_planes": 32, "min_alpha": 0.5}
VIEW_KEYS = ("depth", "n_sources", "depth_tol", "ssim_window", "error_gain")
VERSION = {"dibr": "2", "mpi": "1", "metrics": "1"}


@dataclass
class SynthView(Artifact, stored_as="synth_view"):
    """One synthesised view: the picture and its scores."""

    name: str
    method: str = ""
    rgb: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)  # (H, W, 3) holes filled
    panel: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)  # (H, 3 W, 3) synth | photo | error
    sources: list = field(default_factory=list)  # the views it was synthesised from
    psnr_db: float = float("nan")  # over covered pixels
    ssim: float = float("nan")
    coverage: float = float("nan")  # share of the image some source sees
    psnr_filled_db: float = float("nan")  # over every pixel, holes filled
    seconds: float = float("nan")  # the synthesis itself
    problem: str = ""


def choose_sources(centres: dict, axes: dict, target: str, n: int) -> list[str]:
    """The ``n`` views nearest to ``target`` by camera centre whose optical axis is within 90
    degrees of the target's; ``centres`` / ``axes``: {view: (3,)} (any one frame)."""
    c, a = centres[target], axes[target]
    cands = [v for v in centres if v != target and float(np.dot(axes[v], a)) > 0.0]
    cands.sort(key=lambda v: (float(np.linalg.norm(centres[v] - c)), v))
    return cands[: int(n)]


def _source_from_densify(name, image, depth_map, model) -> Source:
    i = list(model.names).index(name)
    K = np.asarray(model.K[i], np.float64)
    dist = np.asarray(model.dist)[i] if len(model.dist) else None
    return Source(
        name=name,
        rgb=undistort_rgb(np.asarray(image.rgb), K, dist),
        K_image=K,
        depth_z_m=np.asarray(depth_map.depth_z_m, np.float32),
        K_depth=np.asarray(depth_map.K, np.float64),
        cam_from_world=np.asarray(depth_map.cam_from_world, np.float64),
    )


def _source_from_render(render) -> Source:
    return Source(
        name=render.name,
        rgb=np.asarray(render.rgb),
        K_image=np.asarray(render.K, np.float64),
        depth_z_m=np.asarray(render.depth_z_m, np.float32),
        K_depth=np.asarray(render.K, np.float64),
        cam_from_world=np.asarray(render.cam_from_world, np.float64),
    )


def synthesise_view(method: str, params, target, sources: list[Source], K, pose) -> SynthView:
    """Synthesise the target (``target``: (name, photo (H, W, 3) uint8)) at camera (K, pose)
    and score it against the photo."""
    name, photo = target
    h, w = photo.shape[:2]
    t0 = time.perf_counter()
    common = dict(depth_tol=float(params["depth_tol"]))
    if method == "dibr":
        out = dibr(sources, K, pose, w, h, **common)
    else:
        out = mpi(sources, K, pose, w, h, n_planes=int(params["n_planes"]),
                  min_alpha=float(params["min_alpha"]), **common)  # fmt: skip
    seconds = time.perf_counter() - t0
    shown = np.where(out.covered[..., None], out.rgb, 0).astype(np.uint8)
    m = compare_images(shown, photo, out.covered, int(params["ssim_window"]))
    filled = compare_images(out.rgb, photo, np.ones((h, w), bool), int(params["ssim_window"]))
    log.info("synthesize %s (%s, %d sources): PSNR %.2f dB, SSIM %.3f, coverage %.1f%%, %.2f s",
             name, method, len(sources), m["psnr_db"], m["ssim"], 100 * m["coverage"],
             seconds)  # fmt: skip
    return SynthView(
        name=name,
        method=method,
        rgb=out.rgb,
        panel=side_by_side(out.rgb, photo, out.covered, float(params["error_gain"])),
        sources=[s.name for s in sources],
        psnr_db=m["psnr_db"],
        ssim=m["ssim"],
        coverage=m["coverage"],
        psnr_filled_db=filled["psnr_db"],
        seconds=seconds,
    )


def _view_from_densify(method, params, image, model, source_images, depth_maps) -> SynthView:
    name = image.name
    names = list(model.names)
    if (
        not image.ok
        or name not in names
        or not bool(np.asarray(model.registered)[names.index(name)])
    ):
        problem = "image unreadable" if not image.ok else "not registered by sfm"
        log.warning("synthesize: view %s not synthesised: %s", name, problem)
        return SynthView(name=name, method=method, problem=problem)
    i = names.index(name)
    K = np.asarray(model.K[i], np.float64)
    dist = np.asarray(model.dist)[i] if len(model.dist) else None
    photo = undistort_rgb(np.asarray(image.rgb), K, dist)
    sources = [
        _source_from_densify(dm.name, im, dm, model)
        for im, dm in zip(source_images, depth_maps, strict=True)
    ]
    return synthesise_view(method, params, (name, photo), sources, K,
                           np.asarray(model.cam_from_world[i], np.float64))  # fmt: skip


def _view_from_renders(method, params, target, sources) -> SynthView:
    srcs = [_source_from_render(r) for r in sources]
    return synthesise_view(method, params, (target.name, np.asarray(target.rgb)), srcs,
                           np.asarray(target.K, np.float64),
                           np.asarray(target.cam_from_world, np.float64))  # fmt: skip


def _synthesise(method, params, target, sources: list, model=None, source_images=None):
    if params["depth"] == "ground_truth":  # target and sources: RenderedViews
        return _view_from_renders(method, params, target, sources)
    # target: ImageArtifact; sources: DepthMaps of source_images' views in the model's frame
    return _view_from_densify(method, params, target, model, source_images, sources)


@task("synthesize.dibr", version=VERSION["dibr"], reads=VIEW_KEYS)
def _dibr_task(params, target, sources: list, model=None, source_images=None) -> SynthView:
    """:func:`tasks.core.warp.dibr` of one held-out view, scored against its photo."""
    return _synthesise("dibr", params, target, sources, model, source_images)


MPI_KEYS = (*VIEW_KEYS, "n_planes", "min_alpha")


@task("synthesize.mpi", version=VERSION["mpi"], reads=MPI_KEYS)
def _mpi_task(params, target, sources: list, model=None, source_images=None) -> SynthView:
    """:func:`tasks.core.warp.mpi` of one held-out view, scored against its photo."""
    return _synthesise("mpi", params, target, sources, model, source_images)


def synth_metrics(views: list[SynthView]) -> dict:
    """``synth.*``: means over the synthesised views and the per-view values."""
    out: dict = {}
    done = [v for v in views if not v.problem]
    keys = ("psnr_db", "ssim", "coverage", "psnr_filled_db", "seconds")
    for v in done:
        for k in keys:
            out[f"synth.{v.name}.{k}"] = float(getattr(v, k))
    out["synth.views"] = len(done)
    out["synth.views_skipped"] = len(views) - len(done)
    if done:
        for k in keys:
            out[f"synth.{k}"] = float(np.mean([getattr(v, k) for v in done]))
    return out


@task("synthesize.metrics", version=VERSION["metrics"])
def _metrics_task(params, views: list) -> Metrics:
    return Metrics(values=synth_metrics(views))


def export_view(view: SynthView, run_dir: Path) -> dict:
    if view.problem or view.panel.size == 0:
        return {}
    return {f"synthesize_{view.name}": write_picture(view.panel, run_dir,
                                                     f"synthesize/{view.name}.png")}  # fmt: skip


DibrConfig = schema("DibrConfig", "tasks.synthesis.stage:plan_dibr", DIBR_PARAMS,
                    inert=("without_holdout",))  # fmt: skip
MpiConfig = schema("MpiConfig", "tasks.synthesis.stage:plan_mpi", MPI_PARAMS,
                   inert=("without_holdout",))  # fmt: skip
CONFIGS = {("synthesize", "dibr"): DibrConfig, ("synthesize", "mpi"): MpiConfig}


def _plan(cfg: dict, g, method: str) -> SynthesizeOutput:
    if int(cfg["ssim_window"]) < 3 or int(cfg["ssim_window"]) % 2 == 0:
        raise PlanError(f"synthesize.ssim_window={cfg['ssim_window']}: must be odd and >= 3")
    if int(cfg["n_sources"]) < 1:
        raise PlanError(f"synthesize.n_sources={cfg['n_sources']}: must be >= 1")
    if method == "mpi" and int(cfg["n_planes"]) < 2:
        raise PlanError(f"synthesize.n_planes={cfg['n_planes']}: must be >= 2")
    if cfg["depth"] not in ("densify", "ground_truth"):
        raise PlanError(f"synthesize.depth={cfg['depth']!r}: densify or ground_truth")
    if cfg["without_holdout"] not in ("error", "skip"):
        raise PlanError(f"synthesize.without_holdout={cfg['without_holdout']!r}: error or skip")
    sel = g.value(g.stage("views").selection)
    held = [n for n, h in zip(sel.names, held_out_of(sel), strict=True) if h]
    if not held:
        if cfg["without_holdout"] == "skip":
            log.info("synthesize: no view held out (views.holdout): nothing to synthesise")
            return SynthesizeOutput(views={}, metrics=None)
        raise PlanError(
            "synthesize renders held-out views from the others' depth, but no view is held "
            "out: set views.holdout=<count> or views.holdout=[<view>,...]"
        )
    model_node = g.stage("sfm").model
    model = g.value(model_node)
    reg = np.asarray(model.registered, bool)
    poses = {n: np.asarray(model.cam_from_world[i]) for i, n in enumerate(model.names) if reg[i]}
    centres = {n: camera_center(p) for n, p in poses.items()}
    axes = {n: p[2, :3] for n, p in poses.items()}  # optical axis in the world: R's 3rd row
    n_src = int(cfg["n_sources"])
    per_view = {}
    if cfg["depth"] == "ground_truth":
        ds = g.stage("dataset")
        if not ds.ground_truth or not ds.renders:
            raise PlanError("synthesize.depth=ground_truth needs a built-in scene's renders")
        usable = {n for n in ds.renders if n not in held and n in centres}
        for name in held:
            if name not in centres or name not in ds.renders:
                log.warning("synthesize: view %s not registered or not rendered; skipped", name)
                continue
            src = choose_sources({k: centres[k] for k in (usable | {name})}, axes, name, n_src)
            per_view[name] = {
                "inputs": {
                    "target": ds.renders[name],
                    "sources": [ds.renders[s] for s in src],
                },  # fmt: skip
                "describes": f"{method} of held-out view {name} from the rendered depth",
            }
    else:
        dense = g.stage("densify")
        if not dense.depth_maps:
            raise PlanError(
                "synthesize.depth=densify needs per-view depth maps: densify=planesweep "
                "(or synthesize.depth=ground_truth on a built-in scene)"
            )
        images = g.stage("ingest").images
        usable = {n for n in dense.depth_maps if n not in held and n in centres}
        for name in held:
            if name not in images or name not in centres:
                log.warning("synthesize: view %s not registered or not ingested; skipped", name)
                continue
            src = choose_sources({k: centres[k] for k in (usable | {name})}, axes, name, n_src)
            per_view[name] = {
                "inputs": {
                    "target": images[name],
                    "sources": [dense.depth_maps[s] for s in src],
                    "model": model_node,
                    "source_images": [images[s] for s in src],
                },
                "describes": f"{method} of held-out view {name} from {len(src)} depth maps",
            }
    fn = _dibr_task if method == "dibr" else _mpi_task
    views = g.map(fn, per_view, exports=export_view)
    metrics = g.task(_metrics_task, inputs={"views": list(views.values())},
                     exports=export_metrics,
                     describes=f"{len(views)} synthesised views")  # fmt: skip
    return SynthesizeOutput(views=views, metrics=metrics)


def plan_dibr(cfg: dict, g) -> SynthesizeOutput:
    """One ``synthesize.dibr`` task per held-out view, then ``synthesize.metrics``."""
    return _plan(cfg, g, "dibr")


def plan_mpi(cfg: dict, g) -> SynthesizeOutput:
    """One ``synthesize.mpi`` task per held-out view, then ``synthesize.metrics``."""
    return _plan(cfg, g, "mpi")
