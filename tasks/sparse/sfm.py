"""Sparse reconstruction stage: features, matches, camera poses and a sparse point cloud.

Reads
    * :class:`~tasks.core.artifacts.ImageArtifact` (one decoded RGB image per view),
    * :class:`~tasks.core.artifacts.DatasetMeta` (view order, camera groups, known K / poses).

Writes
    * :class:`Features` (one per view), :class:`Matches` (all views), and a
      :class:`~tasks.core.artifacts.SparseModel` (poses, intrinsics, points, observations);
    * :class:`~tasks.core.artifacts.Metrics` (``sfm.*``) against known poses;
    * files: the COLMAP text model ``sparse/``, ``sparse.ply`` (:func:`tasks.io.ply.write_ply`),
      ``sparse_points.png`` (a matplotlib picture of the points and camera centres along three
      axes, for the run report).

Tasks (one per view where the work is per view): ``sfm.extract[<view>]`` reads the
extraction options, ``sfm.match`` the matching ones, ``sfm.map`` / ``sfm.triangulate`` the
mapping ones (:data:`EXTRACT_KEYS`, :data:`MATCH_KEYS`, :data:`MAP_KEYS`,
:data:`TRIANGULATE_KEYS`), so that a matching option does not re-extract features.  The
library functions below take those values as given (a complete dict, e.g.
``pipeline.taskdef.defaults(ColmapSfmConfig, max_ratio=0.7)``); they fill in nothing.

What is pycolmap and what is ours
    * pycolmap (COLMAP 4.2): SIFT extraction (``FeatureExtractor`` on a ``Bitmap``: bit-identical
      to ``pycolmap.extract_features`` on a one-image database and about 1.4x faster), descriptor
      matching and two-view geometric verification (``match_image_pairs``), incremental mapping
      (``incremental_mapping``), triangulation from known poses (``triangulate_points``) and the
      COLMAP text writer (``Reconstruction.write_text``).  pycolmap only talks to files, so
      every call builds a throw-away SQLite database in a ``TemporaryDirectory``.
    * hand-written: image rescaling bookkeeping, pair generation (exhaustive / sequential /
      retrieval, and its coarse pass: vocabulary, bags of words, similarity),
      the database layout (camera, trivial rig, frame and image per view), the conversion of
      COLMAP reconstructions to :class:`SparseModel` in our conventions, point colours and the
      metrics (similarity alignment with :func:`tasks.core.geometry.umeyama`).  The readers of
      Middlebury ``*_par.txt``, ``K.txt`` and COLMAP text models, and the COLMAP writer, are in
      :mod:`tasks.io.colmap_text`.

Matching: which pairs (``sfm.method``, :func:`image_pairs`)
    * ``auto`` (default): ``exhaustive`` up to ``sfm.exhaustive_max_views`` (50) views,
      ``retrieval`` above.  Every data set the tests and presets use (Sceaux 11 views, the
      built-in scene 24, the temple 47) stays exhaustive, with the same matches as before.
    * ``exhaustive``: all n (n - 1) / 2 pairs: quadratic (4,950 pairs at 100 views, 19,900
      at 200).  ``sequential``: view i with i + 1 .. i + ``overlap`` (and i + 2^k,
      ``quadratic_overlap``; around the end with ``loop``, for a ring): for ordered captures
      only (video, a walk around); a folder of unordered photos is no sequence.
    * ``retrieval``: pairs chosen by a coarse pass over the features themselves, in any view
      order: each view's 1,024 descriptors (evenly spread over its list) are quantised on a
      vocabulary of ``retrieval_words`` (1,024) visual words trained (seeded spherical
      k-means) on 32,768 descriptors of the data set itself, so no vocabulary file and no
      download; each view is then a tf-idf bag of words, and it is matched with its
      ``retrieval_neighbors`` (20) most similar views (cosine): at most 20 n pairs, linear.
      pycolmap's own vocabulary tree (``match_vocabtree``) needs a vocabulary file, and
      pycolmap ships none (``VocabTreePairingOptions.vocab_tree_path`` is empty); pycolmap 4.2
      can build one offline (``VisualIndex.build`` and ``write``), but its Python ``query``
      does not return its results, and matching through it would hide the pair selection
      (and its determinism) inside COLMAP's threads, so the coarse pass is ours.
      ``Matches.method`` records the method used (``auto`` resolved).
    * ``spatial``: where the poses are an input (``sfm=known_poses``: a calibrated rig, a
      camera array, a COLMAP model or Middlebury cameras beside the photos), each view with
      its ``spatial_neighbors`` (10) nearest cameras by centre: at most 10 n pairs, and the
      pairs that see the same part of the scene (COLMAP's spatial matcher does the same with
      GPS priors).  InputError where the poses are not known.  ``auto`` does not choose it:
      the built-in scene's known poses are its ground truth, which ``sfm=colmap`` estimates.

    Measured on the built-in scene at 320x240 (fx = fy = 262.5), SIFT defaults, one thread,
    2 cores shared with other work (2026-12-17); pairs tried, matching seconds (the coarse
    pass included: 1.2 s at 50 views, 1.5 s at 200), mapping seconds, registered views,
    camera-centre RMSE relative to the scene extent and mean rotation error:

    ====== ========== ====== ======= ====== ========== ========= =========
    views  method     pairs  match s map s  registered rmse rel  rotation
    ====== ========== ====== ======= ====== ========== ========= =========
    50     exhaustive 1,225  16.3    5.2    50 / 50    7.4e-4    0.069 deg
    50     retrieval  544    8.9     5.2    50 / 50    6.3e-4    0.070 deg
    100    exhaustive 4,950  55.9    19.5   100 / 100  7.6e-4    0.078 deg
    100    retrieval  1,200  16.7    19.1   100 / 100  5.0e-4    0.094 deg
    200    retrieval  2,336  33.4    71.3   200 / 200  6.6e-4    0.101 deg
    ====== ========== ====== ======= ====== ========== ========= =========

    Retrieval keeps every view registered at the same accuracy; its pairs hold every view's
    ring neighbours (at 100 views all of those within 5 steps, 66 % of those 10 steps away;
    at 200 views all within 6 steps) and a few views across the room.  At 25 views the
    default (``auto``) gives matches identical to those of ``exhaustive``, array for array.

    The threshold: exhaustive matching tries n (n - 1) / 2 pairs, retrieval at most 20 n
    (11 n to 12 n here) after a coarse pass of 1 to 2 s.  Matching time alone would favour
    retrieval from about 30 views; 50 keeps exhaustive matching, the most thorough, wherever
    it is affordable (16 s at 50 views here) and every data set used today (47 views at
    most) as it was, and switches before its quadratic cost dominates (56 s at 100 views,
    about 4 x that at 200, where retrieval takes 33 s).

Pixel conventions (see :mod:`tasks.core.geometry`)
    * :attr:`Features.keypoints` are stored in COLMAP's convention (centre of the top-left
      pixel at (0.5, 0.5)) and in full-resolution pixels, exactly as COLMAP's own database would
      hold them, so that they go to pycolmap unchanged.
    * Everything in a :class:`SparseModel` (``K``, ``obs_uv``) is in our (OpenCV) convention;
      conversions go through ``k_to_colmap`` / ``k_from_colmap`` / ``pixels_*_colmap`` only.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pycolmap

from pipeline.artifacts import Progress, export_metrics
from pipeline.taskdef import schema, task
from tasks.core import procpool
from tasks.core.artifacts import (
    DatasetMeta,
    Features,
    ImageArtifact,
    InputError,
    Matches,
    Metrics,
    SparseModel,
)
from tasks.core.geometry import (
    camera_center,
    check_pose,
    k_from_colmap,
    k_to_colmap,
    pixels_from_colmap,
    pixels_to_colmap,
    rotation_angle_deg,
    umeyama,
)
from tasks.core.outputs import SfmOutput
from tasks.io.colmap_text import write_colmap_text
from tasks.io.ply import write_ply

log = logging.getLogger(__name__)

DEFAULT_PARAMS: dict = {
    # --- extraction (extract_features) ---------------------------------------------------
    "max_image_size": 3200,  # px; images are downscaled so that max(w, h) <= this for SIFT
    "max_num_features": 8192,  # SIFT keypoints kept per image (largest scales first)
    "first_octave": -1,  # -1 upsamples once (finds small features); 0 is faster
    "peak_threshold": 0.02 / 3,  # SIFT DoG peak threshold (COLMAP default)
    "edge_threshold": 10.0,  # SIFT edge threshold (COLMAP default)
    "max_num_orientations": 2,  # orientations per keypoint (a keypoint can appear twice)
    "upright": False,  # True: orientation fixed to 0
    "estimate_affine_shape": False,  # affine-covariant SIFT (slower)
    "domain_size_pooling": False,  # DSP-SIFT descriptors (slower)
    "extraction_num_threads": 1,  # threads in one extraction (the engine runs views in parallel)
    # --- matching (match_features) -------------------------------------------------------
    # "auto": exhaustive up to exhaustive_max_views views, retrieval above (module docstring,
    # "Matching"); "exhaustive": all pairs; "sequential": neighbours in view order;
    # "retrieval": each view with its retrieval_neighbors most similar views (a coarse pass
    # over a vocabulary of the data set's own SIFT descriptors); "spatial" (known poses): each
    # view with its spatial_neighbors nearest cameras
    "method": "auto",
    "exhaustive_max_views": 50,  # auto: exhaustive up to this many views, retrieval above
    "retrieval_neighbors": 20,  # retrieval: most similar views matched with each view
    "retrieval_words": 1024,  # retrieval: visual words of the vocabulary (k-means centres)
    "overlap": 10,  # sequential: match view i with i+1 .. i+overlap
    "quadratic_overlap": True,  # sequential: also i+2, i+4, i+8, ... (2^k for k < overlap)
    "loop": False,  # sequential: also wrap around the end of the sequence (a ring of views)
    "spatial_neighbors": 10,  # spatial: each view with this many nearest known cameras
    "max_ratio": 0.8,  # Lowe's ratio test on descriptor distances
    "max_distance": 0.7,  # maximum descriptor distance of a match
    "cross_check": True,  # keep only mutual nearest neighbours
    "max_num_matches": 32768,  # cap of putative matches per pair
    "guided_matching": False,  # re-match guided by the verified F / H
    "min_num_inliers": 15,  # a verified pair needs this many inliers
    "ransac_max_error": 4.0,  # px, two-view RANSAC inlier threshold
    "ransac_confidence": 0.999,
    "ransac_max_num_trials": 10000,
    "ransac_min_inlier_ratio": 0.25,
    "verify_multiple_models": False,  # verification: look for several motions per pair
    "pairs_per_batch": 0,  # pairs per pycolmap call (progress granularity); 0: max(50, P / 10)
    # matching / verification threads (-1: all cores).  1: bit-reproducible.  With several,
    # pycolmap's matcher found about half the putative matches on 2 of 265 pairs of the
    # built-in scene in one of two identical runs (a race inside it); -1 matches ~1.7x faster
    "num_threads": 1,
    "seed": 0,  # PRNG seed of RANSAC and the mapper (with one thread: reproducible results)
    # --- mapping (map_incremental / triangulate_known_poses) ------------------------------
    "camera_model": "SIMPLE_RADIAL",  # unknown intrinsics: SIMPLE_PINHOLE, PINHOLE,
    #                                   SIMPLE_RADIAL, RADIAL or OPENCV
    "focal_factor": 1.2,  # unknown intrinsics: initial focal = focal_factor * max(w, h)
    "refine_intrinsics": None,  # None: hold K fixed iff meta.calibration_fixed; or True / False
    # sfm=colmap when the dataset gives poses (a *_par.txt, a COLMAP model): "ignore" (they
    # only score the result) | "align" (the model moved onto the given cameras by a
    # similarity: their frame and units, the mapper's own poses; what +experiment=photos
    # does).  To hold them fixed instead: sfm=known_poses
    "given_poses": "ignore",
    "min_num_matches": 15,  # mapper ignores pairs with fewer inlier matches
    "min_model_size": 3,  # models with fewer registered views are dropped
    "multiple_models": True,  # mapper: start new models for views the first one misses
    "init_min_num_inliers": 100,  # mapper: inliers of the initial pair
    "init_min_tri_angle": 16.0,  # deg, mapper: triangulation angle of the initial pair
    "abs_pose_min_num_inliers": 30,  # mapper: PnP inliers to register a view
    "abs_pose_max_error": 12.0,  # px, PnP RANSAC threshold
    "filter_max_reproj_error": 4.0,  # px, observations above this are dropped
    "filter_min_tri_angle": 1.5,  # deg, points below this are dropped
    "tri_min_angle": 1.5,  # deg, minimum triangulation angle of a new point
    "mapping_num_threads": 1,  # mapper / bundle adjustment threads (1: bit-reproducible)
}

_CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")

# Initial focal of the throw-away cameras of the matching database (views without a known K;
# their pairs are verified with F / H, which no focal enters).  Matching has always used the
# default sfm.focal_factor here, whatever the config said; it is a constant so that the
# matches (and their key) stay as they were.
MATCH_FOCAL_FACTOR = 1.2


# ------------------------------------------------------------------------------------------
# Helpers
# ------------------------------------------------------------------------------------------


def _colmap_log_level() -> int:
    """COLMAP's glog ``minloglevel`` during our calls: 0 (INFO) when this module's logger is at
    DEBUG, else 1 (WARNING).  Verbosity changes no result, so it is no config value."""
    return 0 if log.isEnabledFor(logging.DEBUG) else 1


@contextlib.contextmanager
def _colmap_log(level: int | None = None):
    """Set COLMAP's glog ``minloglevel`` (default :func:`_colmap_log_level`) during a call."""
    if level is None:
        level = _colmap_log_level()
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = int(level)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def _seed(seed: int) -> None:
    if hasattr(pycolmap, "set_random_seed"):
        pycolmap.set_random_seed(int(seed))


