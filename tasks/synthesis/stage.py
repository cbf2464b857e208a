"""``synthesize=dibr | mpi``: held-out and novel views rendered from other views' colour and depth.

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
      model's frame, with the SfM cameras (photos undistorted with them), their islands of at
      most ``speckle_fraction`` of the pixels dropped (:func:`tasks.core.warp.remove_speckles`);
    * ``ground_truth``: the built-in scenes' rendered depth, images and cameras (world frame):
      what synthesis gives with perfect depth.

Writes per held-out view a :class:`SynthView` (exported as ``synthesize/<view>.png``:
synthesised | photo | error, uncovered pixels blue in the error) and ``synthesize.metrics``
with ``synth.psnr_db``, ``synth.ssim``, ``synth.coverage`` (means over the views; covered:
pixels some source sees, before the holes are filled), ``synth.psnr_filled_db`` (every pixel,
holes filled), ``synth.seconds`` (mean seconds of the synthesis itself per view, without
reading the inputs) and the same per view ``synth.<view>.*``.

Novel cameras (``novel_path``, no photo to compare with): a path through given cameras, each a
view's camera or one moved in its own frame (``{view: name, offset: [x, y, z]}``: beside,
above or in front of the array, where no view was taken), sampled at ``novel_frames`` cameras
uniform in distance (:func:`path_cameras`: centres on the straight segments, rotations by
slerp, K linear), each frame synthesised from its ``n_sources`` nearest usable views (task
``synthesize.novel_dibr`` / ``synthesize.novel_mpi``, one per frame).  Exported as
``synthesize/novel/frame_<k>.png``, the frames' cameras and coverage ``synthesize/novel.json``,
the animation ``synthesize/novel.gif`` and a strip ``synthesize/novel.png``; metrics
``synth.novel.frames``, ``synth.novel.coverage`` (mean share of pixels some source saw),
``synth.novel.min_coverage``, ``synth.novel.seconds``.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.artifacts import Artifact, Metrics, export_metrics
from pipeline.artifacts import empty as _empty
from pipeline.graph import Node, PlanError
from pipeline.taskdef import schema, task
from tasks.core.artifacts import InputError
from tasks.core.evaluation import compare_images, side_by_side
from tasks.core.geometry import camera_center, interpolate_pose, rotation_angle_deg
from tasks.core.image import undistort_rgb, write_picture
from tasks.core.outputs import SynthesizeOutput
from tasks.core.selection import held_out_of
from tasks.core.warp import Source, dibr, mpi, remove_speckles

log = logging.getLogger(__name__)

COMMON_PARAMS: dict = {
    "depth": "densify",  # densify (the densify stage's depth maps) | ground_truth (renders)
    "n_sources": 4,  # nearest views each target is synthesised from
    "depth_tol": 0.02,  # relative depth agreement (visibility and merging)
    # depth=densify: islands of at most this share of a depth map's pixels (depth within
    # depth_tol of their neighbours, none continuing them) are dropped before warping
    # (tasks.core.warp.remove_speckles; the share of stereo=sgbm's speckle window, h w /
    # 2000); 0 keeps them.  On +experiment=array: 29.80 -> 30.27 dB, coverage 0.533 -> 0.522
    "speckle_fraction": 0.0005,
    "ssim_window": 7,  # skimage structural_similarity win_size (odd, >= 3)
    "error_gain": 4.0,  # the error picture shows |synth - photo| times this
    # no view held out: "error" (a plan error saying to set views.holdout) | "skip"
    "without_holdout": "error",
    # novel cameras (no photo): a path through these cameras, each a view's name or
    # {view: name, offset: [x, y, z]} (that camera moved by the offset in its own frame, x
    # right, y down, z forward, model units: metres with known poses), e.g.
    # [grid_r0_c0, grid_r4_c4, {view: grid_r2_c2, offset: [0, 0, 0.15]}]; [] none
    "novel_path": [],
    "novel_frames": 24,  # frames along the path (uniform in distance), one task each
}
DIBR_PARAMS: dict = dict(COMMON_PARAMS)
MPI_PARAMS: dict = {**COMMON_PARAMS, "n_planes": 32, "min_alpha": 0.5}
VIEW_KEYS = ("depth", "n_sources", "depth_tol", "speckle_fraction", "ssim_window", "error_gain")
VERSION = {"dibr": "2", "mpi": "1", "metrics": "1", "novel": "1"}
NOVEL_KEYS = ("novel_path", "novel_frames")
NOVEL_PREVIEW_WIDTH = 320  # the animation and the strip of the novel path, pixels wide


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


def _source_from_densify(name, image, depth_map, model, params) -> Source:
    i = list(model.names).index(name)
    K = np.asarray(model.K[i], np.float64)
    dist = np.asarray(model.dist)[i] if len(model.dist) else None
    depth = np.asarray(depth_map.depth_z_m, np.float32)
    share, tol = float(params["speckle_fraction"]), float(params["depth_tol"])
    if not (0.0 <= share < 1.0 and tol > 0.0):
        raise InputError(
            f"synthesize.speckle_fraction={share} (expected 0 <= it < 1) or "
            f"synthesize.depth_tol={tol} (expected > 0) is out of range"
        )
    max_px = int(round(share * depth.size))
    return Source(
        name=name,
        rgb=undistort_rgb(np.asarray(image.rgb), K, dist),
        K_image=K,
        depth_z_m=remove_speckles(depth, max_px, tol),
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


def _sources(params, sources: list, model=None, source_images=None) -> list[Source]:
    """The task's inputs as :class:`Source` s: ``sources`` are RenderedViews
    (``depth=ground_truth``), or DepthMaps of ``source_images``' views in ``model``'s frame."""
    if params["depth"] == "ground_truth":
        return [_source_from_render(r) for r in sources]
    return [
        _source_from_densify(dm.name, im, dm, model, params)
        for im, dm in zip(source_images, sources, strict=True)
    ]


def render(method: str, params, sources: list[Source], K, pose, width: int, height: int):
    """``(Synthesised, seconds)``: camera (K (3, 3), ``cam_from_world`` pose (3, 4)) of
    ``width`` x ``height`` pixels rendered from ``sources`` by DIBR or MPI."""
    t0 = time.perf_counter()
    common = dict(depth_tol=float(params["depth_tol"]))
    if method == "dibr":
        out = dibr(sources, K, pose, width, height, **common)
    else:
        out = mpi(sources, K, pose, width, height, n_planes=int(params["n_planes"]),
                  min_alpha=float(params["min_alpha"]), **common)  # fmt: skip
    return out, time.perf_counter() - t0


def synthesise_view(method: str, params, target, sources: list[Source], K, pose) -> SynthView:
    """Synthesise the target (``target``: (name, photo (H, W, 3) uint8)) at camera (K, pose)
    and score it against the photo."""
    name, photo = target
    h, w = photo.shape[:2]
    out, seconds = render(method, params, sources, K, pose, w, h)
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


def _target_problem(image, model) -> str:
    """Why the held-out ``image`` cannot be synthesised from ``model``'s cameras ("" if it can)."""
    names = list(model.names)
    if not image.ok:
        return "image unreadable"
    if image.name not in names or not bool(np.asarray(model.registered)[names.index(image.name)]):
        return "not registered by sfm"
    return ""


