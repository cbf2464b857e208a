"""``dataset=folder``: a folder of photos, with optional calibration and known poses.

Reads: ``dataset.path`` (images with the extensions in ``dataset.extensions``; anything else,
and a broken link, is skipped with a warning naming it), optionally a calibration file (a 3x3
``K.txt``) and known poses (Middlebury ``*_par.txt`` or a COLMAP text model folder).  With
``"auto"`` these are looked for in the folder itself.  Without either, ``ingest`` turns
photos upright by their EXIF orientation; with one, the pixels stay as stored, the grid the
calibration was measured on (``ViewInput.exif_orientation``, see :mod:`tasks.sparse.ingest`).
Writes: one :class:`~tasks.core.artifacts.DatasetMeta` task (``dataset.folder``) whose key
covers the calibration and pose files' contents (a COLMAP model's ``cameras.txt`` and
``images.txt`` are its input files); the images themselves are read by ``ingest``, one task
per image.  No path enters a key or a result: moving the folder
keeps every task cached (``DatasetMeta.source`` is "folder of N images"; messages name the
folder from the plan).

The built-in synthetic scene is the other dataset implementation (:mod:`tasks.datasets.indoor`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import MISSING

from pipeline.taskdef import task
from tasks.core.artifacts import DatasetMeta, InputError
from tasks.core.outputs import DatasetOutput, ViewInput
from tasks.io.colmap_text import read_colmap_text_files, read_k_txt, read_middlebury_par
from tasks.io.images import find_file, list_images

log = logging.getLogger(__name__)
VERSION = "1"
IMAGE_EXTENSIONS = [".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp"]
CAMERA_MODES = ("single", "per_image")


@dataclass
class FolderDatasetConfig:
    impl: str = "tasks.datasets.folder:plan_folder"
    path: str = MISSING
    """Folder of photos (not searched recursively)."""
    extensions: list = field(default_factory=lambda: list(IMAGE_EXTENSIONS))
    """File name endings that count as images (case-insensitive)."""
    calibration: Any = "auto"
    """3x3 K file (OpenCV pixel convention), 'auto' (K.txt in the folder) or null."""
    calibration_fixed: bool = True
    """Hold a given calibration fixed in bundle adjustment (see STACK.md, Sceaux)."""
    poses: Any = "auto"
    """Known poses: a Middlebury *_par.txt, a COLMAP text model folder, 'auto' or null."""
    poses_metric: bool = True
    """Whether given poses are in metres (Middlebury and most rigs are)."""
    camera_mode: str = "single"
    """single: all images share one camera (they must have one size) | per_image."""
    limit: Any = None
    """Use only the first N images (sorted by name); null: all."""
    roi_min: Any = None
    """Region of interest [x, y, z] (world frame of the known poses), or null."""
    roi_max: Any = None


CONFIGS = {("dataset", "folder"): FolderDatasetConfig}

# What dataset.folder reads: its values, and the ones that choose its views and files
# (extensions, limit, calibration, poses), so that the view list's inputs are in its key.
META_KEYS = (
    "extensions",
    "limit",
    "calibration",
    "calibration_fixed",
    "poses",
    "poses_metric",
    "camera_mode",
    "roi_min",
    "roi_max",
)


def camera_groups(names: list[str], camera_mode: str) -> list[str]:
    """The camera group of each view: one shared camera, or one camera per image."""
    if camera_mode not in CAMERA_MODES:
        raise InputError(f"dataset.camera_mode={camera_mode!r}: use single or per_image")
    return ["default"] * len(names) if camera_mode == "single" else list(names)


def read_folder_meta(
    params,
    calibration: str | None = None,
    poses: str | None = None,
    colmap_cameras: str | None = None,
    colmap_images: str | None = None,
) -> DatasetMeta:
    """Build the dataset's metadata from the image names and optional calibration/poses.

    ``params``: ``names`` (the views) and the values of :data:`META_KEYS`; the files are the
    calibration ``K.txt``, the poses ``*_par.txt`` or a COLMAP model's two text files.
    """
    names = params["names"]
    n = len(names)
    K = np.full((n, 3, 3), np.nan)
    cam_from_world = np.full((n, 3, 4), np.nan)
    poses_known = False
    if calibration:
        K[:] = read_k_txt(calibration)
    known = where = None
    if colmap_cameras and colmap_images:
        known = {
            Path(k).stem: v[:2]
            for k, v in read_colmap_text_files(colmap_cameras, colmap_images).items()
        }
        where = colmap_images
    elif poses:
        known = {Path(k).stem: v for k, v in read_middlebury_par(poses).items()}
        where = poses
    if known is not None:
        missing = [nm for nm in names if nm not in known]
        if missing:
            raise InputError(
                f"{where}: no pose for {len(missing)} of {n} images (e.g. {missing[:3]})"
            )
        for i, nm in enumerate(names):
            K[i], cam_from_world[i] = known[nm]
        poses_known = True
    has_k = bool(np.isfinite(K).all())
    return DatasetMeta(
        names=list(names),
        width=[None] * n,
        height=[None] * n,
        camera_group=camera_groups(names, params["camera_mode"]),
        K=K,
        cam_from_world=cam_from_world,
        calibration_fixed=bool(has_k and params["calibration_fixed"]),
        poses_known=poses_known,
        metric=bool(poses_known and params["poses_metric"]),
        roi_min=params["roi_min"],
        roi_max=params["roi_max"],
        source=f"folder of {n} images",
    )


@task("dataset.folder", version=VERSION, reads=META_KEYS)
def _folder_meta_task(params, **files) -> DatasetMeta:
    return read_folder_meta(params, **files)


def plan_folder(cfg: dict, g) -> DatasetOutput:
    """One ``dataset.folder`` metadata task; the views are the image files (ingest reads them)."""
    folder = Path(cfg["path"]).expanduser().resolve()
    images = list_images(folder, cfg["extensions"])
    if cfg["limit"]:
        images = images[: int(cfg["limit"])]
    if len(images) < 3:
        raise InputError(
            f"dataset.path={folder}: {len(images)} image file(s) found, at least 3 are needed"
        )
    names = [p.stem for p in images]
    dupes = sorted({nm for nm in names if names.count(nm) > 1})
    if dupes:
        raise InputError(f"{folder}: several files share the name(s) {dupes} (e.g. a.jpg, a.png)")
    groups = camera_groups(names, cfg["camera_mode"])
    files = {}
    calibration = find_file(folder, cfg["calibration"], ["K.txt", "k.txt"])
    poses = find_file(folder, cfg["poses"], ["*_par.txt", "sparse/0", "sparse"])
    intrinsics_from = ""  # the file K comes from (known poses give K too and override K.txt)
    if calibration:
        files["calibration"] = calibration
        intrinsics_from = calibration.name
    if poses and poses.is_dir():  # a COLMAP text model folder: its two text files
        files["colmap_cameras"] = poses / "cameras.txt"
        files["colmap_images"] = poses / "images.txt"
        intrinsics_from = "cameras.txt"
    elif poses:
        files["poses"] = poses
        intrinsics_from = poses.name
    meta = g.task(
        _folder_meta_task,
        params={"names": names},
        files=files,
        describes=f"{folder} ({len(names)} images)",
    )
    # A given calibration was measured on the pixels as stored: EXIF orientation only without.
    upright = not intrinsics_from
    views = {
        nm: ViewInput(name=nm, camera_group=grp, path=str(p), exif_orientation=upright)
        for nm, p, grp in zip(names, images, groups)
    }
    return DatasetOutput(meta=meta, views=views, intrinsics_from=intrinsics_from)