def _finite_k(K) -> bool:
    return K is not None and np.asarray(K).shape == (3, 3) and bool(np.isfinite(K).all())


def _per_view_k(K, n: int) -> list[np.ndarray | None]:
    """K given as None, one (3, 3), a (N, 3, 3) array or a list -> per-view K or None."""
    if K is None:
        return [None] * n
    if isinstance(K, np.ndarray) and K.shape == (3, 3):
        return [K] * n
    Ks = list(K)
    if len(Ks) != n:
        raise ValueError(f"got {len(Ks)} intrinsics for {n} views")
    return [np.asarray(k, np.float64) if _finite_k(k) else None for k in Ks]


def _make_camera(
    camera_id: int,
    width: int,
    height: int,
    K: np.ndarray | None,
    model: str,
    focal_factor: float,
    fixed: bool,
) -> pycolmap.Camera:
    """A pycolmap camera; ``K`` (ours) known -> prior focal, ``fixed`` -> PINHOLE of K."""
    if model not in _CAMERA_MODELS:
        raise ValueError(f"camera_model={model!r}; supported: {_CAMERA_MODELS}")
    if K is not None:
        Kc = k_to_colmap(K)
        fx, fy, cx, cy = Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2]
        if fixed:
            model = "PINHOLE"
    else:
        fx = fy = focal_factor * max(width, height)
        cx, cy = width / 2.0, height / 2.0  # image centre in COLMAP's convention
    f = 0.5 * (fx + fy)
    params = {
        "SIMPLE_PINHOLE": [f, cx, cy],
        "PINHOLE": [fx, fy, cx, cy],
        "SIMPLE_RADIAL": [f, cx, cy, 0.0],
        "RADIAL": [f, cx, cy, 0.0, 0.0],
        "OPENCV": [fx, fy, cx, cy, 0.0, 0.0, 0.0, 0.0],
    }[model]
    cam = pycolmap.Camera(
        model=model, width=int(width), height=int(height), params=params, camera_id=camera_id
    )
    cam.has_prior_focal_length = K is not None
    return cam


def _camera_k_dist(cam: pycolmap.Camera) -> tuple[np.ndarray, np.ndarray]:
    """Our K (3, 3) and OpenCV (k1, k2, p1, p2) from a pycolmap camera."""
    K = k_from_colmap(cam.calibration_matrix())
    p = np.asarray(cam.params, np.float64)
    name = cam.model.name
    dist = np.zeros(4)
    if name == "SIMPLE_RADIAL":
        dist[0] = p[3]
    elif name == "RADIAL":
        dist[:2] = p[3:5]
    elif name == "OPENCV":
        dist[:] = p[4:8]
    elif name not in ("SIMPLE_PINHOLE", "PINHOLE"):
        raise ValueError(f"camera model {name} has no (k1, k2, p1, p2) equivalent")
    return K, dist


def _unique_names(names: Sequence[str]) -> list[str]:
    names = [str(n) for n in names]
    seen: set[str] = set()
    dup = sorted({n for n in names if n in seen or seen.add(n)})
    if dup:
        raise InputError(f"view names must be unique; duplicated: {dup}")
    return names


def _write_database(
    db_path: Path,
    features: Sequence[Features],
    cameras: list[pycolmap.Camera],
    view_camera: list[int],
    descriptors: bool,
) -> list[int]:
    """Write cameras, one trivial rig per camera, one frame + image per view, keypoints.

    ``view_camera[i]`` indexes ``cameras``.  Returns the database image id of each view.
    """
    names = _unique_names([f.name for f in features])
    image_ids: list[int] = []
    with pycolmap.Database.open(str(db_path)) as db:
        camera_ids, rig_ids = [], []
        for cam in cameras:
            cid = db.write_camera(cam, use_camera_id=True)
            rig = pycolmap.Rig()
            rig.add_ref_sensor(pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=cid))
            camera_ids.append(cid)
            rig_ids.append(db.write_rig(rig))
        for name, feat, ci in zip(names, features, view_camera):
            cid = camera_ids[ci]
            image = pycolmap.Image(name=name, camera_id=cid)
            iid = db.write_image(image)
            frame = pycolmap.Frame()
            frame.rig_id = rig_ids[ci]
            frame.add_data_id(
                pycolmap.data_t(
                    sensor_id=pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=cid), id=iid
                )
            )
            fid = db.write_frame(frame)
            image.image_id = iid
            image.frame_id = fid
            db.update_image(image)
            db.write_keypoints(iid, np.ascontiguousarray(feat.keypoints, np.float32))
            if descriptors:
                desc = np.ascontiguousarray(feat.descriptors, np.uint8)
                db.write_descriptors(
                    iid, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, desc)
                )
            image_ids.append(int(iid))
    return image_ids


def _write_two_view_geometries(db_path: Path, matches: Matches, image_ids: list[int]) -> None:
    with pycolmap.Database.open(str(db_path)) as db:
        for p, (i, j) in enumerate(matches.pair_ids):
            m = np.ascontiguousarray(matches.pair(p), np.uint32)
            if len(m) == 0:
                continue
            tvg = pycolmap.TwoViewGeometry()
            tvg.config = int(matches.config[p])
            tvg.inlier_matches = m
            for key in ("F", "E", "H"):
                mat = getattr(matches, key)[p]
                if np.isfinite(mat).all():
                    setattr(tvg, key, np.asarray(mat, np.float64))
            db.write_two_view_geometry(image_ids[int(i)], image_ids[int(j)], tvg)


def _check_matches(features: Sequence[Features], matches: Matches) -> None:
    names = [f.name for f in features]
    if list(matches.names) != names:
        raise InputError(
            f"matches were computed for views {list(matches.names)[:5]}... "
            f"but features are for {names[:5]}..."
        )


