"""Held-out-view evaluation (``evaluate=heldout``): the textured mesh against real photos.

Reads
    * the :class:`~tasks.core.artifacts.TexturedMesh` of the texture stage (``texture=mrf``: atlas
      and per-corner atlas positions; ``texture=vertex``: vertex colours),
    * the :class:`~tasks.core.artifacts.ViewSelection` (``held_out``: the views ``views.holdout``
      kept out of densification and texturing), the :class:`~tasks.core.artifacts.SparseModel`
      (their K, distortion and pose: SfM registered them) and their ingest images.

Writes
    * ``heldout.view[<view>]``: a :class:`HeldoutView` per held-out view, exported as
      ``heldout/<view>.png``: render | photo | error image side by side;
    * ``heldout.metrics``: :class:`~tasks.core.artifacts.Metrics` ``heldout.psnr`` (also
      ``heldout.psnr_db``, the name DESIGN.md lists), ``heldout.ssim``, ``heldout.coverage``,
      ``heldout.psnr_mesh``, ``heldout.ssim_mesh``, ``heldout.mesh_coverage`` (means over
      the views) and per view ``heldout.<view>.psnr_db``, ``.ssim``, ``.coverage``,
      ``.psnr_mesh_db``.

Rendering (no GPU): open3d ``RaycastingScene`` casts ``supersample`` x ``supersample`` rays
through every pixel of the held-out camera (their colours averaged, as a camera pixel integrates
over its area; a pixel is covered when all its rays meet textured faces); the hit face and its
barycentric coordinates give the texture position (``corner_px`` interpolated, bilinear lookup
in the atlas) or the colour (vertex colours interpolated).  The photo is undistorted with the
SfM camera (the texture stage's images are too).  Covered pixels: those where the mesh is hit
by faces that have a texture (faces no view saw show ``empty_color`` and are left out).
That pixel set depends on the texture method and its settings (a setting that leaves more
faces untextured drops pixels, often the hard ones, and gains PSNR), so the same figures are
also computed over every pixel the mesh covers (all rays of the pixel meet the mesh; faces
no view saw in their ``empty_color``, as a viewer shows them): ``heldout.psnr_mesh``,
``heldout.ssim_mesh`` and ``heldout.mesh_coverage``, the same pixels for every texture of
one mesh, the figures to compare texture settings by.
PSNR = 10 log10(255^2 / MSE) over the covered pixels' RGB values (both images 8-bit); SSIM:
``skimage.metrics.structural_similarity`` (RGB, 7 x 7 windows, data range 255) of the photo and
the render whose uncovered pixels are filled with the photo's, averaged over the covered
pixels; coverage: covered share of the image.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.artifacts import Artifact, Metrics, empty, export_metrics
from pipeline.graph import PlanError
from pipeline.taskdef import schema, task
from tasks.core.artifacts import ImageArtifact, SparseModel, TexturedMesh
from tasks.core.evaluation import compare_images as compare
from tasks.core.evaluation import side_by_side
from tasks.core.image import undistort_rgb, write_picture
from tasks.core.outputs import EvaluateOutput
from tasks.core.raycast import RayCaster
from tasks.core.selection import held_out_of

log = logging.getLogger(__name__)

DEFAULT_PARAMS: dict = {
    "error_gain": 4.0,  # the error image shows |render - photo| (mean over RGB) times this
    "ssim_window": 7,  # skimage structural_similarity win_size (odd, >= 3)
    # rays per pixel side: a camera pixel integrates over its area; the render averages
    # supersample^2 rays and a pixel is covered when all of them meet textured faces
    "supersample": 2,
    # no view held out: "error" (a plan error saying to set views.holdout) | "skip" (nothing
    # is evaluated: a preset that evaluates whenever the user holds views out)
    "without_holdout": "error",
}

VERSION = {"view": "2", "metrics": "2"}
VIEW_KEYS = ("error_gain", "ssim_window", "supersample")  # heldout.view reads every value


@dataclass
class HeldoutView(Artifact, stored_as="heldout_view"):
    """One held-out view: the side-by-side image and its scores."""

    name: str
    panel: np.ndarray = empty(0, 0, 3, dtype=np.uint8)  # (H, 3 W, 3) uint8: render | photo | error
    psnr_db: float = float("nan")  # over covered pixels
    ssim: float = float("nan")  # mean SSIM over covered pixels
    coverage: float = float("nan")  # covered (textured) share of the image
    mesh_coverage: float = float("nan")  # share of the image the mesh covers (all rays hit)
    psnr_mesh_db: float = float("nan")  # over the pixels the mesh covers, unseen faces included
    ssim_mesh: float = float("nan")  # mean SSIM over the same pixels
    pixels: int = 0  # covered pixels
    problem: str = ""  # why the view could not be evaluated ("" when it was)


# ------------------------------------------------------------------------------------------
# Rendering and comparison
# ------------------------------------------------------------------------------------------


def render_textured(
    tm: TexturedMesh,
    K: np.ndarray,
    cam_from_world: np.ndarray,
    width: int,
    height: int,
    unseen: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render a textured mesh at a camera (model frame, our pixel convention).

    Returns ``(rgb (H, W, 3) uint8, covered (H, W) bool, hit (H, W) bool)``: ``hit`` where a
    ray meets the mesh, ``covered`` where it meets a face whose colour comes from the views
    (``face_seen``; faces showing ``empty_color`` are not covered); uncovered pixels are black.
    ``unseen=True``: what a viewer shows, faces no view saw in their ``empty_color`` too
    (``rgb`` is then set on every ``hit`` pixel; ``covered`` is unchanged).
    """
    import cv2

    V = np.asarray(tm.vertices, np.float64)
    F = np.asarray(tm.faces, np.int64)
    rgb = np.zeros((height, width, 3), np.uint8)
    if len(F) == 0:
        z = np.zeros((height, width), bool)
        return rgb, z, z
    _, prim, bary = RayCaster(V, F).cast(K, cam_from_world, width, height)
    hit = prim != np.uint32(0xFFFFFFFF)
    f = prim[hit].astype(np.int64)
    b1, b2 = bary[hit, 0:1].astype(np.float32), bary[hit, 1:2].astype(np.float32)
    b0 = 1.0 - b1 - b2
    covered_faces = np.asarray(tm.face_seen, bool)
    if covered_faces.shape != (len(F),):
        covered_faces = np.ones(len(F), bool)
    if tm.mode == "atlas":
        cp = np.asarray(tm.corner_px, np.float32)[f]  # (n, 3, 2)
        xy = b0 * cp[:, 0] + b1 * cp[:, 1] + b2 * cp[:, 2]
        atlas = np.asarray(tm.atlas)
        # cv2.remap's maps are limited to 32767 columns: sample in rows of 4096
        n = len(xy)
        cols = 4096
        rows = (n + cols - 1) // cols
        mx = np.zeros(rows * cols, np.float32)
        my = np.zeros(rows * cols, np.float32)
        mx[:n], my[:n] = xy[:, 0], xy[:, 1]
        out = cv2.remap(
            atlas,
            mx.reshape(rows, cols),
            my.reshape(rows, cols),
            interpolation=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        col = out.reshape(-1, 3)[:n]
    else:
        C = np.asarray(tm.vertex_colors, np.float32)[F[f]]  # (n, 3, 3)
        col = np.clip(np.rint(b0 * C[:, 0] + b1 * C[:, 1] + b2 * C[:, 2]), 0, 255)
        col = col.astype(np.uint8)
    rgb[hit] = col
    covered = np.zeros((height, width), bool)
    covered[hit] = covered_faces[f]
    if not unseen:
        rgb[~covered] = 0
    return rgb, covered, hit


def render_supersampled(
    tm: TexturedMesh,
    K: np.ndarray,
    cam_from_world: np.ndarray,
    width: int,
    height: int,
    supersample: int = 1,
    unseen: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`render_textured` with ``supersample`` x ``supersample`` rays per pixel, averaged.

    ``covered``: every ray of the pixel meets a textured face; ``hit``: any ray meets the mesh.
    ``unseen=True``: ``rgb`` is set (faces no view saw in ``empty_color``) on the pixels
    where every ray meets the mesh, ``hit`` becomes that mask (the pixels the mesh covers).
    """
    s = int(supersample)
    if s < 1:
        raise ValueError(f"supersample={supersample} but expected >= 1")
    if s == 1:  # render_textured leaves the pixels no ray hits black
        return render_textured(tm, K, cam_from_world, width, height, unseen)
    Ks = np.array(K, np.float64, copy=True)
    Ks[0, 0] *= s
    Ks[1, 1] *= s
    Ks[0, 2] = (K[0, 2] + 0.5) * s - 0.5  # pixel centres: see tasks.core.geometry
    Ks[1, 2] = (K[1, 2] + 0.5) * s - 0.5
    rgb, cov, hit = render_textured(tm, Ks, cam_from_world, width * s, height * s, unseen)
    total = rgb.astype(np.float32).reshape(height, s, width, s, 3).sum(axis=(1, 3))
    covered = cov.reshape(height, s, width, s).all(axis=(1, 3))
    hit = hit.reshape(height, s, width, s)
    shown = hit.all(axis=(1, 3)) if unseen else covered
    out = np.zeros((height, width, 3), np.uint8)
    out[shown] = np.clip(np.rint(total[shown] / (s * s)), 0, 255).astype(np.uint8)
    return out, covered, (shown if unseen else hit.any(axis=(1, 3)))


def evaluate_view(
    tm: TexturedMesh, image: ImageArtifact, model: SparseModel, params
) -> HeldoutView:
    """Render ``tm`` at the SfM camera of ``image``'s view and compare (module doc).

    ``params``: the values of :data:`VIEW_KEYS` (read only when the view can be evaluated).
    """
    p = params
    name = image.name
    index = {n: i for i, n in enumerate(model.names)}
    i = index.get(name)
    problem = ""
    if not image.ok:
        problem = f"image missing or unreadable ({image.problem or image.source})"
    elif i is None or not bool(np.asarray(model.registered)[i]):
        problem = "not registered by sfm"
    if problem:
        log.warning("heldout: view %s not evaluated: %s", name, problem)
        return HeldoutView(name=name, problem=problem)
    K = np.asarray(model.K[i], np.float64)
    dist = np.asarray(model.dist)[i] if len(model.dist) else None
    photo = undistort_rgb(np.asarray(image.rgb), K, dist)
    h, w = photo.shape[:2]
    shown, covered, on_mesh = render_supersampled(
        tm, K, np.asarray(model.cam_from_world[i]), w, h, int(p["supersample"]), unseen=True
    )
    render = np.where(covered[..., None], shown, 0).astype(np.uint8)
    m = compare(render, photo, covered, int(p["ssim_window"]))
    m_mesh = compare(shown, photo, on_mesh, int(p["ssim_window"]))
    log.info(
        "heldout %s: PSNR %.2f dB, SSIM %.3f, coverage %.1f%%",
        name,
        m["psnr_db"],
        m["ssim"],
        100 * m["coverage"],
    )
    return HeldoutView(
        name=name,
        panel=side_by_side(render, photo, covered, float(p["error_gain"])),
        psnr_db=m["psnr_db"],
        ssim=m["ssim"],
        coverage=m["coverage"],
        mesh_coverage=m_mesh["coverage"],
        psnr_mesh_db=m_mesh["psnr_db"],
        ssim_mesh=m_mesh["ssim"],
        pixels=m["pixels"],
    )


def heldout_metrics(views: list[HeldoutView]) -> dict:
    """``heldout.*``: means over the evaluated views and the per-view values."""
    out: dict = {}
    done = [v for v in views if not v.problem and v.pixels > 0]
    for v in views:
        if v.problem:
            continue
        out[f"heldout.{v.name}.psnr_db"] = v.psnr_db
        out[f"heldout.{v.name}.ssim"] = v.ssim
        out[f"heldout.{v.name}.coverage"] = v.coverage
        out[f"heldout.{v.name}.psnr_mesh_db"] = v.psnr_mesh_db
    out["heldout.views"] = len(done)
    out["heldout.views_skipped"] = len(views) - len(done)
    if done:
        psnr = float(np.mean([v.psnr_db for v in done]))
        out["heldout.psnr"] = psnr
        out["heldout.psnr_db"] = psnr
        out["heldout.ssim"] = float(np.mean([v.ssim for v in done]))
        out["heldout.coverage"] = float(np.mean([v.coverage for v in done]))
        out["heldout.mesh_coverage"] = float(np.mean([v.mesh_coverage for v in done]))
        out["heldout.psnr_mesh"] = float(np.mean([v.psnr_mesh_db for v in done]))
        out["heldout.ssim_mesh"] = float(np.mean([v.ssim_mesh for v in done]))
    return out


# ------------------------------------------------------------------------------------------
# Stage wiring
# ------------------------------------------------------------------------------------------

HeldoutConfig = schema(
    "HeldoutConfig",
    "tasks.analysis.heldout:plan_heldout",
    DEFAULT_PARAMS,
    inert=("without_holdout",),  # planning only: whether there is anything to evaluate
)
CONFIGS = {("evaluate", "heldout"): HeldoutConfig}


@task("heldout.view", version=VERSION["view"], reads=VIEW_KEYS)
def view_task(
    params, textured: TexturedMesh, image: ImageArtifact, model: SparseModel
) -> HeldoutView:
    """:func:`evaluate_view` of one held-out view."""
    return evaluate_view(textured, image, model, params)


@task("heldout.metrics", version=VERSION["metrics"])
def metrics_task(params, views: list) -> Metrics:
    """:func:`heldout_metrics` over the held-out views."""
    return Metrics(values=heldout_metrics(views))


def export_view(view: HeldoutView, run_dir: Path) -> dict:
    if view.problem or view.panel.size == 0:
        return {}
    return {f"heldout_{view.name}": write_picture(view.panel, run_dir, f"heldout/{view.name}.png")}


def plan_heldout(cfg: dict, g) -> EvaluateOutput:
    """One ``heldout.view[<view>]`` task per held-out view, then ``heldout.metrics``."""
    if int(cfg["ssim_window"]) < 3 or int(cfg["ssim_window"]) % 2 == 0:
        raise PlanError(f"evaluate.ssim_window={cfg['ssim_window']}: must be odd and >= 3")
    if int(cfg["supersample"]) < 1:
        raise PlanError(f"evaluate.supersample={cfg['supersample']}: must be >= 1")
    textured = g.stage("texture").textured
    model = g.stage("sfm").model
    sel = g.value(g.stage("views").selection)
    held = [n for n, h in zip(sel.names, held_out_of(sel)) if h]
    if not held and cfg["without_holdout"] == "skip":
        log.info("evaluate=heldout: no view held out (views.holdout): nothing to evaluate")
        return EvaluateOutput(views={}, metrics=None)
    if cfg["without_holdout"] not in ("error", "skip"):
        raise PlanError(f"evaluate.without_holdout={cfg['without_holdout']!r}: error or skip")
    if not held:
        raise PlanError(
            "evaluate=heldout compares renders with held-out photos, but no view is held out: "
            "set views.holdout=<count> or views.holdout=[<view>,...]"
        )
    images = g.stage("ingest").images
    per_view = {}
    for name in held:
        if name not in images:
            log.warning("heldout: view %s has no ingested image; not evaluated", name)
            continue
        per_view[name] = {
            "inputs": {"textured": textured, "image": images[name], "model": model},
            "describes": f"held-out view {name}",
        }
    views = g.map(view_task, per_view, exports=export_view)
    metrics = g.task(
        metrics_task,
        inputs={"views": list(views.values())},
        exports=export_metrics,
        describes=f"{len(views)} held-out views",
    )
    return EvaluateOutput(views=views, metrics=metrics)
