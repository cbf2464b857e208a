"""``fuse=tsdf``: RGB-D frames with poses integrated into a TSDF, then a mesh and a point cloud.

Reads
    * with a ``depth_camera`` stage: its ``depth_camera.frame[<name>]``
      :class:`~tasks.core.artifacts.DepthMap` (model frame, model units) and ``depth_camera.scale``
      (metres per model unit, to turn the metric params into model units; not read without
      SfM, where the frames are metric, so that appending frames keeps earlier chunks cached);
    * without one: the dataset's depth frames (``dataset=rgbd`` ``depth_frames`` or the built-in
      scene's renders) through this stage's own ``fuse.tsdf_filter[<name>]`` tasks
      (:func:`tasks.core.depth.filter_depth` with the ``filter_*`` values, whose defaults are
      ``depth_camera``'s; ``filter=false``: the raw depth), posed by the frames' own metric poses
      (the dataset trajectory / the scene's cameras);
    * the ingest :class:`~tasks.core.artifacts.ImageArtifact` of each view for colour (resized to
      the depth grid; colour and depth share the pose and field of view).

Writes
    * ``fuse.tsdf_filter[<name>]`` (without a ``depth_camera`` stage): the frame as a metric
      :class:`~tasks.core.artifacts.DepthMap` (filtered unless ``filter=false``);
    * ``fuse.tsdf_chunk[<k>]``: :class:`TsdfState`, the voxel-block grid after integrating frames
      ``[0, (k + 1) N)`` (N = ``chunk_frames``): its hash-map keys and the tsdf / weight / colour
      blocks of every active block;
    * ``fuse.tsdf``: :class:`TsdfSurface`, the mesh (marching cubes) and point cloud (zero
      crossings) of the last state, in the model frame; exports ``tsdf_mesh.ply`` and
      ``tsdf_points.ply`` (names ``tsdf_mesh``, ``tsdf_points``); a grid without surface (0
      vertices and 0 points) stops the run with a message;
    * ``fuse.tsdf_metrics`` (built-in scene only): :class:`~tasks.core.artifacts.Metrics`
      ``tsdf.*``, accuracy / completeness / F-score of the mesh vertices per object against the
      ground-truth mesh (``tasks.core.depth.gt_cloud_metrics``).

Caching.  Reading and filtering are per frame (``dataset.depth``, ``fuse.tsdf_filter``), so
a new frame costs one read.  Integration is sequential (each frame updates the grid the
previous frames left), so it is a chain of chunk tasks: chunk k takes chunk k-1's stored
grid and integrates N more frames.  Appending frames to a sequence leaves the keys of every
complete earlier chunk unchanged: only the last (partial) chunk and the new ones integrate.
Storing / restoring a grid is cheap next to integration (``benchmarks/tsdf.py`` on
livingroom1_micro, 211 frames, 1 cm voxels, 2 shared cores: final grid 4.3k blocks = 44 MB;
dump 0.08 s, restore 0.1-0.3 s per chunk, integration 0.04-0.08 s per 640x480 frame).  A cold
run with 20-frame chunks took 74 s wall and 1.1 GB peak memory against 58 s and 1.8 GB with
one chunk (a single task holds every frame); appending 11 frames to a 200-frame run
re-integrated one chunk, 6 s.  The stored states cost disk (one grid per chunk).  Changing a
fusion parameter or an early frame re-integrates from that chunk on.

Library: open3d ``t.geometry.VoxelBlockGrid`` on ``CPU:0`` (``compute_unique_block_coordinates``,
``integrate``, ``extract_triangle_mesh``, ``extract_point_cloud``, ``save`` / ``load``; 0.20's
legacy ScalableTSDFVolume returns empty meshes, see STACK.md), OpenCV (colour resize).
Hand-written: the chunk chain and the grid's state as plain arrays (restored through the npz
format that ``VoxelBlockGrid.load`` reads).  Poses: ``cam_from_world`` (3, 4), which is
open3d's ``extrinsic``; depth is z-depth (float32, ``depth_scale=1``).
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.artifacts import empty, export_metrics
from pipeline.taskdef import schema, task
from tasks.core.artifacts import Artifact, DepthMap, InputError, Metrics
from tasks.core.depth import (
    FILTER_DEFAULTS,
    FILTER_KEYS,
    filtered_depth_map,
    frame_inputs,
    gt_cloud_metrics,
)
from tasks.core.outputs import FuseOutput
from tasks.io.ply import write_ply

log = logging.getLogger(__name__)
# surface 2: a grid without surface stops the run
VERSION = {"filter": "1", "chunk": "1", "surface": "2", "metrics": "1"}

DEFAULT_PARAMS: dict = {
    "voxel_size_m": 0.01,  # voxel side, metres (converted to model units by depth_camera.scale)
    "trunc_voxels": 4.0,  # truncation distance of the TSDF, in voxels
    "depth_max_m": 3.0,  # depth beyond this is not integrated, metres
    "block_resolution": 8,  # voxels per block side
    "block_count": 2000,  # initial hash-map capacity (blocks); it grows when needed
    "chunk_frames": 20,  # frames per fuse.tsdf_chunk task (the unit of re-integration)
    "use_color": True,  # integrate colour (from the ingest images)
    "weight_threshold": 1.0,  # extraction: voxels integrated fewer times are ignored
    # --- without a depth_camera stage: the frames' filter (tasks.core.depth.filter_depth) ---
    "filter": True,  # filter the frames (false: integrate the raw depth)
    # filter_<value>: <value> of tasks.core.depth.FILTER_DEFAULTS (depth_camera's defaults):
    # filter_depth_min_m 0.3, filter_depth_max_m 4.0, filter_flying_jump_rel 0.04,
    # filter_flying_jump_min_m 0.01, filter_min_neighbors 3, filter_bilateral_radius 2,
    # filter_bilateral_sigma_px 1.5, filter_bilateral_sigma_rel 0.01
    **{f"filter_{k}": v for k, v in FILTER_DEFAULTS.items()},
    # --- evaluation (fuse.tsdf_metrics, built-in scene only; metres) ---
    "tau_m": 0.005,  # distance threshold of precision / completeness / F-score
    "eval_spacing_m": 0.0025,  # spacing of the ground-truth surface samples
}
FILTER_READS = ("filter", *(f"filter_{k}" for k in FILTER_KEYS))
# chunk_frames: how many frames a chunk holds (its inputs; checked by the task)
CHUNK_READS = (
    "voxel_size_m",
    "trunc_voxels",
    "depth_max_m",
    "block_resolution",
    "block_count",
    "use_color",
    "chunk_frames",
)
SURFACE_READS = ("weight_threshold", "block_count")
METRICS_READS = ("tau_m", "eval_spacing_m")

TsdfFuseConfig = schema("TsdfFuseConfig", "tasks.fusion.tsdf:plan_tsdf", DEFAULT_PARAMS)
CONFIGS = {("fuse", "tsdf"): TsdfFuseConfig}

_ATTRS = ("tsdf", "weight", "color")


@dataclass
class TsdfState(Artifact, stored_as="tsdf_state"):
    """A voxel-block grid: M active blocks of R^3 voxels (model frame, model units)."""

    keys: np.ndarray = empty(0, 3, dtype=np.int32)  # (M, 3) block coordinates
    tsdf: np.ndarray = empty(0, 0, 0, 0, 1, dtype=np.float32)  # (M, R, R, R, 1)
    weight: np.ndarray = empty(0, 0, 0, 0, 1, dtype=np.float32)  # (M, R, R, R, 1)
    color: np.ndarray = empty(0, 0, 0, 0, 3, dtype=np.float32)  # (M, R, R, R, 3) in [0, 1]
    voxel_size: float = 0.01  # model units
    block_resolution: int = 8
    frames: list = field(default_factory=list)  # names of the frames integrated so far
    seconds_integrate: float = 0.0  # this chunk's integration time
    seconds_restore: float = 0.0  # restoring the previous chunk's grid


@dataclass
class TsdfSurface(Artifact, stored_as="tsdf_surface"):
    """Mesh and point cloud extracted from the TSDF (model frame, model units)."""

    vertices: np.ndarray = empty(0, 3, dtype=np.float32)  # (V, 3)
    faces: np.ndarray = empty(0, 3, dtype=np.int32)  # (F, 3)
    vertex_colors: np.ndarray = empty(0, 3, dtype=np.uint8)  # (V, 3)
    vertex_normals: np.ndarray = empty(0, 3, dtype=np.float32)  # (V, 3)
    points: np.ndarray = empty(0, 3, dtype=np.float32)  # (P, 3)
    point_colors: np.ndarray = empty(0, 3, dtype=np.uint8)  # (P, 3)
    point_normals: np.ndarray = empty(0, 3, dtype=np.float32)  # (P, 3)
    frames: int = 0
    voxel_size: float = 0.01
    units: str = "m"


# ------------------------------------------------------------------------------ grid


def _o3d():
    from tasks.core.o3d import import_open3d

    return import_open3d()


def new_grid(voxel_size: float, block_resolution: int, block_count: int):
    o3d = _o3d()
    f32 = o3d.core.float32
    return o3d.t.geometry.VoxelBlockGrid(
        attr_names=_ATTRS,
        attr_dtypes=(f32, f32, f32),
        attr_channels=((1), (1), (3)),
        voxel_size=float(voxel_size),
        block_resolution=int(block_resolution),
        block_count=int(block_count),
        device=o3d.core.Device("CPU:0"),
    )


def grid_state(vbg, voxel_size: float, block_resolution: int) -> TsdfState:
    """The active blocks of ``vbg`` as plain arrays."""
    hm = vbg.hashmap()
    idx = hm.active_buf_indices().numpy().astype(np.int64)
    idx.sort()
    vals = [hm.value_tensor(i).numpy()[idx] for i in range(len(_ATTRS))]
    return TsdfState(
        keys=hm.key_tensor().numpy()[idx].astype(np.int32),
        tsdf=vals[0],
        weight=vals[1],
        color=vals[2],
        voxel_size=float(voxel_size),
        block_resolution=int(block_resolution),
    )


def restore_grid(state: TsdfState, block_count: int):
    """A VoxelBlockGrid holding ``state`` (through the npz that ``VoxelBlockGrid.load`` reads)."""
    o3d = _o3d()
    if len(state.keys) == 0:
        return new_grid(state.voxel_size, state.block_resolution, block_count)
    data = {
        "key": np.ascontiguousarray(state.keys, np.int32),
        "value_000": np.ascontiguousarray(state.tsdf, np.float32),
        "value_001": np.ascontiguousarray(state.weight, np.float32),
        "value_002": np.ascontiguousarray(state.color, np.float32),
        "attr_name_tsdf": np.array([0], np.int32),
        "attr_name_weight": np.array([1], np.int32),
        "attr_name_color": np.array([2], np.int32),
        "block_resolution": np.array([state.block_resolution], np.int64),
        "voxel_size": np.array([state.voxel_size], np.float32),
        "CPU:0": np.array(0, np.uint8),
    }
    fd, path = tempfile.mkstemp(suffix=".npz", prefix="tsdf_")
    os.close(fd)
    try:
        np.savez(path, **data)
        return o3d.t.geometry.VoxelBlockGrid.load(path)
    finally:
        os.unlink(path)


def integrate_frames(vbg, frames: list, params: dict, units_per_m: float = 1.0) -> int:
    """Integrate ``[(depth (H, W) float32 units, K, cam_from_world, rgb (H, W, 3) or None)]``."""
    o3d = _o3d()
    depth_max = float(params["depth_max_m"]) * units_per_m
    trunc = float(params["trunc_voxels"])
    n = 0
    for depth, K, pose, rgb in frames:
        d = np.nan_to_num(np.asarray(depth, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        if not d.any() or not np.isfinite(pose).all():
            continue
        depth_img = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(d)))
        Kt = o3d.core.Tensor(np.asarray(K, np.float64))
        ext = o3d.core.Tensor(np.vstack([np.asarray(pose, np.float64), [0, 0, 0, 1]]))
        blocks = vbg.compute_unique_block_coordinates(depth_img, Kt, ext, 1.0, depth_max, trunc)
        if rgb is None:
            rgb = np.zeros(d.shape + (3,), np.float32)
        color = o3d.t.geometry.Image(
            o3d.core.Tensor(np.ascontiguousarray(np.asarray(rgb, np.float32) / 255.0))
        )
        vbg.integrate(blocks, depth_img, color, Kt, Kt, ext, 1.0, depth_max, trunc)
        n += 1
    return n


@task("fuse.tsdf_filter", version=VERSION["filter"], reads=FILTER_READS)
def filter_task(params, frame) -> DepthMap:
    """Task ``fuse.tsdf_filter``: one dataset depth frame as a metric DepthMap in its own camera,
    filtered by :func:`tasks.core.depth.filter_depth` (the ``filter_*`` values) unless
    ``filter`` is false (without a ``depth_camera`` stage)."""
    values = {k: params[f"filter_{k}"] for k in FILTER_KEYS} if params["filter"] else None
    return filtered_depth_map(frame, values)


def _frame_tuple(frame, image, use_color: bool):
    """``(name, depth, K, cam_from_world, rgb resized to the depth grid or None)``."""
    import cv2

    name, z, K, pose = frame_inputs(frame)
    rgb = None
    if use_color and image is not None and getattr(image, "ok", False) and z.size:
        rgb = image.rgb
        if rgb.shape[:2] != z.shape:
            rgb = cv2.resize(rgb, (z.shape[1], z.shape[0]), interpolation=cv2.INTER_AREA)
    return name, z, K, np.asarray(pose, np.float64).reshape(3, 4), rgb


def _units_per_m(scale) -> float:
    return 1.0 if scale is None else 1.0 / float(scale.values["scale.model_to_m"])


@task("fuse.tsdf_chunk", version=VERSION["chunk"], reads=CHUNK_READS)
def chunk_task(params, frames: list, images: list, prev=None, scale=None) -> TsdfState:
    """Task ``fuse.tsdf_chunk``: the previous grid plus this chunk's frames."""
    if len(frames) > int(params["chunk_frames"]):
        raise InputError(
            f"fuse.tsdf_chunk: {len(frames)} frames in a chunk of fuse.chunk_frames="
            f"{params['chunk_frames']}"
        )
    upm = _units_per_m(scale)
    vs = float(params["voxel_size_m"]) * upm
    t0 = time.perf_counter()
    if prev is None:
        vbg = new_grid(vs, params["block_resolution"], params["block_count"])
        names: list = []
    else:
        vbg = restore_grid(prev, params["block_count"])
        names = list(prev.frames)
    t1 = time.perf_counter()
    items = [_frame_tuple(f, im, params["use_color"]) for f, im in zip(frames, images)]
    n = integrate_frames(vbg, [it[1:] for it in items], params, upm)
    t2 = time.perf_counter()
    state = grid_state(vbg, vs, params["block_resolution"])
    state.frames = names + [it[0] for it in items]
    state.seconds_restore = t1 - t0
    state.seconds_integrate = t2 - t1
    log.info(
        "tsdf chunk: %d frames integrated in %.2f s (restore %.2f s); %d blocks",
        n,
        t2 - t1,
        t1 - t0,
        len(state.keys),
    )
    return state


