"""``dataset=rgbd``: a sequence of colour + 16-bit depth image pairs (RGB-D camera).

Reads: ``dataset.path``, a folder with a colour sub-folder (``color/``, ``image/``, ``rgb/``)
and a ``depth/`` sub-folder of 16-bit single-channel PNGs with the same file stems (Redwood /
Open3D layout, e.g. ``../shared/data/redwood_rgbd5`` and ``livingroom1_micro``); intrinsics
from an Open3D ``PinholeCameraIntrinsic`` JSON (``width``, ``height``, column-major
``intrinsic_matrix``) or from ``fx, fy, cx, cy`` params; optionally a trajectory, either an
Open3D / Redwood ``.log`` (per frame a line ``id id n`` then the 4 rows of the 4x4
``world_from_cam``) or TUM ``timestamp tx ty tz qx qy qz qw`` (``world_from_cam``,
quaternion Hamilton x, y, z, w).  Depth values are ``stored / depth_scale`` metres, 0 missing.

Writes
    * ``dataset.rgbd``: the :class:`~tasks.artifacts.DatasetMeta` (names, K per view,
      ``cam_from_world`` from the trajectory (NaN without one), ``poses_known``, ``metric``);
      its key covers the intrinsics and trajectory files' contents;
    * ``dataset.depth[<name>]``: one :class:`DepthFrame` per frame, the validated depth PNG
      with its intrinsics and pose (the pose is a param, so adding frames at the end of a
      sequence leaves the earlier frames' keys unchanged);
    * the colour images are read by ``ingest`` (one task per view, ``views[i]["path"]``).

The planner returns ``{"meta", "views", "depth_frames"}``.  Bad input raises
:class:`~tasks.artifacts.InputError` naming the file: no colour or depth folder, a colour
image without its depth PNG, a depth PNG that is not 16-bit single-channel or whose size
differs from the intrinsics / colour image, an all-zero depth PNG, a trajectory with fewer
poses than frames or a malformed one.

Everything here is hand-written (numpy); PNG decoding is OpenCV's, image headers Pillow's.
Conventions: :mod:`tasks.geometry` (``cam_from_world`` (3, 4), OpenCV pixel centres: the
Open3D intrinsic matrix uses the same convention, z-depth).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tasks._config import schema
from tasks.artifacts import Artifact, DatasetMeta, InputError
from tasks.dataset import find_file
from tasks.geometry import intrinsics, invert_pose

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

RgbdDatasetConfig = schema("RgbdDatasetConfig", "tasks.dataset_rgbd:plan_rgbd", DEFAULT_PARAMS)
CONFIGS = {("dataset", "rgbd"): RgbdDatasetConfig}


def _empty(*shape, dtype=np.float64):
    return field(default_factory=lambda: np.zeros(shape, dtype=dtype))


@dataclass
class DepthFrame(Artifact):
    """One validated depth-camera frame (raw, unfiltered)."""

    name: str
    source: str  # file path or "render:<name>"
    depth_raw: np.ndarray = _empty(0, 0, dtype=np.uint16)  # (H, W) stored units, 0: missing
    depth_scale: float = 1000.0  # stored units per metre
    K: np.ndarray = _empty(3, 3)  # (3, 3) depth camera (our convention)
    cam_from_world: np.ndarray = _empty(3, 4)  # (3, 4) metres, NaN when no trajectory
    valid_fraction: float = 0.0  # share of non-zero pixels

    @property
    def depth_m(self) -> np.ndarray:
        """(H, W) float32 z-depth in metres, NaN where missing."""
        d = self.depth_raw.astype(np.float32) / np.float32(self.depth_scale)
        d[self.depth_raw == 0] = np.nan
        return d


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


def read_log_trajectory(path: str | Path) -> np.ndarray:
    """Open3D / Redwood ``.log`` -> (N, 3, 4) ``cam_from_world`` in file order.

    Each record is a metadata line (``id id n``) followed by four rows of ``world_from_cam``.
    """
    path = Path(path)
    try:
        lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    except OSError as exc:
        raise InputError(f"{path}: cannot read trajectory ({exc.strerror})") from exc
    if len(lines) % 5:
        raise InputError(f"{path}: {len(lines)} non-empty lines, expected 5 per pose (.log)")
    poses = []
    for k in range(0, len(lines), 5):
        try:
            m = np.array([[float(x) for x in lines[k + j]] for j in range(1, 5)])
        except ValueError as exc:
            raise InputError(f"{path}: pose {k // 5}: not numbers ({exc})") from exc
        if m.shape != (4, 4) or not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
            raise InputError(f"{path}: pose {k // 5} is not a 4x4 rigid transform")
        poses.append(invert_pose(m[:3]))
    return np.array(poses).reshape(-1, 3, 4)


def write_log_trajectory(path: str | Path, cam_from_world: np.ndarray) -> None:
    """(N, 3, 4) ``cam_from_world`` to an Open3D ``.log`` (inverse of the reader)."""
    rows = []
    for i, pose in enumerate(np.asarray(cam_from_world, np.float64)):
        m = np.vstack([invert_pose(pose), [0, 0, 0, 1]])
        rows.append(f"{i} {i} {i + 1}")
        rows.extend(" ".join(f"{x:.17g}" for x in r) for r in m)
    Path(path).write_text("\n".join(rows) + "\n")


def quat_to_rot(q) -> np.ndarray:
    """(x, y, z, w) unit quaternion -> (3, 3) rotation."""
    x, y, z, w = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (x, y, z, w) with w >= 0."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(R, np.float64)).as_quat()
    return -q if q[3] < 0 else q


def read_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM ``timestamp tx ty tz qx qy qz qw`` (world_from_cam) -> (timestamps (N,), (N, 3, 4)).

    Lines starting with ``#`` are comments.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"{path}: cannot read trajectory ({exc.strerror})") from exc
    stamps, poses = [], []
    for n, ln in enumerate(text.splitlines(), 1):
        ln = ln.strip()
        if not ln or ln.startswith("#"):
            continue
        parts = ln.replace(",", " ").split()
        try:
            vals = [float(x) for x in parts]
        except ValueError as exc:
            raise InputError(f"{path}: line {n}: not numbers ({exc})") from exc
        if len(vals) != 8:
            raise InputError(f"{path}: line {n} has {len(vals)} values, expected 8 (TUM)")
        R = quat_to_rot(vals[4:8])
        stamps.append(vals[0])
        poses.append(invert_pose(np.hstack([R, np.reshape(vals[1:4], (3, 1))])))
    return np.array(stamps), np.array(poses).reshape(-1, 3, 4)


def write_tum_trajectory(path: str | Path, stamps, cam_from_world: np.ndarray) -> None:
    """Inverse of :func:`read_tum_trajectory`."""
    rows = ["# timestamp tx ty tz qx qy qz qw"]
    for ts, pose in zip(stamps, np.asarray(cam_from_world, np.float64)):
        wfc = invert_pose(pose)
        q = rot_to_quat(wfc[:, :3])
        rows.append(" ".join(f"{x:.17g}" for x in [ts, *wfc[:, 3], *q]))
    Path(path).write_text("\n".join(rows) + "\n")


def read_trajectory(path: str | Path, fmt: str = "auto", stems: list | None = None) -> np.ndarray:
    """(N, 3, 4) ``cam_from_world`` of a .log or TUM file.

    TUM poses are matched to frames by timestamp when every frame stem is a number within
    20 ms of one (TUM's own file naming); otherwise they are taken in file order.
    """
    path = Path(path)
    if fmt == "auto":
        fmt = "log" if path.suffix.lower() == ".log" else "tum"
    if fmt == "log":
        return read_log_trajectory(path)
    if fmt != "tum":
        raise InputError(f"dataset.trajectory_format={fmt!r}: use auto, log or tum")
    stamps, poses = read_tum_trajectory(path)
    if stems and len(stamps):
        try:
            t = np.array([float(s) for s in stems])
        except ValueError:
            return poses
        j = np.abs(t[:, None] - stamps[None, :]).argmin(axis=1)
        if np.all(np.abs(stamps[j] - t) < 0.02):
            return poses[j]
    return poses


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


def read_depth_frame(params: dict, path: str) -> DepthFrame:
    """Task ``dataset.depth``: read and validate one depth PNG (params: name, K, pose, ...)."""
    raw = read_depth_png(path, params.get("width"), params.get("height"))
    pose = params.get("cam_from_world")
    pose = np.full((3, 4), np.nan) if pose is None else np.asarray(pose, np.float64)
    return DepthFrame(
        name=params["name"],
        source=str(path),
        depth_raw=raw,
        depth_scale=float(params["depth_scale"]),
        K=np.asarray(params["K"], np.float64),
        cam_from_world=pose,
        valid_fraction=float((raw > 0).mean()),
    )


def _meta_task(params: dict, **files) -> DatasetMeta:
    n = len(params["names"])
    K = np.repeat(np.asarray(params["K"], np.float64)[None], n, axis=0)
    poses = params.get("poses")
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
        source=params["folder"],
    )


# ------------------------------------------------------------------------------ planner


def list_frames(cfg: dict) -> tuple[Path, list[Path], list[Path]]:
    """``(folder, colour files, depth files)`` after stride and limit; InputError if unpaired."""
    if not cfg.get("path"):
        raise InputError("dataset.path is not set: give the RGB-D sequence folder")
    folder = Path(cfg["path"]).expanduser().resolve()
    if not folder.is_dir():
        raise InputError(f"dataset.path={folder}: no such folder")
    if cfg.get("color_dir", "auto") == "auto":
        cdir = next((folder / d for d in COLOR_DIRS if (folder / d).is_dir()), None)
        if cdir is None:
            raise InputError(f"{folder}: no colour folder (one of {list(COLOR_DIRS)})")
    else:
        cdir = folder / cfg["color_dir"]
        if not cdir.is_dir():
            raise InputError(f"{cdir}: colour folder does not exist")
    ddir = folder / (cfg.get("depth_dir") or "depth")
    if not ddir.is_dir():
        raise InputError(f"{ddir}: depth folder does not exist")
    colors = sorted(
        p for p in cdir.iterdir() if p.suffix.lower() in COLOR_EXTENSIONS and p.is_file()
    )
    stride = int(cfg.get("stride") or 1)
    if stride < 1:
        raise InputError(f"dataset.stride={stride} but expected >= 1")
    colors = colors[::stride]
    if cfg.get("limit"):
        colors = colors[: int(cfg["limit"])]
    if len(colors) < int(cfg.get("min_frames") or 1):
        raise InputError(f"{cdir}: {len(colors)} colour image(s), need {cfg.get('min_frames')}")
    depths = []
    for c in colors:
        d = ddir / f"{c.stem}.png"
        if not d.is_file():
            raise InputError(f"{d}: depth frame missing for colour image {c}")
        depths.append(d)
    return folder, colors, depths


def plan_rgbd(cfg: dict, g) -> dict:
    """One metadata task and one depth-frame task per frame; colour goes to ingest."""
    from PIL import Image

    folder, colors, depths = list_frames(cfg)
    names = [c.stem for c in colors]
    files = {}
    width = height = None
    intr = find_file(folder, cfg.get("intrinsics", "auto"), ["camera*.json", "intrinsic*.json"])
    if intr is not None:
        K, width, height = read_intrinsics_json(intr)
        files["intrinsics"] = intr
    else:
        vals = [cfg.get(k) for k in ("fx", "fy", "cx", "cy")]
        if any(v is None for v in vals):
            raise InputError(
                f"{folder}: no intrinsics JSON found; give dataset.intrinsics=FILE or all of "
                "dataset.fx, fy, cx, cy"
            )
        K = intrinsics(*[float(v) for v in vals])
    try:
        with Image.open(colors[0]) as im:
            cw, ch = im.size
    except OSError as exc:
        raise InputError(f"{colors[0]}: cannot read the colour image ({exc})") from exc
    if width and (cw, ch) != (width, height):
        raise InputError(f"{colors[0]}: colour image is {cw}x{ch} but {intr} says {width}x{height}")
    width, height = cw, ch

    poses = None
    traj = find_file(folder, cfg.get("trajectory", "auto"), ["trajectory*.log"])
    if traj is not None:
        # the pose of frame k of the full sequence is record k: apply stride / limit the same way
        every = sorted(
            p for p in colors[0].parent.iterdir() if p.suffix.lower() in COLOR_EXTENSIONS
        )
        index = {p.stem: i for i, p in enumerate(every)}
        all_poses = read_trajectory(
            traj, cfg.get("trajectory_format", "auto"), [p.stem for p in every]
        )
        idx = [index[nm] for nm in names]
        if max(idx) >= len(all_poses):
            raise InputError(
                f"{traj}: {len(all_poses)} poses but the sequence has {len(every)} frames "
                f"(frame {names[int(np.argmax(idx))]} is number {max(idx)})"
            )
        poses = all_poses[idx]
        files["trajectory"] = traj

    depth_frames = []
    for i, (nm, d) in enumerate(zip(names, depths)):
        depth_frames.append(
            g.task(
                read_depth_frame,
                name="dataset.depth",
                version=VERSION["depth"],
                params={
                    "name": nm,
                    "width": width,
                    "height": height,
                    "depth_scale": float(cfg.get("depth_scale") or 1000.0),
                    "K": K.tolist(),
                    "cam_from_world": None if poses is None else poses[i].tolist(),
                },
                files={"path": d},
                label=f"dataset.depth[{nm}]",
                describes=str(d),
            )
        )
    meta = g.task(
        _meta_task,
        name="dataset.rgbd",
        version=VERSION["meta"],
        params={
            "names": names,
            "K": K.tolist(),
            "width": width,
            "height": height,
            "poses": None if poses is None else poses.tolist(),
            "folder": str(folder),
        },
        files=files,
        describes=f"{folder} ({len(names)} RGB-D frames)",
    )
    views = [
        {"name": nm, "path": str(c), "camera_group": "default"} for nm, c in zip(names, colors)
    ]
    return {"meta": meta, "views": views, "depth_frames": depth_frames}
