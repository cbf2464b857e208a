"""What moved between two RGB-D frames, as rigid motions per segment, and where it will be next.

Pure functions over numpy arrays in the conventions of :mod:`tasks.core.geometry` (poses
``cam_from_world`` (3, 4), our pixel centres, ``depth_z_m`` z-depth on the image grid, NaN
unknown; world points in metres).  Used by the next-frame prediction (``future`` stage,
:mod:`tasks.synthesis.future`).

From frames A (earlier) and B (later) with depth and poses:

0. **The poses made consistent** (:func:`align_earlier`): estimated trajectories (an RGB-D
   system's, SLAM's) carry errors, e.g. where two of their fragments meet, and a static scene
   then seems to move between A and B as a whole.  A's pose re-estimated from B's points and
   their optical-flow partners in A (RANSAC PnP) is taken instead of the given one where it
   reprojects clearly more of the frame (most of a frame is static; what moves is the rest).
1. **Scene flow** (:func:`scene_flow`): dense optical flow from B to A (OpenCV's DIS, on the
   grey images) pairs every pixel of B with one of A; both are lifted by their own depth to
   world points, X_B and X_A.  Where nothing moved X_B = X_A up to depth noise and flow
   error; the camera's own motion is already removed by the poses.
2. **Moving regions** (:func:`moving_mask`, :func:`segments`): the 3D displacement
   |X_B - X_A| above ``min_motion_m`` plus ``rel_motion`` times the depth, with a
   forward-backward consistent flow, opened, in connected components of at least
   ``min_pixels``: the flow finds an object's extent well.  A component is kept where the
   *static* model fails on it too (:func:`_residual`: B's point seen from A has another
   depth or colour there, at the median of its pixels): flow errors on a static texture,
   or the scene behind a window whose glass the depth camera sees, do not.  *Per segment,
   not per object*: nothing here knows object identities; two objects that touch in the
   image are one segment (fitted as one rigid motion).
3. **Rigid motion per segment** (:func:`fit_rigid`): RANSAC over 3-point Kabsch fits
   (:func:`tasks.core.geometry.umeyama` without scale), refined on the inliers: a world-frame
   motion M with X_B = M X_A.  Segments one motion explains alike are merged
   (:func:`_merge_similar`).
4. **Which pixels each motion explains** (:func:`assign_motion`): inside a segment's convex
   hull a pixel moves with it unless the static model explains it better; in a band around
   the hull only where its motion explains it better (moving the pixel's point back to A and
   comparing depth and colour there).  This takes in the object's rim and its texture-poor
   parts, where optical flow is least reliable.
5. **Extrapolation** at constant velocity: :func:`extrapolate_about` (the default of the
   ``future`` stage) moves a body point (the segment's centroid) at constant velocity and
   turns the body at constant angular velocity about it, which is exact for a ball rolling
   about that point and close to it for the centroid of its visible cap;
   :func:`extrapolate` is the constant twist exp(t log M), exact for sliding and for turning
   in place but not for rolling (its instantaneous axis, the contact line, travels with it:
   the constant twist puts the built-in scene's ball 4.2 mm into the table after one frame
   at 10 fps).

Hand-written: scene flow from depth and flow, the segment motions and the per-pixel model
choice.  From libraries: optical flow (OpenCV ``DISOpticalFlow``), connected components and
morphology (OpenCV), the SE(3) logarithm and exponential (``scipy.linalg.logm``/``expm``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tasks.core.geometry import backproject_map, check_pose, project_uvz, umeyama
from tasks.core.image import to_gray


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame: ``rgb`` (H, W, 3) uint8 sRGB, ``depth_z_m`` (H, W) float32 on the
    image grid (NaN unknown), ``K`` (3, 3), ``cam_from_world`` (3, 4), ``time`` in frames."""

    name: str
    rgb: np.ndarray
    depth_z_m: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray
    time: float = 0.0


@dataclass(frozen=True)
class SegmentMotion:
    """A moving segment of the later frame B and its rigid motion from A to B.

    ``mask`` (H, W) bool pixels of B; ``motion`` (4, 4) world-frame X_B = M X_A;
    ``inliers`` share of the seed's correspondences within the RANSAC threshold;
    ``median_error_m`` of the fit over the seed's correspondences."""

    mask: np.ndarray
    motion: np.ndarray
    n_pixels: int
    inliers: float
    median_error_m: float


