"""Typed artifacts: what tasks take and return.

An artifact is a dataclass deriving from :class:`Artifact`.  Its fields are either numpy
arrays (stored by the engine as Zarr arrays) or plain JSON data: str, int, float, bool,
None, and lists / dicts of those (stored as Zarr attributes).  Nothing else: the engine
refuses other types so that every result can be stored, reloaded and hashed the same way
on a laptop and on a cluster.

Shapes and units are in each field's comment; frames and pixel conventions are those of
:mod:`tasks.core.geometry`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.artifacts import Artifact, InputError, Metrics, Progress
from pipeline.artifacts import empty as _empty
from tasks.core.geometry import pixels_from_colmap

__all__ = ["Artifact", "InputError", "Metrics", "Progress"]


@dataclass
class DatasetMeta(Artifact, stored_as="dataset_meta"):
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
class ImageArtifact(Artifact, stored_as="image"):
    """One decoded, validated image (``ingest``)."""

    name: str
    source: str  # "file" (a decoded file) or "render"; never a path (results are content-keyed)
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
class SparseModel(Artifact, stored_as="sparse_model"):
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
class ViewSelection(Artifact, stored_as="view_selection"):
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
class DepthMap(Artifact, stored_as="depth_map"):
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
class PointCloud(Artifact, stored_as="point_cloud"):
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
class TriangleMesh(Artifact, stored_as="triangle_mesh"):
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
class TexturedMesh(Artifact, stored_as="textured_mesh"):
    """A textured triangle mesh (``texture``), in the SfM model frame like :class:`TriangleMesh`.

    ``mode == "atlas"`` (``texture=mrf``): every face corner has a position in the texture
    atlas ``atlas``, ``corner_px[f, k] = (x, y)`` in atlas pixels with our pixel convention
    (:mod:`tasks.core.geometry`: centre of the top-left pixel at (0, 0), x right, y down); exports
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


@dataclass
class DepthFrame(Artifact, stored_as="depth_frame"):
    """One validated depth-camera frame (raw, unfiltered)."""

    name: str
    source: str  # "file" or "render"; never a path (results are content-keyed)
    depth_raw: np.ndarray = _empty(0, 0, dtype=np.uint16)  # (H, W) stored units, 0: missing
    depth_scale: float = 1000.0  # stored units per metre
    K: np.ndarray = _empty(3, 3)  # (3, 3) depth camera (our convention)
    cam_from_world: np.ndarray = _empty(3, 4)  # (3, 4) metres, NaN when no trajectory
    valid_fraction: float = 0.0  # share of non-zero pixels

    @property
    def depth_m(self) -> np.ndarray:
        """(H, W) float32 z-depth in metres, NaN where missing."""
        d = self.depth_raw.astype(np.float32) / np.float32(self.depth_scale)
        d[self.depth_raw == 0] = np.nan
        return d


@dataclass
class StereoPair(Artifact, stored_as="stereo_pair"):
    """One rectified pair: a scene point at left column u is at right column u - d (d >= 0)."""

    name: str
    left_source: str  # "file"; never a path (results are content-keyed)
    right_source: str
    left: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)  # (H, W, 3) uint8 RGB
    right: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)  # (H, W, 3) uint8 RGB, same size
    K: np.ndarray = _empty(3, 3)  # (3, 3) left camera (our convention), NaN when unknown
    baseline_m: float = float("nan")  # metres, NaN when unknown
    cam_from_world: np.ndarray = _empty(3, 4)  # (3, 4) left camera, NaN (no poses)
    gt_disparity_px: np.ndarray = _empty(0, 0, dtype=np.float32)  # (H, W) NaN unknown; (0, 0)
    gt_source: str = ""  # "file" when ground truth was read, "" when none


@dataclass
class RenderedView(Artifact, stored_as="rendered_view"):
    """One rendered view of the indoor scene."""

    name: str
    index: int = 0
    rgb: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)  # (H, W, 3) left/colour camera, sRGB
    rgb_right: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)  # (H, W, 3) rectified partner
    depth_z_m: np.ndarray = _empty(0, 0, dtype=np.float32)  # (H, W) GT z-depth, NaN: no hit
    depth_camera_mm: np.ndarray = _empty(0, 0, dtype=np.uint16)  # (Hd, Wd) mm, 0: missing
    object_id: np.ndarray = _empty(0, 0, dtype=np.int16)  # (H, W) gt_objects index, -1 room
    K: np.ndarray = _empty(3, 3)  # (3, 3) colour camera (left and right)
    K_depth: np.ndarray = _empty(3, 3)  # (3, 3) depth camera
    cam_from_world: np.ndarray = _empty(3, 4)  # (3, 4) left/colour and depth camera
    cam_from_world_right: np.ndarray = _empty(3, 4)  # (3, 4) stereo partner
    stereo_baseline_m: float = 0.10


@dataclass
class StereoDepth(Artifact, stored_as="stereo_depth"):
    """Left-view disparity and depth of one rectified stereo pair (``stereo.sgbm``).

    A pixel has a disparity where it was matched consistently or filled (``filled``);
    NaN where neither.  ``confidence`` is 0 where the disparity is NaN.
    """

    name: str
    disparity_px: np.ndarray  # (H, W) float32 left-view disparity, px, NaN where invalid
    depth_z_m: np.ndarray  # (H, W) float32 z-depth = baseline_m * fx / disparity, NaN invalid
    confidence: np.ndarray  # (H, W) float32 in [0, 1]
    K: np.ndarray  # (3, 3) left camera, our convention
    cam_from_world: np.ndarray  # (3, 4) left camera, NaN where unknown
    baseline_m: float
    filled: np.ndarray  # (H, W) bool: the disparity was filled in, not matched
    min_disparity: int = 0  # px, searched range [min_disparity, min_disparity + num_disparities)
    num_disparities: int = 0
    seconds: float = 0.0  # wall time of compute_disparity


