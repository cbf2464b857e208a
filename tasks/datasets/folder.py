"""``dataset=folder``: a folder of photos, with optional calibration and known poses.

Reads: ``dataset.path`` (images with the extensions in ``dataset.extensions``; anything else,
and a broken link, is skipped with a warning naming it), optionally a calibration file (a 3x3
``K.txt``) and known poses (Middlebury ``*_par.txt`` or a COLMAP text model folder).  With
``"auto"`` these are looked for in the folder itself.  Without either, ``ingest`` turns
photos upright by their EXIF orientation; with one, the pixels stay as stored, the grid the
calibration was measured on (``ViewInput.exif_orientation``, see :mod:`tasks.sparse.ingest`).
Writes: one :class:`~tasks.core.artifacts.DatasetMeta` task (``dataset.folder``) whose key
covers the calibration and pose files' contents (a COLMAP model's ``cameras.txt`` and
``images.txt`` are its input files) and, as data, the camera EXIF of every photo
(:class:`~tasks.io.images.CameraExif`, read from the headers when the folder is planned,
only where it is used: ``camera_mode`` exif or per_image and no calibration given); the
images themselves are read by ``ingest``, one task per image.  No path enters a key or a
result: moving the folder keeps every task cached (``DatasetMeta.source`` is "folder of N
images"; messages name the folder from the plan).

Cameras (``dataset.camera_mode``; ``DatasetMeta.camera_group`` and ``K``, which
:mod:`tasks.sparse.sfm` turns into one pycolmap camera per group, refined per group)
    * ``exif`` (default), COLMAP's grouping: one camera per (EXIF make, model, focal length,
      35 mm equivalent, image size after the EXIF orientation); photos without those tags
      share a camera by size alone (COLMAP gives each such photo its own camera: here a
      folder of PNGs of one size stays one camera, as it was).  The group's focal prior in
      pixels comes from EXIF (:func:`tasks.io.images.exif_focal_px`: the 35 mm
      equivalent, else the focal length and the focal plane resolution) and enters
      ``DatasetMeta.K`` with the principal point at the image centre and
      ``calibration_fixed`` False: SfM starts the group's camera there and refines it,
      trusting the prior only where the verified pairs agree with it
      (:func:`tasks.sparse.sfm.check_focal_priors`: lund's EXIF says 35 mm equivalent where
      SfM finds about 26 mm, and trusting it registers 2 of its 29 views).  Without an EXIF
      focal, SfM starts at ``sfm.focal_factor`` (1.2) x the long side.
    * ``single``: one camera for all views (they must have one size); EXIF is not read,
      the focal starts at 1.2 x the long side.
    * ``per_image``: one camera per view, each with its own EXIF focal prior.
    * A given calibration (``K.txt``, the K of ``*_par.txt`` or of a COLMAP model) wins over
      EXIF: it is the K (held fixed with ``calibration_fixed``), and in ``exif`` mode the
      views with the same given K share a camera ("calibration", or "calibration 1", ...).

The built-in synthetic scene is the other dataset implementation (:mod:`tasks.datasets.indoor`).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import MISSING

from pipeline.taskdef import task
from tasks.core.artifacts import DatasetMeta, InputError
from tasks.core.geometry import intrinsics, k_from_colmap
from tasks.core.outputs import DatasetOutput, ViewInput
from tasks.io.colmap_text import read_colmap_text_files, read_k_txt, read_middlebury_par
from tasks.io.images import (
    CameraExif,
    exif_focal_px,
    find_file,
    list_images,
    oriented_size,
    read_camera_exif,
)

log = logging.getLogger(__name__)
# 2: camera_mode exif (groups and focal priors from EXIF), calibration groups.  The EXIF
# rule (tasks.io.images.exif_focal_px) is this task's code: a change to it bumps this.
VERSION = "2"
IMAGE_EXTENSIONS = [".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp"]
CAMERA_MODES = ("exif", "single", "per_image")
# the modes whose cameras come from EXIF (where no calibration is given)
EXIF_MODES = ("exif", "per_image")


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
    camera_mode: str = "exif"
    """exif: one camera per EXIF make, model, focal length and image size, its focal prior
    from EXIF (COLMAP's grouping) | single: all images share one camera (one size) |
    per_image: one camera per image (focal prior from its EXIF)."""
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


def camera_groups(
    names: list[str],
    camera_mode: str,
    exifs: list[CameraExif | None] | None = None,
    upright: bool = True,
) -> list[str]:
    """The camera group of each view: one shared camera (``single``), one per image
    (``per_image``), or one per EXIF camera (``exif``, :func:`exif_camera_groups`;
    ``exifs`` None: no EXIF read, groups by nothing but the mode)."""
    if camera_mode not in CAMERA_MODES:
        raise InputError(
            f"dataset.camera_mode={camera_mode!r}: use exif (the default: one camera per "
            "EXIF make, model, focal length and image size), single or per_image"
        )
    if camera_mode == "single":
        return ["default"] * len(names)
    if camera_mode == "per_image":
        return list(names)
    return exif_camera_groups(names, exifs or [None] * len(names), upright)


def _camera_name(exif: CameraExif, size: tuple[int, int]) -> str:
    """A readable group name: "Canon EOS 5D 24mm 3000x2000", "4.3mm 1024x768", "640x480"
    (the make is left out where the model names it: "NIKON CORPORATION" "NIKON D700")."""
    parts = []
    model_words = set((exif.model or "").lower().split())
    if exif.make and not model_words & set(exif.make.lower().split()):
        parts.append(exif.make)
    if exif.model:
        parts.append(exif.model)
    if exif.focal_length_mm:
        parts.append(f"{exif.focal_length_mm:g}mm")
    elif exif.focal_length_35mm:
        parts.append(f"{exif.focal_length_35mm:g}mm-equiv")  # 35 mm equivalent
    parts.append(f"{size[0]}x{size[1]}")
    return " ".join(parts)


def exif_camera_groups(
    names: list[str], exifs: list[CameraExif | None], upright: bool = True
) -> list[str]:
    """COLMAP's grouping: one camera per (make, model, focal length, 35 mm equivalent,
    image size as ingest decodes it: after the EXIF orientation when ``upright``).

    Views whose EXIF lacks all of them share a camera by size.  A view whose header could
    not be read (``None``: ingest will skip it) is a group of its own.  Names are readable
    (:func:`_camera_name`), made unique with " #2", " #3" where two keys read alike.
    """
    by_key: dict[tuple, str] = {}
    taken: set[str] = set()
    groups = []
    for name, exif in zip(names, exifs):
        if exif is None:
            groups.append(name)
            taken.add(name)
            continue
        size = oriented_size(exif, upright)
        prior = exif_focal_px(exif)
        key = (
            exif.make,
            exif.model,
            exif.focal_length_mm,
            exif.focal_length_35mm,
            None if prior is None else round(prior[0], 6),
            size,
        )
        if key not in by_key:
            base = label = _camera_name(exif, size)
            k = 1
            while label in taken:
                k += 1
                label = f"{base} #{k}"
            by_key[key] = label
            taken.add(label)
        groups.append(by_key[key])
    return groups


def exif_focal_prior_k(exif: CameraExif, upright: bool = True) -> np.ndarray | None:
    """(3, 3) K (our convention) of a view's EXIF focal prior, principal point at the centre
    of the image as ingest decodes it; None without an EXIF focal."""
    prior = exif_focal_px(exif)
    if prior is None:
        return None
    w, h = oriented_size(exif, upright)
    # the image centre is (w / 2, h / 2) in COLMAP's pixel convention
    return k_from_colmap(intrinsics(prior[0], prior[0], w / 2.0, h / 2.0))


def calibration_groups(K: np.ndarray) -> list[str]:
    """Views with the same given K (N, 3, 3) share a camera: "calibration" when there is
    one, else "calibration 1", "calibration 2", ... in view order."""
    keys = [tuple(np.round(np.asarray(k, np.float64).ravel(), 9)) for k in K]
    order = list(dict.fromkeys(keys))
    if len(order) == 1:
        return ["calibration"] * len(keys)
    return [f"calibration {order.index(k) + 1}" for k in keys]


def given_intrinsics(
    names: list[str],
    calibration: str | None = None,
    poses: str | None = None,
    colmap_cameras: str | None = None,
    colmap_images: str | None = None,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """K (N, 3, 3) and cam_from_world (N, 3, 4) from the dataset's files (NaN where none),
    and whether poses are given; InputError naming the file when a view has no pose."""
    n = len(names)
    K = np.full((n, 3, 3), np.nan)
    cam_from_world = np.full((n, 3, 4), np.nan)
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
    if known is None:
        return K, cam_from_world, False
    missing = [nm for nm in names if nm not in known]
    if missing:
        raise InputError(f"{where}: no pose for {len(missing)} of {n} images (e.g. {missing[:3]})")
    for i, nm in enumerate(names):
        K[i], cam_from_world[i] = known[nm]
    return K, cam_from_world, True


def _exifs(params) -> list[CameraExif | None] | None:
    cameras = params["cameras"]
    if cameras is None:
        return None
    return [None if c is None else CameraExif(**c) for c in cameras]


def read_folder_meta(
    params,
    calibration: str | None = None,
    poses: str | None = None,
    colmap_cameras: str | None = None,
    colmap_images: str | None = None,
) -> DatasetMeta:
    """Build the dataset's metadata from the image names, their camera EXIF and optional
    calibration/poses.

    ``params``: ``names`` (the views), ``cameras`` (per view the
    :class:`~tasks.io.images.CameraExif` as a dict, None for an unreadable header; or None
    where EXIF is not used) and the values of :data:`META_KEYS`; the files are the
    calibration ``K.txt``, the poses ``*_par.txt`` or a COLMAP model's two text files.  A
    given K wins over EXIF; without one, an EXIF focal prior is a view's K (principal point
    at the image centre, not fixed).
    """
    names = params["names"]
    n = len(names)
    mode = params["camera_mode"]
    K, cam_from_world, poses_known = given_intrinsics(
        names, calibration, poses, colmap_cameras, colmap_images
    )
    given = bool(calibration or poses_known)
    has_k = given and bool(np.isfinite(K).all())
    exifs = _exifs(params)
    if given and mode == "exif":
        groups = calibration_groups(K)
    else:
        groups = camera_groups(names, mode, exifs, upright=not given)
    if not given and exifs is not None and mode in EXIF_MODES:
        for i, exif in enumerate(exifs):
            prior = None if exif is None else exif_focal_prior_k(exif)
            if prior is not None:
                K[i] = prior
    return DatasetMeta(
        names=list(names),
        width=[None] * n,
        height=[None] * n,
        camera_group=groups,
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
    sub = folder / "images"
    if not images and sub.is_dir():  # COLMAP's layout: the photos in images/, the rest beside
        images = list_images(sub, cfg["extensions"])
        log.info("dataset.path=%s: the photos are in its images/ folder (%d)", folder, len(images))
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
    mode = cfg["camera_mode"]
    camera_groups(names, mode)  # an unknown mode stops the plan here, before any file is read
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
    # A given calibration was measured on the pixels as stored: EXIF orientation only without.
    upright = not intrinsics_from
    # The camera EXIF, where it decides the cameras: read from the headers now, handed to the
    # task as data (in its key: a changed focal re-plans the dataset and what depends on it).
    exifs = [read_camera_exif(p) for p in images] if upright and mode in EXIF_MODES else None
    if not upright and mode == "exif":
        groups = calibration_groups(
            given_intrinsics(names, **{k: str(v) for k, v in files.items()})[0]
        )
    else:
        groups = camera_groups(names, mode, exifs, upright)
    if exifs is not None:
        _log_cameras(folder, groups, exifs)
    meta = g.task(
        _folder_meta_task,
        params={
            "names": names,
            "cameras": None
            if exifs is None
            else [None if e is None else dataclasses.asdict(e) for e in exifs],
        },
        files=files,
        describes=f"{folder} ({len(names)} images)",
    )
    views = {
        nm: ViewInput(name=nm, camera_group=grp, path=str(p), exif_orientation=upright)
        for nm, p, grp in zip(names, images, groups)
    }
    return DatasetOutput(meta=meta, views=views, intrinsics_from=intrinsics_from)


def _log_cameras(folder: Path, groups: list[str], exifs: list[CameraExif | None]) -> None:
    """One line: the camera groups, their view counts and focal priors (at most 6 shown)."""
    members: dict[str, list[int]] = {}
    for i, grp in enumerate(groups):
        members.setdefault(grp, []).append(i)
    shown = []
    for grp, idx in list(members.items())[:6]:
        exif = exifs[idx[0]]
        prior = None if exif is None else exif_focal_px(exif)
        how = (
            "no EXIF focal: sfm.focal_factor x the long side to start"
            if prior is None
            else f"EXIF focal prior {prior[0]:.1f} px "
            + ("(35 mm equivalent)" if prior[1] == "35mm" else "(focal plane resolution)")
        )
        shown.append(f"{grp!r}: {len(idx)} view(s), {how}")
    more = f"; and {len(members) - 6} more" if len(members) > 6 else ""
    log.info("%s: %d camera(s): %s%s", folder, len(members), "; ".join(shown), more)
