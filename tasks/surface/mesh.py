"""Mesh stage (``mesh=poisson | delaunay | bpa``): a triangle surface from the dense result.

Reads
    * ``poisson`` and ``bpa``: the fused :class:`~tasks.core.artifacts.PointCloud` (model frame,
      normals, colours, visibility): ``fuse``'s ``cloud`` or, with no ``fuse`` configured,
      ``densify=pmvs``'s ``cloud``;
    * ``delaunay``: per-view :class:`~tasks.core.artifacts.DepthMap` (model frame z-depth):
      ``densify``'s filtered ``depth_maps`` (``densify=planesweep``) or, with ``source:
      depth_camera`` (or ``auto`` without depth maps), ``depth_camera``'s model-frame
      ``frames``; the ingest :class:`~tasks.core.artifacts.ImageArtifact` colours;
    * the :class:`~tasks.core.artifacts.SparseModel` (camera centres for normal orientation, K and
      poses for colours and pictures), the :class:`~tasks.core.artifacts.ViewSelection` (region of
      interest, :func:`tasks.core.roi.roi_of`), and for the metrics the ingest
      :class:`~tasks.core.artifacts.DatasetMeta` (ground-truth mesh of the built-in scene).

Writes
    * ``mesh.<option>``: a :class:`~tasks.core.artifacts.TriangleMesh` in the model frame (units of
      the input: ``"m"`` when the reconstruction is metric), faces counter-clockwise seen from
      outside, vertex normals and colours; export ``mesh.ply`` (binary PLY);
    * ``mesh.metrics``: :class:`~tasks.core.artifacts.Metrics` ``mesh.*``: faces, vertices,
      topology (watertight, boundary / non-manifold edges, components), area, and with a
      ground-truth mesh accuracy / precision / completeness / F-score at ``tau_m`` of samples of
      the mesh surface (overall, per object, textured objects), as ``dense.*`` of ``fuse``;
    * ``mesh.views``: :class:`MeshViews`, pictures of the mesh (ray cast, Lambert shading of the
      vertex colours, light at the camera) from ``render_views`` SfM cameras; export
      ``mesh_views/<view>.png``.

Methods
    * ``poisson``: screened Poisson reconstruction (Kazhdan and Hoppe 2013; library: open3d's
      ``create_from_point_cloud_poisson``, single-threaded by default) of the oriented cloud.
      Normals are oriented towards the cameras that saw each point (hand-written: the sign of
      the sum over the point's visibility list of ``n . (c_view - x) / |c_view - x|``; points
      without visibility use the cameras that they project into; missing normals are first
      estimated by open3d from ``normal_knn`` neighbours).  Poisson closes every surface, so it
      is trimmed (hand-written): vertices farther than ``max_dist_spacing`` point spacings
      from the nearest input point go (``trim_spacing``: ``global`` the cloud's median
      nearest-neighbour distance; ``local`` the larger of that and the nearest point's own
      spacing, :func:`~tasks.surface.meshops.local_spacing`, so a tighter margin can be used
      on dense MVS regions without cutting the sparser depth-camera ones), and vertices
      below the ``density_quantile`` quantile of Poisson's density (the octree depth of its
      samples) go; then only faces
      inside the region of interest stay.  Vertex colours: inverse-distance mean of the
      ``color_knn`` nearest points.
    * ``delaunay`` (hand-written; scipy's Delaunay): per view, the depth-map pixels on a grid of
      ``stride_px`` are triangulated in the image (2D Delaunay) and lifted by their depth;
      triangles longer than ``max_edge_strides`` grid steps in the image, with a relative
      depth jump above ``max_depth_jump`` or seen at more than ``max_angle_deg`` go.  Merged
      (the camera-array method of METHODS.md) by ownership: a triangle is kept only by the view
      that samples its surface most finely (footprint ``z / f / cos(angle)``), among the views
      whose depth map agrees with it (``agree_rel_depth``), so overlapping views do not stack
      layers.  Vertex colours from the view's image.  A fast preview: the views' patches are
      not welded.
    * ``bpa``: ball pivoting (Bernardini et al. 1999; open3d
      ``create_from_point_cloud_ball_pivoting``) with radii ``radii`` in median point spacings,
      on the oriented cloud thinned by a voxel grid to at most ``max_points`` points.
    * Cleaning (every option, pymeshlab filters on in-memory arrays, never files): duplicate
      vertices and faces, zero-area faces, non-manifold edges and vertices, connected components
      smaller than ``min_component_share`` of the mesh's bounding-box diagonal, holes of up to
      ``close_holes_max_edges`` boundary edges, optional quadric decimation to
      ``target_faces``; then (numpy) faces are wound coherently per component
      (:func:`~tasks.surface.clean.orient_coherently`) and each component is turned to face
      the cameras (the oriented input normals; for Delaunay the signed volume).
      pymeshlab without ``libOpenGL.so.0`` silently loses nine plugins:
      :func:`~tasks.surface.clean.check_pymeshlab` fails clearly instead, at planning and in
      the task.

Measured on ``+experiment=indoor`` (694k fused points; one thread on a shared, loaded 2-core
machine; F-score at 5 mm of mesh-surface samples against the ground truth in the roi; the
fused cloud itself scores F 0.911):

    option            faces   build s   F      precision  completeness  box / cyl / sphere / block F
    poisson depth 7    35k      4.2    0.890   0.986      0.811         0.998 0.996 0.971 0.444
    poisson depth 8   148k     10.4    0.913   0.980      0.854         0.996 0.999 0.997 0.555
    poisson depth 9   607k     24.5    0.916   0.974      0.864         0.996 0.998 0.996 0.635
    poisson depth 10  2.1M     92.7    0.916   0.972      0.866         0.995 0.998 0.995 0.608
    delaunay           70k     10.0    0.906   0.975      0.845         0.977 0.978 0.961 0.470
    bpa               358k     23.1    0.901   0.975      0.838         0.981 0.980 0.980 0.467

Trimming on ``+experiment=indoor`` (4 views held out, hybrid cloud of 626k points made with
``fuse.mvs_contradict_rel=0.003``, depth 9;
held-out PSNR of ``texture=mrf`` over the covered pixels; measurement: ``measure=default``
relative area errors, the rest within 1 %):

    trimming            faces  F      held-out PSNR / coverage  box / cyl / sphere / block area
    global 6 (default)  611k   0.955  29.13 dB / 0.393          1.30 / 0.65 / 1.69 / 0.71 %
    global 3            536k   0.944  29.56 dB / 0.367          1.27 / 4.03 / 25.0 / 51.7 %
    local 4             611k   0.958  29.44 dB / 0.395          1.30 / 1.13 / 2.42 / 0.26 %
    local 3             593k   0.958  29.70 dB / 0.390          1.32 / 3.23 / 1.69 / 0.68 %

(global 3 cuts holes into the sparser depth-camera surface of the block and into the sphere;
the local margins keep them but move the cylinder's or the sphere's area past 2 %, so the
default stays global 6; ``texture=vertex`` on the default mesh: 28.54 dB).

Decimation (``target_faces``, pymeshlab quadric edge collapse) on the same cloud, default
trimming: ``+experiment=indoor`` sets ``mesh.target_faces=150000`` (with today's default
cloud, ``mvs_contradict_rel=0.0015``: F 0.955, areas 0.86 / 0.29 / 1.43 / 0.14 %, PSNR
29.10 / 26.96 dB):

    faces         F      box / cyl / sphere / block area  PSNR mrf / vertex  (coverage 0.393)
    611k (none)   0.955  1.30 / 0.65 / 1.69 / 0.71 %      29.13 / 28.54 dB
    150k          0.955  1.03 / 0.49 / 1.45 / 0.48 %      29.03 / 26.98 dB
    150k, local 3 0.958  1.07 / 3.26 / 1.46 / 1.14 %      29.67 / 27.27 dB (coverage 0.391)

The quadric collapse keeps the geometry (F-score, dimensions within 0.7 %) and removes part of
the noise-scale roughness that inflates the measured areas; at 611k faces the vertices are
about 1.3 pixels apart in the held-out views (median edge 3.0 mm, pixel footprint ~2.3 mm at
1.2 m, f = 525 px), so vertex colours already resolve nearly what the images do and the
texture adds only 0.6 dB; at 150k (edges 5.6 mm) the atlas carries the detail (+2.05 dB).
Local trimming at 3 spacings takes more of Poisson's extrapolated rims (+0.6 dB held-out
PSNR, F 0.958) but changes the cylinder's open side that the measure closure fills from the
base (area 3.26 %), so it is not the default.

(depth 9 is the default; ``mesh=delaunay mesh.source=depth_camera`` with
``depth_camera=default``: 22k faces, 6.8 s, F 0.935, block 0.968).  The textureless block is
where the fused cloud has holes (its completeness 0.44).
"""

