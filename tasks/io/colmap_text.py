"""Camera files as text: COLMAP text models (read and written), Middlebury ``*_par.txt`` and a
3x3 ``K.txt``.

Readers return our conventions (:mod:`tasks.core.geometry`: OpenCV pixel centres,
``cam_from_world`` (3, 4)); every malformed line raises :class:`InputError` naming the file
and line.  The COLMAP writer is pycolmap's (``Reconstruction.write_text``), fed from a
:class:`~tasks.core.artifacts.SparseModel`.  Used by ``dataset=folder`` (known cameras beside
the photos) and by ``sfm`` (the exported ``sparse/`` model).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pycolmap

from pipeline.artifacts import InputError
from tasks.core.artifacts import SparseModel
from tasks.core.geometry import check_pose, k_from_colmap, k_to_colmap, pixels_to_colmap

# ------------------------------------------------------------------------------------------
# Writer
# ------------------------------------------------------------------------------------------


def _camera_for_model(cid: int, w: int, h: int, K: np.ndarray, dist: np.ndarray):
    Kc = k_to_colmap(K)
    fx, fy, cx, cy = Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2]
    d = np.nan_to_num(np.asarray(dist, np.float64), nan=0.0)
    if not d.any():
        model, params = "PINHOLE", [fx, fy, cx, cy]
    elif fx == fy and not d[1:].any():
        model, params = "SIMPLE_RADIAL", [fx, cx, cy, d[0]]
    else:
        model, params = "OPENCV", [fx, fy, cx, cy, *d]
    return pycolmap.Camera(
        model=model, width=int(w), height=int(h), params=params, camera_id=int(cid)
    )


def write_colmap_text(model: SparseModel, out_dir: Path) -> None:
    """Write ``cameras.txt``, ``images.txt``, ``points3D.txt`` (COLMAP pixel convention).

    Views sharing size, K and distortion share one camera; unregistered views are left out
    (COLMAP lists only registered images).  Written by ``pycolmap.Reconstruction.write_text``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction()
    reg = np.asarray(model.registered, bool)
    cam_of: dict[tuple, int] = {}
    view_image: dict[int, int] = {}
    obs_view = np.asarray(model.obs_view)
    obs_uv_c = pixels_to_colmap(np.asarray(model.obs_uv).reshape(-1, 2))
    obs_row = np.zeros(len(obs_view), np.int64)  # point2D index of each observation
    for i in np.flatnonzero(reg):
        key = (
            int(model.width[i]),
            int(model.height[i]),
            *np.round(model.K[i].ravel(), 9),
            *np.round(np.nan_to_num(model.dist[i]), 12),
        )
        if key not in cam_of:
            cid = len(cam_of) + 1
            cam_of[key] = cid
            cam = _camera_for_model(cid, model.width[i], model.height[i], model.K[i], model.dist[i])
            rec.add_camera_with_trivial_rig(cam)
        sel = np.flatnonzero(obs_view == i)
        obs_row[sel] = np.arange(len(sel))
        iid = len(view_image) + 1
        view_image[int(i)] = iid
        image = pycolmap.Image(
            name=str(model.names[i]),
            keypoints=np.ascontiguousarray(obs_uv_c[sel]),
            camera_id=cam_of[key],
            image_id=iid,
        )
        rec.add_image_with_trivial_frame(
            image, pycolmap.Rigid3d(check_pose(model.cam_from_world[i]))
        )
    rgb = np.asarray(model.points_rgb, np.uint8)
    order = np.argsort(np.asarray(model.obs_point), kind="stable")
    obs_point = np.asarray(model.obs_point)[order]
    bounds = np.searchsorted(obs_point, np.arange(len(model.points_xyz) + 1))
    for k in range(len(model.points_xyz)):
        track = pycolmap.Track()
        for j in order[bounds[k] : bounds[k + 1]]:
            v = int(obs_view[j])
            if v in view_image:
                track.add_element(view_image[v], int(obs_row[j]))
        if track.length() == 0:
            continue
        colour = rgb[k] if len(rgb) > k else np.zeros(3, np.uint8)
        rec.add_point3D(np.asarray(model.points_xyz[k], np.float64), track, colour)
    rec.update_point_3d_errors()
    rec.write_text(str(out_dir))


