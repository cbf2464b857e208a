"""``dataset=stereo``: a folder of rectified stereo pairs, with optional calibration and GT.

Reads ``dataset.path`` in one of two layouts (``dataset.layout``; ``auto``: ``folders`` when
``left/`` and ``right/`` exist, else ``middlebury``):

* ``middlebury``: one sub-folder per pair (or the folder itself is one pair), Middlebury
  2001 / 2003 file names (:data:`tasks.stereo.MIDDLEBURY_LAYOUTS`: ``im2.png`` / ``im6.png``
  with ``disp2.pgm`` (8 per px) or ``disp2.png`` (4 per px), tsukuba's ``im3.png`` /
  ``im4.png`` with ``disp3.pgm`` (16 per px); 0: unknown), e.g.
  ``../shared/data/middlebury_stereo``; the pair's name is the sub-folder's;
* ``folders``: ``left/NAME.<ext>`` and ``right/NAME.<ext>`` (same stem; png, jpg, ppm, pgm,
  bmp, tif), optional ground truth ``disparity/NAME.png|pgm`` (stored value /
  ``disparity_scale`` px, 0 unknown) or ``disparity/NAME.npy`` (float px, NaN or <= 0
  unknown).

Calibration, in either layout: a ``stereo.json`` beside the pairs (``dataset.calibration``;
``auto``: ``stereo.json`` in the folder), e.g.
``{"focal_px": 525, "baseline_m": 0.1, "cx": 319.5, "cy": 239.5, "disparity_scale": 256,
"pairs": {"NAME": {"baseline_m": 0.12}}}`` (``fy`` optional, = ``focal_px``; ``cx``, ``cy``
in our pixel convention, default the image centre; ``pairs`` overrides per pair), or the
same keys as dataset options (``dataset.focal_px=...``) for what the file does not give.
Without a focal length and a baseline (the Middlebury 2001 / 2003 pairs publish none) a pair
has disparity only.

Writes
    * ``dataset.stereo_pair[<name>]``: a :class:`StereoPair`, the decoded left / right images
      (one size), K (NaN unknown), baseline and the ground-truth disparity of the left view;
      its key covers the files' contents;
    * ``dataset.stereo``: the :class:`~tasks.artifacts.DatasetMeta` (one view per pair, each
      its own camera group; no poses), its key covering ``stereo.json``'s content;
    * ``views``: the left images, decoded again by ``ingest`` (the pipeline's usual image
      checks); ``stereo=sgbm`` runs on ``stereo_pairs``.  SfM has nothing to do here (pairs of
      different scenes): drop it, ``python -m pipeline dataset=stereo dataset.path=DIR ~sfm
      stereo=sgbm``; a single pair needs ``ingest.min_images=1``.

Bad input raises :class:`~tasks.artifacts.InputError` naming the file: a missing right image,
a pair of different sizes, a non-positive baseline or focal length, unreadable images or
ground truth, ground truth of another size.  Hand-written (numpy, Pillow headers; decoding by
:mod:`tasks.ingest` / :mod:`tasks.stereo`).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tasks._config import schema
from tasks.artifacts import Artifact, DatasetMeta, InputError
from tasks.dataset import find_file

log = logging.getLogger(__name__)
VERSION = {"pair": "1", "meta": "1"}

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")
GT_EXTENSIONS = (".png", ".pgm", ".npy")
CALIBRATION_KEYS = ("focal_px", "fy", "cx", "cy", "baseline_m", "disparity_scale")

DEFAULT_PARAMS: dict = {
    "path": None,  # str: the folder of pairs (required)
    "layout": "auto",  # auto | middlebury (a sub-folder per pair) | folders (left/, right/)
    "calibration": "auto",  # stereo.json; auto: stereo.json in the folder; null: none
    "focal_px": None,  # focal length (px) where stereo.json gives none; null: unknown
    "baseline_m": None,  # baseline (m, > 0) where stereo.json gives none; null: unknown
    "cx": None,  # principal point (our convention) where stereo.json gives none; null: centre
    "cy": None,
    "disparity_scale": 1.0,  # folders layout: stored GT value per pixel of disparity
    "pairs": None,  # [names]: use only these pairs; null: all
}

StereoDatasetConfig = schema(
    "StereoDatasetConfig", "tasks.dataset_stereo:plan_stereo", DEFAULT_PARAMS
)
CONFIGS = {("dataset", "stereo"): StereoDatasetConfig}


def _empty(*shape, dtype=np.float64):
    return field(default_factory=lambda: np.zeros(shape, dtype=dtype))


@dataclass
class StereoPair(Artifact):
    """One rectified pair: a scene point at left column u is at right column u - d (d >= 0)."""

    name: str
    left_source: str  # file paths
    right_source: str
    left: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)  # (H, W, 3) uint8 RGB
    right: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)  # (H, W, 3) uint8 RGB, same size
    K: np.ndarray = _empty(3, 3)  # (3, 3) left camera (our convention), NaN when unknown
    baseline_m: float = float("nan")  # metres, NaN when unknown
    cam_from_world: np.ndarray = _empty(3, 4)  # (3, 4) left camera, NaN (no poses)
    gt_disparity_px: np.ndarray = _empty(0, 0, dtype=np.float32)  # (H, W) NaN unknown; (0, 0)
    gt_source: str = ""  # ground-truth file, "" when none


# ------------------------------------------------------------------------------ calibration


def read_calibration(path: str | Path) -> dict:
    """``stereo.json`` -> ``{"default": {key: value}, "pairs": {name: {key: value}}}``."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable JSON file ({exc})") from exc
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object with focal_px, baseline_m, ...")
    pairs = data.get("pairs") or {}
    if not isinstance(pairs, dict) or not all(isinstance(v, dict) for v in pairs.values()):
        raise InputError(f"{path}: 'pairs' must map pair names to objects")
    unknown = sorted(set(data) - set(CALIBRATION_KEYS) - {"pairs"})
    unknown += sorted({k for v in pairs.values() for k in v} - set(CALIBRATION_KEYS))
    if unknown:
        raise InputError(f"{path}: unknown keys {unknown}; known: {list(CALIBRATION_KEYS)}")
    default = {k: data[k] for k in CALIBRATION_KEYS if k in data}
    return {"default": default, "pairs": pairs}