from __future__ import annotations

import logging

from pipeline.artifacts import InputError, Metrics, export_metrics
from pipeline.graph import PlanError
from pipeline.taskdef import schema, task
from tasks.core.artifacts import (
    DatasetMeta,
    PointCloud,
    SparseModel,
    TriangleMesh,
    ViewSelection,
)
from tasks.core.image import undistort_rgb
from tasks.core.outputs import MeshOutput
from tasks.core.roi import roi_of
from tasks.surface.bpa import bpa_mesh
from tasks.surface.clean import check_pymeshlab
from tasks.surface.delaunay import delaunay_mesh
from tasks.surface.exports import export_mesh, export_views
from tasks.surface.pictures import MeshViews, mesh_views
from tasks.surface.poisson import poisson_mesh
from tasks.surface.quality import mesh_metrics

log = logging.getLogger(__name__)

# --- parameters shared by every option ----------------------------------------------------
CLEAN_PARAMS: dict = {
    "remove_duplicates": True,  # duplicate vertices / faces, zero-area faces (pymeshlab)
    "repair_non_manifold": True,  # remove faces on non-manifold edges, split such vertices
    "min_component_share": 0.02,  # drop components with a bbox diagonal below this share of
    # the whole mesh's diagonal (0: keep all)
    "close_holes_max_edges": 30,  # close holes with at most this many boundary edges (0: off)
    "target_faces": 0,  # quadric decimation to at most this many faces (0: off; auto, Poisson:
    # edges of 9 sigmas of the cloud's surface noise, tasks.surface.clean.target_face_count)
    "crop_roi": True,  # keep only faces inside the region of interest (when there is one)
    "roi_margin": 0.02,  # ... grown by this share of its size on every side
}
EVAL_PARAMS: dict = {
    "render_views": 3,  # pictures of the mesh from this many SfM cameras (0: none)
    "render_width": 320,  # their width in pixels (height keeps the camera's aspect)
    "tau_m": 0.005,  # distance threshold of precision / completeness / F-score (metres)
    "eval_sample_m": 0.0015,  # spacing of the samples of the mesh surface (metres)
    "eval_spacing_m": 0.0025,  # spacing of the ground-truth surface samples (metres)
    "eval_max_angle_deg": 80.0,  # a ground-truth sample counts as seen within this angle ...
    "eval_min_views": 2,  # ... by at least this many views (the reconstructable surface)
}

