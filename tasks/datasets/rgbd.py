"""``dataset=rgbd``: a sequence of colour + 16-bit depth image pairs (RGB-D camera).

Reads: ``dataset.path``, a folder with a colour sub-folder (``color/``, ``image/``, ``rgb/``)
and a ``depth/`` sub-folder of 16-bit single-channel PNGs with the same file stems (Redwood /
Open3D layout, e.g. ``../shared/data/redwood_rgbd5`` and ``livingroom1_micro``); intrinsics
from an Open3D ``PinholeCameraIntrinsic`` JSON (``width``, ``height``, column-major
``intrinsic_matrix``) or from ``fx, fy, cx, cy`` params; optionally a trajectory, either an
Open3D / Redwood ``.log`` (per frame a line ``id id n`` then the 4 rows of the 4x4
``world_from_cam``) or TUM ``timestamp tx ty tz qx qy qz qw`` (``world_from_cam``,
quaternion Hamilton x, y, z, w; readers in :mod:`tasks.io.trajectory`).  Depth values are
``stored / depth_scale`` metres, 0 missing.

Writes
    * ``dataset.rgbd``: the :class:`~tasks.core.artifacts.DatasetMeta` (names, K per view,
      ``cam_from_world`` from the trajectory (NaN without one), ``poses_known``, ``metric``);
      its key covers the intrinsics and trajectory files' contents;
    * ``dataset.depth[<name>]``: one :class:`DepthFrame` per frame, the validated depth PNG
      with its intrinsics and pose (the pose is a param, so adding frames at the end of a
      sequence leaves the earlier frames' keys unchanged);
    * the colour images are read by ``ingest`` (one task per view, ``ViewInput.path``).

Both tasks take the intrinsics JSON as an input file, or compute K from ``fx, fy, cx, cy``
themselves; the planner only looks (sizes, which frames, the trajectory's poses per frame).
No path enters a key or a result.  The planner returns a
:class:`~tasks.core.outputs.DatasetOutput` with ``depth_frames``.  Bad input raises
:class:`~tasks.core.artifacts.InputError` naming the file: no colour or depth folder, a colour
image without its depth PNG, a depth PNG that is not 16-bit single-channel or whose size
differs from the intrinsics / colour image, an all-zero depth PNG, a trajectory with fewer
poses than frames or a malformed one.

Everything here is hand-written (numpy); PNG decoding is OpenCV's, image headers Pillow's.
Conventions: :mod:`tasks.core.geometry` (``cam_from_world`` (3, 4), OpenCV pixel centres: the
Open3D intrinsic matrix uses the same convention, z-depth).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from pipeline.taskdef import schema, task
from tasks.core.artifacts import DatasetMeta, DepthFrame, InputError
from tasks.core.geometry import intrinsics
from tasks.core.outputs import DatasetOutput, ViewInput
from tasks.io.images import find_file
from tasks.io.trajectory import read_trajectory

log = logging.getLogger(__name__)
VERSION = {"meta": "1", "depth": "1"}

COLOR_DIRS = ("color", "image", "rgb")
COLOR_EXTENSIONS = (".jpg", ".jpeg", ".png")

DEFAULT_PARAMS: dict = {
    "path": None,  # str: the sequence folder (required)
    "color_dir": "auto",  # colour sub-folder name; auto: color/, image/ or rgb/
    "depth_dir": "depth",  # depth sub-folder name
    "depth_scale": 1000.0,  # stored depth units per metre (1000: millimetres)
    "intrinsics": "auto",  # Open3D intrinsic JSON; auto: camera*.json / intrinsic*.json; null
    "fx": None,  # used when no intrinsics JSON is found / given (all four needed)
    "fy": None,
    "cx": None,  # our (OpenCV) convention: centre of the top-left pixel is (0, 0)
    "cy": None,
    "trajectory": "auto",  # .log / TUM .txt; auto: trajectory*.log in the folder; null: none
    "trajectory_format": "auto",  # auto (by extension: .log Open3D, else TUM) | log | tum
    "limit": None,  # use at most this many frames (after stride); null: all
    "stride": 1,  # use every stride-th frame
    "min_frames": 1,  # fewer frames than this stops the run
}

# What the tasks read.  The intrinsics (a JSON input file, or fx..cy) and the trajectory that
# gives a frame its pose are in both; which frames there are (folders, stride, limit) is the
# metadata's.  min_frames only stops a run that has too few frames: it changes no result.
_CAMERA_KEYS = ("intrinsics", "fx", "fy", "cx", "cy", "trajectory", "trajectory_format")
DEPTH_KEYS = ("depth_scale", *_CAMERA_KEYS)
META_KEYS = ("color_dir", "depth_dir", "stride", "limit", *_CAMERA_KEYS)

RgbdDatasetConfig = schema(
    "RgbdDatasetConfig", "tasks.datasets.rgbd:plan_rgbd", DEFAULT_PARAMS, inert=("min_frames",)
)
CONFIGS = {("dataset", "rgbd"): RgbdDatasetConfig}


# ------------------------------------------------------------------------------ readers


def read_intrinsics_json(path: str | Path) -> tuple[np.ndarray, int | None, int | None]:
    """Open3D ``PinholeCameraIntrinsic`` JSON -> ``(K (3, 3), width, height)``.

    ``intrinsic_matrix`` is the 3x3 matrix in column-major order (as Open3D writes it).
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        m = np.asarray(data["intrinsic_matrix"], np.float64)
        if m.size != 9:
            raise ValueError(f"intrinsic_matrix has {m.size} values, expected 9")
        K = m.reshape(3, 3).T
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: not an Open3D intrinsic JSON ({exc})") from exc
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
        raise InputError(f"{path}: implausible intrinsic matrix {K.tolist()}")
    w, h = data.get("width"), data.get("height")
    return K, (int(w) if w else None), (int(h) if h else None)