def _view_from_densify(method, params, image, model, sources: list[Source]) -> SynthView:
    """``image`` (registered, :func:`_target_problem` empty) synthesised at its SfM camera."""
    name = image.name
    i = list(model.names).index(name)
    K = np.asarray(model.K[i], np.float64)
    dist = np.asarray(model.dist)[i] if len(model.dist) else None
    photo = undistort_rgb(np.asarray(image.rgb), K, dist)
    return synthesise_view(method, params, (name, photo), sources, K,
                           np.asarray(model.cam_from_world[i], np.float64))  # fmt: skip


def _view_from_renders(method, params, target, sources: list[Source]) -> SynthView:
    return synthesise_view(method, params, (target.name, np.asarray(target.rgb)), sources,
                           np.asarray(target.K, np.float64),
                           np.asarray(target.cam_from_world, np.float64))  # fmt: skip


def _synthesise(method, params, target, sources: list, model=None, source_images=None):
    if params["depth"] == "ground_truth":  # target: a RenderedView
        return _view_from_renders(method, params, target, _sources(params, sources))
    # target: an ImageArtifact, placed by the model; its sources are built only if it can be
    problem = _target_problem(target, model)
    if problem:
        log.warning("synthesize: view %s not synthesised: %s", target.name, problem)
        return SynthView(name=target.name, method=method, problem=problem)
    srcs = _sources(params, sources, model, source_images)
    return _view_from_densify(method, params, target, model, srcs)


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


