"""Typed artifacts: what tasks take and return.

An artifact is a dataclass deriving from :class:`Artifact`.  Its fields are either numpy
arrays (stored by the engine as Zarr arrays) or plain JSON data: str, int, float, bool,
None, and lists / dicts of those (stored as Zarr attributes).  Nothing else: the engine
refuses other types so that every result can be stored, reloaded and hashed the same way
on a laptop and on a cluster.

Shapes and units are in each field's comment; frames and pixel conventions are those of
:mod:`tasks.geometry`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _empty(*shape, dtype=np.float64):
    return field(default_factory=lambda: np.zeros(shape, dtype=dtype))


@dataclass
class Artifact:
    """Base class of every task result."""


class InputError(Exception):
    """Bad input a user can fix; the message names the file (or value) and the problem."""


@dataclass
class DatasetMeta(Artifact):
    """What a dataset says about its views before any reconstruction.

    Arrays are indexed by view in the order of ``names``.  Unknown values are NaN.
    """

    names: list  # [N] view names (file stems, e.g. "templeR0001")
    width: list  # [N] image width in pixels, or None where unknown before ingest
    height: list  # [N] image height in pixels
    camera_group: list  # [N] views sharing intrinsics have the same group name
    K: np.ndarray = _empty(0, 3, 3)  # (N, 3, 3) known intrinsics (our convention) or NaN
    cam_from_world: np.ndarray = _empty(0, 3, 4)  # (N, 3, 4) known poses or NaN
    calibration_fixed: bool = False  # True: K is trusted and held fixed in bundle adjustment
    poses_known: bool = False  # True: cam_from_world is given for every view
    metric: bool = False  # True: known poses / calibration are in metres
    # Ground truth (synthetic scenes); empty when absent.
    gt_vertices: np.ndarray = _empty(0, 3)  # (V, 3) metres, world frame
    gt_faces: np.ndarray = _empty(0, 3, dtype=np.int32)  # (F, 3)
    gt_face_object: np.ndarray = _empty(0, dtype=np.int16)  # (F,) index into gt_objects, -1: room
    gt_objects: list = field(
        default_factory=list
    )  # [{"name", "dims_m", "area_m2", "volume_m3", ...}]
    scene_extent_m: float | None = None  # diagonal of the ground-truth scene's bounding box
    roi_min: list | None = None  # optional region of interest, world frame
    roi_max: list | None = None
    source: str = ""  # human-readable description (folder path or "built-in indoor scene")
    skipped: list = field(default_factory=list)  # [{"name", "source", "problem"}] unusable inputs


@dataclass
class ImageArtifact(Artifact):
    """One decoded, validated image (``ingest``)."""

    name: str
    source: str  # file path or "render:<key>"
    ok: bool  # False: unusable, ``problem`` says why; rgb is then empty
    problem: str = ""
    rgb: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)  # (H, W, 3) uint8, sRGB
    camera_group: str = "default"
    scale: float = 1.0  # stored pixels per pixel of the file (< 1 when ingest downscaled)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return int(self.rgb.shape[1]), int(self.rgb.shape[0])


@dataclass
class SparseModel(Artifact):
    """A sparse reconstruction (``sfm``), arrays indexed by view in dataset order.

    ``registered[i]`` is False for views that are not in the model; their pose is NaN.
    Observation ``j`` says that point ``obs_point[j]`` is seen in view ``obs_view[j]`` at
    pixel ``obs_uv[j]`` (our pixel convention).
    """

    names: list  # [N]
    width: list  # [N]
    height: list  # [N]
    registered: np.ndarray = _empty(0, dtype=bool)  # (N,)
    K: np.ndarray = _empty(0, 3, 3)  # (N, 3, 3), our convention
    dist: np.ndarray = _empty(0, 4)  # (N, 4) OpenCV k1, k2, p1, p2 (zeros for a pinhole)
    cam_from_world: np.ndarray = _empty(0, 3, 4)  # (N, 3, 4)
    points_xyz: np.ndarray = _empty(0, 3)  # (P, 3) world frame
    points_rgb: np.ndarray = _empty(0, 3, dtype=np.uint8)  # (P, 3)
    points_error_px: np.ndarray = _empty(0)  # (P,) mean reprojection error
    obs_view: np.ndarray = _empty(0, dtype=np.int32)  # (M,)
    obs_point: np.ndarray = _empty(0, dtype=np.int32)  # (M,)
    obs_uv: np.ndarray = _empty(0, 2)  # (M, 2)
    metric: bool = False  # True: units are metres (known metric poses or calibration rig)
    mean_reprojection_error_px: float = float("nan")
    other_models: list = field(default_factory=list)  # [n_registered] of discarded models
    notes: list = field(default_factory=list)  # human-readable remarks (e.g. discarded views)


@dataclass
class Metrics(Artifact):
    """Flat dotted metric names to numbers (merged into ``metrics.json``)."""

    values: dict = field(default_factory=dict)


@dataclass
class ViewSelection(Artifact):
    """``views``: which views a run uses, and for each reference view its source views.

    Indexed by the views of the SfM model (``names``, dataset order).  ``sources[i]`` lists
    source view indices best first, padded with -1; ``scores[i]`` their global scores.
    ``depth_min_m[i]`` / ``depth_max_m[i]``: z-depth range of the SfM points seen by view i
    (model units; "_m" when metric), NaN when view i is not registered.
    """

    names: list  # [N]
    used: np.ndarray = _empty(0, dtype=bool)  # (N,) the run's subset (views.subset)
    # (N,) views kept out of every dense stage and texturing for evaluation (views.holdout);
    # registered by SfM, never in ``used`` nor in ``sources``.  Empty (0,): none.
    held_out: np.ndarray = _empty(0, dtype=bool)
    sources: np.ndarray = _empty(0, 0, dtype=np.int32)  # (N, k)
    scores: np.ndarray = _empty(0, 0)  # (N, k)
    depth_min_m: np.ndarray = _empty(0)  # (N,)
    depth_max_m: np.ndarray = _empty(0)  # (N,)
    # Region of interest (dataset roi_min / roi_max, frame of the known poses), mapped to the
    # model frame: a model point X is inside when lo <= roi_from_model @ [X, 1] <= hi.
    roi_from_model: np.ndarray = _empty(0, 4)  # (3, 4) similarity [s R | t], or (0, 4): none
    roi_min: list | None = None  # [3] box corner in the roi frame, or None
    roi_max: list | None = None
    units: str = "model"  # "m" when the SfM model is metric


@dataclass
class DepthMap(Artifact):
    """One view's depth (``densify``, ``stereo``, ``depth_camera``), in the SfM model frame."""

    name: str
    depth_z_m: np.ndarray = _empty(0, 0, dtype=np.float32)  # (H, W) z-depth, NaN: unknown
    confidence: np.ndarray = _empty(0, 0, dtype=np.float32)  # (H, W) in [0, 1]
    normals_cam: np.ndarray = _empty(0, 0, 3, dtype=np.float32)  # (H, W, 3) or empty
    K: np.ndarray = _empty(3, 3)  # (3, 3) of the depth map's pixel grid (our convention)
    cam_from_world: np.ndarray = _empty(3, 4)  # (3, 4)
    sources: list = field(default_factory=list)  # names of the views it was computed from
    units: str = "model"  # "m" when the reconstruction is metric
    method: str = ""


