"""``ingest``: decode and validate every image once, one task per image.

Reads: the dataset's views (image files, or rendered views of the built-in scene) and its
:class:`~tasks.core.artifacts.DatasetMeta`.  Writes: one
:class:`~tasks.core.artifacts.ImageArtifact` per view (``ingest.image[<view>]``, reads
``max_size`` and ``max_pixels``), and ``ingest.summary`` (reads ``min_images``), the dataset
metadata completed with the image sizes (and intrinsics scaled when images were downscaled)
that every later stage reads.

Results hold no paths: an image's key is its file's content hash, so the same bytes in
another folder are the same result, and ``ImageArtifact.source`` only says ``"file"`` or
``"render"``; a problem is stored without the file name.  Messages that name files come from
the plan (the tasks' ``describes``, the file names the planner passes) and the warnings
logged while a file is decoded.

An unusable file is skipped with a warning naming it and the problem: empty, truncated or
not an image, or larger than ``max_pixels`` (read from the header, before any pixel is
decoded: a decompression bomb, a PNG claiming 100000 x 100000 pixels, is never decoded; the
default, 250 Mpx, is above every camera's photos, 200 Mpx phone modes and 150 Mpx medium
format included).  A broken link among the photos is skipped when the folder is listed
(:func:`tasks.io.images.list_images`).  The run stops with a message naming the views
when fewer than ``min_images`` images are usable, when an image is smaller than
:data:`MIN_IMAGE_SIDE` pixels on its short side (SIFT finds next to nothing there: a run
would end with an empty model), when images of one camera group (``DatasetMeta.camera_group``)
differ in size, or when the given intrinsics put the principal point outside the image
(``K.txt`` for another image size, typically).

Decoding is Pillow's (it detects truncated JPEGs, which OpenCV decodes silently into grey).
EXIF orientation: photos without calibration are turned upright as their EXIF orientation
tag says (``ImageOps.exif_transpose``), so a portrait phone photo is a portrait image and
its upright size is the one the camera groups and the size check see (in the folder
dataset's default ``camera_mode=exif`` portrait and landscape photos of one camera are two
camera groups; in ``single`` mode they are refused, with a message naming the other
modes).  Where the dataset gives calibration (``K.txt``, ``*_par.txt``, a COLMAP model;
the RGB-D and stereo datasets always do) the pixels stay as stored, with a warning naming
each file whose tag is not applied: a calibration is measured on a pixel grid, and COLMAP,
whose ``cameras.txt`` these often are, never rotates pixels (it reads the tag only to
orient its features, so that one camera model serves every orientation).  The dataset says
which (``ViewInput.exif_orientation``).
"""

from __future__ import annotations

import dataclasses
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.taskdef import task
from tasks.core.artifacts import DatasetMeta, ImageArtifact, InputError
from tasks.core.image import decode_image
from tasks.core.outputs import IngestOutput

log = logging.getLogger(__name__)
# image 2: EXIF orientation applied (files without calibration), max_pixels;
# summary 2: minimum image side, principal point inside the image
VERSION = {"image": "2", "summary": "2"}

# Pixels on an image's short side below which it is refused: the floor of inputs that
# cannot be meant (thumbnails, icons).  SIFT's descriptor windows at its finest scales are
# some 10-20 px across and features within about that of the border are dropped: with the
# default sfm values a random texture gives 12 features at 20 x 20, 40 at 32 x 32 and 160
# at 64 x 64, where SfM wants 100 inliers for its first pair (a run that registers too few
# views is stopped by sfm).  The smallest images the project's tests ingest are 64 x 48.
MIN_IMAGE_SIDE = 32


@dataclass
class IngestConfig:
    impl: str = "tasks.sparse.ingest:plan_ingest"
    max_size: Any = None
    """Downscale images whose long side exceeds this many pixels (intrinsics follow); null: keep."""
    max_pixels: int = 250_000_000
    """Skip (with a warning) an image of more pixels than this, before decoding it."""
    min_images: int = 3
    """Fewer usable images than this stops the run."""


CONFIGS = {("ingest", "default"): IngestConfig}


def _downscale(rgb: np.ndarray, max_size) -> tuple[np.ndarray, float]:
    if not max_size or max(rgb.shape[:2]) <= int(max_size):
        return rgb, 1.0
    import cv2

    scale = int(max_size) / max(rgb.shape[:2])
    w = max(1, round(rgb.shape[1] * scale))
    h = max(1, round(rgb.shape[0] * scale))
    out = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    return out, w / rgb.shape[1]


def _unusable(name: str, source: str, problem: str) -> ImageArtifact:
    return ImageArtifact(name=name, source=source, ok=False, problem=problem)


