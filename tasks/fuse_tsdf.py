"""``fuse=tsdf``: RGB-D frames with poses integrated into a TSDF, then a mesh and a point cloud.

Reads
    * with a ``depth_camera`` stage: its ``depth_camera.frame[<name>]``
      :class:`~tasks.artifacts.DepthMap` (model frame, model units) and ``depth_camera.scale``
      (metres per model unit, to turn the metric params into model units; not read without
      SfM, where the frames are metric, so that appending frames keeps earlier chunks cached);
    * without one: the dataset's depth frames (``dataset=rgbd`` ``depth_frames`` or the built-in
      scene's renders) through the ``depth_camera.filter[<name>]`` tasks (filter keys at
      ``tasks.depth_camera.DEFAULT_PARAMS``; ``filter=false``: raw), posed by the frames' own
      metric poses (the dataset trajectory / the scene's cameras);
    * the ingest :class:`~tasks.artifacts.ImageArtifact` of each view for colour (resized to
      the depth grid; colour and depth share the pose and field of view).

Writes
    * ``fuse.tsdf_chunk[<k>]``: :class:`TsdfState`, the voxel-block grid after integrating frames
      ``[0, (k + 1) N)`` (N = ``chunk_frames``): its hash-map keys and the tsdf / weight / colour
      blocks of every active block;
    * ``fuse.tsdf``: :class:`TsdfSurface`, the mesh (marching cubes) and point cloud (zero
      crossings) of the last state, in the model frame; exports ``tsdf_mesh.ply`` and
      ``tsdf_points.ply`` (names ``tsdf_mesh``, ``tsdf_points``);
    * ``fuse.tsdf_metrics`` (built-in scene only): :class:`~tasks.artifacts.Metrics` ``tsdf.*``,
      accuracy / completeness / F-score of the mesh vertices per object against the
      ground-truth mesh (``tasks.depth_camera.gt_cloud_metrics``).

Caching.  Reading and filtering are per frame (``dataset.depth``, ``depth_camera.filter``), so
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

from tasks._config import configured, schema
from tasks.artifacts import Artifact, InputError

log = logging.getLogger(__name__)
VERSION = {"chunk": "1", "surface": "1", "metrics": "1"}

DEFAULT_PARAMS: dict = {
    "voxel_size_m": 0.01,  # voxel side, metres (converted to model units by depth_camera.scale)
    "trunc_voxels": 4.0,  # truncation distance of the TSDF, in voxels
    "depth_max_m": 3.0,  # depth beyond this is not integrated, metres
    "block_resolution": 8,  # voxels per block side
    "block_count": 2000,  # initial hash-map capacity (blocks); it grows when needed
    "chunk_frames": 20,  # frames per fuse.tsdf_chunk task (the unit of re-integration)
    "use_color": True,  # integrate colour (from the ingest images)
    "filter": True,  # without a depth_camera stage: filter frames with its default filter
    "weight_threshold": 1.0,  # extraction: voxels integrated fewer times are ignored
    # --- evaluation (fuse.tsdf_metrics, built-in scene only; metres) ---
    "tau_m": 0.005,  # distance threshold of precision / completeness / F-score
    "eval_spacing_m": 0.0025,  # spacing of the ground-truth surface samples
}
CHUNK_KEYS = [
    "voxel_size_m",
    "trunc_voxels",
    "depth_max_m",
    "block_resolution",
    "block_count",
    "use_color",
]

TsdfFuseConfig = schema("TsdfFuseConfig", "tasks.fuse_tsdf:plan_tsdf", DEFAULT_PARAMS)
CONFIGS = {("fuse", "tsdf"): TsdfFuseConfig}

_ATTRS = ("tsdf", "weight", "color")


def _empty(*shape, dtype=np.float64):
    return field(default_factory=lambda: np.zeros(shape, dtype=dtype))


@dataclass
class TsdfState(Artifact):
    """A voxel-block grid: M active blocks of R^3 voxels (model frame, model units)."""

    keys: np.ndarray = _empty(0, 3, dtype=np.int32)  # (M, 3) block coordinates
    tsdf: np.ndarray = _empty(0, 0, 0, 0, 1, dtype=np.float32)  # (M, R, R, R, 1)
    weight: np.ndarray = _empty(0, 0, 0, 0, 1, dtype=np.float32)  # (M, R, R, R, 1)
    color: np.ndarray = _empty(0, 0, 0, 0, 3, dtype=np.float32)  # (M, R, R, R, 3) in [0, 1]
    voxel_size: float = 0.01  # model units
    block_resolution: int = 8
    frames: list = field(default_factory=list)  # names of the frames integrated so far
    seconds_integrate: float = 0.0  # this chunk's integration time
    seconds_restore: float = 0.0  # restoring the previous chunk's grid


@dataclass
class TsdfSurface(Artifact):
    """Mesh and point cloud extracted from the TSDF (model frame, model units)."""

    vertices: np.ndarray = _empty(0, 3, dtype=np.float32)  # (V, 3)
    faces: np.ndarray = _empty(0, 3, dtype=np.int32)  # (F, 3)
    vertex_colors: np.ndarray = _empty(0, 3, dtype=np.uint8)  # (V, 3)
    vertex_normals: np.ndarray = _empty(0, 3, dtype=np.float32)  # (V, 3)
    points: np.ndarray = _empty(0, 3, dtype=np.float32)  # (P, 3)
    point_colors: np.ndarray = _empty(0, 3, dtype=np.uint8)  # (P, 3)
    point_normals: np.ndarray = _empty(0, 3, dtype=np.float32)  # (P, 3)
    frames: int = 0
    voxel_size: float = 0.01
    units: str = "m"


# ------------------------------------------------------------------------------ grid


def _o3d():
    from tasks._o3d import import_open3d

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


def _frame_tuple(frame, image, use_color: bool):
    """``(name, depth, K, cam_from_world, rgb resized to the depth grid or None)``."""
    import cv2

    from tasks.depth_camera import frame_inputs

    name, z, K, pose = frame_inputs(frame)
    rgb = None
    if use_color and image is not None and getattr(image, "ok", False) and z.size:
        rgb = image.rgb
        if rgb.shape[:2] != z.shape:
            rgb = cv2.resize(rgb, (z.shape[1], z.shape[0]), interpolation=cv2.INTER_AREA)
    return name, z, K, np.asarray(pose, np.float64).reshape(3, 4), rgb


def _units_per_m(scale) -> float:
    return 1.0 if scale is None else 1.0 / float(scale.values["scale.model_to_m"])


def chunk_task(params: dict, frames: list, images: list, prev=None, scale=None) -> TsdfState:
    """Task ``fuse.tsdf_chunk``: the previous grid plus this chunk's frames."""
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