POISSON_PARAMS: dict = {
    "depth": 9,  # octree depth of the Poisson solve (grid of at most 2^depth cells a side), or
    # auto: from the cloud's point spacing and noise (tasks.surface.poisson.auto_depth)
    "scale": 1.1,  # reconstruction cube / bounding cube of the points
    "samples_per_node": 1.5,  # minimum points per octree leaf (more: smoother, less detail)
    "point_weight": 4.0,  # screening weight of the interpolation term (0: plain Poisson)
    "linear_fit": True,  # iso-vertices by linear interpolation (sharper flat faces)
    "threads": 1,  # solver threads (-1: all cores)
    "orient_normals": "auto",  # auto | visibility | keep: orient normals towards the cameras
    # that saw each point (auto: when the cloud has cameras to use)
    "normal_knn": 20,  # neighbours for normals the cloud lacks (open3d estimate_normals)
    "max_dist_spacing": 6.0,  # trim vertices farther than this many point spacings from
    # the nearest input point (None or 0: off) ...
    "trim_spacing": "global",  # ... global: the cloud's median spacing | local: the larger of
    # that and the nearest point's own spacing (median nearest-neighbour distance of its
    # trim_knn nearest points: sparser depth-camera regions keep a wider margin)
    "trim_knn": 8,
    "density_quantile": 0.0,  # trim vertices below this quantile of Poisson's density (0: off)
    "color_knn": 4,  # vertex colour: inverse-distance mean of this many nearest points
    **CLEAN_PARAMS,
    **EVAL_PARAMS,
}