# ------------------------------------------------------------------------------------------
# Readers
# ------------------------------------------------------------------------------------------


def _numbers(path: Path, lineno: int, tokens: Sequence[str], what: str) -> np.ndarray:
    try:
        vals = np.array([float(t) for t in tokens], np.float64)
    except ValueError as e:
        raise InputError(f"{path}:{lineno}: {what}: not a number ({e})") from None
    if not np.isfinite(vals).all():
        raise InputError(f"{path}:{lineno}: {what}: non-finite value in {list(tokens)}")
    return vals


def _check_k(path: Path, lineno: int, K: np.ndarray) -> np.ndarray:
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{path}:{lineno}: not an intrinsics matrix: {K.tolist()}")
    return K


def _check_rotation(path: Path, lineno: int, R: np.ndarray, tol: float = 1e-4) -> None:
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > tol or np.linalg.det(R) < 0:
        raise InputError(
            f"{path}:{lineno}: not a rotation (|R R^T - I| = {err:.2g}, det {np.linalg.det(R):.3f})"
        )


def _read_lines(path: Path) -> list[str]:
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8", errors="strict").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read: {e}") from None


def read_middlebury_par(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Middlebury multi-view ``*_par.txt`` -> {view name (file stem): (K, cam_from_world)}.

    Format: first line the number of images, then per image
    ``name.png k11 .. k33 r11 .. r33 t1 t2 t3`` with ``P = K [R | t]`` and the image origin
    top-left.  K is taken to be in our (OpenCV) convention: pixel centres at integers.
    """
    path = Path(path)
    lines = [(k + 1, ln.strip()) for k, ln in enumerate(_read_lines(path)) if ln.strip()]
    if not lines:
        raise InputError(f"{path}: empty camera parameter file")
    try:
        count = int(lines[0][1].split()[0])
    except ValueError:
        raise InputError(
            f"{path}:1: first line must be the image count, got {lines[0][1]!r}"
        ) from None
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for lineno, line in lines[1:]:
        tok = line.split()
        if len(tok) != 22:
            raise InputError(
                f"{path}:{lineno}: expected 'name k11..k33 r11..r33 t1 t2 t3' (22 fields), "
                f"got {len(tok)}: {line[:80]!r}"
            )
        vals = _numbers(path, lineno, tok[1:], tok[0])
        K = _check_k(path, lineno, vals[:9].reshape(3, 3))
        R = vals[9:18].reshape(3, 3)
        _check_rotation(path, lineno, R)
        name = Path(tok[0]).stem
        if name in out:
            raise InputError(f"{path}:{lineno}: view {name!r} listed twice")
        out[name] = (K, np.hstack([R, vals[18:21].reshape(3, 1)]))
    if len(out) != count:
        raise InputError(f"{path}: header says {count} images but {len(out)} are listed")
    return out


def read_k_txt(path: Path) -> np.ndarray:
    """A 3x3 intrinsics matrix as text (three rows of three numbers), e.g. Sceaux ``K.txt``.

    Returned as written, taken to be in our (OpenCV) convention.
    """
    path = Path(path)
    rows = [(k + 1, ln.split()) for k, ln in enumerate(_read_lines(path)) if ln.strip()]
    if len(rows) != 3 or any(len(r) != 3 for _, r in rows):
        shape = [len(r) for _, r in rows]
        raise InputError(f"{path}: expected 3 rows of 3 numbers, got row lengths {shape}")
    K = np.stack([_numbers(path, k, r, "K row") for k, r in rows])
    return _check_k(path, rows[0][0], K)


def _quat_to_rotation(q: np.ndarray) -> np.ndarray:
    """(qw, qx, qy, qz) -> (3, 3) rotation (normalised first)."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


# Number of parameters and K (COLMAP convention) of the camera models we read.
_COLMAP_TEXT_MODELS = {
    "SIMPLE_PINHOLE": (3, lambda p: (p[0], p[0], p[1], p[2])),
    "PINHOLE": (4, lambda p: (p[0], p[1], p[2], p[3])),
    "SIMPLE_RADIAL": (4, lambda p: (p[0], p[0], p[1], p[2])),
    "RADIAL": (5, lambda p: (p[0], p[0], p[1], p[2])),
    "OPENCV": (8, lambda p: (p[0], p[1], p[2], p[3])),
    "FULL_OPENCV": (12, lambda p: (p[0], p[1], p[2], p[3])),
}


def read_colmap_text_model(
    model_dir: Path,
) -> dict[str, tuple[np.ndarray, np.ndarray, int, int]]:
    """COLMAP ``cameras.txt`` + ``images.txt`` of a model folder (see
    :func:`read_colmap_text_files`)."""
    model_dir = Path(model_dir)
    return read_colmap_text_files(model_dir / "cameras.txt", model_dir / "images.txt")


def read_colmap_text_files(
    cameras_txt: Path, images_txt: Path
) -> dict[str, tuple[np.ndarray, np.ndarray, int, int]]:
    """COLMAP ``cameras.txt`` + ``images.txt`` -> {stem: (K, cam_from_world, width, height)}.

    K is converted to our convention (principal point - 0.5); distortion parameters are
    ignored (read them with pycolmap if needed).  Keys are image-name stems (our view names).
    """
    cam_path, img_path = Path(cameras_txt), Path(images_txt)
    cameras: dict[int, tuple[np.ndarray, int, int]] = {}
    for k, line in enumerate(_read_lines(cam_path)):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        if len(tok) < 4:
            raise InputError(f"{cam_path}:{k + 1}: expected 'id MODEL width height params...'")
        model = tok[1]
        if model not in _COLMAP_TEXT_MODELS:
            raise InputError(
                f"{cam_path}:{k + 1}: camera model {model!r} not supported "
                f"({sorted(_COLMAP_TEXT_MODELS)})"
            )
        nparams, to_k = _COLMAP_TEXT_MODELS[model]
        if len(tok) != 4 + nparams:
            raise InputError(
                f"{cam_path}:{k + 1}: {model} needs {nparams} parameters, got {len(tok) - 4}"
            )
        vals = _numbers(cam_path, k + 1, tok[2:], "camera")
        fx, fy, cx, cy = to_k(vals[2:])
        Kc = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        try:
            cid = int(tok[0])
        except ValueError:
            raise InputError(
                f"{cam_path}:{k + 1}: camera id {tok[0]!r} is not an integer"
            ) from None
        cameras[cid] = (k_from_colmap(Kc), int(vals[0]), int(vals[1]))
    out: dict[str, tuple[np.ndarray, np.ndarray, int, int]] = {}
    lines = _read_lines(img_path)
    k = 0
    expect_points = False
    for k, line in enumerate(lines):
        s = line.strip()
        if s.startswith("#"):
            continue
        if expect_points:  # the POINTS2D line (may be empty)
            expect_points = False
            continue
        if not s:
            continue
        tok = s.split()
        if len(tok) < 10:
            raise InputError(
                f"{img_path}:{k + 1}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME', "
                f"got {s[:80]!r}"
            )
        vals = _numbers(img_path, k + 1, tok[1:9], "pose")
        try:
            cid = int(tok[8])
        except ValueError:
            raise InputError(
                f"{img_path}:{k + 1}: camera id {tok[8]!r} is not an integer"
            ) from None
        if cid not in cameras:
            raise InputError(f"{img_path}:{k + 1}: camera {cid} not in {cam_path.name}")
        q = vals[:4]
        if np.linalg.norm(q) < 1e-9:
            raise InputError(f"{img_path}:{k + 1}: zero quaternion")
        name = Path(" ".join(tok[9:])).stem
        if name in out:
            raise InputError(f"{img_path}:{k + 1}: image {name!r} listed twice")
        K, w, h = cameras[cid]
        pose = np.hstack([_quat_to_rotation(q), vals[4:7].reshape(3, 1)])
        out[name] = (K.copy(), pose, w, h)
        expect_points = True
    return out