@dataclass
class Features(Artifact, stored_as="features"):
    """SIFT features of one view.

    ``keypoints`` rows are ``x, y, a11, a12, a21, a22``: position in COLMAP's pixel convention
    (top-left pixel centre at (0.5, 0.5); subtract 0.5 for ours) at full resolution, and the
    affine shape (full-resolution pixels), exactly COLMAP's database layout.
    """

    name: str
    width: int  # full-resolution image width, px
    height: int
    keypoints: np.ndarray = field(default_factory=lambda: np.zeros((0, 6), np.float32))  # (N, 6)
    descriptors: np.ndarray = field(default_factory=lambda: np.zeros((0, 128), np.uint8))
    extraction_width: int = 0  # size SIFT ran at (after the max_image_size cap)
    extraction_height: int = 0

    @property
    def uv(self) -> np.ndarray:
        """(N, 2) float64 keypoint positions in our pixel convention."""
        return pixels_from_colmap(self.keypoints[:, :2])


@dataclass
class Matches(Artifact, stored_as="matches"):
    """Verified matches between views, packed per pair.

    Pair ``p`` links views ``pair_ids[p] = (i, j)``, ``i < j`` (indices into the feature list);
    its inlier matches are ``inliers[offsets[p]:offsets[p + 1]]``, each row a keypoint index
    into ``features[i]`` and into ``features[j]``.  Every pair with at least one putative match
    is listed (COLMAP stores no empty pairs), also those that failed verification (``config``
    0 or 1, no inliers).
    """

    names: list  # [N] view names, in the order of the features
    pair_ids: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int32))  # (P, 2)
    offsets: np.ndarray = field(default_factory=lambda: np.zeros(1, np.int64))  # (P + 1,)
    inliers: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.uint32))  # (M, 2)
    num_putative: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))  # (P,)
    # pycolmap.TwoViewGeometryConfiguration value: 0 UNDEFINED, 1 DEGENERATE, 2 CALIBRATED,
    # 3 UNCALIBRATED, 4 PLANAR, 5 PANORAMIC, 6 PLANAR_OR_PANORAMIC, 7 WATERMARK, 8 MULTIPLE
    config: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))  # (P,)
    # Two-view matrices in COLMAP's pixel convention (x2^T F x1 = 0 with +0.5 pixels); NaN
    # where not estimated.  E relates normalised camera coordinates.
    F: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))  # (P, 3, 3)
    E: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    H: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    method: str = "exhaustive"

    def pair(self, p: int) -> np.ndarray:
        """(m, 2) uint32 inlier matches of pair ``p``."""
        return self.inliers[self.offsets[p] : self.offsets[p + 1]]


@dataclass
class TerrainModel(Artifact, stored_as="terrain_model"):
    """An elevation model on a square north-up grid (terrain frame of
    :func:`tasks.core.geometry.cam_from_ypr`: x east, y north, z up, metres).

    Cell ``(row, col)`` has its centre at ``x = origin_xy[0] + col * spacing_m``,
    ``y = origin_xy[1] - row * spacing_m`` (row 0 is the northern edge) and height
    ``height_m[row, col]`` (NaN: no data, e.g. the sea in a GSI tile).
    """

    height_m: np.ndarray = _empty(0, 0)  # (H, W) float64 metres, NaN where unknown
    spacing_m: float = 1.0  # ground distance between neighbouring cells
    origin_xy: list = field(default_factory=lambda: [0.0, 0.0])  # centre of cell (0, 0)
    colour: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)  # (H', W', 3) sRGB orthophoto or empty
    source: str = ""  # what it was read or made from (never a path)


@dataclass
class MvsTrainingScene(Artifact, stored_as="mvs_training_scene"):
    """One synthetic training scene for a learned multi-view stereo network
    (``training_data.scene``, :mod:`tasks.datasets.mvs_scenes`): V views of W x H pixels.

    Frames and pixels are those of :mod:`tasks.core.geometry` (metres, world z up);
    ``cam_from_world[i, :3]`` is view i's (3, 4) ``cam_from_world``, the last row (0, 0, 0, 1).
    """

    names: list = field(default_factory=list)  # [V] view names
    images: np.ndarray = _empty(0, 0, 0, 3, dtype=np.uint8)  # (V, H, W, 3) uint8 sRGB
    depth_z_m: np.ndarray = _empty(0, 0, 0, dtype=np.float32)  # (V, H, W) GT z-depth, m; NaN
    # where nothing is hit (none: the scene is a closed room)
    K: np.ndarray = _empty(0, 3, 3)  # (V, 3, 3) float64, our (OpenCV) convention
    cam_from_world: np.ndarray = _empty(0, 4, 4)  # (V, 4, 4) float64, x_cam = T @ [x_world, 1]
    near_m: np.ndarray = _empty(0, dtype=np.float32)  # (V,) 1st percentile of depth_z_m, m
    far_m: np.ndarray = _empty(0, dtype=np.float32)  # (V,) 99.9th percentile of depth_z_m, m
    seed: int = 0  # the training set's seed
    index: int = 0  # the scene's index: its random draws come from (seed, index) alone
    # objects (name, shape, size_m, center_m, yaw_deg, textureless, material), room, camera
    # arc, materials and their texture recipes, lights; metres and degrees
    layout: dict = field(default_factory=dict)