def _views_of_meta(features: Sequence[Features], meta: DatasetMeta) -> None:
    names = [f.name for f in features]
    if list(meta.names) != names:
        raise InputError(
            f"meta.names {list(meta.names)[:5]}... differ from features {names[:5]}..."
        )


def _group_cameras(
    features: Sequence[Features],
    meta: DatasetMeta,
    p: dict,
    fixed: bool,
    require_k: bool = False,
) -> tuple[list[pycolmap.Camera], list[int], list[str]]:
    """One camera per ``meta.camera_group``; returns cameras, view -> camera, notes."""
    n = len(features)
    groups = list(meta.camera_group) if meta.camera_group else ["default"] * n
    if len(groups) != n:
        raise InputError(f"meta.camera_group has {len(groups)} entries for {n} views")
    Ks = np.asarray(meta.K, np.float64) if np.size(meta.K) else np.full((n, 3, 3), np.nan)
    order: list[str] = []
    for g in groups:
        if g not in order:
            order.append(g)
    cameras, notes = [], []
    for ci, g in enumerate(order):
        members = [i for i in range(n) if groups[i] == g]
        first = members[0]
        sizes = {(features[i].width, features[i].height) for i in members}
        if len(sizes) > 1:
            raise InputError(f"camera group {g!r} mixes image sizes {sorted(sizes)}")
        K = next((Ks[i] for i in members if _finite_k(Ks[i])), None)
        if K is None and require_k:
            raise InputError(f"camera group {g!r} has no known K (meta.K is NaN)")
        w, h = features[first].width, features[first].height
        cameras.append(
            _make_camera(
                ci + 1, w, h, K, p["camera_model"], p["focal_factor"], fixed and K is not None
            )
        )
        if K is None:
            notes.append(
                f"camera group {g!r}: no known K, {p['camera_model']} with focal "
                f"{p['focal_factor']} * {max(w, h)} px to start"
            )
        elif not fixed:
            log.info(
                "camera group %r (%d views): %s from the dataset's focal %.1f px, refined",
                g,
                len(members),
                p["camera_model"],
                0.5 * (K[0, 0] + K[1, 1]),
            )
    view_camera = [order.index(g) for g in groups]
    return cameras, view_camera, notes


# A focal prior (a K that is not held fixed: the photos' EXIF focal, or a calibration the
# dataset lets SfM refine) is trusted only when at least this share of the verified pairs of
# its views that were verified with K agree with it (COLMAP's configuration CALIBRATED: the
# essential matrix at the prior focal keeps 95 % of the fundamental matrix's inliers; else
# UNCALIBRATED).  Measured: Sceaux at 1/4 and 1/5 size with EXIF priors 1.4 % and 0.0 % off
# the calibrated focal, 51 of 54 pairs CALIBRATED (94 %); lund, whose EXIF says a 35 mm
# equivalent of 35 mm where SfM finds about 26 mm (1035 px against 759-787 px), 60 of 226
# (27 %), and mapping with that prior trusted registers 2 of its 29 views (all 29 without).
PRIOR_MIN_CALIBRATED_SHARE = 0.5
# Fewer such pairs than this are no evidence either way: the prior stays trusted.
PRIOR_MIN_PAIRS = 3


def check_focal_priors(
    cameras: list[pycolmap.Camera],
    view_camera: list[int],
    matches: Matches,
    constant: set[int],
    group_names: Sequence[str] | None = None,
) -> list[str]:
    """Stop trusting the focal priors that the verified pairs disagree with.

    A camera with a prior (``has_prior_focal_length``) that is not held fixed (its id not in
    ``constant``) keeps it when at least :data:`PRIOR_MIN_CALIBRATED_SHARE` of the verified
    pairs of its views, among those verified with both views' K, are CALIBRATED.  Else its
    ``has_prior_focal_length`` is cleared: its prior focal stays the starting value, and
    registration estimates the focal (COLMAP's uncalibrated route) instead of assuming a
    wrong one, with which it registers next to nothing.  Returns the notes, one per
    camera whose prior is dropped, naming it by ``group_names[camera index]`` (cameras are
    changed in place).
    """
    calibrated = int(pycolmap.TwoViewGeometryConfiguration.CALIBRATED)
    uncalibrated = int(pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED)
    verified = np.diff(matches.offsets) > 0 if len(matches.pair_ids) else np.zeros(0, bool)
    counts = {ci: [0, 0] for ci in range(len(cameras))}
    for (i, j), config, ok in zip(matches.pair_ids, matches.config, verified):
        if not ok or int(config) not in (calibrated, uncalibrated):
            continue
        ci, cj = view_camera[int(i)], view_camera[int(j)]
        if not (cameras[ci].has_prior_focal_length and cameras[cj].has_prior_focal_length):
            continue
        for c in {ci, cj}:
            counts[c][0] += int(config) == calibrated
            counts[c][1] += 1
    notes = []
    for ci, cam in enumerate(cameras):
        agree, total = counts[ci]
        if not cam.has_prior_focal_length or cam.camera_id in constant:
            continue
        if total < PRIOR_MIN_PAIRS or agree >= PRIOR_MIN_CALIBRATED_SHARE * total:
            continue
        cam.has_prior_focal_length = False
        name = repr(group_names[ci]) if group_names else str(cam.camera_id)
        notes.append(
            f"camera group {name}: its focal prior {cam.mean_focal_length():.1f} px disagrees "
            f"with the photos (only {agree} of {total} verified pairs fit it): the focal is "
            "estimated from the matches instead"
        )
    return notes


def _sample_colours(
    images: Sequence[ImageArtifact] | None,
    obs_view: np.ndarray,
    obs_point: np.ndarray,
    obs_uv: np.ndarray,
    n_points: int,
) -> np.ndarray | None:
    """(P, 3) uint8 mean colour of each point over its observations (nearest pixel)."""
    if images is None:
        return None
    if obs_view.size and int(obs_view.max()) >= len(images):
        raise ValueError(f"{len(images)} images given for views up to {int(obs_view.max())}")
    acc = np.zeros((n_points, 3))
    cnt = np.zeros(n_points)
    for v in np.unique(obs_view):
        img = images[int(v)]
        if not img.ok or img.rgb.size == 0:
            continue
        sel = obs_view == v
        h, w = img.rgb.shape[:2]
        uv = np.rint(obs_uv[sel]).astype(np.int64)
        u = np.clip(uv[:, 0], 0, w - 1)
        r = np.clip(uv[:, 1], 0, h - 1)
        np.add.at(acc, obs_point[sel], img.rgb[r, u].astype(np.float64))
        np.add.at(cnt, obs_point[sel], 1.0)
    out = np.zeros((n_points, 3), np.uint8)
    ok = cnt > 0
    out[ok] = np.clip(np.rint(acc[ok] / cnt[ok, None]), 0, 255).astype(np.uint8)
    return out


def _model_from_reconstruction(
    rec: pycolmap.Reconstruction,
    names: list[str],
    widths: list[int],
    heights: list[int],
    images: Sequence[ImageArtifact] | None,
    view_camera_id: Sequence[int] | None = None,
    fallback_K: np.ndarray | None = None,
) -> SparseModel:
    """Convert a pycolmap reconstruction (image names = our view names) to a SparseModel.

    Views missing from ``rec`` get their K from their camera ``view_camera_id[i]`` when the
    reconstruction holds it (another view of the group registered), else ``fallback_K``.
    """
    n = len(names)
    index = {name: i for i, name in enumerate(names)}
    registered = np.zeros(n, bool)
    K = np.full((n, 3, 3), np.nan)
    dist = np.full((n, 4), np.nan)
    poses = np.full((n, 3, 4), np.nan)
    image_view: dict[int, int] = {}
    for image_id, image in rec.images.items():
        i = index.get(image.name)
        if i is None:
            continue
        image_view[int(image_id)] = i
        K[i], dist[i] = _camera_k_dist(rec.cameras[image.camera_id])
        if image.has_pose:
            registered[i] = True
            poses[i] = image.cam_from_world().matrix()
    if view_camera_id is not None:
        for i in np.flatnonzero(~np.isfinite(K).all(axis=(1, 2))):
            cid = int(view_camera_id[i])
            if rec.exists_camera(cid):
                K[i], dist[i] = _camera_k_dist(rec.cameras[cid])
    if fallback_K is not None:
        miss = ~np.isfinite(K).all(axis=(1, 2)) & np.isfinite(fallback_K).all(axis=(1, 2))
        K[miss] = fallback_K[miss]
        dist[miss] = 0.0

    point_ids = sorted(int(pid) for pid in rec.points3D.keys())
    P = len(point_ids)
    xyz = np.zeros((P, 3))
    rgb = np.zeros((P, 3), np.uint8)
    err = np.zeros(P)
    ov, op, ouv = [], [], []
    for k, pid in enumerate(point_ids):
        pt = rec.points3D[pid]
        xyz[k] = pt.xyz
        rgb[k] = pt.color
        err[k] = pt.error
        for el in pt.track.elements:
            iid = int(el.image_id)
            ov.append(image_view[iid])
            op.append(k)
            ouv.append(rec.images[iid].points2D[el.point2D_idx].xy)
    obs_view = np.asarray(ov, np.int32)
    obs_point = np.asarray(op, np.int32)
    obs_uv = pixels_from_colmap(np.asarray(ouv, np.float64).reshape(-1, 2))
    colours = _sample_colours(images, obs_view, obs_point, obs_uv, P)
    if colours is not None:
        rgb = colours
    mre = float(rec.compute_mean_reprojection_error()) if P else float("nan")
    return SparseModel(
        names=list(names),
        width=[int(w) for w in widths],
        height=[int(h) for h in heights],
        registered=registered,
        K=K,
        dist=dist,
        cam_from_world=poses,
        points_xyz=xyz,
        points_rgb=rgb,
        points_error_px=err,
        obs_view=obs_view,
        obs_point=obs_point,
        obs_uv=obs_uv,
        mean_reprojection_error_px=mre,
    )