def to_matrix(pose: np.ndarray) -> np.ndarray:
    """(3, 4) or (4, 4) rigid transform to (4, 4)."""
    p = np.asarray(pose, np.float64)
    if p.shape == (4, 4):
        return p.copy()
    out = np.eye(4)
    out[:3] = check_pose(p)
    return out


def dense_flow(rgb_from: np.ndarray, rgb_to: np.ndarray, preset: str = "medium") -> np.ndarray:
    """(H, W, 2) float32 optical flow: pixel p of ``rgb_from`` is at p + flow(p) in
    ``rgb_to`` (OpenCV DIS on the grey images; preset ``ultrafast``, ``fast`` or
    ``medium``)."""
    import cv2

    presets = {
        "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
        "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
        "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
    }
    if preset not in presets:
        raise ValueError(f"flow preset {preset!r} but expected one of {sorted(presets)}")
    dis = cv2.DISOpticalFlow_create(presets[preset])
    a = cv2.cvtColor(np.ascontiguousarray(rgb_from, np.uint8), cv2.COLOR_RGB2GRAY)
    b = cv2.cvtColor(np.ascontiguousarray(rgb_to, np.uint8), cv2.COLOR_RGB2GRAY)
    return dis.calc(a, b, None)


def _grey(rgb: np.ndarray) -> np.ndarray:
    """(H, W) float32 grey levels 0..255 of a uint8 RGB image (:func:`tasks.core.image.to_gray`
    in 8-bit units: the colour tolerances here are in grey levels)."""
    return to_gray(rgb) * np.float32(255.0)


def _sample(img: np.ndarray, u: np.ndarray, v: np.ndarray, nearest: bool) -> np.ndarray:
    """``img`` at float pixels (u, v) (each (H, W)); NaN (or 0 for integers) outside."""
    import cv2

    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    src = np.ascontiguousarray(img, np.float32)
    shape = np.shape(u)
    if max(shape) >= 32767:  # remap's maps are at most 32766 wide: sample as rows of 4096
        n = int(np.prod(shape))
        pad = (-n) % 4096
        uu = np.pad(np.ravel(u).astype(np.float32), (0, pad)).reshape(-1, 4096)
        vv = np.pad(np.ravel(v).astype(np.float32), (0, pad)).reshape(-1, 4096)
        out = cv2.remap(src, uu, vv, interp, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=float("nan"))  # fmt: skip
        return out.reshape(-1)[:n].reshape(shape)
    return cv2.remap(src, u.astype(np.float32), v.astype(np.float32), interp,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))  # fmt: skip


def scene_flow(a: Frame, b: Frame, flow_ba: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points of B's pixels and of their flow partners in A.

    Returns ``(X_b, X_a)``, each (H, W, 3) float64 metres (NaN where either depth is unknown
    or the partner falls outside A).  A's depth is sampled at the partner by nearest
    neighbour, so that no depth is mixed across an object's edge."""
    h, w = b.depth_z_m.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    ua, va = u + flow_ba[..., 0], v + flow_ba[..., 1]
    za = _sample(a.depth_z_m, ua, va, nearest=True)
    Xb = backproject_map(b.depth_z_m, b.K, b.cam_from_world)
    # A's points at the partner pixels: lift (ua, va, za) in A's camera
    Ki = np.linalg.inv(np.asarray(a.K, np.float64))
    rays = np.stack([ua, va, np.ones_like(ua)], axis=-1).astype(np.float64) @ Ki.T
    pa = check_pose(a.cam_from_world)
    Xa = (rays * za[..., None] - pa[:, 3]) @ pa[:, :3]
    return Xb, Xa


def moving_mask(
    a: Frame,
    b: Frame,
    flow_ba: np.ndarray,
    flow_ab: np.ndarray,
    min_motion_m: float = 0.01,
    rel_motion: float = 0.01,
    max_fb_px: float = 1.5,
    open_px: int = 2,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels of B that the flow moves between A and B.

    Returns ``(moving (H, W) bool, X_b, X_a)`` (the scene flow of :func:`scene_flow`).  A
    pixel moved when its 3D displacement exceeds ``min_motion_m + rel_motion * depth`` and
    its flow is forward-backward consistent within ``max_fb_px``; the mask is then opened
    with a disk of radius ``open_px`` (isolated errors go).  Whether the static model fails
    there too is :func:`estimate_motions`' test, per segment."""
    import cv2

    Xb, Xa = scene_flow(a, b, flow_ba)
    disp = np.linalg.norm(Xb - Xa, axis=2)
    h, w = b.depth_z_m.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    ua, va = u + flow_ba[..., 0], v + flow_ba[..., 1]
    back_u = _sample(flow_ab[..., 0], ua, va, nearest=False)
    back_v = _sample(flow_ab[..., 1], ua, va, nearest=False)
    fb = np.hypot(flow_ba[..., 0] + back_u, flow_ba[..., 1] + back_v)
    z = np.asarray(b.depth_z_m, np.float64)
    with np.errstate(invalid="ignore"):
        moving = (disp > min_motion_m + rel_motion * z) & (fb <= max_fb_px)
    if open_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * open_px + 1, 2 * open_px + 1))
        moving = cv2.morphologyEx(moving.astype(np.uint8), cv2.MORPH_OPEN, k).astype(bool)
    return moving, Xb, Xa


