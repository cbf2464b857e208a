"""``dataset=folder``: a folder of photos, with optional calibration and known poses.

Reads: ``dataset.path`` (images with the extensions in ``dataset.extensions``; anything else
is skipped with a warning), optionally a calibration file (a 3x3 ``K.txt``) and known poses
(Middlebury ``*_par.txt`` or a COLMAP text model folder).  With ``"auto"`` these are looked
for in the folder itself.  Writes: one :class:`~tasks.artifacts.DatasetMeta` task
(``dataset.folder``) whose key covers the calibration and pose files' contents; the images
themselves are read by ``ingest``, one task per image.

The built-in synthetic scene is the other dataset implementation (:mod:`tasks.scene`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import MISSING

from tasks.artifacts import DatasetMeta, InputError

log = logging.getLogger(__name__)
VERSION = "1"
IMAGE_EXTENSIONS = [".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp"]
IGNORED_NAMES = {"thumbs.db", ".ds_store", "desktop.ini"}


@dataclass
class FolderDatasetConfig:
    impl: str = "tasks.dataset:plan_folder"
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


def list_images(folder: str | Path, extensions: list[str]) -> list[Path]:
    """Image files of ``folder`` sorted by name; warns about every other file it skips."""
    folder = Path(folder).expanduser()
    if not folder.is_dir():
        raise InputError(f"dataset.path={folder}: no such folder")
    exts = {e.lower() for e in extensions}
    images = []
    for p in sorted(folder.iterdir()):
        if p.is_dir() or p.name.startswith("."):
            continue
        if p.suffix.lower() in exts:
            images.append(p)
        elif p.name.lower() not in IGNORED_NAMES and not _is_side_file(p):
            log.warning("skipping %s: not an image (extension %r)", p, p.suffix)
    return images


def _is_side_file(p: Path) -> bool:
    # Calibration and pose files that live beside the photos are expected, not noise.
    n = p.name.lower()
    return n == "k.txt" or n.endswith("_par.txt") or n.endswith("_ang.txt") or n == "readme.txt"


def find_file(folder: Path, value, patterns: list[str]) -> Path | None:
    """A side file: ``value`` itself (relative to ``folder`` if it exists there), the first
    match of ``patterns`` in ``folder`` when ``value`` is "auto", or None when it is None."""
    if value is None:
        return None
    if value != "auto":
        p = Path(value).expanduser()
        if not p.is_absolute():
            p = folder / p if (folder / p).exists() else p
        if not p.exists():
            raise InputError(f"{p}: file given in the dataset config does not exist")
        return p
    for pattern in patterns:
        hits = sorted(folder.glob(pattern))
        if hits:
            return hits[0]
    return None


def read_folder_meta(
    params: dict, calibration: str | None = None, poses: str | None = None
) -> DatasetMeta:
    """Build the dataset's metadata from the image names and optional calibration/poses."""
    from tasks import sfm

    names = params["names"]
    n = len(names)
    K = np.full((n, 3, 3), np.nan)
    cam_from_world = np.full((n, 3, 4), np.nan)
    poses_known = False
    if calibration:
        K[:] = sfm.read_k_txt(calibration)
    if poses:
        p = Path(poses)
        if p.is_dir():
            known = {Path(k).stem: v[:2] for k, v in sfm.read_colmap_text_model(p).items()}
        else:
            known = {Path(k).stem: v for k, v in sfm.read_middlebury_par(p).items()}
        missing = [nm for nm in names if nm not in known]
        if missing:
            raise InputError(
                f"{poses}: no pose for {len(missing)} of {n} images (e.g. {missing[:3]})"
            )
        for i, nm in enumerate(names):
            K[i], cam_from_world[i] = known[nm]
        poses_known = True
    has_k = bool(np.isfinite(K).all())
    return DatasetMeta(
        names=names,
        width=[None] * n,
        height=[None] * n,
        camera_group=params["camera_group"],
        K=K,
        cam_from_world=cam_from_world,
        calibration_fixed=bool(has_k and params["calibration_fixed"]),
        poses_known=poses_known,
        metric=bool(poses_known and params["poses_metric"]),
        roi_min=params.get("roi_min"),
        roi_max=params.get("roi_max"),
        source=params["folder"],
    )


def plan_folder(cfg: dict, g) -> dict:
    folder = Path(cfg["path"]).expanduser().resolve()
    images = list_images(folder, cfg["extensions"])
    if cfg.get("limit"):
        images = images[: int(cfg["limit"])]
    if len(images) < 3:
        raise InputError(
            f"dataset.path={folder}: {len(images)} image file(s) found, at least 3 are needed"
        )
    names = [p.stem for p in images]
    dupes = sorted({nm for nm in names if names.count(nm) > 1})
    if dupes:
        raise InputError(f"{folder}: several files share the name(s) {dupes} (e.g. a.jpg, a.png)")
    if cfg["camera_mode"] not in ("single", "per_image"):
        raise InputError(f"dataset.camera_mode={cfg['camera_mode']!r}: use single or per_image")
    groups = ["default"] * len(names) if cfg["camera_mode"] == "single" else list(names)
    files = {}
    calibration = find_file(folder, cfg.get("calibration"), ["K.txt", "k.txt"])
    poses = find_file(folder, cfg.get("poses"), ["*_par.txt", "sparse/0", "sparse"])
    if calibration:
        files["calibration"] = calibration
    if poses and poses.is_file():
        files["poses"] = poses
    params = {
        "names": names,
        "camera_group": groups,
        "calibration_fixed": cfg["calibration_fixed"],
        "poses_metric": cfg["poses_metric"],
        "roi_min": cfg.get("roi_min"),
        "roi_max": cfg.get("roi_max"),
        "folder": str(folder),
    }
    if poses and poses.is_dir():  # a COLMAP model folder: hash its text files
        for part in ("cameras.txt", "images.txt"):
            files[f"colmap_{part}"] = poses / part
        params["poses_dir"] = str(poses)
    meta = g.task(
        _folder_meta_task,
        name="dataset.folder",
        version=VERSION,
        params=params,
        files=files,
        describes=f"{folder} ({len(names)} images)",
    )
    views = [
        {"name": nm, "path": str(p), "camera_group": grp}
        for nm, p, grp in zip(names, images, groups)
    ]
    return {"meta": meta, "views": views}


def _folder_meta_task(params: dict, calibration=None, poses=None, **colmap_files) -> DatasetMeta:
    if params.get("poses_dir"):
        poses = params["poses_dir"]
    return read_folder_meta(params, calibration=calibration, poses=poses)
