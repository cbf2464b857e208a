"""Camera trajectories as text: Open3D / Redwood ``.log`` and TUM ``timestamp tx ty tz qx qy
qz qw``, read and written.

``.log``: per frame a line ``id id n`` then the 4 rows of the 4x4 ``world_from_cam``.  TUM:
``world_from_cam`` as translation and unit quaternion (Hamilton, x, y, z, w), lines starting
with ``#`` are comments.  Readers return (N, 3, 4) ``cam_from_world`` (:mod:`tasks.core.geometry`)
and raise :class:`InputError` naming the file for anything malformed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.artifacts import InputError
from tasks.core.geometry import invert_pose


def read_log_trajectory(path: str | Path) -> np.ndarray:
    """Open3D / Redwood ``.log`` -> (N, 3, 4) ``cam_from_world`` in file order.

    Each record is a metadata line (``id id n``) followed by four rows of ``world_from_cam``.
    """
    path = Path(path)
    try:
        lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    except OSError as exc:
        raise InputError(f"{path}: cannot read trajectory ({exc.strerror})") from exc
    if len(lines) % 5:
        raise InputError(f"{path}: {len(lines)} non-empty lines, expected 5 per pose (.log)")
    poses = []
    for k in range(0, len(lines), 5):
        try:
            m = np.array([[float(x) for x in lines[k + j]] for j in range(1, 5)])
        except ValueError as exc:
            raise InputError(f"{path}: pose {k // 5}: not numbers ({exc})") from exc
        if m.shape != (4, 4) or not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
            raise InputError(f"{path}: pose {k // 5} is not a 4x4 rigid transform")
        poses.append(invert_pose(m[:3]))
    return np.array(poses).reshape(-1, 3, 4)


def write_log_trajectory(path: str | Path, cam_from_world: np.ndarray) -> None:
    """(N, 3, 4) ``cam_from_world`` to an Open3D ``.log`` (inverse of the reader)."""
    rows = []
    for i, pose in enumerate(np.asarray(cam_from_world, np.float64)):
        m = np.vstack([invert_pose(pose), [0, 0, 0, 1]])
        rows.append(f"{i} {i} {i + 1}")
        rows.extend(" ".join(f"{x:.17g}" for x in r) for r in m)
    Path(path).write_text("\n".join(rows) + "\n")


def quat_to_rot(q) -> np.ndarray:
    """(x, y, z, w) unit quaternion -> (3, 3) rotation."""
    x, y, z, w = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (x, y, z, w) with w >= 0."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(R, np.float64)).as_quat()
    return -q if q[3] < 0 else q


def read_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM ``timestamp tx ty tz qx qy qz qw`` (world_from_cam) -> (timestamps (N,), (N, 3, 4)).

    Lines starting with ``#`` are comments.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"{path}: cannot read trajectory ({exc.strerror})") from exc
    stamps, poses = [], []
    for n, ln in enumerate(text.splitlines(), 1):
        ln = ln.strip()
        if not ln or ln.startswith("#"):
            continue
        parts = ln.replace(",", " ").split()
        try:
            vals = [float(x) for x in parts]
        except ValueError as exc:
            raise InputError(f"{path}: line {n}: not numbers ({exc})") from exc
        if len(vals) != 8:
            raise InputError(f"{path}: line {n} has {len(vals)} values, expected 8 (TUM)")
        R = quat_to_rot(vals[4:8])
        stamps.append(vals[0])
        poses.append(invert_pose(np.hstack([R, np.reshape(vals[1:4], (3, 1))])))
    return np.array(stamps), np.array(poses).reshape(-1, 3, 4)


def write_tum_trajectory(path: str | Path, stamps, cam_from_world: np.ndarray) -> None:
    """Inverse of :func:`read_tum_trajectory`."""
    rows = ["# timestamp tx ty tz qx qy qz qw"]
    for ts, pose in zip(stamps, np.asarray(cam_from_world, np.float64)):
        wfc = invert_pose(pose)
        q = rot_to_quat(wfc[:, :3])
        rows.append(" ".join(f"{x:.17g}" for x in [ts, *wfc[:, 3], *q]))
    Path(path).write_text("\n".join(rows) + "\n")


def read_trajectory(path: str | Path, fmt: str = "auto", stems: list | None = None) -> np.ndarray:
    """(N, 3, 4) ``cam_from_world`` of a .log or TUM file.

    TUM poses are matched to frames by timestamp when every frame stem is a number within
    20 ms of one (TUM's own file naming); otherwise they are taken in file order.
    """
    path = Path(path)
    if fmt == "auto":
        fmt = "log" if path.suffix.lower() == ".log" else "tum"
    if fmt == "log":
        return read_log_trajectory(path)
    if fmt != "tum":
        raise InputError(f"dataset.trajectory_format={fmt!r}: use auto, log or tum")
    stamps, poses = read_tum_trajectory(path)
    if stems and len(stamps):
        try:
            t = np.array([float(s) for s in stems])
        except ValueError:
            return poses
        j = np.abs(t[:, None] - stamps[None, :]).argmin(axis=1)
        if np.all(np.abs(stamps[j] - t) < 0.02):
            return poses[j]
    return poses