def _empty_model(names, widths, heights, notes) -> SparseModel:
    n = len(names)
    return SparseModel(
        names=list(names),
        width=list(widths),
        height=list(heights),
        registered=np.zeros(n, bool),
        K=np.full((n, 3, 3), np.nan),
        dist=np.full((n, 4), np.nan),
        cam_from_world=np.full((n, 3, 4), np.nan),
        notes=list(notes),
    )


# ------------------------------------------------------------------------------------------
# Extraction
# ------------------------------------------------------------------------------------------


def _extraction_options(p: dict) -> pycolmap.FeatureExtractionOptions:
    opts = pycolmap.FeatureExtractionOptions()
    opts.max_image_size = int(p["max_image_size"])
    opts.num_threads = int(p["extraction_num_threads"])
    opts.use_gpu = False
    s = opts.sift
    s.max_num_features = int(p["max_num_features"])
    s.first_octave = int(p["first_octave"])
    s.peak_threshold = float(p["peak_threshold"])
    s.edge_threshold = float(p["edge_threshold"])
    s.max_num_orientations = int(p["max_num_orientations"])
    s.upright = bool(p["upright"])
    s.estimate_affine_shape = bool(p["estimate_affine_shape"])
    s.domain_size_pooling = bool(p["domain_size_pooling"])
    return opts


def _sift(rgb: np.ndarray, option_values: dict) -> tuple[np.ndarray, np.ndarray, int, int]:
    """SIFT of an (H, W, 3) uint8 image, in a worker process (:mod:`tasks.core.procpool`):
    grey (COLMAP's ``Bitmap.clone_as_grey``), rescaled bilinearly to ``int(W * s) x int(H * s)``
    with ``s = max_image_size / max(W, H)`` when larger, then extraction.  Returns (N, 6)
    float32 keypoints (x, y, a11, a12, a21, a22) at the extraction size, (N, 128) uint8
    descriptors and that size (width, height).  Plain arrays in and out; everything that
    holds the GIL runs here, not in the engine's thread."""
    h, w = rgb.shape[:2]
    bitmap = pycolmap.Bitmap.from_array(rgb).clone_as_grey()
    cap = int(option_values["max_image_size"])
    if cap > 0 and max(w, h) > cap:
        s = cap / max(w, h)
        bitmap.rescale(int(w * s), int(h * s))
    opts = _extraction_options(option_values)
    with _colmap_log():
        extractor = pycolmap.FeatureExtractor.create(opts, device=pycolmap.Device.cpu)
        kps, desc = extractor.extract(bitmap)
    kp = np.array([(k.x, k.y, k.a11, k.a12, k.a21, k.a22) for k in kps], np.float32)
    d = np.asarray(desc.data, np.uint8).reshape(-1, 128)
    return kp.reshape(-1, 6), np.ascontiguousarray(d), bitmap.width, bitmap.height


def extract_features(image: ImageArtifact, K: np.ndarray | None, params: dict) -> Features:
    """SIFT keypoints and descriptors of one view (pycolmap, CPU).

    The image is converted to grey by COLMAP's ``Bitmap.clone_as_grey`` and, when
    ``max(w, h) > max_image_size``, rescaled bilinearly to ``int(w * s) x int(h * s)`` with
    ``s = max_image_size / max(w, h)``, as ``pycolmap.extract_features`` does; keypoints are
    scaled back to full resolution (COLMAP's ``FeatureKeypoint.rescale``), so the result is
    bit-identical to COLMAP's own database extraction.  ``K`` is not used by SIFT; it is in
    the signature so that the engine hashes extraction together with the calibration.
    """
    del K
    p = params
    if not image.ok or image.rgb.size == 0:
        raise InputError(f"image {image.name!r} ({image.source}) is unusable: {image.problem}")
    rgb = np.ascontiguousarray(image.rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise InputError(f"image {image.name!r}: rgb {rgb.dtype} {rgb.shape}, want (H, W, 3) uint8")
    h, w = rgb.shape[:2]
    t0 = time.perf_counter()
    # pycolmap's extraction holds the GIL: in a worker process, extractions run in parallel
    kp, d, nw, nh = procpool.call(_sift, rgb, {k: p[k] for k in EXTRACT_KEYS})
    sx, sy = np.float32(w / nw), np.float32(h / nh)
    kp[:, [0, 2, 4]] *= sx  # x, a11, a21
    kp[:, [1, 3, 5]] *= sy  # y, a12, a22
    log.debug(
        "%s: %d SIFT features at %dx%d in %.2f s",
        image.name,
        len(kp),
        nw,
        nh,
        time.perf_counter() - t0,
    )
    return Features(
        name=image.name,
        width=int(w),
        height=int(h),
        keypoints=kp,
        descriptors=np.ascontiguousarray(d),
        extraction_width=int(nw),
        extraction_height=int(nh),
    )


# ------------------------------------------------------------------------------------------
# Matching
# ------------------------------------------------------------------------------------------


METHODS = ("auto", "exhaustive", "sequential", "retrieval", "spatial")

# The coarse pass of ``retrieval`` (constants: they are part of the code, as its version is).
RETRIEVAL_FEATURES = 1024  # descriptors per view, evenly spread over its list
RETRIEVAL_TRAIN = 32768  # descriptors, evenly drawn from all views, that train the vocabulary
RETRIEVAL_ITERATIONS = 10  # k-means iterations
_BLOCK = 8192  # rows per matrix product (bounds the memory of the coarse pass)


def resolve_method(n: int, params: dict) -> str:
    """The matching method used for ``n`` views: ``method``, with ``auto`` resolved to
    ``exhaustive`` up to ``exhaustive_max_views`` views and to ``retrieval`` above."""
    method = params["method"]
    if method not in METHODS:
        raise ValueError(f"method={method!r}; expected one of {', '.join(METHODS)}")
    if method == "auto":
        return "exhaustive" if n <= int(params["exhaustive_max_views"]) else "retrieval"
    return method


def image_pairs(
    n: int,
    params: dict,
    features: Sequence[Features] | None = None,
    centres: np.ndarray | None = None,
) -> list[tuple[int, int]]:
    """(i, j), i < j, sorted: the view pairs to match (:func:`resolve_method`).

    ``exhaustive``: all n (n - 1) / 2 pairs.  ``sequential``: i with i + 1 .. i + overlap
    (and i + 2^k with ``quadratic_overlap``; around the end with ``loop``).  ``retrieval``:
    :func:`retrieval_pairs` of ``features`` (needed then), at most n * retrieval_neighbors
    pairs.  ``spatial``: i with its ``spatial_neighbors`` nearest of the known camera
    ``centres`` (N, 3) (needed then; ties by index)."""
    p = params
    method = resolve_method(n, p)
    if method == "exhaustive":
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    if method == "spatial":
        C = None if centres is None else np.asarray(centres, np.float64)
        if C is None or C.shape != (n, 3) or not np.all(np.isfinite(C)):
            raise ValueError(f"spatial pairs need the {n} views' known camera centres")
        k = min(int(p["spatial_neighbors"]), n - 1)
        d = np.linalg.norm(C[:, None] - C[None], axis=-1)
        np.fill_diagonal(d, np.inf)
        pairs = set()
        for i in range(n):
            for j in np.argsort(d[i], kind="stable")[:k]:
                pairs.add((min(i, int(j)), max(i, int(j))))
        return sorted(pairs)
    if method == "retrieval":
        if features is None or len(features) != n:
            raise ValueError(f"retrieval pairs need the {n} views' features")
        return retrieval_pairs(
            features, int(p["retrieval_neighbors"]), int(p["retrieval_words"]), int(p["seed"])
        )
    steps = set(range(1, int(p["overlap"]) + 1))
    if p["quadratic_overlap"]:
        steps |= {2**k for k in range(int(p["overlap"]))}
    pairs = set()
    for i in range(n):
        for s in steps:
            j = i + s
            if p["loop"]:
                j %= n
            elif j >= n:
                continue
            if j != i:
                pairs.add((min(i, j), max(i, j)))
    return sorted(pairs)


def _unit_rows(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float32)
    norm = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.maximum(norm, 1e-12)


def _nearest_word(desc: np.ndarray, words: np.ndarray) -> np.ndarray:
    """Index of the most similar (unit) word of each (unit) descriptor, in row blocks."""
    out = np.empty(len(desc), np.int64)
    for s in range(0, len(desc), _BLOCK):
        out[s : s + _BLOCK] = np.argmax(desc[s : s + _BLOCK] @ words.T, axis=1)
    return out


def build_vocabulary(train: np.ndarray, num_words: int, seed: int) -> np.ndarray:
    """(W, D) unit visual words: spherical k-means (seeded, :data:`RETRIEVAL_ITERATIONS`
    iterations) of the unit rows ``train``; W = min(num_words, len(train))."""
    train = _unit_rows(train)
    k = max(1, min(int(num_words), len(train)))
    rng = np.random.default_rng([int(seed), 17])
    words = train[np.sort(rng.choice(len(train), k, replace=False))].copy()
    for _ in range(RETRIEVAL_ITERATIONS):
        assign = _nearest_word(train, words)
        order = np.argsort(assign, kind="stable")
        used, starts = np.unique(assign[order], return_index=True)
        sums = np.add.reduceat(train[order], starts, axis=0)
        words[used] = _unit_rows(sums)  # a word that attracts nothing keeps its place
    return words


def _retrieval_subsample(f: Features) -> np.ndarray:
    """(m, 128) uint8: at most :data:`RETRIEVAL_FEATURES` descriptors, evenly spread."""
    d = np.asarray(f.descriptors).reshape(-1, 128)
    if len(d) > RETRIEVAL_FEATURES:
        d = d[np.linspace(0, len(d) - 1, RETRIEVAL_FEATURES).round().astype(np.int64)]
    return d


def bags_of_words(features: Sequence[Features], num_words: int, seed: int) -> np.ndarray:
    """(N, W) unit tf-idf bags of visual words of the views (a row of zeros: no descriptors).

    The coarse pass of ``retrieval`` matching: :data:`RETRIEVAL_FEATURES` descriptors per view
    (evenly spread over its list), a vocabulary of ``num_words`` words trained on
    :data:`RETRIEVAL_TRAIN` of them (evenly drawn from all views; :func:`build_vocabulary`:
    the data set's own words, no vocabulary file), each view a histogram of its descriptors'
    nearest words weighted by ``log(N / views containing the word)``.  Memory: the training
    sample, the words and the bags; the views are quantised one at a time.
    """
    n = len(features)
    subs = [_retrieval_subsample(f) for f in features]
    counts = np.array([len(d) for d in subs], np.int64)
    total = int(counts.sum())
    if n == 0 or total == 0:
        return np.zeros((n, 1))
    pick = np.arange(total)
    if total > RETRIEVAL_TRAIN:
        pick = np.linspace(0, total - 1, RETRIEVAL_TRAIN).round().astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)])
    view_of = np.searchsorted(starts, pick, side="right") - 1
    train = np.concatenate([subs[v][pick[view_of == v] - starts[v]] for v in np.unique(view_of)])
    words = build_vocabulary(train, num_words, seed)
    tf = np.zeros((n, len(words)))
    for i, d in enumerate(subs):
        if len(d):
            tf[i] = np.bincount(_nearest_word(_unit_rows(d), words), minlength=len(words))
    df = (tf > 0).sum(axis=0)
    bags = tf * np.log(n / np.maximum(df, 1))
    bags /= np.maximum(np.linalg.norm(bags, axis=1, keepdims=True), 1e-12)
    return bags


