"""Middlebury stereo folders: layouts, image pairs, ground-truth disparity (PNG / PFM)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.artifacts import InputError
from tasks.core.image import decode_image


def read_stereo_pair(left_path: str | Path, right_path: str | Path):
    """Decode a rectified pair of image files: (H, W, 3) uint8 RGB each.

    InputError naming the file for an unreadable or non-image file, and naming both for
    images of different sizes.
    """
    left, right = decode_image(left_path), decode_image(right_path)
    if left.shape[:2] != right.shape[:2]:
        raise InputError(
            f"stereo pair of different sizes: {left_path} is {left.shape[1]}x{left.shape[0]}, "
            f"{right_path} is {right.shape[1]}x{right.shape[0]} (a rectified pair has one size)"
        )
    return left, right


def find_middlebury_files(folder: str | Path) -> tuple[Path, Path, Path | None, float | None]:
    """``(left, right, ground truth or None, its scale or None)`` of a Middlebury pair folder.

    Layouts: :data:`MIDDLEBURY_LAYOUTS`, a pair with its ground truth first.  InputError naming
    the folder when it is none, naming the missing right image when only a left one is there.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder with a Middlebury stereo pair")
    for left_name, right_name, gt_name, scale in MIDDLEBURY_LAYOUTS:  # with ground truth
        if all((folder / n).is_file() for n in (left_name, right_name, gt_name)):
            return folder / left_name, folder / right_name, folder / gt_name, scale
    for left_name, right_name, _, _ in MIDDLEBURY_LAYOUTS:  # a pair without ground truth
        if (folder / left_name).is_file() and (folder / right_name).is_file():
            return folder / left_name, folder / right_name, None, None
    for left_name, right_name, _, _ in MIDDLEBURY_LAYOUTS:
        if (folder / left_name).is_file():
            raise InputError(
                f"{folder / right_name}: right image missing (the left image "
                f"{folder / left_name} is there)"
            )
    layouts = sorted({f"{a} + {b}" for a, b, _, _ in MIDDLEBURY_LAYOUTS})
    raise InputError(f"{folder}: no stereo pair found (looked for {layouts})")


def read_gt_disparity(path: str | Path, scale: float) -> np.ndarray:
    """(H, W) float32 px of a ground-truth disparity file, NaN where unknown.

    ``.npy``: float disparities (NaN or <= 0 unknown); an image (8 / 16-bit PNG, PGM): stored
    value / ``scale``, 0 unknown.
    """
    path = Path(path)
    if path.suffix.lower() == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputError(f"{path}: not a readable .npy disparity map ({exc})") from exc
        if arr.ndim != 2 or arr.dtype.kind not in "fiu":
            raise InputError(f"{path}: a disparity map must be (H, W) numbers, got {arr.shape}")
        gt = arr.astype(np.float32)
        gt[~(gt > 0)] = np.nan
        return gt
    return _read_gt(path, scale)


# (left, right, ground truth of the left view, scale): Middlebury 2001 (tsukuba: im3 / im4,
# disp3.pgm at 16 per px; venus, sawtooth, ...: im2 / im6, disp2.pgm at 8) and 2003 (teddy,
# cones: im2 / im6, disp2.png at 4).  0 in a ground-truth file means unknown.
MIDDLEBURY_LAYOUTS = [
    ("im3.png", "im4.png", "disp3.pgm", 16.0),
    ("im2.png", "im6.png", "disp2.pgm", 8.0),
    ("im2.png", "im6.png", "disp2.png", 4.0),
    ("im2.ppm", "im6.ppm", "disp2.pgm", 8.0),
]


def _read_gt(path: Path, scale: float) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            im.load()
            arr = np.asarray(im.convert("L") if im.mode not in ("L", "I;16", "I") else im)
    except (UnidentifiedImageError, OSError) as exc:
        raise InputError(f"{path}: not a readable disparity image ({exc})") from exc
    if arr.ndim != 2:
        raise InputError(f"{path}: a disparity map must be single-channel, got {arr.shape}")
    gt = arr.astype(np.float32) / np.float32(scale)
    gt[arr == 0] = np.nan
    return gt
