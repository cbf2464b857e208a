"""``ingest``: decode and validate every image once, one task per image.

Reads: the dataset's views (image files, or rendered views of the built-in scene) and its
:class:`~tasks.artifacts.DatasetMeta`.  Writes: one :class:`~tasks.artifacts.ImageArtifact`
per view (``ingest.image``), and ``ingest.summary``, the dataset metadata completed with the
image sizes (and intrinsics scaled when images were downscaled) that every later stage reads.

An unreadable file (empty, truncated or not an image) is skipped with a warning naming it
and the problem; fewer than 3 usable images, or images of different sizes in one camera
group, stop the run with a message naming the files.  Decoding is Pillow's (it detects
truncated JPEGs, which OpenCV decodes silently into grey); the EXIF orientation flag is
deliberately ignored, as COLMAP does, so that pixels match a given calibration.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tasks.artifacts import DatasetMeta, ImageArtifact, InputError

log = logging.getLogger(__name__)
VERSION = {"image": "1", "summary": "1"}


@dataclass
class IngestConfig:
    impl: str = "tasks.ingest:plan_ingest"
    max_size: Any = None
    """Downscale images whose long side exceeds this many pixels (intrinsics follow); null: keep."""
    min_images: int = 3
    """Fewer usable images than this stops the run."""


CONFIGS = {("ingest", "default"): IngestConfig}


def decode_image(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB pixels of an image file; InputError naming the file otherwise."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from exc
    if size == 0:
        raise InputError(f"{path}: empty file (0 bytes)")
    try:
        with Image.open(path) as im:
            im.load()  # raises on truncated data
            if im.mode in ("I;16", "I;16B", "I", "F"):
                arr = np.asarray(im, dtype=np.float64)
                top = arr.max() or 1.0
                arr = np.clip(arr / top * 255.0 + 0.5, 0, 255).astype(np.uint8)
                return np.repeat(arr[:, :, None], 3, axis=2)
            return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()
    except UnidentifiedImageError as exc:
        raise InputError(f"{path}: not a decodable image (unknown or corrupt format)") from exc
    except (OSError, SyntaxError, ValueError) as exc:
        raise InputError(f"{path}: corrupt image ({exc})") from exc


def _downscale(rgb: np.ndarray, max_size) -> tuple[np.ndarray, float]:
    if not max_size or max(rgb.shape[:2]) <= int(max_size):
        return rgb, 1.0
    import cv2

    scale = int(max_size) / max(rgb.shape[:2])
    w = max(1, round(rgb.shape[1] * scale))
    h = max(1, round(rgb.shape[0] * scale))
    out = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    return out, w / rgb.shape[1]


def ingest_file(params: dict, path: str) -> ImageArtifact:
    """Decode one image file; an unusable file gives ``ok=False`` with the problem."""
    try:
        rgb = decode_image(path)
    except InputError as exc:
        log.warning("skipping %s", exc)
        return ImageArtifact(
            name=params["name"],
            source=path,
            ok=False,
            problem=str(exc),
            camera_group=params["camera_group"],
        )
    rgb, scale = _downscale(rgb, params.get("max_size"))
    return ImageArtifact(
        name=params["name"],
        source=path,
        ok=True,
        rgb=rgb,
        camera_group=params["camera_group"],
        scale=scale,
    )


def ingest_render(params: dict, view) -> ImageArtifact:
    """Take the colour image of a rendered view of the built-in scene."""
    rgb, scale = _downscale(np.ascontiguousarray(view.rgb, dtype=np.uint8), params.get("max_size"))
    return ImageArtifact(
        name=params["name"],
        source=f"render:{params['name']}",
        ok=True,
        rgb=rgb,
        camera_group=params["camera_group"],
        scale=scale,
    )


def summarize(params: dict, meta: DatasetMeta, images: list[ImageArtifact]) -> DatasetMeta:
    """Validate the image set as a whole and complete the metadata with sizes.

    Raises InputError when fewer than ``min_images`` are usable or when one camera group
    mixes image sizes.
    """
    if [im.name for im in images] != list(meta.names):
        raise InputError("ingest: images and dataset names disagree (internal planning error)")
    skipped = [
        {"name": im.name, "source": im.source, "problem": im.problem} for im in images if not im.ok
    ]
    usable = [im for im in images if im.ok]
    if len(usable) < params["min_images"]:
        why = "; ".join(s["problem"] for s in skipped[:5])
        raise InputError(
            f"{meta.source}: only {len(usable)} usable image(s), at least {params['min_images']}"
            f" are needed" + (f" (skipped: {why})" if why else "")
        )
    by_group: dict[str, dict[tuple, list[str]]] = {}
    for im in usable:
        by_group.setdefault(im.camera_group, {}).setdefault(im.size, []).append(im.source)
    for group, sizes in by_group.items():
        if len(sizes) > 1:
            common = max(sizes, key=lambda s: len(sizes[s]))
            odd = [(s, files) for s, files in sizes.items() if s != common]
            (w, h), files = odd[0]
            raise InputError(
                f"images of different sizes in camera group {group!r}: {len(sizes[common])} are "
                f"{common[0]}x{common[1]} (e.g. {sizes[common][0]}) but {files[0]} is {w}x{h}. "
                "Resize them, or set dataset.camera_mode=per_image to give each its own camera."
            )
    keep = [i for i, im in enumerate(images) if im.ok]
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
        log.warning("skipped %s: %s", s["source"], s["problem"])
    return {}


def plan_ingest(cfg: dict, g) -> dict:
    ds = g.stage("dataset")
    images = []
    for view in ds["views"]:
        params = {
            "name": view["name"],
            "camera_group": view["camera_group"],
            "max_size": cfg.get("max_size"),
        }
        if "path" in view:
            node = g.task(
                ingest_file,
                name="ingest.image",
                version=VERSION["image"],
                params=params,
                files={"path": view["path"]},
                label=f"ingest.image[{view['name']}]",
            )
        else:
            node = g.task(
                ingest_render,
                name="ingest.image",
                version=VERSION["image"],
                params=params,
                inputs={"view": view["node"]},
                label=f"ingest.image[{view['name']}]",
                describes=f"rendered view {view['name']}",
            )
        images.append(node)
    summary = g.task(
        summarize,
        name="ingest.summary",
        version=VERSION["summary"],
        params={"min_images": cfg["min_images"]},
        inputs={"meta": ds["meta"], "images": images},
        exports=export_summary,
        describes=f"{len(images)} images",
    )
    return {"images": images, "meta": summary}