def view_similarity(features: Sequence[Features], num_words: int, seed: int) -> np.ndarray:
    """(N, N) cosine similarity of the views' :func:`bags_of_words` (diagonal 0; a view
    without descriptors is similar to none)."""
    bags = bags_of_words(features, num_words, seed)
    sim = bags @ bags.T
    np.fill_diagonal(sim, 0.0)
    return sim


def retrieval_pairs(
    features: Sequence[Features], neighbors: int, num_words: int, seed: int
) -> list[tuple[int, int]]:
    """(i, j), i < j, sorted: each view with its ``neighbors`` most similar views by their
    :func:`bags_of_words` (cosine; ties: the lower index; similarity 0: none), both ways
    merged: at most N * neighbors pairs, so matching grows linearly with the views.  The
    similarities are computed in blocks of rows (memory linear in N)."""
    n = len(features)
    if n < 2 or neighbors <= 0:
        return []
    bags = bags_of_words(features, num_words, seed)
    pairs = set()
    rows = max(1, _BLOCK * 16 // n)
    for s in range(0, n, rows):
        block = bags[s : s + rows] @ bags.T
        for r, row in enumerate(block):
            i = s + r
            row[i] = -np.inf
            for j in np.argsort(-row, kind="stable")[:neighbors]:
                if row[j] > 0:
                    pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def _matching_options(p: dict):
    mo = pycolmap.FeatureMatchingOptions()
    mo.use_gpu = False
    mo.num_threads = int(p["num_threads"])
    mo.max_num_matches = int(p["max_num_matches"])
    mo.guided_matching = bool(p["guided_matching"])
    mo.sift.max_ratio = float(p["max_ratio"])
    mo.sift.max_distance = float(p["max_distance"])
    mo.sift.cross_check = bool(p["cross_check"])
    vo = pycolmap.TwoViewGeometryOptions()
    vo.min_num_inliers = int(p["min_num_inliers"])
    vo.multiple_models = bool(p["verify_multiple_models"])
    vo.ransac.max_error = float(p["ransac_max_error"])
    vo.ransac.confidence = float(p["ransac_confidence"])
    vo.ransac.max_num_trials = int(p["ransac_max_num_trials"])
    vo.ransac.min_inlier_ratio = float(p["ransac_min_inlier_ratio"])
    vo.ransac.random_seed = int(p["seed"])  # reseeded per estimate: thread-order independent
    vo.ransac.num_threads = 1
    return mo, vo


def _mat_or_nan(m) -> np.ndarray:
    if m is None:
        return np.full((3, 3), np.nan)
    return np.asarray(m, np.float64).reshape(3, 3)


def match_features(
    features: list[Features],
    params: dict,
    K: list | np.ndarray | None = None,
    progress: Progress = None,
    centres: np.ndarray | None = None,
) -> Matches:
    """Match SIFT descriptors between view pairs and verify them geometrically (pycolmap).

    ``K``: None, one (3, 3) K for all views, or per-view K (list / (N, 3, 3), NaN where
    unknown), our convention.  Pairs whose two views both have a known K are verified with an
    essential matrix (config CALIBRATED); the others with a fundamental matrix.  Pairs come
    from :func:`image_pairs` (``method`` auto / exhaustive / sequential / retrieval /
    spatial, which needs the known camera ``centres`` (N, 3);
    ``Matches.method`` is the one used, ``auto`` resolved) and are sent to pycolmap's
    ``match_image_pairs`` in batches of ``pairs_per_batch`` so that ``progress`` gets a line
    after each batch; results do not depend on the batching (RANSAC is reseeded per pair).
    """
    p = params
    n = len(features)
    names = _unique_names([f.name for f in features])
    method = resolve_method(n, p)
    t0 = time.perf_counter()
    pairs = image_pairs(n, p, features, centres)
    log.info(
        "matching %d views: %s%s, %d pairs in %.1f s",
        n,
        method,
        " (sfm.method=auto)" if p["method"] == "auto" else "",
        len(pairs),
        time.perf_counter() - t0,
    )
    Ks = _per_view_k(K, n)
    empty = Matches(names=names, method=method)
    if not pairs:
        return empty
    batch = int(p["pairs_per_batch"]) or max(50, math.ceil(len(pairs) / 10))
    mo, vo = _matching_options(p)
    cameras = [
        _make_camera(i + 1, f.width, f.height, Ks[i], "SIMPLE_RADIAL", MATCH_FOCAL_FACTOR, True)
        for i, f in enumerate(features)
    ]
    with (
        tempfile.TemporaryDirectory(prefix="sfm_match_") as tmp,
        _colmap_log(),
    ):
        db_path = Path(tmp) / "database.db"
        image_ids = _write_database(db_path, features, cameras, list(range(n)), descriptors=True)
        for start in range(0, len(pairs), batch):
            chunk = pairs[start : start + batch]
            list_path = Path(tmp) / "pairs.txt"
            list_path.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in chunk))
            po = pycolmap.ImportedPairingOptions()
            po.match_list_path = str(list_path)
            pycolmap.match_image_pairs(
                str(db_path),
                matching_options=mo,
                pairing_options=po,
                verification_options=vo,
                device=pycolmap.Device.cpu,
            )
            done = min(start + batch, len(pairs))
            if progress is not None:
                progress(f"matching {done}/{len(pairs)} pairs")
            log.debug("matched %d/%d pairs", done, len(pairs))
        view_of = {iid: i for i, iid in enumerate(image_ids)}
        with pycolmap.Database.open(str(db_path)) as db:
            raw_ids, raw_counts = db.read_num_matches()
            putative = dict(zip((int(x) for x in raw_ids), (int(c) for c in raw_counts)))
            geo_ids, geos = db.read_two_view_geometries()
            geo = dict(zip((int(x) for x in geo_ids), geos))
    rows = []
    for pid in sorted(set(putative) | set(geo)):
        a, b = pycolmap.pair_id_to_image_pair(pid)
        i, j = view_of[int(a)], view_of[int(b)]
        tvg = geo.get(pid)
        m = np.zeros((0, 2), np.uint32) if tvg is None else np.asarray(tvg.inlier_matches)
        m = m.astype(np.uint32).reshape(-1, 2)
        if i > j:  # pycolmap orders pairs by image id; ours by view index
            i, j, m = j, i, m[:, ::-1]
        rows.append((i, j, m, putative.get(pid, 0), tvg))
    rows.sort(key=lambda r: (r[0], r[1]))
    P = len(rows)
    if P == 0:
        return empty
    lengths = np.array([len(r[2]) for r in rows], np.int64)
    out = Matches(
        names=names,
        pair_ids=np.array([(r[0], r[1]) for r in rows], np.int32).reshape(P, 2),
        offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
        inliers=np.ascontiguousarray(np.concatenate([r[2] for r in rows]).astype(np.uint32)),
        num_putative=np.array([r[3] for r in rows], np.int32),
        config=np.array([0 if r[4] is None else int(r[4].config) for r in rows], np.int32),
        F=np.stack([_mat_or_nan(None if r[4] is None else r[4].F) for r in rows]),
        E=np.stack([_mat_or_nan(None if r[4] is None else r[4].E) for r in rows]),
        H=np.stack([_mat_or_nan(None if r[4] is None else r[4].H) for r in rows]),
        method=method,
    )
    verified = int((lengths > 0).sum())
    log.info(
        "matching: %d pairs, %d verified, %d inlier matches in %.1f s",
        P,
        verified,
        int(lengths.sum()),
        time.perf_counter() - t0,
    )
    return out


# ------------------------------------------------------------------------------------------
# Mapping
# ------------------------------------------------------------------------------------------