def require_surface(state: TsdfState, n_vertices: int, n_points: int, weight_threshold) -> None:
    """InputError when the final grid gives no surface (0 vertices and 0 points), saying why:
    no frame put depth into the grid, or no voxel reached the weight threshold."""
    if n_vertices or n_points:
        return
    frames = len(state.frames)
    if not len(state.keys):
        why = (
            f"none of the {frames} depth frames put any depth into the grid (every pixel "
            "invalid, or farther than fuse.depth_max_m: look at the depth frames and their "
            "units)"
        )
    else:
        why = (
            f"the {len(state.keys)} blocks the {frames} frames touched hold no surface with "
            f"fuse.weight_threshold={weight_threshold:g} (frames that do not overlap, or "
            "poses that do not fit the depth: lower the threshold or check the trajectory)"
        )
    raise InputError(f"fuse.tsdf: the TSDF fused into 0 points: {why}")


@task("fuse.tsdf", version=VERSION["surface"], reads=SURFACE_READS)
def surface_task(params, state: TsdfState, scale=None) -> TsdfSurface:
    """Task ``fuse.tsdf``: marching-cubes mesh and surface points of the final grid;
    InputError when it has neither (:func:`require_surface`)."""
    wt = float(params["weight_threshold"])
    if not len(state.keys):  # open3d's extraction fails on an empty grid (a RuntimeError)
        require_surface(state, 0, 0, wt)
    vbg = restore_grid(state, params["block_count"])
    mesh = vbg.extract_triangle_mesh(weight_threshold=wt)
    pcd = vbg.extract_point_cloud(weight_threshold=wt)

    def arr(tmap, key, shape, dtype):
        return tmap[key].numpy().astype(dtype) if key in tmap else np.zeros(shape, dtype)

    V = arr(mesh.vertex, "positions", (0, 3), np.float32)
    F = arr(mesh.triangle, "indices", (0, 3), np.int32) if len(V) else np.zeros((0, 3), np.int32)
    vc = arr(mesh.vertex, "colors", (len(V), 3), np.float32)
    vn = arr(mesh.vertex, "normals", (len(V), 3), np.float32)
    P = arr(pcd.point, "positions", (0, 3), np.float32)
    pc = arr(pcd.point, "colors", (len(P), 3), np.float32)
    pn = arr(pcd.point, "normals", (len(P), 3), np.float32)
    to_u8 = lambda c: np.clip(c * 255.0 + 0.5, 0, 255).astype(np.uint8)  # noqa: E731
    log.info(
        "tsdf: %d frames, %d vertices, %d faces, %d points",
        len(state.frames),
        len(V),
        len(F),
        len(P),
    )
    require_surface(state, len(V), len(P), wt)
    return TsdfSurface(
        vertices=V,
        faces=F,
        vertex_colors=to_u8(vc),
        vertex_normals=vn,
        points=P,
        point_colors=to_u8(pc),
        point_normals=pn,
        frames=len(state.frames),
        voxel_size=float(state.voxel_size),
        units="m" if scale is None else "model",
    )