def segments(mask: np.ndarray, min_pixels: int) -> list[np.ndarray]:
    """Connected components (8-connected) of ``mask`` with at least ``min_pixels`` pixels,
    largest first: a list of (H, W) bool masks."""
    import cv2

    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    order = sorted(range(1, n), key=lambda i: -stats[i, cv2.CC_STAT_AREA])
    return [labels == i for i in order if stats[i, cv2.CC_STAT_AREA] >= min_pixels]


def fit_rigid(
    Xa: np.ndarray,
    Xb: np.ndarray,
    threshold_m: float,
    iterations: int = 200,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Rigid motion M (4, 4) with Xb ~ M Xa from (N, 3) correspondences with outliers.

    RANSAC over minimal 3-point Kabsch fits, then a least-squares refit on the inliers (those
    within ``threshold_m``).  Returns ``(M, inlier (N,) bool)``; ValueError for < 3 points."""
    Xa, Xb = np.asarray(Xa, np.float64), np.asarray(Xb, np.float64)
    n = len(Xa)
    if n < 3:
        raise ValueError(f"fit_rigid needs at least 3 correspondences, got {n}")
    rng = np.random.default_rng(seed)
    best, best_count = None, -1
    for _ in range(int(iterations)):
        idx = rng.choice(n, 3, replace=False)
        try:
            _, R, t = umeyama(Xa[idx], Xb[idx], with_scale=False)
        except np.linalg.LinAlgError:
            continue
        inl = np.linalg.norm(Xa @ R.T + t - Xb, axis=1) < threshold_m
        count = int(inl.sum())
        if count > best_count:
            best, best_count = inl, count
    if best is None or best_count < 3:
        best = np.ones(n, bool)
    for _ in range(3):  # refit on the inliers, which may grow
        _, R, t = umeyama(Xa[best], Xb[best], with_scale=False)
        new = np.linalg.norm(Xa @ R.T + t - Xb, axis=1) < threshold_m
        if new.sum() < 3 or np.array_equal(new, best):
            break
        best = new
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    return M, best


@dataclass(frozen=True)
class Alignment:
    """:func:`align_earlier`'s result: ``frame`` A with its camera corrected (or A itself);
    ``static_share`` / ``aligned_share``: the share of B's pixels of known depth whose flow
    partner in A the given pose, and the re-estimated one, reproject within ``max_px``;
    ``applied``."""

    frame: Frame
    static_share: float
    aligned_share: float
    applied: bool


def align_earlier(
    a: Frame,
    b: Frame,
    flow_ba: np.ndarray,
    max_px: float = 2.0,
    min_share: float = 0.5,
    margin: float = 0.15,
    max_points: int = 20000,
    seed: int = 0,
) -> Alignment:
    """A's camera re-estimated from B's points and their optical-flow partners in A.

    B's pixels of known depth, lifted to the world by B's depth and pose, and their partners
    in A (``flow_ba``; up to ``max_points`` of them) give A's pose by RANSAC PnP (OpenCV
    ``solvePnPRansac``, started at the given pose, inliers within ``max_px``).  Where the new
    pose reprojects at least ``min_share`` of them within ``max_px`` and ``margin`` more
    than the given pose does, the given poses are taken to be off and A's camera is the new
    one (what moves is then found relative to the static scene); otherwise A is kept.

    In the image, not in 3D: two frames a few centimetres apart see a depth error of B's as a
    small shift in A, so a noisy depth map (a plane sweep's) does not pass for a pose error,
    where a pose error of a centimetre or a fraction of a degree shifts every pixel."""
    import cv2

    h, w = b.depth_z_m.shape
    Xb = backproject_map(b.depth_z_m, b.K, b.cam_from_world).reshape(-1, 3)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    ua, va = (u + flow_ba[..., 0]).ravel(), (v + flow_ba[..., 1]).ravel()
    inside = (ua >= -0.5) & (ua <= w - 0.5) & (va >= -0.5) & (va <= h - 0.5)
    valid = np.isfinite(Xb).all(axis=1) & inside  # NaN where B's depth is unknown
    if valid.sum() < 100:
        return Alignment(a, 0.0, 0.0, False)
    idx = np.flatnonzero(valid)
    if len(idx) > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(idx, max_points, replace=False))
    X, uv = Xb[idx], np.stack([ua[idx], va[idx]], axis=1)
    K = np.asarray(a.K, np.float64)
    given = check_pose(a.cam_from_world)

    def share(pose: np.ndarray) -> float:
        pu, pv, pz = project_uvz(K, pose, X)
        err = np.hypot(pu - uv[:, 0], pv - uv[:, 1])
        return float(np.mean((pz > 0) & (err < max_px)))

    static_share = share(given)
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(given[:, :3]))
    tvec = given[:, 3].reshape(3, 1).copy()
    cv2.setRNGSeed(int(seed))
    ok, rvec, tvec, _ = cv2.solvePnPRansac(
        X, uv, K, None, rvec, tvec, useExtrinsicGuess=True, iterationsCount=200,
        reprojectionError=float(max_px), confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE,
    )  # fmt: skip
    if not ok:
        return Alignment(a, static_share, 0.0, False)
    pose = np.hstack([cv2.Rodrigues(rvec)[0], np.asarray(tvec, np.float64).reshape(3, 1)])
    aligned_share = share(pose)
    if aligned_share < min_share or aligned_share <= static_share + margin:
        return Alignment(a, static_share, aligned_share, False)
    moved = Frame(a.name, a.rgb, a.depth_z_m, a.K, pose, a.time)
    return Alignment(moved, static_share, aligned_share, True)


def extrapolate(motion: np.ndarray, dt_ab: float, dt: float) -> np.ndarray:
    """The (4, 4) motion over ``dt`` frames at the constant velocity of ``motion`` over
    ``dt_ab`` frames: exp((dt / dt_ab) log M) (a screw motion at constant speed)."""
    from scipy.linalg import expm, logm

    M = to_matrix(motion)
    if np.allclose(M, np.eye(4), atol=1e-12):
        return np.eye(4)
    L = np.real(logm(M))
    out = np.real(expm(L * (float(dt) / float(dt_ab))))
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def extrapolate_about(motion: np.ndarray, point: np.ndarray, dt_ab: float, dt: float) -> np.ndarray:
    """The (4, 4) motion over ``dt`` frames when the body point at ``point`` (its position at
    the later frame, world) moves at constant velocity and the body turns at constant
    angular velocity about it: X' = R^s (X - p) + p + s (p - M^-1 p), s = dt / dt_ab.

    For a ball rolling at constant speed with ``point`` its centre this is exact, where the
    constant twist of :func:`extrapolate` is not (the rolling ball's instantaneous axis, its
    contact line, travels with it); for a body turning in place about an axis through
    ``point``, or sliding, both are exact."""
    from scipy.spatial.transform import Rotation

    M = to_matrix(motion)
    s = float(dt) / float(dt_ab)
    p = np.asarray(point, np.float64).reshape(3)
    p_before = np.linalg.solve(M[:3, :3], p - M[:3, 3])
    Rs = Rotation.from_rotvec(Rotation.from_matrix(M[:3, :3]).as_rotvec() * s).as_matrix()
    out = np.eye(4)
    out[:3, :3] = Rs
    out[:3, 3] = p + s * (p - p_before) - Rs @ p
    return out


def _residual(
    X: np.ndarray,
    other: Frame,
    grey_self: np.ndarray,
    grey_other: np.ndarray,
    depth_tol: float,
    colour_tol: float,
    occluded_ok: float = 0.0,
) -> np.ndarray:
    """How badly points X (H, W, 3) agree with ``other``'s depth and colour where they
    project: |dz| / (z depth_tol) + |dI| / colour_tol; inf outside or without depth.
    ``occluded_ok`` > 0: points behind the other frame's surface there (it could not see
    them: no evidence either way) get this residual instead."""
    K, pose = np.asarray(other.K, np.float64), check_pose(other.cam_from_world)
    u, v, z = (c.reshape(X.shape[:-1]) for c in project_uvz(K, pose, X.reshape(-1, 3)))
    zo = _sample(other.depth_z_m, u, v, nearest=True)
    go = _sample(grey_other, u, v, nearest=False)
    with np.errstate(invalid="ignore"):
        r = (
            np.abs(z - zo) / (np.maximum(zo, 1e-6) * depth_tol)
            + np.abs(grey_self - go) / colour_tol
        )
        if occluded_ok:  # behind the other frame's surface: it could not see the point
            r = np.where(z > zo * (1.0 + depth_tol), np.float32(occluded_ok), r)
    return np.where(np.isfinite(r) & (z > 1e-6), r, np.inf)


def _hull(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool filled convex hull of ``mask``'s pixels."""
    import cv2

    ys, xs = np.nonzero(mask)
    out = np.zeros(mask.shape, np.uint8)
    if len(xs) >= 3:
        hull = cv2.convexHull(np.stack([xs, ys], axis=1).astype(np.int32))
        cv2.fillConvexPoly(out, hull, 1)
    out[mask] = 1
    return out.astype(bool)


