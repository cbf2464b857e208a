"""Finding a dataset's files: images in a folder, side files (calibration, poses), sizes,
and what a photo's EXIF says about its camera.

Used by the dataset planners at plan time (they only look; the tasks read the files, which
reach them through ``files=`` so that their contents, not their paths, enter the keys).
The camera EXIF (:func:`read_camera_exif`: make, model, focal length, the 35 mm equivalent,
the focal plane resolution, the orientation) is read from the headers at plan time too and
handed to the dataset task as data, so that a changed focal changes that task's key and
what depends on it.  Every problem is an :class:`InputError` naming the file or folder.

Hand-written (Pillow reads the tags; no library turns them into a focal in pixels):
:func:`exif_focal_px`, COLMAP 4.2's rule, cross-checked against ``pycolmap`` in the tests.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

from pipeline.artifacts import InputError

log = logging.getLogger(__name__)


IGNORED_NAMES = {"thumbs.db", ".ds_store", "desktop.ini", "license", "license.md", "readme"}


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


# ------------------------------------------------------------------------------------------
# EXIF: which camera took a photo, and its focal length in pixels
# ------------------------------------------------------------------------------------------

EXIF_IFD = 0x8769  # the Exif sub-IFD: FocalLength and the rest live there, not in IFD0
TAG_MAKE = 0x010F
TAG_MODEL = 0x0110
TAG_ORIENTATION = 0x0112
TAG_FOCAL_LENGTH = 0x920A  # mm, RATIONAL
TAG_FOCAL_35MM = 0xA405  # FocalLengthIn35mmFilm, mm, SHORT
TAG_FOCAL_PLANE_X_RES = 0xA20E  # pixels per FocalPlaneResolutionUnit on the sensor
TAG_FOCAL_PLANE_UNIT = 0xA210  # 2 inch, 3 cm, 4 mm, 5 micrometre (1 or absent: none)
TAG_PIXEL_X_DIMENSION = 0xA002  # the image's width and height as the camera wrote it
TAG_PIXEL_Y_DIMENSION = 0xA003
# FocalPlaneResolutionUnit -> millimetres per unit (2-3 are EXIF's; 4-5 TIFF/EP's, which
# COLMAP reads too)
FOCAL_PLANE_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
# The diagonal of a 36 x 24 mm frame, as CIPA DC-008 rounds it (and COLMAP uses it): the
# 35 mm equivalent focal length is defined by the ratio of the diagonals,
# f35 = f * 43.27 mm / sensor diagonal.
FILM_35MM_DIAGONAL_MM = 43.27


@dataclass(frozen=True)
class CameraExif:
    """What a photo's EXIF says about its camera, and the stored image size.

    Only the values that decide the camera group and the focal prior; None where the tag
    is absent or unusable (zero, not a number).  Plain values, so that the dataset task can
    take them as data (their change changes its key).
    """

    width: int  # stored pixels (before the orientation tag is applied)
    height: int
    orientation: int = 1  # EXIF Orientation (1: upright; 5-8 swap width and height)
    make: str | None = None
    model: str | None = None
    focal_length_mm: float | None = None  # FocalLength
    focal_length_35mm: float | None = None  # FocalLengthIn35mmFilm
    focal_plane_x_resolution: float | None = None  # pixels per unit, along the stored width
    focal_plane_resolution_unit: int | None = None
    pixel_x_dimension: int | None = None  # the width and height the camera wrote
    pixel_y_dimension: int | None = None


def _text(value) -> str | None:
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    if not isinstance(value, str):
        return None
    value = value.replace("\x00", "").strip()
    return value or None


def _positive(value, kind=float):
    try:
        x = kind(float(value))
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return x if math.isfinite(x) and x > 0 else None


def read_camera_exif(path: str | Path) -> CameraExif | None:
    """The camera EXIF of an image file (Pillow's ``getexif()``, IFD0 and the Exif IFD
    0x8769), reading the header only; None when the file is not a readable image (ingest
    decodes it later and reports the problem, naming the file).  A file without EXIF (a
    PNG, a stripped JPEG) gives its size and None for every tag."""
    from PIL import Image, UnidentifiedImageError
    from PIL.Image import DecompressionBombError

    try:
        with Image.open(path) as im:
            w, h = im.size
            exif = im.getexif()
            sub = exif.get_ifd(EXIF_IFD)
    except (UnidentifiedImageError, DecompressionBombError, OSError, SyntaxError, ValueError):
        return None
    orientation = exif.get(TAG_ORIENTATION, 1)
    return CameraExif(
        width=int(w),
        height=int(h),
        orientation=int(orientation) if isinstance(orientation, int) else 1,
        make=_text(exif.get(TAG_MAKE)),
        model=_text(exif.get(TAG_MODEL)),
        focal_length_mm=_positive(sub.get(TAG_FOCAL_LENGTH)),
        focal_length_35mm=_positive(sub.get(TAG_FOCAL_35MM)),
        focal_plane_x_resolution=_positive(sub.get(TAG_FOCAL_PLANE_X_RES)),
        focal_plane_resolution_unit=_positive(sub.get(TAG_FOCAL_PLANE_UNIT), int),
        pixel_x_dimension=_positive(sub.get(TAG_PIXEL_X_DIMENSION), int),
        pixel_y_dimension=_positive(sub.get(TAG_PIXEL_Y_DIMENSION), int),
    )


def oriented_size(exif: CameraExif, apply_orientation: bool) -> tuple[int, int]:
    """(width, height) of the image as ingest decodes it: turned upright by its EXIF
    orientation (5-8 swap the sides) when ``apply_orientation``, else as stored."""
    if apply_orientation and exif.orientation in (5, 6, 7, 8):
        return exif.height, exif.width
    return exif.width, exif.height


def exif_focal_px(exif: CameraExif) -> tuple[float, str] | None:
    """The focal length in pixels of the stored image that its EXIF gives, and how it was
    found; None when it gives none.  In the order of COLMAP 4.2 (``Bitmap::ExifFocalLength``,
    the same values as ``pycolmap.Bitmap.exif_focal_length``):

    * ``FocalLengthIn35mmFilm`` f35: f_px = f35 / 43.27 mm * diagonal_px (CIPA DC-008: the
      35 mm equivalent keeps the angle of view across the diagonal of a 36 x 24 mm frame).
      For a 3:2 image this is f35 / 36 mm * max(w, h) exactly; for 4:3 it is 4 % longer
      than that older formula (COLMAP before 3.12 used f35 / 35 * max(w, h)).
    * ``FocalLength`` f_mm with ``FocalPlaneXResolution`` / ``FocalPlaneResolutionUnit``
      (the sensor's pixels per unit): f_px = f_mm * pixels_per_mm.  Beyond COLMAP: when
      ``PixelXDimension`` / ``PixelYDimension`` say the camera wrote another size (a copy
      resized with its EXIF kept), the focal is scaled by the ratio of the long sides.
    * No table of sensor widths by make and model (COLMAP's camera database): a photo with
      only ``FocalLength`` has no prior.

    Orientation does not change either value (the focal is the same along both axes).
    """
    w, h = exif.width, exif.height
    if exif.focal_length_35mm:
        return exif.focal_length_35mm / FILM_35MM_DIAGONAL_MM * math.hypot(w, h), "35mm"
    unit_mm = FOCAL_PLANE_UNIT_MM.get(exif.focal_plane_resolution_unit or 0)
    if exif.focal_length_mm and exif.focal_plane_x_resolution and unit_mm:
        f = exif.focal_length_mm * exif.focal_plane_x_resolution / unit_mm
        if exif.pixel_x_dimension and exif.pixel_y_dimension:
            f *= max(w, h) / max(exif.pixel_x_dimension, exif.pixel_y_dimension)
        return f, "focal_plane"
    return None
