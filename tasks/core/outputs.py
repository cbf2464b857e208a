"""What each stage hands the stages after it: one small frozen dataclass per stage.

A planner returns its stage's output; a later planner asks for it with
``g.stage("<stage>")`` and reads typed fields, never probes dict keys.  Every field holds
graph nodes (:class:`pipeline.graph.Node`), not results: a node's artifact type is named in
the field's comment.  Per-view nodes are ``{view name: Node}`` in the dataset's view order,
so a view's identity travels as data (``Node.view`` holds it too); nothing is parsed out of
a task label.  What a stage knows of the scene (ground truth or not, metric or not) is a
field, so no stage has to guess it from another stage's internals.

The flow (see ARCHITECTURE.md): dataset -> ingest -> sfm -> views -> densify / stereo /
depth_camera -> fuse -> mesh -> texture / measure -> evaluate.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline.graph import Node


@dataclass(frozen=True)
class ViewInput:
    """One view as a dataset gives it: an image file or a render task (not both)."""

    name: str
    camera_group: str = "default"  # views of one group share intrinsics
    path: str | None = None  # image file (folder datasets); content-hashed by ingest
    render: Node | None = None  # RenderedView (synthetic scenes)
    # True: ingest turns the file's pixels upright as its EXIF orientation tag says (photos
    # without calibration); False: the pixels stay as stored, the grid a given calibration
    # was measured on.
    exif_orientation: bool = False


@dataclass(frozen=True)
class DatasetOutput:
    """``dataset``: what the data is, before any reconstruction."""

    meta: Node  # DatasetMeta (SceneModel for the built-in scene)
    views: dict[str, ViewInput]  # by view name, dataset order
    # True when the scene's geometry is known (ground-truth mesh and per-view depth): the
    # built-in synthetic scenes.  Stages that can score themselves against it do so.
    ground_truth: bool = False
    # RenderedView by view: ground-truth depth, depth-camera frame (``rgb_right`` empty)
    renders: dict[str, Node] = field(default_factory=dict)
    # ImageArtifact by view: the render's rectified stereo partner (baseline
    # ``RenderedView.stereo_baseline_m``); planned only when the run configures ``stereo``
    stereo_partners: dict[str, Node] = field(default_factory=dict)
    depth_frames: dict[str, Node] = field(default_factory=dict)  # DepthFrame (rgbd folders)
    stereo_pairs: dict[str, Node] = field(default_factory=dict)  # StereoPair by pair name
    # The file name the known intrinsics (DatasetMeta.K) come from ("K.txt", "cameras.txt"),
    # for messages about them; empty when none is given or they come from config values.
    intrinsics_from: str = ""
    terrain: Node | None = None  # TerrainModel: the scene's elevation model (outdoor scenes)

    def depth_sources(self) -> dict[str, Node]:
        """Views with a depth frame: the RGB-D frames, else the synthetic renders (their
        simulated depth camera); empty when the dataset has none."""
        return dict(self.depth_frames or self.renders)


@dataclass(frozen=True)
class IngestOutput:
    """``ingest``: decoded, validated images."""

    images: dict[str, Node]  # ImageArtifact by view name
    meta: Node  # DatasetMeta updated with the decoded sizes and skipped files


@dataclass(frozen=True)
class SfmOutput:
    """``sfm``: cameras and sparse points."""

    features: dict[str, Node]  # Features by view name
    matches: Node  # Matches
    model: Node  # SparseModel
    metrics: Node  # Metrics


@dataclass(frozen=True)
class ViewsOutput:
    """``views``: the run's views and each reference view's source views."""

    selection: Node  # ViewSelection


@dataclass(frozen=True)
class DensifyOutput:
    """``densify``: per-view depth maps (plane sweep) and / or a patch cloud (PMVS)."""

    selection: Node  # ViewSelection the maps were computed for
    depth_maps: dict[str, Node] = field(default_factory=dict)  # filtered DepthMap by view
    raw_depth_maps: dict[str, Node] = field(default_factory=dict)  # before the filter
    patches: dict[str, Node] = field(default_factory=dict)  # per-view patch clouds (PMVS)
    cloud: Node | None = None  # PointCloud of patches (PMVS); None for depth maps
    metrics: Node | None = None  # Metrics against ground truth, where there is some


@dataclass(frozen=True)
class DepthCameraOutput:
    """``depth_camera``: depth-camera frames filtered, registered and in the model frame."""

    filtered: dict[str, Node]  # DepthFrame by view (filtered)
    registrations: dict[str, Node]  # FrameRegistration by view
    scale: Node  # Metrics-like scale result (metres per model unit)
    frames: dict[str, Node]  # DepthMap in the model frame, by view
    metric: bool  # True: frames in metres in the dataset's frame (no SfM configured)
    metrics: Node | None = None  # Metrics against ground truth (built-in scene)


@dataclass(frozen=True)
class StereoOutput:
    """``stereo``: depth from rectified stereo pairs."""

    depths: dict[str, Node]  # StereoDepth by view (or pair) name
    metrics: Node  # Metrics (bad1, coverage) where ground truth exists
    cloud_metrics: Node | None = None  # Metrics of the stereo clouds per object (built-in)


@dataclass(frozen=True)
class FuseOutput:
    """``fuse``: one point cloud (or, for TSDF, a surface)."""

    cloud: Node | None = None  # PointCloud (fuse=depth, fuse=hybrid)
    metrics: Node | None = None  # Metrics against ground truth
    mvs_cloud: Node | None = None  # PointCloud of MVS alone (fuse=hybrid)
    surface: Node | None = None  # TSDF surface (fuse=tsdf)
    chunks: list[Node] = field(default_factory=list)  # chained TSDF states (fuse=tsdf)


@dataclass(frozen=True)
class MeshOutput:
    """``mesh``: a cleaned, outward-oriented triangle mesh."""

    mesh: Node  # TriangleMesh
    metrics: Node | None = None  # Metrics against ground truth
    views: Node | None = None  # MeshViews (shaded pictures for the report)


@dataclass(frozen=True)
class TextureOutput:
    """``texture``: the textured mesh."""

    textured: Node  # TexturedMesh
    metrics: Node | None = None  # Metrics (seams, coverage)


@dataclass(frozen=True)
class MeasureOutput:
    """``measure``: objects, dimensions, area, volume."""

    measurements: Node  # Measurements
    metrics: Node | None = None  # Metrics against ground-truth objects


@dataclass(frozen=True)
class EvaluateOutput:
    """``evaluate``: held-out views rendered and scored."""

    views: dict[str, Node]  # HeldoutView by view name
    metrics: Node | None  # Metrics (heldout.*); None: no view held out, nothing evaluated


@dataclass(frozen=True)
class TerrainOutput:
    """``terrain``: absolute depth of outdoor photos from an elevation model."""

    depth: dict[str, Node]  # TerrainDepth by view name
    metrics: Node | None = None  # Metrics terrain.* (scenes with ground truth)


@dataclass(frozen=True)
class EnhanceOutput:
    """``enhance``: photos enhanced with their depth (haze removed, depth of field, focus)."""

    views: dict[str, dict[str, Node]]  # EnhancedView by kind (dehaze, dof, refocus), by view
    metrics: Node  # Metrics dehaze.*, dof.*, focus.*


@dataclass(frozen=True)
class SynthesizeOutput:
    """``synthesize``: held-out views synthesised from the other views' colour and depth."""

    views: dict[str, Node]  # SynthView by view name
    metrics: Node | None = None  # Metrics synth.*
    novel: Node | None = None  # NovelPath of synthesize.novel_path (None: no novel cameras)


@dataclass(frozen=True)
class FutureOutput:
    """``future``: next frames of a sequence predicted from two earlier ones."""

    predictions: dict[str, Node]  # FuturePrediction by predicted frame name
    scores: dict[str, Node]  # FutureScore by predicted frame name
    metrics: Node  # FutureMetrics (future.*)


@dataclass(frozen=True)
class DepthAlignOutput:
    """``depth_align``: relative (monocular) depth made metric by a per-image fit."""

    # DepthMap by view (tasks.dense.depth_align.AlignedDepth: the fit and its scores too), in
    # the frame of its metric samples: the dataset's (depth camera) or the SfM model's (sfm)
    depth_maps: dict[str, Node]
    metrics: Node | None = None  # Metrics depth_align.*


@dataclass(frozen=True)
class TrainingDataOutput:
    """``training_data``: generated training scenes for a learned multi-view stereo network."""

    scenes: dict[str, Node]  # MvsTrainingScene by scene name (scene_0000, ...), in order
    preview: Node | None = None  # ImageArtifact: contact sheet of the first scenes