def surface_task(params: dict, state: TsdfState, scale=None) -> TsdfSurface:
    """Task ``fuse.tsdf``: marching-cubes mesh and surface points of the final grid."""
    vbg = restore_grid(state, params["block_count"])
    wt = float(params["weight_threshold"])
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


def write_ply(path: Path, vertices, colors=None, normals=None, faces=None) -> None:
    """Binary little-endian PLY of points (float xyz, float normals, uchar colours) / faces."""
    V = np.asarray(vertices, "<f4")
    cols = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    props = ["property float x", "property float y", "property float z"]
    if normals is not None and len(normals) == len(V):
        cols += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
        props += ["property float nx", "property float ny", "property float nz"]
    if colors is not None and len(colors) == len(V):
        cols += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        props += ["property uchar red", "property uchar green", "property uchar blue"]
    rec = np.zeros(len(V), dtype=cols)
    rec["x"], rec["y"], rec["z"] = V[:, 0], V[:, 1], V[:, 2]
    if "nx" in rec.dtype.names:
        n = np.asarray(normals, "<f4")
        rec["nx"], rec["ny"], rec["nz"] = n[:, 0], n[:, 1], n[:, 2]
    if "red" in rec.dtype.names:
        c = np.asarray(colors, np.uint8)
        rec["red"], rec["green"], rec["blue"] = c[:, 0], c[:, 1], c[:, 2]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(V)}", *props]
    body = [rec.tobytes()]
    if faces is not None:
        F = np.asarray(faces, np.int32)
        header += [f"element face {len(F)}", "property list uchar int vertex_indices"]
        frec = np.zeros(len(F), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        frec["n"], frec["i"] = 3, F
        body.append(frec.tobytes())
    header.append("end_header")
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        for b in body:
            fh.write(b)


def export_surface(surface: TsdfSurface, run_dir: Path) -> dict:
    run_dir = Path(run_dir)
    write_ply(
        run_dir / "tsdf_mesh.ply",
        surface.vertices,
        surface.vertex_colors,
        surface.vertex_normals,
        surface.faces,
    )
    write_ply(
        run_dir / "tsdf_points.ply", surface.points, surface.point_colors, surface.point_normals
    )
    return {"tsdf_mesh": "tsdf_mesh.ply", "tsdf_points": "tsdf_points.ply"}


def metrics_task(params: dict, surface: TsdfSurface, meta, model=None):
    """Task ``fuse.tsdf_metrics``: mesh vertices vs the ground-truth mesh (``tsdf.*``)."""
    from tasks.artifacts import Metrics
    from tasks.depth_camera import gt_cloud_metrics

    m = gt_cloud_metrics(surface.vertices, meta, model, params["tau_m"], params["eval_spacing_m"])
    m["faces"] = int(len(surface.faces))
    return Metrics(values={f"tsdf.{k}": v for k, v in m.items()})


def export_metrics(metrics, run_dir: Path) -> dict:
    return {}  # merged into metrics.json by the engine


# ------------------------------------------------------------------------------ planner


def plan_tsdf(cfg: dict, g) -> dict:
    """Chained ``fuse.tsdf_chunk`` tasks of ``chunk_frames`` frames, then ``fuse.tsdf``."""
    from tasks import depth_camera as DC

    p = {**DEFAULT_PARAMS, **cfg}
    unknown = sorted(set(cfg) - set(DEFAULT_PARAMS))
    if unknown:
        raise InputError(f"unknown fuse=tsdf params {unknown}; known: {list(DEFAULT_PARAMS)}")
    if int(p["chunk_frames"]) < 1:
        raise InputError(f"fuse.chunk_frames={p['chunk_frames']} but expected >= 1")
    scale = None
    if configured(g, "depth_camera"):
        dc = g.stage("depth_camera")
        frames = dc["frames"]
        scale = None if dc.get("metric") else dc["scale"]  # metres: no conversion needed
    elif p["filter"]:
        frames = DC.plan_filter(g, DC.DEFAULT_PARAMS)
    else:
        frames = [node for _, node in DC.depth_sources(g)]
    if not frames:
        raise InputError("fuse=tsdf: the dataset has no depth frames")
    images = g.stage("ingest")["images"]
    if len(images) != len(frames):
        raise InputError(f"fuse=tsdf: {len(frames)} depth frames but {len(images)} images")
    sub = {k: p[k] for k in CHUNK_KEYS}
    n = int(p["chunk_frames"])
    extra = {"scale": scale} if scale is not None else {}
    prev = None
    chunks = []
    for k, i0 in enumerate(range(0, len(frames), n)):
        inputs = {"frames": frames[i0 : i0 + n], "images": images[i0 : i0 + n], **extra}
        if prev is not None:
            inputs["prev"] = prev
        prev = g.task(
            chunk_task,
            name="fuse.tsdf_chunk",
            version=VERSION["chunk"],
            params=sub,
            inputs=inputs,
            label=f"fuse.tsdf_chunk[{k}]",
            describes=f"frames {i0}..{min(i0 + n, len(frames)) - 1}",
        )
        chunks.append(prev)
    surface = g.task(
        surface_task,
        name="fuse.tsdf",
        version=VERSION["surface"],
        params={"weight_threshold": p["weight_threshold"], "block_count": p["block_count"]},
        inputs={"state": prev, **extra},
        exports=export_surface,
        describes=f"{len(frames)} RGB-D frames",
    )
    out = {"chunks": chunks, "surface": surface}
    if g.stage("dataset").get("renders"):  # the built-in scene: score the mesh
        model = None
        if scale is not None and configured(g, "sfm"):
            model = g.stage("sfm")["model"]
        out["metrics"] = g.task(
            metrics_task,
            name="fuse.tsdf_metrics",
            version=VERSION["metrics"],
            params={"tau_m": p["tau_m"], "eval_spacing_m": p["eval_spacing_m"]},
            inputs={
                "surface": surface,
                "meta": g.stage("ingest")["meta"],
                **({"model": model} if model is not None else {}),
            },
            exports=export_metrics,
            describes="TSDF mesh vs the ground-truth mesh",
        )
    return out
