"""Camera and pixel conventions: the one place they are defined.

Every task in this project uses these conventions; conversions to other libraries happen
only through the functions below, and ``tests/tasks/test_geometry.py`` pins each of them.

Frames and poses
    * Camera frame: x right, y down, z forward (OpenCV and COLMAP agree).
    * ``cam_from_world``: a (3, 4) float64 matrix ``[R | t]`` with
      ``x_cam = R @ x_world + t``.  Its inverse is ``world_from_cam``.
    * Camera centre in the world frame: ``-R.T @ t``.
    * Units: metres whenever the reconstruction is metric; otherwise arbitrary.

Pixels
    * Our intrinsics ``K`` (3, 3) follow OpenCV: the *centre* of the top-left pixel is
      (0, 0); pixel (u, v) covers [u - 0.5, u + 0.5] x [v - 0.5, v + 0.5].
    * COLMAP puts the centre of the top-left pixel at (0.5, 0.5): its principal point is
      ours plus 0.5 (``k_to_colmap`` / ``k_from_colmap``).
    * open3d's ``RaycastingScene.create_rays_pinhole`` shoots rays through (u + 0.5, v + 0.5)
      for integer u, v, i.e. it uses COLMAP's convention: give it ``k_to_colmap(K)`` to get rays
      through our pixel centres.  Its rays have z = 1 in the camera frame, so its ``t_hit``
      is z-depth.

Depth
    * ``depth_z_m``: distance along the optical axis (z in the camera frame), metres, NaN
      where unknown.  Never ray length unless a name says ``ray_length``.
"""

from __future__ import annotations

import numpy as np


def check_pose(cam_from_world: np.ndarray) -> np.ndarray:
    """Return ``cam_from_world`` as a (3, 4) float64 array or raise ValueError."""
    pose = np.asarray(cam_from_world, dtype=np.float64)
    if pose.shape != (3, 4):
        raise ValueError(f"{pose.shape=} but expected (3, 4) cam_from_world")
    return pose


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(3, 3) float64 K in our (OpenCV) pixel convention."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def k_to_colmap(K: np.ndarray) -> np.ndarray:
    """Our K (pixel centre of top-left pixel at 0,0) to COLMAP's (at 0.5, 0.5)."""
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, 2] += 0.5
    out[1, 2] += 0.5
    return out


def k_from_colmap(K_colmap: np.ndarray) -> np.ndarray:
    """COLMAP's K to ours; inverse of :func:`k_to_colmap`."""
    out = np.array(K_colmap, dtype=np.float64, copy=True)
    out[0, 2] -= 0.5
    out[1, 2] -= 0.5
    return out


def pixels_to_colmap(uv: np.ndarray) -> np.ndarray:
    """(N, 2) pixel coordinates, ours to COLMAP's (+0.5)."""
    return np.asarray(uv, dtype=np.float64) + 0.5


def pixels_from_colmap(uv_colmap: np.ndarray) -> np.ndarray:
    """(N, 2) pixel coordinates, COLMAP's to ours (-0.5)."""
    return np.asarray(uv_colmap, dtype=np.float64) - 0.5


def compose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(3, 3) rotation and (3,) translation to a (3, 4) pose."""
    return np.hstack([np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3, 1)])


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Invert a (3, 4) rigid pose: ``cam_from_world`` <-> ``world_from_cam``."""
    pose = check_pose(pose)
    R, t = pose[:, :3], pose[:, 3]
    return compose(R.T, -R.T @ t)


def camera_center(cam_from_world: np.ndarray) -> np.ndarray:
    """(3,) camera centre in the world frame, or (N, 3) for a stack of (N, 3, 4) poses."""
    pose = np.asarray(cam_from_world, dtype=np.float64)
    if pose.ndim == 3:
        return -np.einsum("nji,nj->ni", pose[:, :, :3], pose[:, :, 3])
    pose = check_pose(pose)
    return -pose[:, :3].T @ pose[:, 3]


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``cam_from_world`` of a camera at ``eye`` looking at ``target``.

    ``up`` is the world direction that should appear upwards in the image (i.e. along -y of
    the camera).  Raises ValueError when the viewing direction is parallel to ``up``.
    """
    eye = np.asarray(eye, np.float64)
    z = np.asarray(target, np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(-np.asarray(up, np.float64), z)  # image y (down) is -up: x = y x z
    n = np.linalg.norm(x)
    if n < 1e-9:
        raise ValueError(f"look_at: viewing direction {z} is parallel to up={up}")
    x /= n
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    return compose(R, -R @ eye)


def cam_from_ypr(position, yaw: float, pitch: float, roll: float) -> np.ndarray:
    """``cam_from_world`` of a camera at ``position`` in a terrain frame (x east, y north,
    z up; metres) with a compass orientation, angles in radians:

    * ``yaw``: heading of the optical axis, clockwise from north (pi / 2: looking east);
    * ``pitch``: elevation of the optical axis above the horizon (positive: looking up);
    * ``roll``: turn about the optical axis, positive clockwise as the photographer sees it
      from behind the camera (the image's right side goes down, its horizon tilts up to the
      right).

    All zero: looking north, image x east, image y down.
    """
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    forward = np.array([sy * cp, cy * cp, sp])
    right0 = np.array([cy, -sy, 0.0])
    up0 = np.cross(right0, forward)
    cr, sr = np.cos(roll), np.sin(roll)
    right = cr * right0 - sr * up0
    up = sr * right0 + cr * up0
    R = np.stack([right, -up, forward])
    return compose(R, -R @ np.asarray(position, np.float64))


def ypr_from_cam(cam_from_world: np.ndarray) -> tuple[float, float, float]:
    """``(yaw, pitch, roll)`` in radians of a pose in the terrain frame (inverse of
    :func:`cam_from_ypr` for pitch within (-pi / 2, pi / 2))."""
    R = check_pose(cam_from_world)[:, :3]
    right, down, forward = R
    yaw = float(np.arctan2(forward[0], forward[1]))
    pitch = float(np.arcsin(np.clip(forward[2], -1.0, 1.0)))
    cy, sy = np.cos(yaw), np.sin(yaw)
    right0 = np.array([cy, -sy, 0.0])
    up0 = np.cross(right0, forward)
    roll = float(np.arctan2(-(right @ up0), right @ right0))
    return yaw, pitch, roll


def interpolate_pose(pose_a: np.ndarray, pose_b: np.ndarray, t: float) -> np.ndarray:
    """The ``cam_from_world`` (3, 4) a fraction ``t`` (0: ``pose_a``, 1: ``pose_b``) of the way
    between two poses: the camera centre on the straight line, the rotation by slerp (the
    shortest rotation between the two, at constant angular speed)."""
    from scipy.spatial.transform import Rotation, Slerp

    a, b = check_pose(pose_a), check_pose(pose_b)
    t = float(t)
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([a[:, :3], b[:, :3]])))
    R = slerp([t]).as_matrix()[0]
    c = (1.0 - t) * camera_center(a) + t * camera_center(b)
    return compose(R, -R @ c)


def transform(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (3, 4) pose to (N, 3) points."""
    pose = check_pose(pose)
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{pts.shape=} but expected (N, 3)")
    return pts @ pose[:, :3].T + pose[:, 3]