def _pipeline_options(
    p: dict, refine: bool, constant_cameras: set[int] | None = None
) -> pycolmap.IncrementalPipelineOptions:
    """Mapper options; ``refine`` switches focal / distortion refinement for all cameras
    except ``constant_cameras`` (ids), which registration and bundle adjustment keep fixed."""
    o = pycolmap.IncrementalPipelineOptions()
    if constant_cameras:
        o.constant_cameras = set(constant_cameras)
        o.mapper.constant_cameras = set(constant_cameras)
    o.min_num_matches = int(p["min_num_matches"])
    o.min_model_size = int(p["min_model_size"])
    o.multiple_models = bool(p["multiple_models"])
    o.extract_colors = False  # colours come from the ImageArtifacts, not from files
    o.num_threads = int(p["mapping_num_threads"])
    o.random_seed = int(p["seed"])
    o.ba_refine_focal_length = refine
    o.ba_refine_principal_point = False
    o.ba_refine_extra_params = refine
    o.mapper.init_min_num_inliers = int(p["init_min_num_inliers"])
    o.mapper.init_min_tri_angle = float(p["init_min_tri_angle"])
    o.mapper.abs_pose_min_num_inliers = int(p["abs_pose_min_num_inliers"])
    o.mapper.abs_pose_max_error = float(p["abs_pose_max_error"])
    o.mapper.abs_pose_refine_focal_length = refine
    o.mapper.abs_pose_refine_extra_params = refine
    o.mapper.filter_max_reproj_error = float(p["filter_max_reproj_error"])
    o.mapper.filter_min_tri_angle = float(p["filter_min_tri_angle"])
    o.triangulation.min_angle = float(p["tri_min_angle"])
    return o


def map_incremental(
    features: list[Features],
    matches: Matches,
    meta: DatasetMeta,
    params: dict,
    images: list[ImageArtifact] | None = None,
    progress: Progress = None,
) -> SparseModel:
    """Incremental structure from motion (pycolmap ``incremental_mapping``).

    Cameras: one per ``meta.camera_group``, each refined on its own.  A group with a finite
    ``meta.K`` (a given calibration, or the focal prior of its photos' EXIF, which the folder
    dataset puts there with the principal point at the image centre) starts from it
    (``has_prior_focal_length``, as COLMAP's EXIF priors: registration then uses the focal
    instead of estimating it); with ``meta.calibration_fixed`` (or ``refine_intrinsics``
    False) it is a PINHOLE camera held fixed in registration and bundle adjustment, else
    ``camera_model`` refined from there, its prior trusted only where the verified pairs
    agree with it (:func:`check_focal_priors`).  A group without K gets ``camera_model`` with focal
    ``focal_factor * max(w, h)`` and its centre at the image centre, refined (focal and
    distortion; the principal point stays fixed).

    The largest model (most registered views, then most points) is returned; the others are
    listed in ``other_models`` (their registered counts) and ``notes``.  Seeded and, with
    ``mapping_num_threads`` 1, bit-reproducible.  ``images`` (same order) give point colours.
    """
    p = params
    _check_matches(features, matches)
    _views_of_meta(features, meta)
    names = [f.name for f in features]
    widths = [f.width for f in features]
    heights = [f.height for f in features]
    n = len(features)
    refine = p["refine_intrinsics"]
    if refine is None:
        refine = not bool(meta.calibration_fixed)
    cameras, view_camera, notes = _group_cameras(features, meta, p, fixed=not refine)
    # Held fixed: cameras with a known K when not refining; the others are refined.
    constant = {c.camera_id for c in cameras if not refine and c.has_prior_focal_length}
    groups = list(dict.fromkeys(meta.camera_group)) if meta.camera_group else None
    notes += check_focal_priors(cameras, view_camera, matches, constant, groups)
    refine_any = len(constant) < len(cameras)
    if constant and refine_any:
        notes.append("intrinsics held fixed only for the camera groups with a known K")
    t0 = time.perf_counter()
    _seed(p["seed"])
    registered_count = [0]

    def on_registered(k: int) -> None:
        registered_count[0] += k
        if progress is not None:
            progress(f"mapping: {registered_count[0]}/{n} views registered")

    with tempfile.TemporaryDirectory(prefix="sfm_map_") as tmp, _colmap_log():
        db_path = Path(tmp) / "database.db"
        image_ids = _write_database(db_path, features, cameras, view_camera, descriptors=False)
        _write_two_view_geometries(db_path, matches, image_ids)
        out_dir = Path(tmp) / "sparse"
        out_dir.mkdir()
        (Path(tmp) / "images").mkdir()
        if progress is not None:
            progress(f"mapping {n} views")
        recs = pycolmap.incremental_mapping(
            str(db_path),
            str(Path(tmp) / "images"),
            str(out_dir),
            options=_pipeline_options(p, refine_any, constant),
            initial_image_pair_callback=lambda: on_registered(2),
            next_image_callback=lambda: on_registered(1),
        )
        if not recs:
            notes.append("incremental mapping found no model (too few verified matches?)")
            log.warning("map_incremental: no model from %d views", n)
            return _empty_model(names, widths, heights, notes)

        def size(r):
            return (r.num_reg_images(), r.num_points3D())

        keys = sorted(recs, key=lambda k: size(recs[k]), reverse=True)
        best = recs[keys[0]]
        fallback = np.asarray(meta.K, np.float64) if np.size(meta.K) else None
        model = _model_from_reconstruction(
            best,
            names,
            widths,
            heights,
            images,
            [cameras[c].camera_id for c in view_camera],
            fallback,
        )
        others = [recs[k].num_reg_images() for k in keys[1:]]
    left_out = [names[i] for i in range(n) if not model.registered[i]]
    if others:
        notes.append(f"{len(others)} smaller model(s) discarded, registered views: {others}")
    if left_out:
        notes.append(f"views left out of the model ({len(left_out)}): {', '.join(left_out)}")
    model.other_models = others
    model.notes = notes
    model.metric = False
    log.info(
        "mapping: %d/%d views, %d points, %.2f px in %.1f s",
        int(model.registered.sum()),
        n,
        len(model.points_xyz),
        model.mean_reprojection_error_px,
        time.perf_counter() - t0,
    )
    return model


# A model of fewer registered views is no reconstruction to densify: the run stops there.
MIN_REGISTERED_VIEWS = 3


def require_registered_views(model: SparseModel, matches: Matches, params: dict) -> None:
    """InputError when incremental mapping registered fewer than :data:`MIN_REGISTERED_VIEWS`
    views: how many of how many, the verified view pairs, the mapper's notes and advice.

    ``params``: the mapping values (:data:`MAP_KEYS`; the advice quotes two of them)."""
    n = len(model.names)
    registered = int(np.asarray(model.registered, bool).sum())
    if registered >= MIN_REGISTERED_VIEWS:
        return
    inliers = np.diff(np.asarray(matches.offsets, np.int64))
    verified = int((inliers >= int(params["min_num_matches"])).sum())
    # the mapper's notes on the outcome (no model, smaller models, views left out), not
    # those on the cameras it started from
    outcome = [note for note in model.notes if "model" in note]
    why = "; ".join(outcome) or "the mapper found no larger model"
    raise InputError(
        f"sfm: only {registered} of {n} views registered, at least {MIN_REGISTERED_VIEWS} are "
        f"needed to go on ({verified} view pairs with {params['min_num_matches']} or more "
        f"verified matches; {why}). The photos need texture and overlap: each part of the "
        "scene in 3 or more photos taken a few steps apart, not from one spot; add photos in "
        f"between, or lower sfm.init_min_num_inliers={params['init_min_num_inliers']} and "
        f"sfm.abs_pose_min_num_inliers={params['abs_pose_min_num_inliers']}."
    )


def triangulate_known_poses(
    features: list[Features],
    matches: Matches,
    meta: DatasetMeta,
    params: dict,
    images: list[ImageArtifact] | None = None,
    progress: Progress = None,
) -> SparseModel:
    """Triangulate the verified matches with the given K and poses (``sfm=known_poses``).

    pycolmap's ``triangulate_points`` with the poses and intrinsics held fixed: it
    triangulates, merges and completes tracks, and bundle-adjusts the points only.  All views
    are registered; ``metric = meta.metric``.  Raises InputError without known poses / K.
    """
    p = params
    if not meta.poses_known:
        raise InputError(f"triangulate_known_poses needs known poses; {meta.source!r} has none")
    _check_matches(features, matches)
    _views_of_meta(features, meta)
    names = [f.name for f in features]
    n = len(features)
    poses = np.asarray(meta.cam_from_world, np.float64)
    if poses.shape != (n, 3, 4) or not np.isfinite(poses).all():
        raise InputError(f"meta.cam_from_world {poses.shape} must be finite (N={n}, 3, 4)")
    cameras, view_camera, _ = _group_cameras(features, meta, p, fixed=True, require_k=True)
    t0 = time.perf_counter()
    _seed(p["seed"])
    with tempfile.TemporaryDirectory(prefix="sfm_tri_") as tmp, _colmap_log():
        db_path = Path(tmp) / "database.db"
        image_ids = _write_database(db_path, features, cameras, view_camera, descriptors=False)
        _write_two_view_geometries(db_path, matches, image_ids)
        rec = pycolmap.Reconstruction()
        for cam in cameras:
            rec.add_camera_with_trivial_rig(cam)
        for i in range(n):
            image = pycolmap.Image(
                name=names[i],
                keypoints=pixels_to_colmap(np.zeros((0, 2))),
                camera_id=cameras[view_camera[i]].camera_id,
                image_id=image_ids[i],
            )
            rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(check_pose(poses[i])))
        out_dir = Path(tmp) / "sparse"
        out_dir.mkdir()
        (Path(tmp) / "images").mkdir()
        if progress is not None:
            progress(f"triangulating {len(matches.pair_ids)} pairs over {n} views")
        opts = _pipeline_options(p, refine=False)
        # triangulate_points reads colours from image files whatever extract_colors says (one
        # warning per view); ours come from ``images``, so its warnings are muted here.
        with _colmap_log(max(_colmap_log_level(), 2)):
            rec = pycolmap.triangulate_points(
                rec,
                str(db_path),
                str(Path(tmp) / "images"),
                str(out_dir),
                clear_points=True,
                options=opts,
                refine_intrinsics=False,
            )
        model = _model_from_reconstruction(
            rec, names, [f.width for f in features], [f.height for f in features], images
        )
    model.registered[:] = True
    model.cam_from_world = poses.copy()
    model.metric = bool(meta.metric)
    model.notes = ["poses and intrinsics given (held fixed); points triangulated"]
    log.info(
        "triangulation: %d points, %.2f px in %.1f s",
        len(model.points_xyz),
        model.mean_reprojection_error_px,
        time.perf_counter() - t0,
    )
    return model