def pair_calibration(
    name: str, width: int, height: int, calib: dict | None, cfg: dict, where: str
) -> tuple[np.ndarray, float, float]:
    """``(K (3, 3) or NaN, baseline_m or NaN, disparity_scale)`` of one pair.

    stereo.json's per-pair values, then its defaults, then the dataset options; InputError
    naming ``where`` (the file or the option) for a non-positive or non-numeric value.
    """
    values: dict = {}
    for k in CALIBRATION_KEYS:
        if cfg.get(k) is not None:
            values[k] = (cfg[k], f"dataset.{k}")
    if calib is not None:
        for k, v in calib["default"].items():
            values[k] = (v, where)
        for k, v in calib["pairs"].get(name, {}).items():
            values[k] = (v, f"{where} (pair {name})")

    def number(key, positive=True):
        if key not in values or values[key][0] is None:
            return None
        v, src = values[key]
        try:
            x = float(v)
        except (TypeError, ValueError):
            raise InputError(f"{src}: {key}={v!r} is not a number") from None
        if not math.isfinite(x) or (positive and x <= 0):
            unit = " (metres)" if key == "baseline_m" else ""
            raise InputError(f"{src}: {key}={v!r} must be > 0{unit} (pair {name})")
        return x

    f = number("focal_px")
    fy = number("fy") or f
    b = number("baseline_m")
    cx, cy = number("cx", False), number("cy", False)
    scale = number("disparity_scale") or 1.0
    K = np.full((3, 3), np.nan)
    if f is not None:
        K = np.array(
            [
                [f, 0.0, (width - 1) / 2 if cx is None else cx],
                [0.0, fy, (height - 1) / 2 if cy is None else cy],
                [0.0, 0.0, 1.0],
            ]
        )
    return K, (float("nan") if b is None else b), scale