DELAUNAY_PARAMS: dict = {
    "source": "auto",  # auto | densify | depth_camera: which depth maps (auto: densify's,
    # else the depth-camera frames)
    "stride_px": 3,  # sample every stride_px-th pixel of each row and column
    "min_confidence": 0.0,  # ignore depth pixels with a lower confidence
    "max_edge_strides": 2.5,  # drop triangles with an image edge longer than this many strides
    "max_depth_jump": 0.03,  # drop triangles whose z-depths differ by more than this share
    "max_angle_deg": 80.0,  # drop triangles seen at a larger angle to their normal
    "agree_rel_depth": 0.01,  # another view "sees" a triangle when its depth agrees this well
    **CLEAN_PARAMS,
    "min_component_share": 0.005,  # (the views' patches are not welded: keep smaller pieces)
    "close_holes_max_edges": 0,  # (off: a small patch's outline would be capped as a "hole")
    **EVAL_PARAMS,
}

BPA_PARAMS: dict = {
    "radii": [1.5, 3.0, 6.0],  # ball radii in median point spacings (of the thinned cloud)
    "max_points": 250000,  # thin the cloud on a voxel grid to at most this many points (0: all)
    "orient_normals": "auto",  # as for poisson
    "normal_knn": 20,  # as for poisson
    **CLEAN_PARAMS,
    "close_holes_max_edges": 60,  # ball pivoting leaves many small holes
    **EVAL_PARAMS,
}

# What each task reads (the values of its option's schema it uses)
CLEAN_KEYS = tuple(CLEAN_PARAMS)  # finishing: every mesh option
EVAL_KEYS = ("tau_m", "eval_sample_m", "eval_spacing_m", "eval_max_angle_deg", "eval_min_views")
RENDER_KEYS = ("render_views", "render_width")
POISSON_KEYS = (
    "depth",
    "scale",
    "samples_per_node",
    "point_weight",
    "linear_fit",
    "threads",
    "orient_normals",
    "normal_knn",
    "max_dist_spacing",
    "trim_spacing",
    "trim_knn",
    "density_quantile",
    "color_knn",
    *CLEAN_KEYS,
)
# ``source`` chooses the depth maps the planner hands the task: part of what it meshes
DELAUNAY_KEYS = (
    "source",
    "stride_px",
    "min_confidence",
    "max_edge_strides",
    "max_depth_jump",
    "max_angle_deg",
    "agree_rel_depth",
    *CLEAN_KEYS,
)
BPA_KEYS = ("radii", "max_points", "orient_normals", "normal_knn", *CLEAN_KEYS)

# poisson 4: target_faces=auto from the cloud's surface noise (edges of AUTO_EDGE_NOISE sigmas)
VERSION = {"poisson": "4", "delaunay": "3", "bpa": "3", "metrics": "2", "views": "2"}