# ------------------------------------------------------------------------------------------
# Novel cameras: a path through given cameras, rendered without a photo to compare with
# ------------------------------------------------------------------------------------------


@dataclass
class NovelFrame(Artifact, stored_as="novel_frame"):
    """One frame of the novel path: ``rgb`` (H, W, 3) uint8 holes filled, ``coverage`` the
    share of pixels some source saw, ``K`` / ``cam_from_world`` its camera."""

    index: int
    method: str = ""
    rgb: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)
    coverage: float = float("nan")
    sources: list = field(default_factory=list)
    seconds: float = float("nan")
    K: np.ndarray = field(default_factory=lambda: np.eye(3))
    cam_from_world: np.ndarray = field(default_factory=lambda: np.eye(3, 4))


@dataclass
class NovelPath(Artifact, stored_as="novel_path"):
    """The novel path's frames in order: ``frames`` (F, H, W, 3) uint8 (holes filled), per
    frame ``coverage`` (F,), ``seconds`` (F,), ``K`` (F, 3, 3), ``cam_from_world`` (F, 3, 4)
    and ``sources`` (the views each was synthesised from)."""

    method: str = ""
    frames: np.ndarray = _empty(0, 0, 0, 3, dtype=np.uint8)
    coverage: np.ndarray = _empty(0)
    seconds: np.ndarray = _empty(0)
    K: np.ndarray = _empty(0, 3, 3)
    cam_from_world: np.ndarray = _empty(0, 3, 4)
    sources: list = field(default_factory=list)


def path_keypoint(item, cameras: dict) -> tuple[str, np.ndarray, np.ndarray]:
    """``(view name, K (3, 3), cam_from_world (3, 4))`` of one entry of ``novel_path``: a view's
    name, or ``{view: name, offset: [x, y, z]}`` (that camera moved by ``offset`` in its own
    frame).  ``cameras``: {view: (K, cam_from_world)}.  PlanError for an unknown view or a
    malformed entry."""
    if isinstance(item, str):
        name, offset = item, (0.0, 0.0, 0.0)
    elif isinstance(item, dict) and set(item) <= {"view", "offset"} and "view" in item:
        name, offset = str(item["view"]), item.get("offset", (0.0, 0.0, 0.0))
    else:
        raise PlanError(
            f"synthesize.novel_path: entry {item!r}: give a view's name or "
            "{view: <name>, offset: [x, y, z]}"
        )
    if name not in cameras:
        some = ", ".join(sorted(cameras)[:6])
        raise PlanError(
            f"synthesize.novel_path: view {name!r} is not a registered view (e.g. {some})"
        )
    offset = np.asarray(offset, np.float64).reshape(-1)
    if offset.shape != (3,) or not np.all(np.isfinite(offset)):
        raise PlanError(f"synthesize.novel_path: offset of {name} must be 3 finite numbers")
    K, pose = cameras[name]
    pose = np.asarray(pose, np.float64)
    R = pose[:, :3]
    centre = camera_center(pose) + R.T @ offset  # the camera frame's offset in the world
    return name, np.asarray(K, np.float64), np.hstack([R, (-R @ centre)[:, None]])


