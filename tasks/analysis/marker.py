"""Scale from a printed marker: a ChArUco board (or separate ArUco markers) of known size found
in the photos, its corners triangulated with the SfM cameras, metres per model unit with an
uncertainty.

Reads
    * per view the ingest :class:`~tasks.core.artifacts.ImageArtifact` (task
      ``measure.marker_detect[<view>]``, reads :data:`DETECT_KEYS`): the board's corners found
      in the photo, a :class:`MarkerDetections`; it does not depend on SfM, so a new SfM
      leaves every detection cached;
    * the detections of all views, the :class:`~tasks.core.artifacts.SparseModel` (cameras:
      ``K``, ``dist``, ``cam_from_world``, ``registered``) and, for the check against the
      ground truth, the ingest :class:`~tasks.core.artifacts.DatasetMeta` (task
      ``measure.marker``, reads :data:`TRIANGULATE_KEYS`).

Writes
    * ``measure.marker``: a :class:`MarkerScale`, whose ``values`` are merged into
      metrics.json: ``marker.metres_per_unit``, ``marker.rel_uncertainty``,
      ``marker.markers_seen`` (distinct marker ids found in the registered photos),
      ``marker.views_detected``, ``marker.views_used`` (registered views with an observation
      kept by the triangulation), ``marker.points`` (corners triangulated),
      ``marker.distances`` (corner pairs of known distance), ``marker.ratio_spread_rel``,
      ``marker.reprojection_error_px``, and where the true scale is known (built-in scene:
      the SfM cameras against the true ones) ``marker.true_metres_per_unit`` and
      ``marker.scale_rel_error``; exported as ``measure/marker.json`` (board, per-view counts,
      triangulated points in the model frame).

Board (config values :data:`MARKER_DEFAULTS`): ``marker_square_m > 0``: a ChArUco board as
OpenCV numbers it (``cv2.aruco.CharucoBoard((squares_x, squares_y), square_m, length_m,
dictionary)``, ids from 0, ``marker_legacy`` for boards laid out before OpenCV 4.6);
``marker_square_m = 0``: separate ArUco markers of side ``marker_length_m`` (0: unknown; the
markers are then located, for ``measure.known_distance``, but give no scale).  The dictionary
is the smallest predefined ``DICT_<b>X<b>_<n>`` (``b = marker_bits``) that holds the board's
ids (``n`` = 50, 100, 250, 1000: the smaller dictionaries are the first codes of the larger,
so a board printed from any of them is found), ``DICT_<b>X<b>_250`` for separate markers.

Detection (OpenCV): ``cv2.aruco.CharucoDetector`` (ChArUco corners, refined to sub-pixel
accuracy by OpenCV on the chessboard saddle points) or ``cv2.aruco.ArucoDetector`` with
``CORNER_REFINE_SUBPIX`` (marker corners), on the grey image enlarged 2x (bicubic) when its
long side is under ``UPSCALE_BELOW_PX``: small markers decode more often and the corners
are placed better (measured on the 24 640 x 480 views of the built-in scene's board: 8
instead of 7 views with 4 or more of the 9 corners, 69 instead of 54 corners, 14 instead of
13 views with a marker; distance to the true corners' projections: median 0.068 px both, 90th
percentile 0.15 instead of 0.30 px).
Pixel coordinates follow :mod:`tasks.core.geometry` (OpenCV: the top-left pixel's centre at
(0, 0); the enlargement maps ``u -> (u + 0.5) / 2 - 0.5``).

Triangulation (hand-written numpy: OpenCV's ``triangulatePoints`` takes two views only).  The
observations of the registered views are undistorted to normalised coordinates
(``cv2.undistortPoints`` with the view's K and k1, k2, p1, p2); each point with at least
``marker_min_views`` views is triangulated by the linear DLT (the smallest eigenvector of the
stacked ``x P3 - P1``, ``y P3 - P2`` rows, all points at once), then refined by 5 Gauss-Newton
steps on the reprojection error (pixels: normalised residuals times the view's focal
length).  Observations farther than ``marker_max_error_px`` from their point's projection are
dropped and the point triangulated again; points whose rays meet at less than
``MIN_RAY_ANGLE_DEG`` are dropped.  A point's position uncertainty is ``rms * sqrt(trace(
(J^T J)^-1) / 3)`` (model units; ``rms`` the point's reprojection error, at least 0.05 px).

Scale.  ChArUco: every pair of triangulated chessboard corners has a known distance on the
board (``getChessboardCorners``); separate markers: the 4 sides and 2 diagonals of each
marker.  Metres per model unit = the median of ``known metres / triangulated model units``
over the pairs; its relative uncertainty = the standard deviation of that median over 200
bootstrap resamplings of the views (seeded; the views are what is independent, the pairs of
one view's corners are not), or, with fewer than 3 views, the robust spread of the ratios
(1.4826 MAD) over the square root of the number of points.  ``marker.ratio_spread_rel`` is
that spread over the median.

Measured on ``+experiment=indoor_marker`` (the built-in scene with its 0.20 m board, SfM in
arbitrary units, 24 views at 640 x 480): 0.271669 m per model unit +- 0.022 % (bootstrap)
against the true 0.271528 (from the true cameras): 0.052 % off; 36 distances between the 9
chessboard corners, 41 points with the markers' corners, 14 views, RMS reprojection error
0.40 px (per point, median: the chessboard corners 0.09 px, the markers' corners 0.43 px).
The bootstrap spread leaves out what all views share (the renderer's blur, the SfM cameras'
own errors), hence an error of 2.4 of its sigmas here.  The objects measured with this
scale: :mod:`tasks.analysis.measure` and conf/experiment/indoor_marker.yaml.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.artifacts import Artifact, InputError, Metrics, empty
from tasks.core.artifacts import DatasetMeta, ImageArtifact, SparseModel
from tasks.core.evaluation import model_to_world_similarity
from tasks.core.marker import aruco_dictionary, charuco_board

log = logging.getLogger(__name__)

# The measure stage's marker values (tasks/analysis/measure.py merges them into its schema).
MARKER_DEFAULTS: dict = {
    "marker": False,  # true: find the printed marker below in the photos, metres from it
    "marker_bits": 4,  # bits per side of its ArUco markers (4: DICT_4X4_50 ... _1000)
    "marker_squares_x": 4,  # ChArUco board: squares across (OpenCV's squaresX)
    "marker_squares_y": 4,  # ... and down (squaresY)
    "marker_square_m": 0.05,  # ChArUco square side, metres; 0: separate ArUco markers
    "marker_length_m": 0.0375,  # ArUco marker side, metres (separate markers: 0 = unknown)
    "marker_legacy": False,  # a ChArUco board laid out before OpenCV 4.6 (even squares_y)
    "marker_min_views": 2,  # a corner is triangulated from at least this many views
    "marker_max_error_px": 1.5,  # observations farther from the corner's projection: dropped
}
# ``marker`` too: the tasks exist because it is true (the key contract: a task a value adds
# declares it)
DETECT_KEYS = (
    "marker",
    "marker_bits",
    "marker_squares_x",
    "marker_squares_y",
    "marker_square_m",
    "marker_length_m",
    "marker_legacy",
)
TRIANGULATE_KEYS = (*DETECT_KEYS, "marker_min_views", "marker_max_error_px")

UPSCALE_BELOW_PX = 2000  # images with a shorter long side are enlarged 2x for detection
MIN_RAY_ANGLE_DEG = 2.0  # a point's rays must span at least this angle
GAUSS_NEWTON_STEPS = 5
BOOTSTRAP = 200  # resamplings of the views for the uncertainty
MIN_SIGMA_PX = 0.05  # floor of a point's reprojection error in its position uncertainty


# ------------------------------------------------------------------------------------------
# Artifacts
# ------------------------------------------------------------------------------------------


@dataclass
class MarkerDetections(Artifact, stored_as="marker_detections"):
    """``measure.marker_detect[<view>]``: what was found in one photo (pixels, our
    convention).  ``corner_ids`` (C,) ChArUco corner ids and ``corner_uv`` (C, 2);
    ``marker_ids`` (M,) ArUco ids and ``marker_uv`` (M, 4, 2) their corners in OpenCV's order
    (top-left, top-right, bottom-right, bottom-left of the printed marker)."""

    name: str = ""
    ok: bool = True  # False: the image was unusable (skipped by ingest)
    width: int = 0
    height: int = 0
    corner_ids: np.ndarray = empty(0, dtype=np.int32)
    corner_uv: np.ndarray = empty(0, 2)
    marker_ids: np.ndarray = empty(0, dtype=np.int32)
    marker_uv: np.ndarray = empty(0, 4, 2)


@dataclass
class MarkerScale(Metrics, stored_as="marker_scale"):
    """``measure.marker``: the triangulated marker and the scale it gives.

    ``values``: the ``marker.*`` metrics (module docstring; ``marker.metres_per_unit`` only
    when the marker gives a scale, else ``problem`` says why).  Points, model frame, model
    units: ``point_names`` [P] (``"corner:<id>"`` a ChArUco corner, ``"marker:<id>:<k>"``
    corner k of an ArUco marker), ``points_model`` (P, 3), ``point_views`` (P,) views kept,
    ``point_error_px`` (P,) RMS reprojection error, ``point_sigma`` (P,) position
    uncertainty.  ``board``: the board's description; ``per_view``: ``[{name, corners,
    markers, used}]``.
    """

    board: dict = field(default_factory=dict)
    problem: str = ""
    point_names: list = field(default_factory=list)
    points_model: np.ndarray = empty(0, 3)
    point_views: np.ndarray = empty(0, dtype=np.int32)
    point_error_px: np.ndarray = empty(0)
    point_sigma: np.ndarray = empty(0)
    per_view: list = field(default_factory=list)

    def named_point(self, name: str) -> tuple[np.ndarray, float]:
        """``(xyz, sigma)`` (model units) of ``"marker:<id>"`` (the centre of the marker's
        four triangulated corners), ``"marker:<id>:<k>"`` or ``"corner:<id>"``; InputError
        when it was not triangulated."""
        index = {n: i for i, n in enumerate(self.point_names)}
        parts = str(name).split(":")
        if len(parts) == 2 and parts[0] == "marker":
            keys = [f"{name}:{k}" for k in range(4)]
        else:
            keys = [str(name)]
        if not all(k in index for k in keys):
            have = sorted({":".join(n.split(":")[:2]) for n in self.point_names})
            raise InputError(
                f"measure.known_distance: {name!r} was not triangulated (seen in too few "
                f"registered views); triangulated: {', '.join(have) or 'none'}"
            )
        rows = [index[k] for k in keys]
        xyz = np.asarray(self.points_model, np.float64)[rows].mean(0)
        sigma = float(np.sqrt(np.mean(np.asarray(self.point_sigma)[rows] ** 2) / len(rows)))
        return xyz, sigma


# ------------------------------------------------------------------------------------------
# The board
# ------------------------------------------------------------------------------------------


def check_board(p) -> None:
    """InputError for board values (:data:`DETECT_KEYS`) no board can be made of."""
    if p["marker_bits"] not in (4, 5, 6, 7):
        raise InputError(f"measure.marker_bits={p['marker_bits']!r}: use 4, 5, 6 or 7")
    square, length = float(p["marker_square_m"]), float(p["marker_length_m"])
    if square < 0 or length < 0:
        raise InputError("measure.marker_square_m and measure.marker_length_m must be >= 0")
    if square > 0:
        for key in ("marker_squares_x", "marker_squares_y"):
            if int(p[key]) < 2 or int(p[key]) != p[key]:
                raise InputError(f"measure.{key}={p[key]!r}: a ChArUco board needs >= 2")
        if not 0 < length < square:
            raise InputError(
                f"measure.marker_length_m={length} with marker_square_m={square}: the "
                "marker must be smaller than its square (0 < length < square)"
            )


def check_params(p) -> None:
    """InputError for marker values no board or triangulation can be made with (only when
    ``marker`` is on)."""
    check_board(p)
    if int(p["marker_min_views"]) < 2:
        raise InputError(f"measure.marker_min_views={p['marker_min_views']!r}: must be >= 2")
    if not float(p["marker_max_error_px"]) > 0:
        raise InputError(f"measure.marker_max_error_px={p['marker_max_error_px']!r}: > 0")


def make_board(p):
    """``(description, board or None, dictionary)`` of the marker values ``p``: an OpenCV
    ``CharucoBoard`` when ``marker_square_m > 0``, else None (separate markers)."""
    check_board(p)
    bits, square = int(p["marker_bits"]), float(p["marker_square_m"])
    if square > 0:
        sx, sy = int(p["marker_squares_x"]), int(p["marker_squares_y"])
        name, board, dictionary = charuco_board(
            sx, sy, square, float(p["marker_length_m"]), bits, bool(p["marker_legacy"])
        )
        desc = {
            "kind": "charuco",
            "dictionary": name,
            "squares_x": sx,
            "squares_y": sy,
            "square_m": square,
            "marker_m": float(p["marker_length_m"]),
            "legacy": bool(p["marker_legacy"]),
        }
        return desc, board, dictionary
    name, dictionary = aruco_dictionary(bits, 250)
    length = float(p["marker_length_m"])
    desc = {"kind": "markers", "dictionary": name, "marker_m": length if length > 0 else None}
    return desc, None, dictionary


def known_distances(p, names: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(i, j, metres)``: the pairs of ``names`` (point names, see :class:`MarkerScale`)
    whose distance on the printed board is known."""
    desc, board, _ = make_board(p)
    index = {n: k for k, n in enumerate(names)}
    pts: dict[str, np.ndarray] = {}
    if board is not None:  # every pair of chessboard corners
        for cid, xyz in enumerate(np.asarray(board.getChessboardCorners(), np.float64)):
            pts[f"corner:{cid}"] = xyz
        have = [n for n in names if n in pts]
        ii, jj = np.triu_indices(len(have), 1)
        i = np.array([index[have[a]] for a in ii], np.int64)
        j = np.array([index[have[b]] for b in jj], np.int64)
        d = np.array([np.linalg.norm(pts[have[a]] - pts[have[b]]) for a, b in zip(ii, jj)])
        return i, j, d.reshape(-1)
    length = desc["marker_m"]
    out_i, out_j, out_d = [], [], []
    if length:  # sides and diagonals of each marker
        ids = sorted({n.split(":")[1] for n in names if n.startswith("marker:")}, key=int)
        for mid in ids:
            for a in range(4):
                for b in range(a + 1, 4):
                    na, nb = f"marker:{mid}:{a}", f"marker:{mid}:{b}"
                    if na in index and nb in index:
                        out_i.append(index[na])
                        out_j.append(index[nb])
                        out_d.append(length * (math.sqrt(2.0) if b - a == 2 else 1.0))
    return np.array(out_i, np.int64), np.array(out_j, np.int64), np.array(out_d, np.float64)