def align_to_given_poses(model: SparseModel, meta: DatasetMeta) -> SparseModel:
    """The SfM model moved onto the dataset's cameras (``sfm.given_poses=align``).

    The similarity ``x_given = s R x_sfm + t`` that best maps the registered views' camera
    centres onto the given ones (Umeyama, least squares) is applied to the points and the
    poses: ``X' = s R X + t``, ``cam_from_world' = [R_c R^T | s t_c - R_c R^T t]``, so that
    every point projects where it did (same pixels, same K).  The model then has the given
    frame and, with ``meta.metric``, metres, while keeping the mapper's own poses, which fit
    the photos' features better than a rig calibration's may (on the temple, +experiment=photos
    with 5 views held out: 23.5 dB held-out PSNR against 23.2 dB with the given poses held
    fixed).  With fewer than 3 registered views with a given pose, or centres on one line,
    the model is returned unchanged with a note.
    """
    gt = np.asarray(meta.cam_from_world, np.float64)
    est = np.asarray(model.cam_from_world, np.float64)
    reg = np.asarray(model.registered, bool)
    if gt.shape != est.shape:
        model.notes.append(f"given poses {gt.shape} do not match the model's {est.shape}")
        return model
    use = reg & np.isfinite(gt).all(axis=(1, 2)) & np.isfinite(est).all(axis=(1, 2))
    c_est, c_gt = camera_center(est[use]), camera_center(gt[use])
    if use.sum() < 3 or np.linalg.matrix_rank(c_est - c_est.mean(0), tol=1e-9) < 2:
        note = f"not aligned to the given poses: {int(use.sum())} usable camera centres"
        log.warning("sfm: %s", note)
        model.notes.append(note)
        return model
    s, R, t = umeyama(c_est, c_gt)
    rmse = float(np.sqrt(np.mean(np.sum((s * c_est @ R.T + t - c_gt) ** 2, axis=1))))
    out = dataclasses.replace(model)
    out.points_xyz = s * np.asarray(model.points_xyz, np.float64) @ R.T + t
    poses = est.copy()
    Rc = est[reg, :, :3] @ R.T
    poses[reg, :, :3] = Rc
    poses[reg, :, 3] = s * est[reg, :, 3] - Rc @ t
    out.cam_from_world = poses
    out.metric = bool(meta.metric)
    extent = float(np.linalg.norm(c_gt.max(0) - c_gt.min(0)))
    note = (
        f"aligned to the given poses of {int(use.sum())} views (scale {s:.6g}; camera centres "
        f"within {rmse:.3g} {'m' if meta.metric else 'units'} RMS, {rmse / extent:.2%} of "
        "their extent)"
    )
    log.info("sfm: %s", note)
    out.notes = [*model.notes, note]
    return out


# ------------------------------------------------------------------------------------------
# Metrics
# ------------------------------------------------------------------------------------------


def sfm_metrics(model: SparseModel, meta: DatasetMeta) -> Metrics:
    """``sfm.*`` metrics; pose errors after a similarity alignment to meta's known poses.

    ``sfm.camera_center_rmse_m``: RMSE of the aligned camera centres in GT units;
    ``sfm.camera_center_rmse_rel``: that divided by ``sfm.extent_m``, which is
    ``meta.scene_extent_m`` or, when None, the diagonal of the GT camera centres' bounding box
    (then ``sfm.extent_from_cameras`` is 1); ``sfm.rotation_error_deg`` / ``_max_deg``: angle
    between aligned and GT camera rotations; ``sfm.scale``: GT units per model unit.
    """
    reg = np.asarray(model.registered, bool)
    v: dict = {
        "sfm.registered_views": int(reg.sum()),
        "sfm.total_views": len(model.names),
        "sfm.mean_reprojection_error_px": float(model.mean_reprojection_error_px),
        "sfm.points": len(model.points_xyz),
    }
    if not meta.poses_known:
        return Metrics(values=v)
    if list(meta.names) != list(model.names):
        raise InputError("sfm_metrics: model and meta list different views")
    gt = np.asarray(meta.cam_from_world, np.float64)
    est = np.asarray(model.cam_from_world, np.float64)
    use = reg & np.isfinite(gt).all(axis=(1, 2)) & np.isfinite(est).all(axis=(1, 2))
    c_gt_all = camera_center(gt[np.isfinite(gt).all(axis=(1, 2))])
    if meta.scene_extent_m is not None:
        extent, from_cams = float(meta.scene_extent_m), 0
    else:
        extent = float(np.linalg.norm(c_gt_all.max(0) - c_gt_all.min(0))) if len(c_gt_all) else 0.0
        from_cams = 1
    v["sfm.extent_m"] = extent
    v["sfm.extent_from_cameras"] = from_cams
    nan = float("nan")
    if use.sum() < 3:
        v.update(
            {
                "sfm.camera_center_rmse_m": nan,
                "sfm.camera_center_rmse_rel": nan,
                "sfm.rotation_error_deg": nan,
                "sfm.rotation_error_max_deg": nan,
                "sfm.scale": nan,
            }
        )
        return Metrics(values=v)
    c_est = camera_center(est[use])
    c_gt = camera_center(gt[use])
    s, R, t = umeyama(c_est, c_gt)  # c_gt ~ s R c_est + t
    aligned = s * c_est @ R.T + t
    rmse = float(np.sqrt(np.mean(np.sum((aligned - c_gt) ** 2, axis=1))))
    # x_est = R^T (x_gt - t) / s  =>  rotation of the aligned camera: R_est R^T.
    ang = np.array(
        [
            rotation_angle_deg(Re @ R.T @ Rg.T)
            for Re, Rg in zip(est[use][:, :, :3], gt[use][:, :, :3])
        ]
    )
    v.update(
        {
            "sfm.camera_center_rmse_m": rmse,
            "sfm.camera_center_rmse_rel": rmse / extent if extent > 0 else nan,
            "sfm.rotation_error_deg": float(ang.mean()),
            "sfm.rotation_error_max_deg": float(ang.max()),
            "sfm.scale": float(s),
        }
    )
    return Metrics(values=v)


# ------------------------------------------------------------------------------------------
# Writers
# ------------------------------------------------------------------------------------------


def _picture_axes(points: np.ndarray, metric: bool) -> tuple[np.ndarray, list[str]]:
    """(3, 3) rows = the axes the sparse picture projects on, and their labels.

    A metric model (known poses) keeps its world axes; an SfM frame is arbitrary, so it is
    shown along the principal axes of the points (largest spread first: for a room or a
    table top the third axis is close to the vertical, so panel 1 looks from above), the
    first two turned within their plane to the tightest bounding box.
    """
    if metric or len(points) < 3:
        return np.eye(3), ["x", "y", "z"]
    centred = points - np.median(points, axis=0)
    _, vecs = np.linalg.eigh(np.cov(centred.T))
    axes = vecs[:, ::-1].T.copy()  # decreasing variance
    # In the plane of the first two axes, turn to the angle whose bounding box (2nd-98th
    # percentiles) is smallest: walls and box sides come out parallel to the picture's axes
    # (the principal axes of a square room are arbitrary within its floor).
    uv = centred @ axes[:2].T
    best, best_area = 0.0, np.inf
    for ang in np.deg2rad(np.arange(-44.0, 46.0, 1.0)):  # the smallest turn: axis 1 stays
        c, s_ = np.cos(ang), np.sin(ang)
        rot = uv @ np.array([[c, -s_], [s_, c]])
        lo, hi = np.percentile(rot, [2, 98], axis=0)
        area = float(np.prod(hi - lo))
        if area < best_area - 1e-12 or (area < best_area + 1e-12 and abs(ang) < abs(best)):
            best, best_area = ang, area
    c, s_ = np.cos(best), np.sin(best)
    axes[:2] = np.array([[c, s_], [-s_, c]]) @ axes[:2]
    for a in axes:  # a deterministic sign: largest component positive
        if a[np.argmax(np.abs(a))] < 0:
            a *= -1.0
    if np.linalg.det(axes) < 0:  # keep a right-handed frame
        axes[2] *= -1.0
    return axes, ["axis 1", "axis 2", "axis 3 (least spread)"]