@dataclass
class PointCloud(Artifact):
    """A dense point cloud (``densify=pmvs``, ``fuse``), in the SfM model frame.

    Visibility: point ``p`` is seen by views ``vis_views[vis_offsets[p]:vis_offsets[p + 1]]``.
    """

    points_xyz: np.ndarray = _empty(0, 3, dtype=np.float32)  # (P, 3)
    normals: np.ndarray = _empty(0, 3, dtype=np.float32)  # (P, 3) unit, or (0, 3)
    colors: np.ndarray = _empty(0, 3, dtype=np.uint8)  # (P, 3)
    score: np.ndarray = _empty(0, dtype=np.float32)  # (P,) e.g. mean NCC or view count
    source: np.ndarray = _empty(0, dtype=np.int8)  # (P,) 0 MVS, 1 depth camera, 2 stereo
    vis_offsets: np.ndarray = _empty(1, dtype=np.int64)  # (P + 1,)
    vis_views: np.ndarray = _empty(0, dtype=np.int32)  # view indices (SfM model order)
    names: list = field(default_factory=list)  # view names the indices refer to
    units: str = "model"


@dataclass
class TriangleMesh(Artifact):
    """A triangle mesh (``mesh``), in the SfM model frame (metres when ``units == "m"``).

    Faces are counter-clockwise seen from outside (outward normals by the right-hand rule).
    """

    vertices: np.ndarray = _empty(0, 3)  # (V, 3) float64, model frame
    faces: np.ndarray = _empty(0, 3, dtype=np.int32)  # (F, 3) vertex indices
    vertex_normals: np.ndarray = _empty(0, 3, dtype=np.float32)  # (V, 3) unit, or (0, 3)
    vertex_colors: np.ndarray = _empty(0, 3, dtype=np.uint8)  # (V, 3) sRGB, or (0, 3)
    units: str = "model"  # "m" when the reconstruction is metric
    method: str = ""  # e.g. "poisson", "delaunay", "bpa"
    notes: list = field(default_factory=list)  # human-readable remarks (cleaning, trimming)