# ------------------------------------------------------------------------------ listing


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.size
    except (UnidentifiedImageError, OSError) as exc:
        raise InputError(f"{path}: not a decodable image ({exc})") from exc


def _with_stem(folder: Path, stem: str, extensions) -> Path | None:
    for ext in extensions:
        for cand in (folder / f"{stem}{ext}", folder / f"{stem}{ext.upper()}"):
            if cand.is_file():
                return cand
    return None


def list_pairs(folder: Path, layout: str) -> list[dict]:
    """``[{"name", "left", "right", "gt", "gt_scale"}]`` (paths; gt None when absent)."""
    from tasks.stereo import find_middlebury_files

    if layout == "auto":
        layout = (
            "folders"
            if (folder / "left").is_dir() and (folder / "right").is_dir()
            else ("middlebury")
        )
    if layout == "folders":
        ldir, rdir, gdir = folder / "left", folder / "right", folder / "disparity"
        for d in (ldir, rdir):
            if not d.is_dir():
                raise InputError(f"{d}: folder missing (layout 'folders': left/ and right/)")
        lefts = sorted(
            p for p in ldir.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS
        )
        out = []
        for lp in lefts:
            rp = _with_stem(rdir, lp.stem, IMAGE_EXTENSIONS)
            if rp is None:
                raise InputError(f"{rdir / lp.name}: right image missing for left image {lp}")
            gp = _with_stem(gdir, lp.stem, GT_EXTENSIONS) if gdir.is_dir() else None
            out.append({"name": lp.stem, "left": lp, "right": rp, "gt": gp, "gt_scale": None})
        return out
    if layout != "middlebury":
        raise InputError(f"dataset.layout={layout!r}: use auto, middlebury or folders")
    try:  # the folder itself is one pair
        lp, rp, gp, scale = find_middlebury_files(folder)
        return [{"name": folder.name, "left": lp, "right": rp, "gt": gp, "gt_scale": scale}]
    except InputError as exc:
        if "right image missing" in str(exc):
            raise
    out = []
    for sub in sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")):
        try:
            lp, rp, gp, scale = find_middlebury_files(sub)
        except InputError as exc:
            if "right image missing" in str(exc):
                raise
            log.warning("dataset=stereo: skipping %s: %s", sub, exc)
            continue
        out.append({"name": sub.name, "left": lp, "right": rp, "gt": gp, "gt_scale": scale})
    return out


# ------------------------------------------------------------------------------ tasks


def read_pair_task(params: dict, left: str, right: str, gt: str | None = None) -> StereoPair:
    """Task ``dataset.stereo_pair``: decode and check one pair (params: name, K, baseline...)."""
    from tasks.stereo import read_gt_disparity, read_stereo_pair

    lim, rim = read_stereo_pair(left, right)
    gt_disp = np.zeros((0, 0), np.float32)
    if gt is not None:
        gt_disp = read_gt_disparity(gt, float(params["gt_scale"]))
        if gt_disp.shape != lim.shape[:2]:
            raise InputError(
                f"{gt}: ground truth is {gt_disp.shape[1]}x{gt_disp.shape[0]} but {left} is "
                f"{lim.shape[1]}x{lim.shape[0]}"
            )
    K = params.get("K")
    b = params.get("baseline_m")
    return StereoPair(
        name=params["name"],
        left_source=str(left),
        right_source=str(right),
        left=lim,
        right=rim,
        K=np.full((3, 3), np.nan) if K is None else np.asarray(K, np.float64),
        baseline_m=float("nan") if b is None else float(b),
        cam_from_world=np.full((3, 4), np.nan),
        gt_disparity_px=gt_disp,
        gt_source=str(gt) if gt is not None else "",
    )