# ------------------------------------------------------------------------------------------
# Detection
# ------------------------------------------------------------------------------------------


def detect_markers(image: ImageArtifact, p) -> MarkerDetections:
    """The board's corners (ChArUco) and its markers' corners found in ``image``."""
    import cv2

    if not image.ok or image.rgb.size == 0:
        return MarkerDetections(name=image.name, ok=False)
    _, board, dictionary = make_board(p)
    rgb = np.ascontiguousarray(image.rgb)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
    h, w = gray.shape[:2]
    up = 2 if max(h, w) < UPSCALE_BELOW_PX else 1
    if up > 1:
        gray = cv2.resize(gray, (w * up, h * up), interpolation=cv2.INTER_CUBIC)
    dp = cv2.aruco.DetectorParameters()
    dp.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    ch_uv = ch_ids = None
    if board is not None:
        det = cv2.aruco.CharucoDetector(board, cv2.aruco.CharucoParameters(), dp)
        ch_uv, ch_ids, m_uv, m_ids = det.detectBoard(gray)
    else:
        m_uv, m_ids, _ = cv2.aruco.ArucoDetector(dictionary, dp).detectMarkers(gray)

    def ours(uv) -> np.ndarray:  # the enlarged image's pixels -> ours
        return (np.asarray(uv, np.float64) + 0.5) / up - 0.5

    out = MarkerDetections(name=image.name, width=w, height=h)
    if ch_ids is not None and len(ch_ids):
        out.corner_ids = np.asarray(ch_ids, np.int32).reshape(-1)
        out.corner_uv = ours(ch_uv).reshape(-1, 2)
    if m_ids is not None and len(m_ids):
        out.marker_ids = np.asarray(m_ids, np.int32).reshape(-1)
        out.marker_uv = ours(np.asarray(m_uv).reshape(-1, 4, 2))
    return out