@dataclass
class TexturedMesh(Artifact):
    """A textured triangle mesh (``texture``), in the SfM model frame like :class:`TriangleMesh`.

    ``mode == "atlas"`` (``texture=mrf``): every face corner has a position in the texture
    atlas ``atlas``, ``corner_px[f, k] = (x, y)`` in atlas pixels with our pixel convention
    (:mod:`tasks.geometry`: centre of the top-left pixel at (0, 0), x right, y down); exports
    convert to OBJ / glTF texture coordinates.  ``mode == "vertex"`` (``texture=vertex``): one
    colour per vertex in ``vertex_colors``; ``atlas`` and ``corner_px`` are empty.
    ``face_view[f]``: index into ``names`` of the view face f takes its texture from, -1 where
    no view sees it (it then shows ``empty_color``); ``face_patch[f]``: its atlas patch (a
    connected set of faces with one view), -1 for those faces.
    """

    vertices: np.ndarray = _empty(0, 3)  # (V, 3) float64, model frame
    faces: np.ndarray = _empty(0, 3, dtype=np.int32)  # (F, 3) vertex indices, CCW outward
    mode: str = "atlas"  # "atlas" | "vertex"
    atlas: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)  # (H, W, 3) sRGB texture image
    corner_px: np.ndarray = _empty(0, 3, 2, dtype=np.float32)  # (F, 3, 2) atlas pixel x, y
    vertex_colors: np.ndarray = _empty(0, 3, dtype=np.uint8)  # (V, 3) sRGB ("vertex" mode)
    face_view: np.ndarray = _empty(0, dtype=np.int32)  # (F,) index into names, -1: unseen
    face_patch: np.ndarray = _empty(0, dtype=np.int32)  # (F,) atlas patch, -1: unseen
    # (F,) True where the face's colour comes from the views (False: empty_color); in vertex
    # mode: all three of its vertices were seen
    face_seen: np.ndarray = _empty(0, dtype=bool)
    names: list = field(default_factory=list)  # view names face_view refers to
    empty_color: list = field(default_factory=lambda: [128, 128, 128])  # sRGB of unseen faces
    units: str = "model"  # "m" when the reconstruction is metric
    method: str = ""  # e.g. "mrf", "vertex"
    stats: dict = field(default_factory=dict)  # texture.* metrics (seam edges, unseen faces, s)
    notes: list = field(default_factory=list)  # human-readable remarks (skipped views)