def assign_motion(
    a: Frame,
    Xb: np.ndarray,
    grey_a: np.ndarray,
    grey_b: np.ndarray,
    motions: list[np.ndarray],
    seeds: list[np.ndarray],
    band_px: int = 6,
    depth_tol: float = 0.01,
    colour_tol: float = 20.0,
    tie: float = 0.5,
) -> list[np.ndarray]:
    """Re-label B's pixels in and around each seed segment by the model that explains them.

    ``Xb`` (H, W, 3) B's points in the world (:func:`scene_flow`), ``grey_a`` / ``grey_b``
    the frames' grey levels (:func:`_grey`).  Each pixel's point X_B moved back by a
    candidate model (static: identity, or a
    segment's M^-1) is compared with A's depth and colour there (:func:`_residual`).
    Inside a seed's filled convex hull (where flow found the segment, and the texture-poor
    parts of the same object it skipped) a pixel joins the segment unless the static model
    explains it (residual below 1) better by ``tie``; in a band of ``band_px`` around the
    hull it joins only where the motion explains it (below 1) better than the static model
    (a point A could not see, hidden behind A's surface, counts as static with residual
    0.25).  Where segments overlap, the better motion wins.  Returns
    the new (H, W) bool masks, one per motion (a pixel in at most one)."""
    import cv2

    if not motions:
        return []
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * band_px + 1, 2 * band_px + 1))
    hulls = [_hull(sd) for sd in seeds]
    regions = [cv2.dilate(hl.astype(np.uint8), k).astype(bool) for hl in hulls]
    region = np.logical_or.reduce(regions)
    ys, xs = np.nonzero(region)
    Xr = Xb[ys, xs][None]  # (1, n, 3): _residual works on any (..., 3)
    gr = grey_b[ys, xs][None]
    static = _residual(Xr, a, gr, grey_a, depth_tol, colour_tol, occluded_ok=0.25)[0]
    best_k = np.full(len(ys), -1)
    best_r = np.full(len(ys), np.inf)
    for i, M in enumerate(motions):
        Minv = np.linalg.inv(to_matrix(M))
        r = _residual(Xr @ Minv[:3, :3].T + Minv[:3, 3], a, gr, grey_a, depth_tol, colour_tol)[0]
        inside = hulls[i][ys, xs]
        near = regions[i][ys, xs]
        # inside the hull the segment is the prior: a pixel stays with it unless the static
        # model explains it (residual below 1) better by ``tie`` (shading that turns with a
        # rolling ball fails the motion's colour test, and the pixel still moves with it)
        in_wins = ~((static < 1.0) & (static + tie < r))
        band_wins = (r < static) & (r < 1.0)
        wins = np.where(inside, in_wins, band_wins) & near & (r < best_r)
        best_k[wins], best_r[wins] = i, r[wins]
    out = []
    for i in range(len(motions)):
        m = np.zeros(region.shape, bool)
        take = best_k == i
        m[ys[take], xs[take]] = True
        out.append(m)
    return out