def _meta_task(params: dict, **files) -> DatasetMeta:
    n = len(params["names"])
    K = np.full((n, 3, 3), np.nan)
    for i, k in enumerate(params["K"]):
        if k is not None:
            K[i] = np.asarray(k, np.float64)
    return DatasetMeta(
        names=list(params["names"]),
        width=list(params["width"]),
        height=list(params["height"]),
        camera_group=list(params["names"]),  # every pair is its own camera
        K=K,
        cam_from_world=np.full((n, 3, 4), np.nan),
        calibration_fixed=bool(np.isfinite(K).all()) if n else False,
        poses_known=False,
        metric=False,
        source=params["folder"],
    )


# ------------------------------------------------------------------------------ planner


def plan_stereo(cfg: dict, g) -> dict:
    """One ``dataset.stereo_pair`` task per pair, one ``dataset.stereo`` metadata task.

    Returns ``{"meta", "views" (the left images, for ingest), "stereo_pairs"}``.
    """
    if not cfg.get("path"):
        raise InputError("dataset.path is not set: give the folder of stereo pairs")
    folder = Path(cfg["path"]).expanduser().resolve()
    if not folder.is_dir():
        raise InputError(f"dataset.path={folder}: no such folder")
    pairs = list_pairs(folder, str(cfg.get("layout") or "auto"))
    if cfg.get("pairs"):
        wanted = [str(n) for n in cfg["pairs"]]
        missing = sorted(set(wanted) - {p["name"] for p in pairs})
        if missing:
            raise InputError(f"dataset.pairs: {missing} not found in {folder}")
        pairs = [p for p in pairs if p["name"] in wanted]
    if not pairs:
        raise InputError(
            f"{folder}: no stereo pairs (a sub-folder per Middlebury pair, or left/ and right/)"
        )
    calib_path = find_file(folder, cfg.get("calibration", "auto"), ["stereo.json"])
    calib = read_calibration(calib_path) if calib_path is not None else None
    where = str(calib_path) if calib_path is not None else "dataset"
    files = {"calibration": calib_path} if calib_path is not None else {}
    nodes, names, widths, heights, Ks, views = [], [], [], [], [], []
    for pr in pairs:
        (wl, hl), (wr, hr) = _image_size(pr["left"]), _image_size(pr["right"])
        if (wl, hl) != (wr, hr):
            raise InputError(
                f"stereo pair of different sizes: {pr['left']} is {wl}x{hl}, {pr['right']} is "
                f"{wr}x{hr} (a rectified pair has one size)"
            )
        K, b, scale = pair_calibration(pr["name"], wl, hl, calib, cfg, where)
        gt_scale = pr["gt_scale"] if pr["gt_scale"] is not None else scale
        known_K = bool(np.isfinite(K).all())
        pair_files = {"left": pr["left"], "right": pr["right"]}
        if pr["gt"] is not None:
            pair_files["gt"] = pr["gt"]
        nodes.append(
            g.task(
                read_pair_task,
                name="dataset.stereo_pair",
                version=VERSION["pair"],
                params={
                    "name": pr["name"],
                    "K": K.tolist() if known_K else None,
                    "baseline_m": None if math.isnan(b) else b,
                    "gt_scale": float(gt_scale),
                },
                files=pair_files,
                label=f"dataset.stereo_pair[{pr['name']}]",
                describes=f"{pr['left']} + {pr['right']}",
            )
        )
        names.append(pr["name"])
        widths.append(wl)
        heights.append(hl)
        Ks.append(K.tolist() if known_K else None)
        views.append({"name": pr["name"], "path": str(pr["left"]), "camera_group": pr["name"]})
    log.info("dataset=stereo: %d pairs in %s", len(nodes), folder)
    meta = g.task(
        _meta_task,
        name="dataset.stereo",
        version=VERSION["meta"],
        params={
            "names": names,
            "width": widths,
            "height": heights,
            "K": Ks,
            "folder": str(folder),
        },
        files=files,
        describes=f"{folder} ({len(names)} stereo pairs)",
    )
    return {"meta": meta, "views": views, "stereo_pairs": nodes}