PoissonMeshConfig = schema(
    "PoissonMeshConfig",
    "tasks.surface.mesh:plan_poisson",
    POISSON_PARAMS,
    untyped=("depth", "target_faces"),  # or auto
)
DelaunayMeshConfig = schema(
    "DelaunayMeshConfig", "tasks.surface.mesh:plan_delaunay", DELAUNAY_PARAMS
)
BpaMeshConfig = schema("BpaMeshConfig", "tasks.surface.mesh:plan_bpa", BPA_PARAMS)
CONFIGS = {
    ("mesh", "poisson"): PoissonMeshConfig,
    ("mesh", "delaunay"): DelaunayMeshConfig,
    ("mesh", "bpa"): BpaMeshConfig,
}


# ------------------------------------------------------------------------------------------
# Tasks
# ------------------------------------------------------------------------------------------


def _roi(selection: ViewSelection | None):
    return roi_of(selection) if selection is not None else None


@task("mesh.poisson", version=VERSION["poisson"], reads=POISSON_KEYS)
def poisson_task(
    params,
    cloud: PointCloud,
    model: SparseModel | None = None,
    selection: ViewSelection | None = None,
    progress=None,
) -> TriangleMesh:
    """:func:`~tasks.surface.poisson.poisson_mesh` of the fused cloud, in the selection's roi."""
    mesh = poisson_mesh(cloud, params, model, _roi(selection), progress)
    log.info("mesh=poisson: %d faces (%s)", len(mesh.faces), "; ".join(mesh.notes))
    return mesh


@task("mesh.bpa", version=VERSION["bpa"], reads=BPA_KEYS)
def bpa_task(
    params,
    cloud: PointCloud,
    model: SparseModel | None = None,
    selection: ViewSelection | None = None,
    progress=None,
) -> TriangleMesh:
    """:func:`~tasks.surface.bpa.bpa_mesh` of the fused cloud, in the selection's roi."""
    mesh = bpa_mesh(cloud, params, model, _roi(selection), progress)
    log.info("mesh=bpa: %d faces (%s)", len(mesh.faces), "; ".join(mesh.notes))
    return mesh


@task("mesh.delaunay", version=VERSION["delaunay"], reads=DELAUNAY_KEYS)
def delaunay_task(
    params,
    depth_maps: list,
    images: list | None = None,
    model: SparseModel | None = None,
    selection: ViewSelection | None = None,
    progress=None,
) -> TriangleMesh:
    """:func:`~tasks.surface.delaunay.delaunay_mesh` of the depth maps, coloured from the
    (undistorted) images of their registered views."""
    colours: list = [None] * len(depth_maps)
    if images and model is not None:
        index = {n: i for i, n in enumerate(model.names)}
        by_name = {im.name: im for im in images}
        for k, dm in enumerate(depth_maps):
            im, i = by_name.get(dm.name), index.get(dm.name)
            if im is None or not im.ok or i is None or not model.registered[i]:
                continue
            dist = model.dist[i] if len(model.dist) else None
            rgb = undistort_rgb(im.rgb, model.K[i], dist)
            colours[k] = (rgb, model.K[i], model.cam_from_world[i])
    mesh = delaunay_mesh(depth_maps, colours, params, _roi(selection), progress)
    log.info("mesh=delaunay: %d faces (%s)", len(mesh.faces), "; ".join(mesh.notes))
    return mesh


@task("mesh.metrics", version=VERSION["metrics"], reads=EVAL_KEYS)
def metrics_task(
    params, mesh: TriangleMesh, model: SparseModel | None = None, meta: DatasetMeta | None = None
) -> Metrics:
    return Metrics(values=mesh_metrics(mesh, model, meta, params))


@task("mesh.views", version=VERSION["views"], reads=RENDER_KEYS)
def views_task(params, mesh: TriangleMesh, model: SparseModel) -> MeshViews:
    return mesh_views(mesh, model, int(params["render_views"]), int(params["render_width"]))


# ------------------------------------------------------------------------------------------
# Planners
# ------------------------------------------------------------------------------------------


def _common_inputs(g) -> dict:
    """SfM model and view selection (roi) where the run has them."""
    out = {}
    if g.configured("sfm"):
        out["model"] = g.stage("sfm").model
    if g.configured("views"):
        out["selection"] = g.stage("views").selection
    elif g.configured("densify") and g.stage("densify").selection is not None:
        out["selection"] = g.stage("densify").selection
    return out