@task("ingest.image", version=VERSION["image"], reads=("max_size", "max_pixels"))
def ingest_file(params, path: str) -> ImageArtifact:
    """Decode one image file; an unusable file gives ``ok=False`` with the problem.

    ``params``: ``name`` (the view), ``exif_orientation`` (turn the pixels upright by the
    file's EXIF tag: the dataset's ``ViewInput.exif_orientation``), ``max_size`` and
    ``max_pixels``.  The warning names the file; the stored problem does not (the result is
    the file's content, wherever it lies).
    """
    try:
        rgb = decode_image(
            path, exif_orientation=params["exif_orientation"], max_pixels=params["max_pixels"]
        )
    except InputError as exc:
        log.warning("skipping %s", exc)
        return _unusable(params["name"], "file", str(exc).removeprefix(f"{Path(path)}: "))
    rgb, scale = _downscale(rgb, params["max_size"])
    return ImageArtifact(name=params["name"], source="file", ok=True, rgb=rgb, scale=scale)


@task("ingest.image", version=VERSION["image"], reads=("max_size", "max_pixels"))
def ingest_render(params, view) -> ImageArtifact:
    """Take the colour image of a rendered view of the built-in scene (``max_pixels`` holds
    for it as for a file: a larger render is skipped with a warning)."""
    h, w = np.shape(view.rgb)[:2]
    if w * h > int(params["max_pixels"]):
        problem = f"image too large: {w}x{h} is more than ingest.max_pixels={params['max_pixels']}"
        log.warning("skipping rendered view %s: %s", params["name"], problem)
        return _unusable(params["name"], "render", problem)
    rgb, scale = _downscale(np.ascontiguousarray(view.rgb, dtype=np.uint8), params["max_size"])
    return ImageArtifact(name=params["name"], source="render", ok=True, rgb=rgb, scale=scale)


def _check_image_sides(images: list[ImageArtifact], usable: list[int], shown: dict) -> None:
    """InputError naming the usable images whose short side is below MIN_IMAGE_SIDE."""
    small = [images[i] for i in usable if min(images[i].size) < MIN_IMAGE_SIDE]
    if not small:
        return
    listed = ", ".join(f"{shown[im.name]} is {im.size[0]}x{im.size[1]}" for im in small[:5])
    more = f" and {len(small) - 5} more" if len(small) > 5 else ""
    raise InputError(
        f"{len(small)} image(s) too small to reconstruct from: {listed}{more}; an image "
        f"needs at least {MIN_IMAGE_SIDE} pixels on its short side for features to be found "
        "(thumbnails or icons? use the full-size photos; ingest.max_size well above that)"
    )


def _check_sizes(group: str, sizes: dict[tuple, list[str]], intrinsics_from: str = "") -> None:
    """InputError when one camera group mixes image sizes (``sizes``: (w, h) -> views).

    Without a given calibration only ``dataset.camera_mode=single`` puts photos of several
    sizes in one group (the default, exif, has the size in its key): the message names the
    modes that give each size its own camera.  With one (``intrinsics_from``, the file), the
    images must be those it was measured on."""
    if len(sizes) <= 1:
        return
    common = max(sizes, key=lambda s: len(sizes[s]))
    odd = [(s, views) for s, views in sizes.items() if s != common]
    (w, h), views = odd[0]
    modes = (
        "set dataset.camera_mode=exif (the default: one camera per EXIF make, model, focal "
        "length and image size) or dataset.camera_mode=per_image (one camera per image)"
    )
    if intrinsics_from:
        # per_image would not help: each view would get the K of another size
        hint = (
            f" {intrinsics_from} gives them one camera, measured on one image size: use the "
            "images it was measured on, or set dataset.calibration=null and dataset.poses=null "
            "to do without it (one camera per EXIF make, model, focal length and size)."
        )
    elif (h, w) == common:
        hint = (
            " They are one size turned by 90 degrees (portrait and landscape photos, turned "
            f"upright by their EXIF orientation?): {modes}."
        )
    else:
        hint = f" Resize them, or {modes}."
    raise InputError(
        f"images of different sizes in camera group {group!r}: {len(sizes[common])} are "
        f"{common[0]}x{common[1]} (e.g. {sizes[common][0]}) but {views[0]} is {w}x{h}.{hint}"
    )


def _check_principal_points(
    given: np.ndarray, K: np.ndarray, images: list[ImageArtifact], keep: list[int], shown, source
) -> None:
    """InputError naming the intrinsics' file when a known principal point lies outside its
    image.  Pixel centres are integers (:mod:`tasks.core.geometry`), so a W x H image spans
    [-0.5, W - 0.5] x [-0.5, H - 0.5].  ``given``: (N, 3, 3) the dataset's K (the file's
    pixels); ``K``: the same scaled to the ingested images (``ingest.max_size``);
    ``source``: the file the intrinsics come from, or "" (named generically)."""
    for i in keep:
        if not np.isfinite(K[i]).all():
            continue
        im = images[i]
        w, h = im.size
        cx, cy = float(K[i, 0, 2]), float(K[i, 1, 2])
        if -0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5:
            continue
        scaled = (
            "" if im.scale == 1.0 else f" as ingested (downscaled: it scales to ({cx:g}, {cy:g}))"
        )
        raise InputError(
            f"{source or 'the dataset intrinsics'}: principal point "
            f"({given[i, 0, 2]:g}, {given[i, 1, 2]:g}) lies outside the image {shown[im.name]}, "
            f"which is {w}x{h} pixels{scaled}: the intrinsics are for another image size "
            "(measured on the full-resolution photos?). Scale K to these images, or use the "
            "images it was measured on."
        )