def project(K: np.ndarray, cam_from_world: np.ndarray, points_world: np.ndarray):
    """Project (N, 3) world points.

    Returns ``(uv, depth_z)``: (N, 2) pixel coordinates in our convention and (N,) z-depth.
    Points behind the camera get z <= 0 and meaningless uv; callers mask them.
    """
    pts_cam = transform(cam_from_world, points_world)
    z = pts_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = pts_cam @ np.asarray(K, np.float64).T
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, z


def backproject(K: np.ndarray, cam_from_world: np.ndarray, uv: np.ndarray, depth_z: np.ndarray):
    """(N, 2) pixels with (N,) z-depth to (N, 3) world points."""
    uv = np.asarray(uv, np.float64)
    z = np.asarray(depth_z, np.float64).reshape(-1)
    if uv.ndim != 2 or uv.shape[1] != 2 or uv.shape[0] != z.shape[0]:
        raise ValueError(f"{uv.shape=} and {z.shape=} but expected (N, 2) and (N,)")
    rays = np.hstack([uv, np.ones((uv.shape[0], 1))]) @ np.linalg.inv(K).T
    pts_cam = rays * z[:, None]
    return transform(invert_pose(cam_from_world), pts_cam)


def pixel_grid(width: int, height: int) -> np.ndarray:
    """(H, W, 2) float64 array of our pixel-centre coordinates (u, v)."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.stack([u, v], axis=-1)


def depth_z_from_ray_length(K: np.ndarray, ray_length: np.ndarray) -> np.ndarray:
    """(H, W) distance along each pixel's ray to (H, W) z-depth."""
    h, w = ray_length.shape
    rays = pixel_grid(w, h).reshape(-1, 2)
    rays = np.hstack([rays, np.ones((rays.shape[0], 1))]) @ np.linalg.inv(K).T
    norm = np.linalg.norm(rays, axis=1).reshape(h, w)
    return ray_length / norm


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a (3, 3) rotation, degrees, numerically safe near 0 and 180."""
    c = (np.trace(R) - 1.0) / 2.0
    s = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    return float(np.degrees(np.arctan2(s, c)))


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True):
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991).

    ``src``, ``dst``: (N, 3) with N >= 3 points not all collinear.  Returns ``(s, R, t)``.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 3:
        raise ValueError(f"{src.shape=} {dst.shape=} but expected equal (N>=3, 3)")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / src.shape[0]
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_s = (xs**2).sum() / src.shape[0]
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def backproject_map(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """(H, W) z-depth -> (H, W, 3) world points (NaN where depth is NaN)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    Ki = np.linalg.inv(np.asarray(K, np.float64))
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.ascontiguousarray(Ki.T)
    pts_cam = rays * np.asarray(depth, np.float64)[..., None]
    pose = np.asarray(cam_from_world, np.float64)
    R, t = np.ascontiguousarray(pose[:, :3]), pose[:, 3]
    return (pts_cam - t) @ R  # R^T (x - t)


def project_uvz(K: np.ndarray, pose: np.ndarray, X: np.ndarray):
    """(N,) u, v, z of (N, 3) world points in a camera (our pixel convention).

    The same mapping as :func:`project` (for an upper-triangular ``K``), with the
    principal point added after the division instead of dividing ``K @ x`` by z, so the two
    differ in the last bits.  The texture stage (visibility, atlas, vertex colours) uses this
    form so that its results stay bit-identical to those it was validated with.
    """
    Xc = X @ np.ascontiguousarray(pose[:, :3].T) + pose[:, 3]
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (K[0, 0] * Xc[:, 0] + K[0, 1] * Xc[:, 1]) / z + K[0, 2]
        v = K[1, 1] * Xc[:, 1] / z + K[1, 2]
    return u, v, z