def _cloud_node(g, option: str):
    if g.configured("fuse"):
        cloud = g.stage("fuse").cloud
        if cloud is not None:
            return cloud
        raise PlanError(
            f"mesh={option} meshes a point cloud, but fuse={g.config['fuse']['impl']} makes "
            "none (use fuse=depth; fuse=tsdf already makes a mesh)"
        )
    if g.configured("densify") and g.stage("densify").cloud is not None:
        return g.stage("densify").cloud
    raise PlanError(
        f"mesh={option} meshes a point cloud: configure fuse=depth (with densify=planesweep) "
        "or densify=pmvs"
    )


def _plan_outputs(cfg: dict, g, mesh, common: dict) -> MeshOutput:
    inputs = {"mesh": mesh}
    if "model" in common:
        inputs["model"] = common["model"]
    inputs["meta"] = g.stage("ingest").meta
    metrics = g.task(
        metrics_task,
        inputs=inputs,
        exports=export_metrics,
        describes="mesh vs the ground truth",
    )
    views = None
    if "model" in common and int(cfg["render_views"]) > 0:
        views = g.task(
            views_task,
            inputs={"mesh": mesh, "model": common["model"]},
            exports=export_views,
            describes="mesh pictures from SfM cameras",
        )
    return MeshOutput(mesh=mesh, metrics=metrics, views=views)


def _plan_check() -> None:
    try:
        check_pymeshlab()
    except InputError as exc:
        raise PlanError(str(exc)) from None


def _plan_cloud_method(cfg: dict, g, option: str, fn) -> MeshOutput:
    _plan_check()
    cloud = _cloud_node(g, option)
    common = _common_inputs(g)
    mesh = g.task(
        fn,
        inputs={"cloud": cloud, **common},
        exports=export_mesh,
        describes="fused point cloud",
    )
    return _plan_outputs(cfg, g, mesh, common)


def plan_poisson(cfg: dict, g) -> MeshOutput:
    """``mesh.poisson`` on the fused cloud, then ``mesh.metrics`` and ``mesh.views``."""
    return _plan_cloud_method(cfg, g, "poisson", poisson_task)


def plan_bpa(cfg: dict, g) -> MeshOutput:
    """``mesh.bpa`` on the fused cloud, then ``mesh.metrics`` and ``mesh.views``."""
    return _plan_cloud_method(cfg, g, "bpa", bpa_task)


def _depth_maps(cfg: dict, g) -> dict:
    """The per-view depth maps ``mesh.source`` names, ``{view: Node}`` (PlanError: none)."""
    source = cfg["source"]
    if source not in ("auto", "densify", "depth_camera"):
        raise PlanError(f"mesh.source={source!r}: use auto, densify or depth_camera")
    if source in ("auto", "densify") and g.configured("densify"):
        maps = g.stage("densify").depth_maps
        if maps:
            return maps
    if source in ("auto", "depth_camera") and g.configured("depth_camera"):
        return g.stage("depth_camera").frames
    raise PlanError(
        "mesh=delaunay triangulates per-view depth maps: configure densify=planesweep "
        "(or depth_camera=default with mesh.source=depth_camera)"
    )


def plan_delaunay(cfg: dict, g) -> MeshOutput:
    """``mesh.delaunay`` over the per-view depth maps, then ``mesh.metrics`` / ``mesh.views``."""
    _plan_check()
    maps = _depth_maps(cfg, g)
    common = _common_inputs(g)
    inputs = {"depth_maps": list(maps.values()), **common}
    images = g.stage("ingest").images
    if "model" in common:  # colours: the views' images (matched by name in the task)
        wanted = [n for n in maps if n in images] or list(images)
        inputs["images"] = [images[n] for n in wanted]
    mesh = g.task(
        delaunay_task,
        inputs=inputs,
        exports=export_mesh,
        describes=f"{len(maps)} depth maps",
    )
    return _plan_outputs(cfg, g, mesh, common)