@task("ingest.summary", version=VERSION["summary"], reads=("min_images",))
def summarize(params, meta: DatasetMeta, images: list[ImageArtifact]) -> DatasetMeta:
    """Validate the image set as a whole and complete the metadata with sizes.

    ``params``: ``min_images``, ``file_names`` (view -> file name, for messages) and
    ``intrinsics_from`` (the file name the known K comes from, or "").  Raises InputError
    naming the views when fewer than ``min_images`` are usable, when an image's short side is
    below :data:`MIN_IMAGE_SIDE` pixels, when one camera group (``meta.camera_group``) mixes
    image sizes, or naming the intrinsics' file when a known principal point lies outside
    its image.
    """
    if [im.name for im in images] != list(meta.names):
        raise InputError("ingest: images and dataset names disagree (internal planning error)")
    # messages name a view by its file name (no folder: the result is the files' content)
    shown = {im.name: params["file_names"].get(im.name) or im.name for im in images}
    skipped = [
        {"name": im.name, "file": shown[im.name], "source": im.source, "problem": im.problem}
        for im in images
        if not im.ok
    ]
    usable = [i for i, im in enumerate(images) if im.ok]
    if len(usable) < params["min_images"]:
        why = "; ".join(f"{s['file']}: {s['problem']}" for s in skipped[:5])
        raise InputError(
            f"{meta.source}: only {len(usable)} usable image(s), at least {params['min_images']}"
            f" are needed" + (f" (skipped: {why})" if why else "")
        )
    _check_image_sides(images, usable, shown)
    by_group: dict[str, dict[tuple, list[str]]] = {}
    for i in usable:
        im = images[i]
        by_group.setdefault(meta.camera_group[i], {}).setdefault(im.size, []).append(shown[im.name])
    for group, sizes in by_group.items():
        _check_sizes(group, sizes, params["intrinsics_from"])
    keep = usable
    K = np.array(meta.K, dtype=np.float64)
    for i in keep:
        s = images[i].scale
        if s != 1.0 and np.isfinite(K[i]).all():
            # pixel centres: u' + 0.5 = s (u + 0.5)
            K[i, :2, :2] *= s
            K[i, :2, 2] = s * (K[i, :2, 2] + 0.5) - 0.5
    if len(K):
        given = np.asarray(meta.K, dtype=np.float64)
        _check_principal_points(given, K, images, keep, shown, params["intrinsics_from"])
    # A plain DatasetMeta: subclasses (the built-in scene) carry render data nobody needs here.
    base = DatasetMeta(**{f.name: getattr(meta, f.name) for f in dataclasses.fields(DatasetMeta)})
    out = dataclasses.replace(
        base,
        names=[meta.names[i] for i in keep],
        width=[images[i].size[0] for i in keep],
        height=[images[i].size[1] for i in keep],
        camera_group=[meta.camera_group[i] for i in keep],
        K=K[keep] if len(K) else K,
        cam_from_world=meta.cam_from_world[keep]
        if len(meta.cam_from_world)
        else meta.cam_from_world,
        skipped=list(meta.skipped) + skipped,
    )
    return out


def export_summary(meta: DatasetMeta, run_dir: Path) -> dict:
    for s in meta.skipped:
        log.warning("skipped %s: %s", s.get("file", s["name"]), s["problem"])
    return {}


def _where(paths: list[str]) -> str:
    """The folder the image files are in, for messages (their common folder)."""
    if not paths:
        return "rendered views"
    try:
        return os.path.commonpath([str(Path(p).parent) for p in paths])
    except ValueError:  # different drives
        return str(Path(paths[0]).parent)


def plan_ingest(cfg: dict, g) -> IngestOutput:
    """One ``ingest.image`` task per view (a file or a render), then ``ingest.summary``."""
    ds = g.stage("dataset")
    files = {n: v for n, v in ds.views.items() if v.path is not None}
    renders = {n: v for n, v in ds.views.items() if v.path is None}
    missing = [n for n, v in renders.items() if v.render is None]
    if missing:
        raise InputError(f"dataset views {missing[:3]} have neither an image file nor a render")
    nodes = {
        **g.map(
            ingest_file,
            {
                n: {
                    "params": {"name": n, "exif_orientation": v.exif_orientation},
                    "files": {"path": v.path},
                }
                for n, v in files.items()
            },
        ),
        **g.map(
            ingest_render,
            {
                n: {
                    "params": {"name": n},
                    "inputs": {"view": v.render},
                    "describes": f"rendered view {n}",
                }
                for n, v in renders.items()
            },
        ),
    }
    images = {n: nodes[n] for n in ds.views}  # dataset order
    where = _where([v.path for v in files.values()])
    summary = g.task(
        summarize,
        params={
            "file_names": {n: Path(v.path).name for n, v in files.items()},
            "intrinsics_from": ds.intrinsics_from,
        },
        inputs={"meta": ds.meta, "images": list(images.values())},
        exports=export_summary,
        describes=f"{len(images)} images ({where})",
    )
    return IngestOutput(images=images, meta=summary)