# ------------------------------------------------------------------------------------------
# Triangulation
# ------------------------------------------------------------------------------------------


def normalised(uv: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    """(N, 2) pixels (our convention) -> (N, 2) undistorted normalised camera coordinates."""
    import cv2

    uv = np.asarray(uv, np.float64).reshape(-1, 1, 2)
    d = np.zeros(4) if dist is None or len(dist) == 0 else np.asarray(dist, np.float64)
    return cv2.undistortPoints(uv, np.asarray(K, np.float64), d.reshape(-1)).reshape(-1, 2)


def triangulate(
    xn: np.ndarray,
    point: np.ndarray,
    cam_from_world: np.ndarray,
    focal: np.ndarray,
    n_points: int,
    weight: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Multi-view triangulation of ``n_points`` points (hand-written: DLT + Gauss-Newton).

    ``xn`` (O, 2) normalised observations, ``point`` (O,) their point index,
    ``cam_from_world`` (O, 3, 4) each observation's camera, ``focal`` (O,) its focal length
    (pixels, to measure residuals in pixels), ``weight`` (O,) observation weights (bootstrap
    counts; default 1).  Returns ``(X (P, 3), residual_px (O,), normal (P, 3, 3))`` with
    ``normal`` the Gauss-Newton matrix ``J^T W J`` (pixels^2 per model unit^2); a point
    without two weighted observations is NaN.
    """
    xn = np.asarray(xn, np.float64).reshape(-1, 2)
    point = np.asarray(point, np.int64).reshape(-1)
    P = np.asarray(cam_from_world, np.float64).reshape(-1, 3, 4)
    f = np.asarray(focal, np.float64).reshape(-1)
    w = np.ones(len(point)) if weight is None else np.asarray(weight, np.float64).reshape(-1)
    # DLT: rows x P3 - P1, y P3 - P2 of each observation; A^T A summed per point
    rows = np.concatenate([xn[:, :1] * P[:, 2] - P[:, 0], xn[:, 1:] * P[:, 2] - P[:, 1]], 0)
    rows /= np.maximum(np.linalg.norm(rows, axis=1, keepdims=True), 1e-300)
    ata = np.zeros((n_points, 4, 4))
    np.add.at(
        ata,
        np.concatenate([point, point]),
        np.concatenate([w, w])[:, None, None] * (rows[:, :, None] * rows[:, None, :]),
    )
    count = np.bincount(point, weights=(w > 0).astype(np.float64), minlength=n_points)
    _, vecs = np.linalg.eigh(ata)
    h = vecs[:, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = h[:, :3] / h[:, 3:]
    X[count < 2] = np.nan
    R, t = P[:, :, :3], P[:, :, 3]
    normal = np.zeros((n_points, 3, 3))
    for _ in range(GAUSS_NEWTON_STEPS):
        Xc = np.einsum("oij,oj->oi", R, X[point]) + t
        z = Xc[:, 2]
        proj = Xc[:, :2] / z[:, None]
        r = (proj - xn) * f[:, None]  # pixels
        # d proj / d X = [[1, 0, -x], [0, 1, -y]] / z @ R, in pixels
        D = np.zeros((len(point), 2, 3))
        D[:, 0, 0] = D[:, 1, 1] = 1.0
        D[:, 0, 2], D[:, 1, 2] = -proj[:, 0], -proj[:, 1]
        J = (f / z)[:, None, None] * np.einsum("oij,ojk->oik", D, R)
        normal = np.zeros((n_points, 3, 3))
        grad = np.zeros((n_points, 3))
        np.add.at(normal, point, w[:, None, None] * np.einsum("oji,ojk->oik", J, J))
        np.add.at(grad, point, w[:, None] * np.einsum("oji,oj->oi", J, r))
        ok = (count >= 2) & np.isfinite(X).all(1)
        step = np.zeros_like(X)
        if ok.any():
            damp = 1e-12 * np.trace(normal[ok], axis1=1, axis2=2)[:, None, None] * np.eye(3)
            step[ok] = np.linalg.solve(normal[ok] + damp, -grad[ok][..., None])[..., 0]
        X = X + step
    Xc = np.einsum("oij,oj->oi", R, X[point]) + t
    residual = np.linalg.norm((Xc[:, :2] / Xc[:, 2:3] - xn) * f[:, None], axis=1)
    return X, residual, normal


def _ray_angle_deg(X: np.ndarray, centres: np.ndarray, point: np.ndarray, n: int) -> np.ndarray:
    """(P,) the largest angle between two of each point's viewing rays (from the first
    observation's ray: enough to reject near-parallel rays)."""
    rays = X[point] - centres
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-300)
    first = np.full(n, -1)
    first[point[::-1]] = np.arange(len(point))[::-1]
    cosang = np.einsum("oi,oi->o", rays, rays[first[point]])
    best = np.ones(n)
    np.minimum.at(best, point, cosang)
    return np.degrees(np.arccos(np.clip(best, -1.0, 1.0)))


def _observations(detections: list[MarkerDetections], model: SparseModel):
    """Every observation of a registered view: (names [P], point (O,), view (O,), uv (O, 2))."""
    index = {n: i for i, n in enumerate(model.names)}
    reg = np.asarray(model.registered, bool)
    names: dict[str, int] = {}
    point, view, uv = [], [], []
    for det in detections:
        v = index.get(det.name)
        if v is None or not reg[v] or not det.ok:
            continue
        items = [(f"corner:{int(c)}", xy) for c, xy in zip(det.corner_ids, det.corner_uv)]
        for mid, quad in zip(det.marker_ids, det.marker_uv):
            items += [(f"marker:{int(mid)}:{k}", quad[k]) for k in range(4)]
        for name, xy in items:
            point.append(names.setdefault(name, len(names)))
            view.append(v)
            uv.append(xy)
    return (
        list(names),
        np.asarray(point, np.int64),
        np.asarray(view, np.int64),
        np.asarray(uv, np.float64).reshape(-1, 2),
    )


def _sorted_names(names: list[str]) -> list[int]:
    def key(i):
        parts = names[i].split(":")
        return (parts[0] != "corner", *(int(x) for x in parts[1:]))

    return sorted(range(len(names)), key=key)


def _true_scale(model: SparseModel, meta: DatasetMeta | None) -> float | None:
    if model.metric:
        return 1.0
    if meta is None or not (meta.poses_known and meta.metric):
        return None
    try:
        return float(model_to_world_similarity(model, meta)[0])
    except ValueError as exc:
        log.warning("marker: no true scale to compare with: %s", exc)
        return None


def marker_scale(
    detections: list[MarkerDetections],
    model: SparseModel,
    p,
    meta: DatasetMeta | None = None,
) -> MarkerScale:
    """Triangulate the marker seen in ``detections`` with ``model``'s cameras and compare its
    corner distances with the board's (see the module docstring)."""
    desc, _, _ = make_board(p)
    reg = np.asarray(model.registered, bool)
    by_name = {n: i for i, n in enumerate(model.names)}
    per_view = []
    seen_ids: set[int] = set()
    for det in detections:
        v = by_name.get(det.name)
        registered = v is not None and bool(reg[v])
        if registered:
            seen_ids.update(int(i) for i in det.marker_ids)
        per_view.append(
            {
                "name": det.name,
                "registered": registered,
                "corners": len(det.corner_ids),
                "markers": len(det.marker_ids),
            }
        )
    values: dict = {
        "marker.markers_seen": len(seen_ids),
        "marker.views_detected": sum(
            1 for pv in per_view if pv["registered"] and (pv["corners"] or pv["markers"])
        ),
    }
    out = MarkerScale(values=values, board=desc, per_view=per_view)
    names, point, view, uv = _observations(detections, model)
    if not len(point):
        return _without_scale(
            out, f"the marker was not found in any of the {int(reg.sum())} registered photos"
        )
    K = np.asarray(model.K, np.float64)
    dist = np.asarray(model.dist, np.float64) if len(model.dist) else None
    xn = np.zeros_like(uv)
    for v in np.unique(view):
        sel = view == v
        xn[sel] = normalised(uv[sel], K[v], None if dist is None else dist[v])
    cams = np.asarray(model.cam_from_world, np.float64)[view]
    focal = np.sqrt(K[view, 0, 0] * K[view, 1, 1])
    centres = -np.einsum("oji,oj->oi", cams[:, :, :3], cams[:, :, 3])
    n = len(names)
    keep = np.ones(len(point), bool)
    min_views, max_err = int(p["marker_min_views"]), float(p["marker_max_error_px"])
    for _ in range(4):  # triangulate, drop the far observations, again
        n_views = np.bincount(point[keep], minlength=n)
        keep &= n_views[point] >= min_views
        X, res, normal = triangulate(xn, point, cams, focal, n, keep.astype(np.float64))
        bad = keep & ~(res <= max_err)
        if not bad.any():
            break
        keep &= ~bad
    else:  # the last pass dropped observations: the points without them
        n_views = np.bincount(point[keep], minlength=n)
        keep &= n_views[point] >= min_views
        X, res, normal = triangulate(xn, point, cams, focal, n, keep.astype(np.float64))
    n_views = np.bincount(point[keep], minlength=n)
    angle = np.zeros(n)
    if keep.any():
        angle = _ray_angle_deg(X, centres[keep], point[keep], n)
    good = (n_views >= min_views) & np.isfinite(X).all(1) & (angle >= MIN_RAY_ANGLE_DEG)
    keep &= good[point]
    rms = np.sqrt(
        np.bincount(point[keep], weights=res[keep] ** 2, minlength=n) / np.maximum(n_views, 1)
    )
    order = [i for i in _sorted_names(names) if good[i]]
    if not order:
        return _without_scale(
            out,
            f"no marker corner was seen in {min_views} or more "
            f"registered photos with rays {MIN_RAY_ANGLE_DEG} degrees apart",
        )
    sigma = np.full(n, np.nan)
    for i in order:
        cov = np.linalg.inv(normal[i]) * max(rms[i], MIN_SIGMA_PX) ** 2
        sigma[i] = math.sqrt(max(np.trace(cov), 0.0) / 3)
    out.point_names = [names[i] for i in order]
    out.points_model = X[order]
    out.point_views = n_views[order].astype(np.int32)
    out.point_error_px = rms[order]
    out.point_sigma = sigma[order]
    used_views = sorted({int(v) for v in view[keep]})
    for pv in per_view:
        pv["used"] = bool(pv["registered"] and by_name[pv["name"]] in used_views)
    values.update(
        {
            "marker.points": len(order),
            "marker.views_used": len(used_views),
            "marker.reprojection_error_px": float(np.sqrt(np.mean(res[keep] ** 2))),
        }
    )
    i, j, metres = known_distances(p, out.point_names)
    if not len(metres):
        why = (
            "the marker's size is not known (measure.marker_length_m=0): its corners are "
            "located (for measure.known_distance) but give no scale"
            if desc.get("marker_m") is None
            else "no two corners of known distance were triangulated"
        )
        return _without_scale(out, why)
    units = np.linalg.norm(out.points_model[i] - out.points_model[j], axis=1)
    ratios = metres / units
    s = float(np.median(ratios))
    spread = 1.4826 * float(np.median(np.abs(ratios - s)))
    rel = spread / s / math.sqrt(len(order))
    if len(used_views) >= 3:
        rel = _bootstrap_rel(xn, point, view, cams, focal, keep, good, order, i, j, metres, s)
    values.update(
        {
            "marker.metres_per_unit": s,
            "marker.rel_uncertainty": rel,
            "marker.distances": len(metres),
            "marker.ratio_spread_rel": spread / s,
        }
    )
    true = _true_scale(model, meta)
    if true is not None:
        values["marker.true_metres_per_unit"] = true
        values["marker.scale_rel_error"] = abs(s / true - 1.0)
    log.info(
        "marker: %.6g m per model unit +- %.2g %% from %d distances between %d corners in %d "
        "views (reprojection %.3f px)%s",
        s,
        100 * rel,
        len(metres),
        len(order),
        len(used_views),
        values["marker.reprojection_error_px"],
        f", error {100 * values['marker.scale_rel_error']:.3f} %" if true is not None else "",
    )
    return out


def _without_scale(out: MarkerScale, why: str) -> MarkerScale:
    out.problem = why
    log.warning("marker: no scale: %s", why)
    return out


def _bootstrap_rel(xn, point, view, cams, focal, keep, good, order, i, j, metres, s) -> float:
    """Relative standard deviation of the median ratio over resamplings of the views."""
    rng = np.random.default_rng(0)
    views = np.unique(view[keep])
    slot = np.searchsorted(views, view)
    n = len(good)
    row = np.full(n, -1)
    row[order] = np.arange(len(order))
    medians = []
    for _ in range(BOOTSTRAP):
        counts = np.bincount(rng.integers(0, len(views), len(views)), minlength=len(views))
        w = np.where(keep, counts[np.minimum(slot, len(views) - 1)], 0).astype(np.float64)
        X, _, _ = triangulate(xn, point, cams, focal, n, w)
        nv = np.bincount(point[w > 0], minlength=n)  # a corner appears once per view
        Xo = X[order]
        ok = (nv[order] >= 2) & np.isfinite(Xo).all(1)
        sel = ok[i] & ok[j]
        if not sel.any():
            continue
        r = metres[sel] / np.linalg.norm(Xo[i[sel]] - Xo[j[sel]], axis=1)
        medians.append(float(np.median(r)))
    if len(medians) < BOOTSTRAP // 2:
        return float("nan")
    return float(np.std(medians, ddof=1) / s)


# ------------------------------------------------------------------------------------------
# Export
# ------------------------------------------------------------------------------------------


def marker_document(m: MarkerScale) -> dict:
    """``measure/marker.json``: board, scale, per-view counts, points (model frame)."""
    return {
        "board": dict(m.board),
        "units": "model units (the SfM frame)",
        "metres_per_model_unit": m.values.get("marker.metres_per_unit"),
        "rel_uncertainty": m.values.get("marker.rel_uncertainty"),
        "problem": m.problem or None,
        "metrics": dict(m.values),
        "views": list(m.per_view),
        "points": [
            {
                "name": name,
                "xyz_model": [float(v) for v in xyz],
                "views": int(nv),
                "reprojection_error_px": float(e),
                "sigma_model": float(sg),
            }
            for name, xyz, nv, e, sg in zip(
                m.point_names, m.points_model, m.point_views, m.point_error_px, m.point_sigma
            )
        ],
    }


def export_marker(m: MarkerScale, run_dir) -> dict:
    out = Path(run_dir) / "measure"
    out.mkdir(parents=True, exist_ok=True)
    (out / "marker.json").write_text(json.dumps(marker_document(m), indent=2, default=float))
    return {"marker": "measure/marker.json"}
