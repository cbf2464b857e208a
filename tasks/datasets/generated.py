"""``dataset=generated``: one generated scene of the MVS training distribution, as a dataset.

A held-out benchmark scene for learned multi-view stereo (``densify=mvsnet``): the scene is
:func:`tasks.datasets.mvs_scenes.build_training_scene` at ``scene_index`` (default 100000).
``training_data=mvsnet`` makes scenes ``0 .. n_scenes - 1`` (48 by default, a few hundred at
most in practice) from the same ``seed``, so with the default index and seed the network has
never seen this scene; the generator's values (room, objects, textures, lights, the cameras'
radius / height / focal / spacing ranges) default to the training defaults
(:data:`tasks.datasets.mvs_scenes.DEFAULT_PARAMS`), so the scene is drawn from the training
distribution.  It then runs through the normal pipeline like any built-in scene:
render -> ingest -> ``sfm=known_poses`` (or colmap) -> views -> densify -> fuse, and the
stages that score themselves against ground truth do so (``dense.*`` of ``fuse=depth``).

Reads: nothing but its ``params`` (:data:`DEFAULT_PARAMS`).
Writes: task ``dataset.generated`` (reads :data:`BUILD_KEYS`): the
:class:`~tasks.datasets.indoor.SceneModel` (dataset metadata, ground truth, what rendering
needs); per view ``dataset.render[<view>]`` (indoor's task, reads
:data:`tasks.datasets.render.RENDER_KEYS`): a :class:`~tasks.core.artifacts.RenderedView`
(colour image, ground-truth z-depth and object ids, a simulated depth-camera frame); the
rectified stereo partners only when the run configures ``stereo`` (indoor's
``dataset.render_right``).  Exports ``ground_truth/scene.ply`` (the ground-truth mesh with a
per-face ``object_id``, :func:`tasks.datasets.indoor.write_gt_mesh_ply`) and
``ground_truth/objects.json`` (objects, region of interest, cameras, the layout's draws).

Cameras: ``n_views`` cameras (default 12) on the training scene's arc: its first
``min(n_views, views_per_scene)`` cameras are exactly those of training scene ``scene_index``
at ``views_per_scene`` views (the scene's own random draws: radius in ``radius_range_m``,
height in ``height_range_m``, fx = fy in ``fx_range_px``, the look-at point, the arc's start
and direction, gaps in ``spacing_range_deg``); the arc goes on in the same direction with
further gaps drawn in ``spacing_range_deg`` from ``default_rng([seed, scene_index, 7919, 1])``,
a stream of its own, so the room, objects, textures and lights do not depend on ``n_views``
(12 views at 8-20 degrees span 90-220 degrees).  ``width`` x ``height`` (640 x 480), principal
point at the image centre.  The depth camera has ``K_depth`` = K scaled by ``depth_scale``
about the pixel corners (:func:`tasks.datasets.render.scale_k`, 320 x 240 at 0.5), the indoor
scene's noise model (``depth_noise_*``, ...).  Poses are known and metric
(``sfm=known_poses`` works), calibration fixed.  View names ``view_000`` ...

Ground truth: ``gt_objects`` are the scene's objects, named ``<shape>_<k>`` (``box_0``,
``sphere_1``, ...; ``training_name`` keeps the generator's ``object_<n>``), each with its
``textureless`` flag (uniform matte colour: ``fuse=depth`` then scores it apart from
``dense.textured.*``, and gives ``dense.<name>.completeness`` for every object).  The region of
interest (``roi_min`` / ``roi_max``) is the objects' bounding box grown by ``roi_margin_m`` in
x, y and at the top, from 2 cm below the ground: the fused cloud keeps the objects and a strip
of ground around them; the reference surface of the dense metrics is the faces entirely inside
it, i.e. the objects (the ground tiles are larger than the box).  ``scene_extent_m``: its
diagonal.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np

from pipeline.artifacts import InputError
from pipeline.taskdef import defaults, schema, task
from tasks.core.outputs import DatasetOutput
from tasks.datasets import mvs_scenes as mvs
from tasks.datasets.indoor import (
    SceneModel,
    plan_rendered_views,
    write_gt_mesh_ply,
)
from tasks.datasets.render import RENDER_KEYS, check_render_params, scale_k

log = logging.getLogger(__name__)

DEFAULT_SCENE_INDEX = 100000  # far beyond any training run's 0 .. n_scenes - 1
EXTRA_GAPS_TAG = 1  # fourth word of the seed of the gaps beyond views_per_scene
ROI_BELOW_GROUND_M = 0.02  # the region of interest starts this far under the ground

DEFAULT_PARAMS: dict = {
    # --- build (task dataset.generated) ---
    "scene_index": DEFAULT_SCENE_INDEX,  # which scene of the generator (training: 0 .. n-1)
    "n_views": 12,  # cameras on the arc
    # the generator's values (training_data=mvsnet's defaults: the training distribution);
    # views_per_scene is the training arc's count, whose draws the first cameras keep
    **{k: mvs.DEFAULT_PARAMS[k] for k in mvs.BUILD_KEYS},
    "depth_scale": 0.5,  # depth-camera resolution / colour resolution
    "roi_margin_m": 0.05,  # the region of interest: the objects' box grown by this
    # --- render (training_data=mvsnet's supersample / shadows / lod_bias, indoor's depth
    # camera) ---
    "supersample": mvs.DEFAULT_PARAMS["supersample"],
    "shadows": mvs.DEFAULT_PARAMS["shadows"],
    "lod_bias": mvs.DEFAULT_PARAMS["lod_bias"],
    "depth_noise_k": 0.0015,  # depth-camera sigma = depth_noise_min_m + depth_noise_k * z^2
    "depth_noise_min_m": 0.0005,
    "depth_max_angle_deg": 75.0,  # holes where normal vs viewing ray exceeds this
    "depth_dropout": 0.015,  # fraction of random missing depth-camera pixels
    "depth_min_m": 0.2,  # depth-camera working range; outside: 0 (missing)
    "depth_max_m": 6.0,
}
BUILD_KEYS = ("scene_index", "n_views", *mvs.BUILD_KEYS, "depth_scale", "roi_margin_m")


# ----------------------------------------------------------------------------- params


def check_build_params(params) -> dict:
    """The :data:`BUILD_KEYS` of ``params``, checked (InputError naming the value)."""
    p = {k: params[k] for k in BUILD_KEYS}
    try:
        p.update(mvs.check_build_params(p))
    except InputError as exc:  # the generator names its values training_data.*
        raise InputError(str(exc).replace("training_data.", "dataset.")) from None
    for key, lo in (("scene_index", 0), ("n_views", 2)):
        v = p[key]
        if not isinstance(v, int | np.integer) or isinstance(v, bool) or v < lo:
            raise InputError(f"dataset.{key}={v!r}: expected an int >= {lo}")
        p[key] = int(v)
    s = float(p["depth_scale"])
    if not 0.0 < s <= 1.0:
        raise InputError(f"dataset.depth_scale={p['depth_scale']}: expected in (0, 1]")
    m = float(p["roi_margin_m"])
    if not 0.0 <= m <= 1.0:
        raise InputError(f"dataset.roi_margin_m={p['roi_margin_m']}: expected in [0, 1] m")
    p["depth_scale"], p["roi_margin_m"] = s, m
    return p


def resolve_params(overrides: dict | None = None) -> dict:
    """Every value (the config's defaults with ``overrides``), for calling
    :func:`build_generated_scene` and :func:`tasks.datasets.render.render_view` directly
    (tests, notebooks).  Unknown names raise KeyError."""
    return defaults(GeneratedDatasetConfig, **(overrides or {}))


# ----------------------------------------------------------------------------- build


def _arc(p: dict, camera: dict) -> np.ndarray:
    """Azimuths (degrees) of the ``n_views`` cameras: the training arc's, then further gaps
    in the same direction from a stream of their own."""
    az = np.asarray(camera["azimuth_deg"], np.float64)
    n = p["n_views"]
    if n <= len(az):
        return az[:n]
    sign = 1.0 if az[1] >= az[0] else -1.0
    rng = np.random.default_rng([p["seed"], p["scene_index"], mvs.SCENE_SEED_TAG, EXTRA_GAPS_TAG])
    gaps = rng.uniform(*p["spacing_range_deg"], size=n - len(az))
    return np.concatenate([az, az[-1] + sign * np.cumsum(gaps)])


def build_generated_scene(params) -> SceneModel:
    """Generated scene ``scene_index`` with ``n_views`` cameras on its arc, its depth camera at
    ``depth_scale``, its objects named by shape and its region of interest (module docstring).
    ``params``: a mapping with the :data:`BUILD_KEYS`.  Deterministic in them; the room,
    objects, textures and lights depend on neither ``n_views`` nor ``roi_margin_m``."""
    p = check_build_params(params)
    base = mvs.build_training_scene(p, p["scene_index"])
    layout = json.loads(json.dumps(base.build_params["layout"]))
    cam = layout["camera"]
    az = _arc(p, cam)
    poses = mvs.arc_poses(cam["radius_m"], cam["height_m"], cam["target_m"], az)
    cam["azimuth_deg"] = [float(a) for a in az]
    cam["gaps_deg"] = [float(g) for g in np.abs(np.diff(az))]
    n, W, H = p["n_views"], p["width"], p["height"]
    K = np.asarray(base.K[0], np.float64)
    s = p["depth_scale"]

    objects = []
    for o in base.gt_objects:
        o = json.loads(json.dumps(o))
        o["training_name"], o["name"] = o["name"], f"{o['shape']}_{o['index']}"
        objects.append(o)
    verts, faces, fo = base.gt_vertices, base.gt_faces, np.asarray(base.gt_face_object)
    used = np.unique(faces[fo >= 0])
    m = p["roi_margin_m"]
    lo = verts[used].min(0) - [m, m, 0.0]
    hi = verts[used].max(0) + m
    lo[2] = -ROI_BELOW_GROUND_M
    scene = dataclasses.replace(
        base,
        names=[f"view_{i:03d}" for i in range(n)],
        width=[W] * n,
        height=[H] * n,
        camera_group=["default"] * n,
        K=np.repeat(K[None], n, axis=0),
        cam_from_world=poses,
        gt_objects=objects,
        roi_min=[float(x) for x in lo],
        roi_max=[float(x) for x in hi],
        scene_extent_m=float(np.linalg.norm(hi - lo)),
        source=f"generated scene {p['scene_index']} (seed {p['seed']})",
        K_depth=scale_k(K, s),
        depth_width=max(int(round(W * s)), 1),
        depth_height=max(int(round(H * s)), 1),
        build_params={**{k: p[k] for k in BUILD_KEYS}, "layout": layout},
    )
    log.info(
        "generated scene %d: %d views on a %.0f-degree arc, radius %.2f m, height %.2f m, "
        "%d objects (%d textureless), roi %.2f m",
        p["scene_index"],
        n,
        abs(az[-1] - az[0]),
        cam["radius_m"],
        cam["height_m"],
        len(objects),
        sum(o["textureless"] for o in objects),
        scene.scene_extent_m,
    )
    return scene


# ----------------------------------------------------------------------------- export


def gt_objects_json(scene: SceneModel) -> dict:
    """Ground truth for export as JSON: objects, region of interest, cameras, layout."""
    return {
        "source": scene.source,
        "units": "m",
        "frame": "world: z up, origin on the ground at the centre of the object disc",
        "room_size_m": list(scene.room_size_m),
        "scene_extent_m": scene.scene_extent_m,
        "scene_extent_definition": "diagonal of the region of interest",
        "roi_min": scene.roi_min,
        "roi_max": scene.roi_max,
        "roi_definition": "the objects' bounding box grown by roi_margin_m (x, y, top), "
        f"from {ROI_BELOW_GROUND_M} m below the ground",
        "objects": json.loads(json.dumps(scene.gt_objects)),
        "cameras": {
            name: {
                "K": np.asarray(scene.K[i]).tolist(),
                "cam_from_world": np.asarray(scene.cam_from_world[i]).tolist(),
            }
            for i, name in enumerate(scene.names)
        },
        "build_params": json.loads(json.dumps(scene.build_params)),
    }


def export_ground_truth(scene: SceneModel, run_dir: Path) -> dict:
    """``ground_truth/scene.ply`` (the mesh) and ``ground_truth/objects.json``."""
    out = Path(run_dir) / "ground_truth"
    out.mkdir(parents=True, exist_ok=True)
    write_gt_mesh_ply(scene, out / "scene.ply")
    (out / "objects.json").write_text(json.dumps(gt_objects_json(scene), indent=2))
    return {
        "ground_truth_mesh": "ground_truth/scene.ply",
        "ground_truth": "ground_truth/objects.json",
    }


# ------------------------------------------------------------------------------------------
# Stage wiring: config schema and planner (declarative; the engine runs the tasks)
# ------------------------------------------------------------------------------------------

VERSION = {"build": "1"}

# ``dataset=generated``: every key of DEFAULT_PARAMS (see its comments) is a config value.
GeneratedDatasetConfig = schema(
    "GeneratedDatasetConfig", "tasks.datasets.generated:plan_generated", DEFAULT_PARAMS
)
CONFIGS = {("dataset", "generated"): GeneratedDatasetConfig}


@task("dataset.generated", version=VERSION["build"], reads=BUILD_KEYS)
def _build_task(params) -> SceneModel:
    return build_generated_scene(params)


def plan_generated(cfg: dict, g) -> DatasetOutput:
    """The scene task, then one render task per view (the indoor scene's render task)."""
    p = check_build_params(cfg)
    try:
        check_render_params({k: cfg[k] for k in RENDER_KEYS})
    except ValueError as exc:
        raise InputError(f"dataset.{exc}") from None
    scene = g.task(
        _build_task,
        exports=export_ground_truth,
        describes=f"generated scene {p['scene_index']}",
    )
    return plan_rendered_views(g, scene, int(p["n_views"]), "generated scene")