def camera_k(params, intrinsics_file: str | None = None) -> np.ndarray:
    """(3, 3) K of the sequence: the intrinsics JSON when there is one, else ``fx, fy, cx, cy``
    (all four needed; InputError otherwise)."""
    if intrinsics_file is not None:
        return read_intrinsics_json(intrinsics_file)[0]
    vals = [params[k] for k in ("fx", "fy", "cx", "cy")]
    if any(v is None for v in vals):
        raise InputError(
            "no intrinsics JSON found; give dataset.intrinsics=FILE or all of dataset.fx, fy, "
            "cx, cy"
        )
    return intrinsics(*[float(v) for v in vals])


# ------------------------------------------------------------------------------ depth frames


def read_depth_png(path: str | Path, width: int | None, height: int | None) -> np.ndarray:
    """(H, W) uint16 of a 16-bit single-channel PNG; InputError naming the file otherwise."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: depth image missing")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError(f"{path}: not a decodable image")
    if raw.ndim != 2:
        raise InputError(
            f"{path}: depth image has {raw.shape[2]} channels, expected one 16-bit channel"
        )
    if raw.dtype != np.uint16:
        raise InputError(f"{path}: depth image is {raw.dtype}, expected 16-bit (uint16)")
    if width and height and raw.shape != (int(height), int(width)):
        raise InputError(
            f"{path}: depth image is {raw.shape[1]}x{raw.shape[0]}, expected {width}x{height}"
            " (the colour image / intrinsics size)"
        )
    if not raw.any():
        raise InputError(f"{path}: depth image is all zero (no measurement)")
    return raw


@task("dataset.depth", version=VERSION["depth"], reads=DEPTH_KEYS)
def read_depth_frame(params, path: str, intrinsics: str | None = None) -> DepthFrame:
    """Task ``dataset.depth``: read and validate one depth PNG.

    ``params``: the frame's ``name``, ``width`` / ``height`` and ``cam_from_world`` (None:
    no trajectory), and :data:`DEPTH_KEYS`; ``intrinsics``: the JSON file, if any.
    """
    raw = read_depth_png(path, params["width"], params["height"])
    pose = params["cam_from_world"]
    pose = np.full((3, 4), np.nan) if pose is None else np.asarray(pose, np.float64)
    return DepthFrame(
        name=params["name"],
        source="file",
        depth_raw=raw,
        depth_scale=float(params["depth_scale"]),
        K=camera_k(params, intrinsics),
        cam_from_world=pose,
        valid_fraction=float((raw > 0).mean()),
    )


@task("dataset.rgbd", version=VERSION["meta"], reads=META_KEYS)
def _meta_task(params, intrinsics: str | None = None, trajectory: str | None = None):
    """The sequence's :class:`DatasetMeta`; ``params``: ``names``, ``width``, ``height`` and
    ``poses`` (per frame, from ``trajectory``; None without one)."""
    n = len(params["names"])
    K = np.repeat(camera_k(params, intrinsics)[None], n, axis=0)
    poses = params["poses"]
    cam_from_world = np.full((n, 3, 4), np.nan) if poses is None else np.asarray(poses)
    return DatasetMeta(
        names=list(params["names"]),
        width=[params["width"]] * n,
        height=[params["height"]] * n,
        camera_group=["default"] * n,
        K=K,
        cam_from_world=cam_from_world.reshape(n, 3, 4),
        calibration_fixed=True,
        poses_known=poses is not None,
        metric=True,  # depth-camera data: depth and trajectory are in metres
        source=f"RGB-D sequence of {n} frames",
    )


# ------------------------------------------------------------------------------ planner


def list_frames(cfg: dict) -> tuple[Path, list[Path], list[Path]]:
    """``(folder, colour files, depth files)`` after stride and limit; InputError if unpaired."""
    if not cfg["path"]:
        raise InputError("dataset.path is not set: give the RGB-D sequence folder")
    folder = Path(cfg["path"]).expanduser().resolve()
    if not folder.is_dir():
        raise InputError(f"dataset.path={folder}: no such folder")
    if cfg["color_dir"] == "auto":
        cdir = next((folder / d for d in COLOR_DIRS if (folder / d).is_dir()), None)
        if cdir is None:
            raise InputError(f"{folder}: no colour folder (one of {list(COLOR_DIRS)})")
    else:
        cdir = folder / cfg["color_dir"]
        if not cdir.is_dir():
            raise InputError(f"{cdir}: colour folder does not exist")
    ddir = folder / (cfg["depth_dir"] or "depth")
    if not ddir.is_dir():
        raise InputError(f"{ddir}: depth folder does not exist")
    colors = sorted(
        p for p in cdir.iterdir() if p.suffix.lower() in COLOR_EXTENSIONS and p.is_file()
    )
    stride = int(cfg["stride"] or 1)
    if stride < 1:
        raise InputError(f"dataset.stride={stride} but expected >= 1")
    colors = colors[::stride]
    if cfg["limit"]:
        colors = colors[: int(cfg["limit"])]
    if len(colors) < int(cfg["min_frames"] or 1):
        raise InputError(f"{cdir}: {len(colors)} colour image(s), need {cfg['min_frames']}")
    depths = []
    for c in colors:
        d = ddir / f"{c.stem}.png"
        if not d.is_file():
            raise InputError(f"{d}: depth frame missing for colour image {c}")
        depths.append(d)
    return folder, colors, depths


def plan_rgbd(cfg: dict, g) -> DatasetOutput:
    """One metadata task and one depth-frame task per frame; colour goes to ingest."""
    from PIL import Image

    folder, colors, depths = list_frames(cfg)
    if not float(cfg["depth_scale"]) > 0:
        raise InputError(f"dataset.depth_scale={cfg['depth_scale']} but expected > 0")
    names = [c.stem for c in colors]
    camera_files = {}
    width = height = None
    intr = find_file(folder, cfg["intrinsics"], ["camera*.json", "intrinsic*.json"])
    if intr is not None:
        _, width, height = read_intrinsics_json(intr)
        camera_files["intrinsics"] = intr
    else:
        try:
            camera_k(cfg)
        except InputError as exc:
            raise InputError(f"{folder}: {exc}") from None
    try:
        with Image.open(colors[0]) as im:
            cw, ch = im.size
    except OSError as exc:
        raise InputError(f"{colors[0]}: cannot read the colour image ({exc})") from exc
    if width and (cw, ch) != (width, height):
        raise InputError(f"{colors[0]}: colour image is {cw}x{ch} but {intr} says {width}x{height}")
    width, height = cw, ch

    poses = None
    meta_files = dict(camera_files)
    traj = find_file(folder, cfg["trajectory"], ["trajectory*.log"])
    if traj is not None:
        # the pose of frame k of the full sequence is record k: apply stride / limit the same way
        every = sorted(
            p for p in colors[0].parent.iterdir() if p.suffix.lower() in COLOR_EXTENSIONS
        )
        index = {p.stem: i for i, p in enumerate(every)}
        all_poses = read_trajectory(traj, cfg["trajectory_format"], [p.stem for p in every])
        idx = [index[nm] for nm in names]
        if max(idx) >= len(all_poses):
            raise InputError(
                f"{traj}: {len(all_poses)} poses but the sequence has {len(every)} frames "
                f"(frame {names[int(np.argmax(idx))]} is number {max(idx)})"
            )
        poses = all_poses[idx]
        meta_files["trajectory"] = traj

    depth_frames = g.map(
        read_depth_frame,
        {
            nm: {
                "params": {
                    "name": nm,
                    "width": width,
                    "height": height,
                    "cam_from_world": None if poses is None else poses[i].tolist(),
                },
                "files": {"path": d, **camera_files},
                "describes": str(d),
            }
            for i, (nm, d) in enumerate(zip(names, depths))
        },
    )
    meta = g.task(
        _meta_task,
        params={
            "names": names,
            "width": width,
            "height": height,
            "poses": None if poses is None else poses.tolist(),
        },
        files=meta_files,
        describes=f"{folder} ({len(names)} RGB-D frames)",
    )
    views = {nm: ViewInput(name=nm, path=str(c)) for nm, c in zip(names, colors)}
    intrinsics_from = intr.name if intr is not None else "dataset.fx/fy/cx/cy"
    return DatasetOutput(
        meta=meta, views=views, depth_frames=depth_frames, intrinsics_from=intrinsics_from
    )
