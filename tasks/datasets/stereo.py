"""``dataset=stereo``: a folder of rectified stereo pairs, with optional calibration and GT.

Reads ``dataset.path`` in one of two layouts (``dataset.layout``; ``auto``: ``folders`` when
``left/`` and ``right/`` exist, else ``middlebury``):

* ``middlebury``: one sub-folder per pair (or the folder itself is one pair), Middlebury
  2001 / 2003 file names (:data:`tasks.io.middlebury.MIDDLEBURY_LAYOUTS`: ``im2.png`` / ``im6.png``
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
      its key covers the files' contents (and ``stereo.json``'s, from which the task takes
      the pair's calibration with the dataset options: :data:`CALIBRATION_OPTIONS`);
    * ``dataset.stereo``: the :class:`~tasks.core.artifacts.DatasetMeta` (one view per pair, each
      its own camera group; no poses), its key covering ``stereo.json``'s content;
    * ``views``: the left images, decoded again by ``ingest`` (the pipeline's usual image
      checks); ``stereo=sgbm`` runs on ``stereo_pairs``.  SfM has nothing to do here (pairs of
      different scenes): drop it, ``python -m pipeline dataset=stereo dataset.path=DIR ~sfm
      stereo=sgbm``; a single pair needs ``ingest.min_images=1``.

Bad input raises :class:`~tasks.core.artifacts.InputError` naming the file: a missing right image,
a pair of different sizes, a non-positive baseline or focal length, unreadable images or
ground truth, ground truth of another size.  Hand-written (numpy, Pillow headers; decoding
and the Middlebury layouts: :mod:`tasks.io.middlebury`).  No path enters a key or a result.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np

from pipeline.taskdef import schema, task
from tasks.core.artifacts import DatasetMeta, InputError, StereoPair
from tasks.core.outputs import DatasetOutput, ViewInput
from tasks.io.images import find_file, image_size
from tasks.io.middlebury import find_middlebury_files, read_gt_disparity, read_stereo_pair

log = logging.getLogger(__name__)
VERSION = {"pair": "1", "meta": "1"}

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")
GT_EXTENSIONS = (".png", ".pgm", ".npy")
CALIBRATION_KEYS = ("focal_px", "fy", "cx", "cy", "baseline_m", "disparity_scale")
# The calibration values that are also dataset options (fy: in stereo.json only).
CALIBRATION_OPTIONS = ("focal_px", "cx", "cy", "baseline_m", "disparity_scale")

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

# What the tasks read: the calibration (stereo.json, its choice, the options) in both; which
# pairs there are (layout, pairs) is the metadata's.
PAIR_KEYS = ("calibration", *CALIBRATION_OPTIONS)
META_KEYS = ("layout", "pairs", *PAIR_KEYS)

StereoDatasetConfig = schema(
    "StereoDatasetConfig", "tasks.datasets.stereo:plan_stereo", DEFAULT_PARAMS
)
CONFIGS = {("dataset", "stereo"): StereoDatasetConfig}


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
    name: str, width: int, height: int, calib: dict | None, cfg, where: str
) -> tuple[np.ndarray, float, float]:
    """``(K (3, 3) or NaN, baseline_m or NaN, disparity_scale)`` of one pair.

    stereo.json's per-pair values, then its defaults, then the dataset options
    (:data:`CALIBRATION_OPTIONS` of ``cfg``); InputError naming ``where`` (the file or the
    option) for a non-positive or non-numeric value.
    """
    values: dict = {}
    for k in CALIBRATION_OPTIONS:
        if cfg[k] is not None:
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


def _calibration_of(params, name, width, height, calibration: str | None):
    calib = read_calibration(calibration) if calibration is not None else None
    where = str(calibration) if calibration is not None else "dataset"
    return pair_calibration(name, width, height, calib, params, where)


# ------------------------------------------------------------------------------ listing


def _with_stem(folder: Path, stem: str, extensions) -> Path | None:
    for ext in extensions:
        for cand in (folder / f"{stem}{ext}", folder / f"{stem}{ext.upper()}"):
            if cand.is_file():
                return cand
    return None


def list_pairs(folder: Path, layout: str) -> list[dict]:
    """``[{"name", "left", "right", "gt", "gt_scale"}]`` (paths; gt None when absent)."""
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


@task("dataset.stereo_pair", version=VERSION["pair"], reads=PAIR_KEYS)
def read_pair_task(
    params, left: str, right: str, gt: str | None = None, calibration: str | None = None
) -> StereoPair:
    """Task ``dataset.stereo_pair``: decode and check one pair.

    ``params``: the pair's ``name``, ``gt_scale`` (the Middlebury layout's ground-truth
    scale; None: ``disparity_scale``) and :data:`PAIR_KEYS`; ``calibration``: stereo.json.
    """
    lim, rim = read_stereo_pair(left, right)
    height, width = lim.shape[:2]
    K, b, scale = _calibration_of(params, params["name"], width, height, calibration)
    gt_scale = params["gt_scale"] if params["gt_scale"] is not None else scale
    gt_disp = np.zeros((0, 0), np.float32)
    if gt is not None:
        gt_disp = read_gt_disparity(gt, float(gt_scale))
        if gt_disp.shape != lim.shape[:2]:
            raise InputError(
                f"{gt}: ground truth is {gt_disp.shape[1]}x{gt_disp.shape[0]} but {left} is "
                f"{lim.shape[1]}x{lim.shape[0]}"
            )
    return StereoPair(
        name=params["name"],
        left_source="file",
        right_source="file",
        left=lim,
        right=rim,
        K=K if np.isfinite(K).all() else np.full((3, 3), np.nan),
        baseline_m=float(b),
        cam_from_world=np.full((3, 4), np.nan),
        gt_disparity_px=gt_disp,
        gt_source="file" if gt is not None else "",
    )


@task("dataset.stereo", version=VERSION["meta"], reads=META_KEYS)
def _meta_task(params, calibration: str | None = None) -> DatasetMeta:
    """One view per pair (``params``: ``names``, ``width``, ``height``), each its own camera."""
    n = len(params["names"])
    K = np.full((n, 3, 3), np.nan)
    for i, (name, w, h) in enumerate(zip(params["names"], params["width"], params["height"])):
        k = _calibration_of(params, name, w, h, calibration)[0]
        if np.isfinite(k).all():
            K[i] = k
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
        source=f"{n} stereo pairs",
    )


# ------------------------------------------------------------------------------ planner


def plan_stereo(cfg: dict, g) -> DatasetOutput:
    """One ``dataset.stereo_pair`` task per pair, one ``dataset.stereo`` metadata task.

    The views are the left images (for ingest); ``stereo_pairs`` the pairs by name.
    """
    if not cfg["path"]:
        raise InputError("dataset.path is not set: give the folder of stereo pairs")
    folder = Path(cfg["path"]).expanduser().resolve()
    if not folder.is_dir():
        raise InputError(f"dataset.path={folder}: no such folder")
    pairs = list_pairs(folder, str(cfg["layout"] or "auto"))
    if cfg["pairs"]:
        wanted = [str(n) for n in cfg["pairs"]]
        missing = sorted(set(wanted) - {p["name"] for p in pairs})
        if missing:
            raise InputError(f"dataset.pairs: {missing} not found in {folder}")
        pairs = [p for p in pairs if p["name"] in wanted]
    if not pairs:
        raise InputError(
            f"{folder}: no stereo pairs (a sub-folder per Middlebury pair, or left/ and right/)"
        )
    calib_path = find_file(folder, cfg["calibration"], ["stereo.json"])
    calib = read_calibration(calib_path) if calib_path is not None else None
    where = str(calib_path) if calib_path is not None else "dataset"
    files = {"calibration": calib_path} if calib_path is not None else {}
    per_pair, widths, heights = {}, [], []
    for pr in pairs:
        (wl, hl), (wr, hr) = image_size(pr["left"]), image_size(pr["right"])
        if (wl, hl) != (wr, hr):
            raise InputError(
                f"stereo pair of different sizes: {pr['left']} is {wl}x{hl}, {pr['right']} is "
                f"{wr}x{hr} (a rectified pair has one size)"
            )
        pair_calibration(pr["name"], wl, hl, calib, cfg, where)  # bad values fail here, early
        pair_files = {"left": pr["left"], "right": pr["right"], **files}
        if pr["gt"] is not None:
            pair_files["gt"] = pr["gt"]
        per_pair[pr["name"]] = {
            "params": {"name": pr["name"], "gt_scale": pr["gt_scale"]},
            "files": pair_files,
            "describes": f"{pr['left']} + {pr['right']}",
        }
        widths.append(wl)
        heights.append(hl)
    stereo_pairs = g.map(read_pair_task, per_pair)
    log.info("dataset=stereo: %d pairs in %s", len(stereo_pairs), folder)
    names = list(per_pair)
    meta = g.task(
        _meta_task,
        params={"names": names, "width": widths, "height": heights},
        files=files,
        describes=f"{folder} ({len(names)} stereo pairs)",
    )
    views = {
        pr["name"]: ViewInput(name=pr["name"], camera_group=pr["name"], path=str(pr["left"]))
        for pr in pairs
    }
    return DatasetOutput(meta=meta, views=views, stereo_pairs=stereo_pairs)