def _write_surface_ply(path: Path, vertices, colors, normals, faces=None) -> None:
    """Binary PLY of float xyz, float normals and uchar colours (each only where there is one
    per vertex) and the faces (:func:`tasks.io.ply.write_ply`)."""
    n = len(vertices)
    write_ply(
        path,
        vertices,
        normals=normals if normals is not None and len(normals) == n else None,
        colors=colors if colors is not None and len(colors) == n else None,
        faces=faces,
    )


def export_surface(surface: TsdfSurface, run_dir: Path) -> dict:
    run_dir = Path(run_dir)
    _write_surface_ply(
        run_dir / "tsdf_mesh.ply",
        surface.vertices,
        surface.vertex_colors,
        surface.vertex_normals,
        surface.faces,
    )
    _write_surface_ply(
        run_dir / "tsdf_points.ply", surface.points, surface.point_colors, surface.point_normals
    )
    return {"tsdf_mesh": "tsdf_mesh.ply", "tsdf_points": "tsdf_points.ply"}


@task("fuse.tsdf_metrics", version=VERSION["metrics"], reads=METRICS_READS)
def metrics_task(params, surface: TsdfSurface, meta, model=None) -> Metrics:
    """Task ``fuse.tsdf_metrics``: mesh vertices vs the ground-truth mesh (``tsdf.*``)."""
    m = gt_cloud_metrics(surface.vertices, meta, model, params["tau_m"], params["eval_spacing_m"])
    m["faces"] = int(len(surface.faces))
    return Metrics(values={f"tsdf.{k}": v for k, v in m.items()})