def write_points_picture(model: SparseModel, path: Path, max_points: int = 30000) -> None:
    """A PNG of the sparse points (their colours) and the camera centres, along three axes.

    Three panels project the points on axis pairs (1, 2), (1, 3) and (2, 3) (see
    :func:`_picture_axes`); registered camera centres are red dots with an arrow along the
    viewing direction (+z of the camera).  Limits are the 1st-99th percentiles of
    the points (outliers do not shrink the picture) and the cameras, equal aspect.  At most
    ``max_points`` points are drawn (an even subsample).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    xyz = np.asarray(model.points_xyz, np.float64).reshape(-1, 3)
    rgb = np.asarray(model.points_rgb).reshape(-1, 3)
    keep = np.isfinite(xyz).all(axis=1)
    xyz, rgb = xyz[keep], (rgb[keep] if len(rgb) == len(keep) else None)
    if len(xyz) > max_points:
        sel = np.linspace(0, len(xyz) - 1, max_points).astype(np.int64)
        xyz, rgb = xyz[sel], (rgb[sel] if rgb is not None else None)
    reg = np.asarray(model.registered, bool)
    poses = np.asarray(model.cam_from_world, np.float64).reshape(-1, 3, 4)[reg]
    poses = poses[np.isfinite(poses).all(axis=(1, 2))]
    centres = camera_center(poses) if len(poses) else np.zeros((0, 3))
    looks = poses[:, 2, :3]  # camera +z (viewing direction) in the world frame
    axes, labels = _picture_axes(xyz if len(xyz) >= 3 else centres, bool(model.metric))
    p2, c2, l2 = xyz @ axes.T, centres @ axes.T, looks @ axes.T
    both = np.vstack([p2, c2]) if len(p2) or len(c2) else np.zeros((1, 3))
    if len(p2) >= 10:
        lo = np.minimum(np.percentile(p2, 1, axis=0), c2.min(axis=0) if len(c2) else np.inf)
        hi = np.maximum(np.percentile(p2, 99, axis=0), c2.max(axis=0) if len(c2) else -np.inf)
    else:
        lo, hi = both.min(axis=0), both.max(axis=0)
    span = float(np.max(hi - lo)) if np.isfinite(hi - lo).all() else 0.0
    span = span if span > 0 else 1.0
    lo, hi = lo - 0.05 * span, hi + 0.05 * span
    units = "m" if model.metric else "model units"

    fig = Figure(figsize=(13.5, 4.8), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    colours = rgb / 255.0 if rgb is not None and len(rgb) else "0.3"
    for k, (i, j) in enumerate([(0, 1), (0, 2), (1, 2)]):
        ax = fig.add_subplot(1, 3, k + 1)
        if len(p2):
            ax.scatter(p2[:, i], p2[:, j], s=0.6, c=colours, linewidths=0, rasterized=True)
        if len(c2):
            ax.quiver(
                c2[:, i],
                c2[:, j],
                l2[:, i] * 0.06 * span,
                l2[:, j] * 0.06 * span,
                angles="xy",
                scale_units="xy",
                scale=1,
                color="tab:red",
                width=0.004,
            )
            ax.plot(c2[:, i], c2[:, j], "o", color="tab:red", ms=3.5, label="camera centres")
        ax.set_xlim(lo[i], hi[i])
        ax.set_ylim(lo[j], hi[j])
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel(f"{labels[i]} ({units})")
        ax.set_ylabel(f"{labels[j]} ({units})")
        ax.grid(True, lw=0.3, alpha=0.5)
    fig.suptitle(
        f"Sparse points: {len(model.points_xyz)} points, {int(reg.sum())} of {len(reg)} "
        f"cameras registered (red: centre and viewing direction)"
        + ("" if labels[0] == "x" else "; axes: principal axes of the points")
        + ("" if len(xyz) == len(model.points_xyz) else f"; {len(xyz)} points drawn"),
        fontsize=11,
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")


# ------------------------------------------------------------------------------------------
# Readers
# ------------------------------------------------------------------------------------------


# ------------------------------------------------------------------------------------------
# Stage wiring: config schemas and planners (declarative; the engine runs the tasks)
# ------------------------------------------------------------------------------------------

# map 2: fewer than MIN_REGISTERED_VIEWS registered views stop the run; 3: a focal prior
# the verified pairs disagree with is not trusted (check_focal_priors)
VERSION = {"extract": "1", "match": "1", "map": "3", "triangulate": "1", "metrics": "2"}

# What each task reads (a matching option must not re-extract features).
EXTRACT_KEYS = (
    "max_image_size",
    "max_num_features",
    "first_octave",
    "peak_threshold",
    "edge_threshold",
    "max_num_orientations",
    "upright",
    "estimate_affine_shape",
    "domain_size_pooling",
    "extraction_num_threads",
)
MATCH_KEYS = (
    "method",
    "exhaustive_max_views",
    "retrieval_neighbors",
    "retrieval_words",
    "overlap",
    "quadratic_overlap",
    "loop",
    "spatial_neighbors",
    "max_ratio",
    "max_distance",
    "cross_check",
    "max_num_matches",
    "guided_matching",
    "min_num_inliers",
    "ransac_max_error",
    "ransac_confidence",
    "ransac_max_num_trials",
    "ransac_min_inlier_ratio",
    "verify_multiple_models",
    "pairs_per_batch",
    "num_threads",
    "seed",
)
_MAPPER_KEYS = (
    "camera_model",
    "focal_factor",
    "min_num_matches",
    "min_model_size",
    "multiple_models",
    "init_min_num_inliers",
    "init_min_tri_angle",
    "abs_pose_min_num_inliers",
    "abs_pose_max_error",
    "filter_max_reproj_error",
    "filter_min_tri_angle",
    "tri_min_angle",
    "mapping_num_threads",
    "seed",
)
MAP_KEYS = ("refine_intrinsics", "given_poses", *_MAPPER_KEYS)  # sfm.map (incremental mapping)
TRIANGULATE_KEYS = _MAPPER_KEYS  # sfm.triangulate: intrinsics are never refined

ColmapSfmConfig = schema("ColmapSfmConfig", "tasks.sparse.sfm:plan_colmap", DEFAULT_PARAMS)
# With the dataset's cameras held fixed, refine_intrinsics has nothing to refine.
KnownPosesSfmConfig = schema(
    "KnownPosesSfmConfig",
    "tasks.sparse.sfm:plan_known_poses",
    DEFAULT_PARAMS,
    inert=("refine_intrinsics", "given_poses"),
)
CONFIGS = {("sfm", "colmap"): ColmapSfmConfig, ("sfm", "known_poses"): KnownPosesSfmConfig}


def _given_poses_mode(value) -> str:
    """sfm.given_poses checked: "ignore" or "align"; InputError otherwise."""
    if value not in ("ignore", "align"):
        raise InputError(
            f"sfm.given_poses={value!r}: give ignore or align (to hold the given poses "
            "fixed: sfm=known_poses)"
        )
    return value


def _usable(items: list, meta: DatasetMeta) -> list:
    """The items (features, images) of the views that ingest kept, in ``meta.names`` order."""
    by_name = {it.name: it for it in items}
    return [by_name[n] for n in meta.names]


@task("sfm.extract", version=VERSION["extract"], reads=EXTRACT_KEYS)
def _extract_task(params, image: ImageArtifact) -> Features:
    if not image.ok:  # skipped by ingest (and reported there)
        return Features(name=image.name, width=0, height=0)
    return extract_features(image, None, params)


@task("sfm.match", version=VERSION["match"], reads=MATCH_KEYS)
def _match_task(params, features: list, meta: DatasetMeta, progress=None) -> Matches:
    centres = None
    if params["method"] == "spatial":
        if not meta.poses_known:
            raise InputError(
                "sfm.method=spatial matches each view with its nearest known cameras, but "
                "the data set gives no poses (a rig, a COLMAP model or Middlebury cameras "
                "beside the photos); use sfm.method=auto"
            )
        centres = camera_center(np.asarray(meta.cam_from_world, np.float64))
    return match_features(
        _usable(features, meta), params, K=meta.K, progress=progress, centres=centres
    )


@task("sfm.map", version=VERSION["map"], reads=MAP_KEYS)
def _map_task(params, features, matches, meta, images, progress=None) -> SparseModel:
    """Incremental mapping of the usable views; stops the run (InputError) when fewer than
    :data:`MIN_REGISTERED_VIEWS` register (:func:`require_registered_views`).  With
    ``given_poses`` "align" and poses in ``meta``: moved onto them
    (:func:`align_to_given_poses`)."""
    mode = _given_poses_mode(params["given_poses"])
    model = map_incremental(
        _usable(features, meta), matches, meta, params, _usable(images, meta), progress
    )
    require_registered_views(model, matches, params)
    if mode == "align" and meta.poses_known:
        model = align_to_given_poses(model, meta)
    return model


@task("sfm.triangulate", version=VERSION["triangulate"], reads=TRIANGULATE_KEYS)
def _triangulate_task(params, features, matches, meta, images, progress=None) -> SparseModel:
    return triangulate_known_poses(
        _usable(features, meta), matches, meta, params, _usable(images, meta), progress
    )


@task("sfm.metrics", version=VERSION["metrics"])
def _metrics_task(params, model: SparseModel, meta: DatasetMeta) -> Metrics:
    metrics = sfm_metrics(model, meta)
    metrics.values["sfm.metric_scale"] = int(bool(model.metric))  # 1: metres, 0: arbitrary
    return metrics


def export_model(model: SparseModel, run_dir: Path) -> dict:
    write_colmap_text(model, Path(run_dir) / "sparse")
    write_ply(Path(run_dir) / "sparse.ply", model.points_xyz, colors=model.points_rgb)
    # Beside the COLMAP model, not inside it: sparse/ stays a plain COLMAP text model.
    write_points_picture(model, Path(run_dir) / "sparse_points.png")
    for note in model.notes:
        log.warning("sfm: %s", note)
    return {"sparse": "sparse", "sparse_ply": "sparse.ply", "sparse_points": "sparse_points.png"}


def _plan(g, mapper) -> SfmOutput:
    ing = g.stage("ingest")
    features = g.map(
        _extract_task, {view: {"inputs": {"image": im}} for view, im in ing.images.items()}
    )
    images = list(ing.images.values())
    matches = g.task(
        _match_task,
        inputs={"features": list(features.values()), "meta": ing.meta},
        describes=f"{len(features)} views",
    )
    model = g.task(
        mapper,
        inputs={
            "features": list(features.values()),
            "matches": matches,
            "meta": ing.meta,
            "images": images,
        },
        label="sfm.map",
        exports=export_model,
        describes=f"{len(features)} views",
    )
    metrics = g.task(
        _metrics_task, inputs={"model": model, "meta": ing.meta}, exports=export_metrics
    )
    return SfmOutput(features=features, matches=matches, model=model, metrics=metrics)


def plan_colmap(cfg: dict, g) -> SfmOutput:
    """Per-view SIFT, matching, incremental mapping, metrics."""
    return _plan(g, _map_task)


def plan_known_poses(cfg: dict, g) -> SfmOutput:
    """Per-view SIFT, matching, triangulation with the dataset's cameras, metrics."""
    return _plan(g, _triangulate_task)