def _merge_similar(seeds, motions, Xa, Xb, valid, threshold_m: float):
    """Segments whose motions move each other's points alike (median difference below
    ``threshold_m``) are one rigid body cut apart (by a texture-poor stretch): merged and
    refitted.  ``valid``: the pixels whose points are known in both frames."""
    i = 0
    while i < len(seeds):
        j = i + 1
        while j < len(seeds):
            both = (seeds[i] | seeds[j]) & valid
            P = Xa[both]
            Mi, Mj = motions[i], motions[j]
            d = np.linalg.norm(
                P @ Mi[:3, :3].T + Mi[:3, 3] - (P @ Mj[:3, :3].T + Mj[:3, 3]), axis=1
            )
            if np.median(d) < threshold_m:
                seeds[i] = seeds[i] | seeds[j]
                motions[i], _ = fit_rigid(P, Xb[both], threshold_m)
                del seeds[j], motions[j]
            else:
                j += 1
        i += 1
    return seeds, motions


def estimate_motions(
    a: Frame,
    b: Frame,
    min_motion_m: float = 0.01,
    rel_motion: float = 0.01,
    min_pixels: int = 150,
    ransac_threshold_m: float = 0.005,
    band_px: int = 6,
    flow_preset: str = "medium",
    seed: int = 0,
    static_fail: float = 0.8,
    flows: tuple[np.ndarray, np.ndarray] | None = None,
) -> list[SegmentMotion]:
    """The moving segments of B and their rigid motions from A (steps 1 to 5 of the module
    doc): connected regions the flow moves by more than the threshold where the static
    model fails too (the median of its residual :func:`_residual`, depth tolerance 1 %,
    colour 8 grey levels, above ``static_fail``).  A segment whose motion explains fewer
    than half of its correspondences is dropped (not one rigid body), and so is one whose
    motion moves its points (median) less than the moving threshold (flow or depth noise
    that passed the mask, not motion).  Segments that one motion explains alike are merged
    (:func:`_merge_similar`).  ``flows``: the optical flows (B to A, A to B) when known
    (:func:`dense_flow`), else computed."""
    if flows is None:
        flows = (dense_flow(b.rgb, a.rgb, flow_preset), dense_flow(a.rgb, b.rgb, flow_preset))
    flow_ba, flow_ab = flows
    flowing, Xb, Xa = moving_mask(a, b, flow_ba, flow_ab, min_motion_m, rel_motion)
    valid = np.isfinite(Xa).all(axis=2) & np.isfinite(Xb).all(axis=2)
    grey_a, grey_b = _grey(a.rgb), _grey(b.rgb)
    static = _residual(Xb, a, grey_b, grey_a, 0.01, 8.0, occluded_ok=1e-6)
    seeds, motions = [], []
    # a segment: a region the flow moves (it finds an object's extent well), where the static
    # model fails: its median residual above ``static_fail`` (flow errors on a static
    # texture, or the scene behind a window whose glass the depth camera sees, fail it on a
    # few pixels, not on most)
    for seg in segments(flowing, min_pixels):
        if np.median(np.minimum(static[seg], 10.0)) <= static_fail:
            continue
        ok = seg & valid
        if ok.sum() < 3:
            continue
        M, inl = fit_rigid(Xa[ok], Xb[ok], ransac_threshold_m, seed=seed)
        if inl.mean() < 0.5:
            continue
        # a motion that moves its own points less than the noise floor is no motion
        P = Xa[ok][inl]
        moved = np.median(np.linalg.norm(P @ M[:3, :3].T + M[:3, 3] - P, axis=1))
        if moved <= min_motion_m + rel_motion * float(np.median(b.depth_z_m[ok])):
            continue
        seeds.append(seg)
        motions.append(M)
    seeds, motions = _merge_similar(seeds, motions, Xa, Xb, valid, ransac_threshold_m)
    masks = assign_motion(a, Xb, grey_a, grey_b, motions, seeds, band_px=band_px)
    out = []
    for m, M, sd in zip(masks, motions, seeds, strict=True):
        if m.sum() < min_pixels:
            continue
        ok = sd & valid
        err = np.linalg.norm(Xa[ok] @ M[:3, :3].T + M[:3, 3] - Xb[ok], axis=1)
        out.append(SegmentMotion(mask=m, motion=M, n_pixels=int(m.sum()),
                                 inliers=float(np.mean(err < ransac_threshold_m)),
                                 median_error_m=float(np.median(err))))  # fmt: skip
    return out