# ------------------------------------------------------------------------------ planner


def _depth_frames(g) -> tuple[dict, object]:
    """``({view: node}, scale)``: the frames to integrate, the depth camera's model-frame maps
    (and its scale node unless they are metric) or the dataset's depth frames through
    ``fuse.tsdf_filter`` (scale None: metres)."""
    if g.configured("depth_camera"):
        dc = g.stage("depth_camera")
        # metres (no SfM): no conversion needed, and appending frames keeps the chunks cached
        return dict(dc.frames), (None if dc.metric else dc.scale)
    sources = g.stage("dataset").depth_sources()
    if not sources:
        raise InputError(
            "fuse=tsdf: the dataset has no depth frames: use dataset=rgbd (colour + depth PNGs) "
            "or the built-in scene (dataset=indoor)"
        )
    per_view = {
        name: {"inputs": {"frame": node}, "describes": f"depth frame {name}"}
        for name, node in sources.items()
    }
    return g.map(filter_task, per_view), None


def plan_tsdf(cfg: dict, g) -> FuseOutput:
    """Chained ``fuse.tsdf_chunk`` tasks of ``chunk_frames`` frames, then ``fuse.tsdf``."""
    n = int(cfg["chunk_frames"])
    if n < 1:
        raise InputError(f"fuse.chunk_frames={cfg['chunk_frames']} but expected >= 1")
    frames, scale = _depth_frames(g)
    if not frames:
        raise InputError("fuse=tsdf: the dataset has no depth frames")
    ingest = g.stage("ingest")
    missing = [name for name in frames if name not in ingest.images]
    if missing:
        raise InputError(
            f"fuse=tsdf: {len(frames)} depth frames but no image for {len(missing)} of them "
            f"({', '.join(missing[:5])})"
        )
    names = list(frames)
    extra = {"scale": scale} if scale is not None else {}
    prev = None
    chunks = []
    for k, i0 in enumerate(range(0, len(names), n)):
        part = names[i0 : i0 + n]
        inputs = {
            "frames": [frames[v] for v in part],
            "images": [ingest.images[v] for v in part],
            **extra,
        }
        if prev is not None:
            inputs["prev"] = prev
        prev = g.task(
            chunk_task,
            inputs=inputs,
            label=f"fuse.tsdf_chunk[{k}]",
            describes=f"frames {i0}..{i0 + len(part) - 1}",
        )
        chunks.append(prev)
    surface = g.task(
        surface_task,
        inputs={"state": prev, **extra},
        exports=export_surface,
        describes=f"{len(names)} RGB-D frames",
    )
    metrics = None
    if g.stage("dataset").ground_truth:  # the built-in scene: score the mesh
        model = None
        if scale is not None and g.configured("sfm"):
            model = g.stage("sfm").model
        metrics = g.task(
            metrics_task,
            inputs={
                "surface": surface,
                "meta": ingest.meta,
                **({"model": model} if model is not None else {}),
            },
            exports=export_metrics,
            describes="TSDF mesh vs the ground-truth mesh",
        )
    return FuseOutput(surface=surface, chunks=chunks, metrics=metrics)
