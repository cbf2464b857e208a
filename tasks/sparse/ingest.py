"""``ingest``: decode and validate every image once, one task per image.

Reads: the dataset's views (image files, or rendered views of the built-in scene) and its
:class:`~tasks.core.artifacts.DatasetMeta`.  Writes: one
:class:`~tasks.core.artifacts.ImageArtifact` per view (``ingest.image[<view>]``, reads
``max_size``), and ``ingest.summary`` (reads ``min_images``), the dataset metadata completed
with the image sizes (and intrinsics scaled when images were downscaled) that every later
stage reads.

Results hold no paths: an image's key is its file's content hash, so the same bytes in
another folder are the same result, and ``ImageArtifact.source`` only says ``"file"`` or
``"render"``; a problem is stored without the file name.  Messages that name files come from
the plan (the tasks' ``describes``) and the warnings logged while a file is decoded.

An unreadable file (empty, truncated or not an image) is skipped with a warning naming it
and the problem; fewer than ``min_images`` usable images, or images of different sizes in
one camera group (the dataset's groups, ``DatasetMeta.camera_group``), stop the run with a
message naming the views.  Decoding is Pillow's (it detects
truncated JPEGs, which OpenCV decodes silently into grey); the EXIF orientation flag is
deliberately ignored, as COLMAP does, so that pixels match a given calibration.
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
VERSION = {"image": "1", "summary": "1"}


@dataclass
class IngestConfig:
    impl: str = "tasks.sparse.ingest:plan_ingest"
    max_size: Any = None
    """Downscale images whose long side exceeds this many pixels (intrinsics follow); null: keep."""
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


@task("ingest.image", version=VERSION["image"], reads=("max_size",))
def ingest_file(params, path: str) -> ImageArtifact:
    """Decode one image file; an unusable file gives ``ok=False`` with the problem.

    ``params``: ``name`` (the view) and ``max_size``.  The warning names the file; the stored
    problem does not (the result is the file's content, wherever it lies).
    """
    try:
        rgb = decode_image(path)
    except InputError as exc:
        log.warning("skipping %s", exc)
        return ImageArtifact(
            name=params["name"],
            source="file",
            ok=False,
            problem=str(exc).removeprefix(f"{Path(path)}: "),
        )
    rgb, scale = _downscale(rgb, params["max_size"])
    return ImageArtifact(name=params["name"], source="file", ok=True, rgb=rgb, scale=scale)


@task("ingest.image", version=VERSION["image"], reads=("max_size",))
def ingest_render(params, view) -> ImageArtifact:
    """Take the colour image of a rendered view of the built-in scene."""
    rgb, scale = _downscale(np.ascontiguousarray(view.rgb, dtype=np.uint8), params["max_size"])
    return ImageArtifact(name=params["name"], source="render", ok=True, rgb=rgb, scale=scale)


@task("ingest.summary", version=VERSION["summary"], reads=("min_images",))
def summarize(params, meta: DatasetMeta, images: list[ImageArtifact]) -> DatasetMeta:
    """Validate the image set as a whole and complete the metadata with sizes.

    Raises InputError naming the views when fewer than ``min_images`` are usable or when one
    camera group (``meta.camera_group``) mixes image sizes.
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
    by_group: dict[str, dict[tuple, list[str]]] = {}
    for i in usable:
        im = images[i]
        by_group.setdefault(meta.camera_group[i], {}).setdefault(im.size, []).append(shown[im.name])
    for group, sizes in by_group.items():
        if len(sizes) > 1:
            common = max(sizes, key=lambda s: len(sizes[s]))
            odd = [(s, views) for s, views in sizes.items() if s != common]
            (w, h), views = odd[0]
            raise InputError(
                f"images of different sizes in camera group {group!r}: {len(sizes[common])} are "
                f"{common[0]}x{common[1]} (e.g. {sizes[common][0]}) but {views[0]} is {w}x{h}. "
                "Resize them, or set dataset.camera_mode=per_image to give each its own camera."
            )
    keep = usable
    K = np.array(meta.K, dtype=np.float64)
    for i in keep:
        s = images[i].scale
        if s != 1.0 and np.isfinite(K[i]).all():
            # pixel centres: u' + 0.5 = s (u + 0.5)
            K[i, :2, :2] *= s
            K[i, :2, 2] = s * (K[i, :2, 2] + 0.5) - 0.5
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
            {n: {"params": {"name": n}, "files": {"path": v.path}} for n, v in files.items()},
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
        params={"file_names": {n: Path(v.path).name for n, v in files.items()}},
        inputs={"meta": ds.meta, "images": list(images.values())},
        exports=export_summary,
        describes=f"{len(images)} images ({where})",
    )
    return IngestOutput(images=images, meta=summary)
