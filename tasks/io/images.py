"""Finding a dataset's files: images in a folder, side files (calibration, poses), sizes.

Used by the dataset planners at plan time (they only look; the tasks read the files, which
reach them through ``files=`` so that their contents, not their paths, enter the keys).
Every problem is an :class:`InputError` naming the file or folder.
"""

from __future__ import annotations

import logging
from pathlib import Path

from pipeline.artifacts import InputError

log = logging.getLogger(__name__)


IGNORED_NAMES = {"thumbs.db", ".ds_store", "desktop.ini"}


def list_images(folder: str | Path, extensions: list[str]) -> list[Path]:
    """Image files of ``folder`` sorted by name; warns about every other file it skips (also
    a broken link, whose file is gone: the rest of the folder is still a dataset)."""
    folder = Path(folder).expanduser()
    if not folder.is_dir():
        raise InputError(f"dataset.path={folder}: no such folder")
    exts = {e.lower() for e in extensions}
    images = []
    for p in sorted(folder.iterdir()):
        if p.name.startswith("."):
            continue
        if p.is_symlink() and not p.exists():
            log.warning("%s: a broken link to %s, skipped", p, _link_target(p))
            continue
        if p.is_dir():
            continue
        if p.suffix.lower() in exts:
            images.append(p)
        elif p.name.lower() not in IGNORED_NAMES and not _is_side_file(p):
            log.warning("skipping %s: not an image (extension %r)", p, p.suffix)
    return images


def _link_target(p: Path) -> str:
    try:
        return str(p.readlink())
    except OSError as exc:
        return f"an unreadable target ({exc.strerror})"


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


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image from its header (Pillow); InputError naming the file."""
    from PIL import Image, UnidentifiedImageError
    from PIL.Image import DecompressionBombError

    try:
        with Image.open(path) as im:
            return im.size
    except (UnidentifiedImageError, DecompressionBombError, OSError) as exc:
        raise InputError(f"{path}: not a decodable image ({exc})") from exc