def path_cameras(keypoints: list, n_frames: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n_frames`` cameras ``(K, cam_from_world)`` along the path through ``keypoints``
    (``[(K, cam_from_world), ...]``), from the first to the last, uniform in distance travelled
    by the camera centre (in rotation angle where the centres do not move): centre on the
    straight segments, rotation by slerp, K linear between two keypoints."""
    if not keypoints:
        return []
    if len(keypoints) == 1 or n_frames == 1:
        return [keypoints[0]] * (1 if len(keypoints) == 1 else int(n_frames))
    poses = [np.asarray(p, np.float64) for _, p in keypoints]
    lengths = np.array(
        [np.linalg.norm(camera_center(b) - camera_center(a)) for a, b in zip(poses, poses[1:])]
    )
    angles = np.array([rotation_angle_deg(b[:, :3] @ a[:, :3].T) for a, b in zip(poses, poses[1:])])
    moving = lengths > 1e-9 * max(float(lengths.max()), 1e-300)
    # a segment that only turns counts its angle (radians) times the mean length of the others
    per_radian = float(lengths[moving].mean()) if moving.any() else 1.0
    seg = np.where(moving, lengths, np.radians(angles) * per_radian)
    if seg.sum() <= 0:  # one camera given twice
        seg = np.ones(len(seg))
    ends = np.concatenate([[0.0], np.cumsum(seg)])
    out = []
    for s in np.linspace(0.0, ends[-1], int(n_frames)):
        i = int(np.clip(np.searchsorted(ends, s, side="right") - 1, 0, len(seg) - 1))
        t = float(np.clip((s - ends[i]) / seg[i], 0.0, 1.0)) if seg[i] > 0 else 0.0
        K = (1.0 - t) * keypoints[i][0] + t * keypoints[i + 1][0]
        out.append((K, interpolate_pose(poses[i], poses[i + 1], t)))
    return out


def _novel_frame(method, params, sources: list, model=None, source_images=None) -> NovelFrame:
    srcs = _sources(params, sources, model, source_images)
    K = np.asarray(params["K"], np.float64)
    pose = np.asarray(params["cam_from_world"], np.float64)
    out, seconds = render(method, params, srcs, K, pose, int(params["width"]),
                          int(params["height"]))  # fmt: skip
    coverage = float(np.mean(out.covered))
    log.info("synthesize novel frame %d (%s, %d sources): coverage %.1f%%, %.2f s",
             params["index"], method, len(srcs), 100 * coverage, seconds)  # fmt: skip
    return NovelFrame(index=int(params["index"]), method=method, rgb=out.rgb,
                      coverage=coverage, sources=[s.name for s in srcs], seconds=seconds,
                      K=K, cam_from_world=pose)  # fmt: skip


# the path's values too: a frame's camera (planner data) is where they put it
FRAME_KEYS = ("depth", "depth_tol", "speckle_fraction", *NOVEL_KEYS)


@task("synthesize.novel_dibr", version=VERSION["novel"], reads=FRAME_KEYS)
def _novel_dibr_task(params, sources: list, model=None, source_images=None) -> NovelFrame:
    """One frame of the novel path by DIBR (planner data: ``index``, ``K``,
    ``cam_from_world``, ``width``, ``height``)."""
    return _novel_frame("dibr", params, sources, model, source_images)


@task("synthesize.novel_mpi", version=VERSION["novel"],
      reads=(*FRAME_KEYS, "n_planes", "min_alpha"))  # fmt: skip
def _novel_mpi_task(params, sources: list, model=None, source_images=None) -> NovelFrame:
    """One frame of the novel path by MPI (planner data as ``synthesize.novel_dibr``)."""
    return _novel_frame("mpi", params, sources, model, source_images)


@task("synthesize.novel", version=VERSION["novel"], reads=NOVEL_KEYS)
def _novel_path_task(params, frames: list) -> NovelPath:
    """The frames of the novel path, in order."""
    return NovelPath(
        method=frames[0].method,
        frames=np.stack([np.asarray(f.rgb) for f in frames]).astype(np.uint8),
        coverage=np.array([f.coverage for f in frames], np.float64),
        seconds=np.array([f.seconds for f in frames], np.float64),
        K=np.stack([np.asarray(f.K, np.float64) for f in frames]),
        cam_from_world=np.stack([np.asarray(f.cam_from_world, np.float64) for f in frames]),
        sources=[list(f.sources) for f in frames],
    )


@task("synthesize.novel_metrics", version=VERSION["novel"])
def _novel_metrics_task(params, path: NovelPath) -> Metrics:
    """``synth.novel.frames``, ``synth.novel.coverage`` (mean share of pixels some source
    saw), ``synth.novel.min_coverage`` and ``synth.novel.seconds`` (mean per frame)."""
    return Metrics(
        values={
            "synth.novel.frames": len(path.coverage),
            "synth.novel.coverage": float(np.mean(path.coverage)),
            "synth.novel.min_coverage": float(np.min(path.coverage)),
            "synth.novel.seconds": float(np.mean(path.seconds)),
        }
    )


def export_novel_path(path: NovelPath, run_dir: Path) -> dict:
    """The frames ``synthesize/novel/frame_<k>.png``, their cameras ``synthesize/novel.json``,
    the animation ``synthesize/novel.gif`` (``NOVEL_PREVIEW_WIDTH`` wide at most, 10 frames a
    second) and ``synthesize/novel.png`` (up to 6 frames side by side)."""
    import cv2
    from PIL import Image

    frames = np.asarray(path.frames)
    doc = {"method": path.method, "frames": []}
    previews = []
    for k, rgb in enumerate(frames):
        rel = write_picture(rgb, run_dir, f"synthesize/novel/frame_{k:03d}.png")
        doc["frames"].append({
            "file": rel,
            "K": np.round(path.K[k], 6).tolist(),
            "cam_from_world": np.round(path.cam_from_world[k], 9).tolist(),
            "coverage": round(float(path.coverage[k]), 4),
            "sources": path.sources[k],
        })  # fmt: skip
        h, w = rgb.shape[:2]
        if w > NOVEL_PREVIEW_WIDTH:
            size = (NOVEL_PREVIEW_WIDTH, max(1, round(h * NOVEL_PREVIEW_WIDTH / w)))
            rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        previews.append(rgb)
    out = Path(run_dir) / "synthesize" / "novel.json"
    out.write_text(json.dumps(doc, indent=1))
    pics = [Image.fromarray(f) for f in previews]
    pics[0].save(out.with_suffix(".gif"), save_all=True, append_images=pics[1:], duration=100,
                 loop=0)  # fmt: skip
    pick = np.unique(np.linspace(0, len(previews) - 1, min(6, len(previews))).round().astype(int))
    strip = np.concatenate([previews[i] for i in pick], axis=1)
    return {
        "synthesize_novel_animation": "synthesize/novel.gif",
        "synthesize_novel_strip": write_picture(strip, run_dir, "synthesize/novel.png"),
        "synthesize_novel_cameras": "synthesize/novel.json",
    }


def _plan_novel(cfg: dict, g, method: str, usable: set, centres: dict, axes: dict, cameras,
                sizes: dict, source_inputs) -> Node:  # fmt: skip
    """The novel path's frame tasks, its collector and its metrics (``novel_path`` set)."""
    n_frames = int(cfg["novel_frames"])
    if n_frames < 1:
        raise PlanError(f"synthesize.novel_frames={n_frames}: must be >= 1")
    keys = [path_keypoint(item, cameras) for item in cfg["novel_path"]]
    size = {sizes[name] for name, _, _ in keys}
    if len(size) > 1:
        raise PlanError(
            "synthesize.novel_path: its views differ in image size "
            + ", ".join(f"{n} {sizes[n][0]}x{sizes[n][1]}" for n, _, _ in keys)
        )
    width, height = size.pop()
    per_frame = {}
    for k, (K, pose) in enumerate(path_cameras([(K, p) for _, K, p in keys], n_frames)):
        here = {**centres, "__frame__": camera_center(pose)}
        where = {**axes, "__frame__": pose[2, :3]}
        src = choose_sources({v: here[v] for v in (usable | {"__frame__"})}, where,
                             "__frame__", int(cfg["n_sources"]))  # fmt: skip
        if not src:
            raise PlanError(f"synthesize.novel_path: frame {k} faces away from every view")
        per_frame[f"{k:03d}"] = {
            "params": {
                "index": k,
                "K": np.round(K, 9).tolist(),
                "cam_from_world": np.round(pose, 12).tolist(),
                "width": int(width),
                "height": int(height),
            },
            "inputs": source_inputs(src),
            "describes": f"novel frame {k} from {len(src)} views",
        }
    fn = _novel_dibr_task if method == "dibr" else _novel_mpi_task
    frames = g.map(fn, per_frame)
    path = g.task(_novel_path_task, inputs={"frames": list(frames.values())},
                  exports=export_novel_path, describes=f"{len(frames)} novel frames")  # fmt: skip
    g.task(_novel_metrics_task, inputs={"path": path}, exports=export_metrics,
           describes="the novel path")  # fmt: skip
    return path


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
    novel = list(cfg["novel_path"] or [])
    if not held and not novel:
        if cfg["without_holdout"] == "skip":
            log.info("synthesize: no view held out (views.holdout): nothing to synthesise")
            return SynthesizeOutput(views={}, metrics=None)
        raise PlanError(
            "synthesize renders held-out views from the others' depth, but no view is held "
            "out: set views.holdout=<count> or views.holdout=[<view>,...] (or give novel "
            "cameras: synthesize.novel_path=[<view>,<view>,...])"
        )
    model_node = g.stage("sfm").model
    model = g.value(model_node)
    reg = np.asarray(model.registered, bool)
    poses = {n: np.asarray(model.cam_from_world[i]) for i, n in enumerate(model.names) if reg[i]}
    centres = {n: camera_center(p) for n, p in poses.items()}
    axes = {n: p[2, :3] for n, p in poses.items()}  # optical axis in the world: R's 3rd row
    n_src = int(cfg["n_sources"])
    per_view = {}
    novel_node = None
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
        if novel:  # the renders' cameras (world frame), the keypoints' renders read
            wanted = {e if isinstance(e, str) else str(e.get("view")) for e in novel}
            cameras, sizes = {}, {}
            for name in sorted(wanted & set(ds.renders)):
                r = g.value(ds.renders[name])
                cameras[name] = (np.asarray(r.K), np.asarray(r.cam_from_world))
                sizes[name] = (int(np.asarray(r.rgb).shape[1]), int(np.asarray(r.rgb).shape[0]))
            novel_node = _plan_novel(cfg, g, method, usable, centres, axes, cameras, sizes,
                        lambda src: {"sources": [ds.renders[s] for s in src]})  # fmt: skip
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
        if novel:  # the SfM cameras (model frame)
            cameras = {n: (np.asarray(model.K[i]), poses[n]) for i, n in
                       enumerate(model.names) if n in poses}  # fmt: skip
            sizes = {n: (int(model.width[i]), int(model.height[i]))
                     for i, n in enumerate(model.names)}  # fmt: skip
            novel_node = _plan_novel(
                cfg, g, method, usable, centres, axes, cameras, sizes,
                lambda src: {
                    "sources": [dense.depth_maps[s] for s in src],
                    "model": model_node,
                    "source_images": [images[s] for s in src],
                },
            )  # fmt: skip
    fn = _dibr_task if method == "dibr" else _mpi_task
    views = g.map(fn, per_view, exports=export_view)
    metrics = None
    if views:
        metrics = g.task(_metrics_task, inputs={"views": list(views.values())},
                         exports=export_metrics,
                         describes=f"{len(views)} synthesised views")  # fmt: skip
    return SynthesizeOutput(views=views, metrics=metrics, novel=novel_node)


def plan_dibr(cfg: dict, g) -> SynthesizeOutput:
    """One ``synthesize.dibr`` task per held-out view, then ``synthesize.metrics``."""
    return _plan(cfg, g, "dibr")


def plan_mpi(cfg: dict, g) -> SynthesizeOutput:
    """One ``synthesize.mpi`` task per held-out view, then ``synthesize.metrics``."""
    return _plan(cfg, g, "mpi")
