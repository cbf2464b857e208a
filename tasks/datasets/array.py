"""The built-in ``array`` scene: the indoor room seen by a rectified grid of cameras.

Reads: nothing but its ``params`` (see :data:`DEFAULT_PARAMS`).  The room, the table and its
four objects (box, cylinder, sphere, the textureless block) are the built-in indoor scene's
(:func:`tasks.datasets.indoor.build_indoor_scene`), built by the same task ``dataset.scene``
with the same key: the array changes only the cameras, so a run of ``dataset=indoor`` and one
of ``dataset=array`` with the same ``seed``, ``texture_size`` and segment counts share one
scene in the cache.  The scene's own (orbit) cameras are built with the indoor defaults and
never used here.

Writes
    * ``dataset.array``: an :class:`ArrayRig`, the dataset metadata (names, K, poses, ground
      truth mesh and objects, region of interest) of the rig's cameras and the rig's layout;
    * ``dataset.render[<view>]``: one :class:`~tasks.core.artifacts.RenderedView` per camera
      (:func:`tasks.datasets.render.render_view` of the scene with the rig's cameras): colour,
      ground-truth z-depth and object ids, a simulated depth-camera frame, and a rectified
      stereo partner one grid step to the right (``stereo_baseline_m`` = ``baseline_m``: for a
      grid view not in the last column it is exactly the image of its right neighbour, so
      ``stereo=sgbm`` runs on the grid's horizontal pairs).

The rig (metres, the indoor scene's world frame: z up, the table top at z = 0.75): a centre
point ``distance_m`` from the table-top centre horizontally, in the direction ``azimuth_deg``
(from +x towards +y; -90: on the -y side, looking towards +y), ``height_m`` above the table
top; one rotation for every camera, that of a camera at the centre point looking at the point
``look_at_height_m`` above the table-top centre with the image's up along world +z (a side
view from slightly above: the box and the cylinder behind, the block and the sphere in front).
Grid position (row r, column c) in grid steps, rows downwards and columns rightwards as the
images show them, the grid centred on the centre point: the camera centre is

    C(r, c) = C0 + baseline_m * ((c - (cols - 1) / 2) x_cam + (r - (rows - 1) / 2) y_cam)

with ``x_cam`` / ``y_cam`` the world directions of the image's right / down axes (the first two
rows of the shared rotation), so every centre lies on the plane through C0 perpendicular to
the optical axis: the views are rectified, and a point at z-depth z moves by
``(-fx * dc * baseline_m / z, -fy * dr * baseline_m / z)`` pixels from view (r, c) to view
(r + dr, c + dc).  One K for all: ``fx`` (None: 525 px per 640 px of width, the indoor
scene's field of view at any image size), ``fy`` (None: fx), ``cx``, ``cy`` (None: the image
centre).

Views, in this order: the grid, ``grid_r{r}_c{c}`` row by row; then the held-out cameras
``between_{k}`` at the grid positions ``heldout_between[k]`` (half-spacing offsets inside the
grid, e.g. [1.5, 1.5] or [2.0, 2.5]) and ``outside_{k}`` at ``heldout_outside[k]`` (beside the
grid, e.g. [2.0, -1.0] one step left of its middle row).  Their names are
:attr:`ArrayRig.heldout_names` (:func:`heldout_names` from a config); a run holds them out
with ``views.holdout=[between_0,between_1,outside_0,outside_1]`` (the defaults).  No view
name holds a dot (they appear in metric names).

Poses are known (``poses_known``, ``metric``, ``calibration_fixed``) as for a calibrated rig:
``sfm=known_poses`` triangulates with them held fixed; ``sfm=colmap`` estimates them instead
(and scores itself against them; at 320 x 240 it registers all 29 views, rotation error
0.12 deg, and ``densify=multibaseline`` on its poses gives AbsRel 0.0080 against 0.0069 on
the known ones).

Hand-written here: the rig's layout (:func:`rig_layout`, :func:`rig_cameras`).  Everything
else is reused: the scene from :mod:`tasks.datasets.indoor`, the renderer from
:mod:`tasks.datasets.render`, conventions from :mod:`tasks.core.geometry` (``cam_from_world``
(3, 4), x right y down z forward, OpenCV pixel centres; ``look_at``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.artifacts import empty as _empty
from pipeline.taskdef import defaults, schema, task
from tasks.core.artifacts import DatasetMeta, ImageArtifact, InputError, RenderedView
from tasks.core.geometry import compose, intrinsics, look_at
from tasks.core.outputs import DatasetOutput, ViewInput
from tasks.datasets import indoor
from tasks.datasets.indoor import SceneModel, build_indoor_scene, export_ground_truth
from tasks.datasets.render import (
    RENDER_KEYS,
    check_render_params,
    render_partner,
    render_view,
    scale_k,
)

log = logging.getLogger(__name__)

# The scene values the array takes from its config; every other build value of the indoor
# scene (its orbit cameras, image size, K) is the indoor default, so that the scene task's
# key is the indoor scene's (see the module docstring).
SCENE_KEYS = ("seed", "texture_size", "sphere_segments", "cylinder_segments")
FOCAL_PER_WIDTH = 525.0 / 640.0  # default fx / width: the indoor scene's cameras

DEFAULT_PARAMS: dict = {
    # --- scene (task dataset.scene, shared with dataset=indoor) ---
    "seed": 0,  # int: textures' noise, depth-camera noise (per view: seed, index)
    "texture_size": 1024,  # every texture is S x S texels
    "sphere_segments": 160,
    "cylinder_segments": 128,
    # --- rig (task dataset.array) ---
    "rows": 5,  # grid rows (image down)
    "cols": 5,  # grid columns (image right)
    "baseline_m": 0.04,  # grid spacing, metres (one step, along rows and columns)
    "distance_m": 0.8,  # grid centre: horizontal distance from the table-top centre
    "height_m": 0.35,  # ... and its height above the table top
    "azimuth_deg": -90.0,  # direction of the grid centre from the table centre (from +x to +y)
    "look_at_height_m": 0.0,  # the shared optical axis points at this height above the table
    "width": 640,  # image size, pixels
    "height": 480,
    "fx": None,  # pixels; None: 525 * width / 640 (the indoor scene's field of view, 62.7 deg)
    "fy": None,  # None: fx (square pixels)
    "cx": None,  # None: image centre (W - 1) / 2 in our convention
    "cy": None,  # None: (H - 1) / 2
    "depth_scale": 0.5,  # depth-camera resolution / colour resolution
    # held-out cameras, [row, col] in grid steps (floats): between grid positions, and beside
    # the grid (outside its rows x cols box)
    "heldout_between": [[1.5, 1.5], [2.0, 2.5]],
    "heldout_outside": [[2.0, -1.0], [-1.0, 2.0]],
    # --- render (RENDER_KEYS, tasks.datasets.render) ---
    "supersample": 2,
    "shadows": True,
    "lod_bias": 0.0,
    "depth_noise_k": 0.0015,
    "depth_noise_min_m": 0.0005,
    "depth_max_angle_deg": 75.0,
    "depth_dropout": 0.015,
    "depth_min_m": 0.2,
    "depth_max_m": 6.0,
}

RIG_KEYS = (
    "rows",
    "cols",
    "baseline_m",
    "distance_m",
    "height_m",
    "azimuth_deg",
    "look_at_height_m",
    "width",
    "height",
    "fx",
    "fy",
    "cx",
    "cy",
    "depth_scale",
    "heldout_between",
    "heldout_outside",
)


@dataclass
class ArrayRig(DatasetMeta, stored_as="array_rig"):
    """The array scene's metadata: the rig's cameras (``names``, ``K``, ``cam_from_world``,
    all with one rotation) with the indoor scene's ground truth, and the rig's layout.

    ``grid_rc`` (N, 2) float64: each view's [row, col] in grid steps (held-out views at
    fractional or outside positions); ``grid_names``: the rows x cols grid views, row by row;
    ``heldout_names``: the between and outside views.  ``K_depth`` (3, 3), ``depth_width`` /
    ``depth_height``: the simulated depth camera of every view.
    """

    rows: int = 0
    cols: int = 0
    baseline_m: float = 0.0  # one grid step, metres
    grid_rc: np.ndarray = _empty(0, 2)
    grid_names: list = field(default_factory=list)
    heldout_names: list = field(default_factory=list)
    K_depth: np.ndarray = _empty(3, 3)
    depth_width: int = 0
    depth_height: int = 0


# ----------------------------------------------------------------------------- layout


def _int_param(p, key: str, lo: int) -> int:
    v = p[key]
    if not isinstance(v, int | np.integer) or isinstance(v, bool) or v < lo:
        raise InputError(f"dataset.{key}={v!r}: expected an int >= {lo}")
    return int(v)


def _positions(value, key: str) -> list[tuple[float, float]]:
    out = []
    for item in value or []:
        try:
            r, c = (float(x) for x in item)
        except (TypeError, ValueError):
            raise InputError(
                f"dataset.{key}: {item!r} is not a [row, col] pair of numbers (grid steps)"
            ) from None
        if not (math.isfinite(r) and math.isfinite(c)):
            raise InputError(f"dataset.{key}: {item!r} is not finite")
        out.append((r, c))
    return out


def rig_layout(params) -> tuple[list[str], np.ndarray, list[str], list[str]]:
    """``(names, grid_rc (N, 2), grid_names, heldout_names)`` of the rig's views.

    ``params``: a mapping with ``rows``, ``cols``, ``heldout_between``, ``heldout_outside``.
    InputError for a grid of fewer than 2 cameras, a "between" position that is a grid
    position or lies outside the grid, an "outside" position inside it, or two views at one
    position.
    """
    rows, cols = _int_param(params, "rows", 1), _int_param(params, "cols", 1)
    if rows * cols < 2:
        raise InputError(f"dataset.rows={rows}, dataset.cols={cols}: the grid needs 2 cameras")
    between = _positions(params["heldout_between"], "heldout_between")
    outside = _positions(params["heldout_outside"], "heldout_outside")
    inside = lambda r, c: 0 <= r <= rows - 1 and 0 <= c <= cols - 1  # noqa: E731
    for r, c in between:
        if not inside(r, c):
            raise InputError(
                f"dataset.heldout_between: [{r}, {c}] is outside the {rows} x {cols} grid "
                f"(rows 0..{rows - 1}, cols 0..{cols - 1}); put it in dataset.heldout_outside"
            )
        if float(r).is_integer() and float(c).is_integer():
            raise InputError(
                f"dataset.heldout_between: [{r}, {c}] is a grid camera's position; give a "
                "half-step offset such as [1.5, 1.5]"
            )
    for r, c in outside:
        if inside(r, c):
            raise InputError(
                f"dataset.heldout_outside: [{r}, {c}] is inside the {rows} x {cols} grid "
                f"(rows 0..{rows - 1}, cols 0..{cols - 1})"
            )
    grid = [(float(r), float(c)) for r in range(rows) for c in range(cols)]
    grid_names = [f"grid_r{r}_c{c}" for r in range(rows) for c in range(cols)]
    held = [f"between_{k}" for k in range(len(between))]
    held += [f"outside_{k}" for k in range(len(outside))]
    rc = np.array(grid + between + outside, np.float64).reshape(-1, 2)
    _, first = np.unique(np.round(rc * 1e6), axis=0, return_index=True)
    if len(first) != len(rc):
        dup = sorted(set(range(len(rc))) - set(first.tolist()))
        raise InputError(f"dataset: two views at grid position {rc[dup[0]].tolist()}")
    return grid_names + held, rc, grid_names, held


def heldout_names(params) -> list[str]:
    """The names of the held-out cameras of a config (for ``views.holdout``)."""
    return rig_layout(params)[3]


def rig_cameras(params) -> tuple[np.ndarray, np.ndarray]:
    """``(K (3, 3), cam_from_world (N, 3, 4))`` of the rig's views, in :func:`rig_layout`'s
    order.  ``params``: a mapping with :data:`RIG_KEYS`.  InputError naming a bad value."""
    _, rc, _, _ = rig_layout(params)
    W, H = _int_param(params, "width", 8), _int_param(params, "height", 8)
    b = float(params["baseline_m"])
    if not (math.isfinite(b) and b > 0):
        raise InputError(f"dataset.baseline_m={params['baseline_m']!r}: expected > 0 (metres)")
    fx = FOCAL_PER_WIDTH * W if params["fx"] is None else float(params["fx"])
    fy = fx if params["fy"] is None else float(params["fy"])
    if not (fx > 0 and fy > 0):
        raise InputError(f"dataset.fx={fx}, dataset.fy={fy}: expected > 0 (pixels)")
    cx = (W - 1) / 2 if params["cx"] is None else float(params["cx"])
    cy = (H - 1) / 2 if params["cy"] is None else float(params["cy"])
    d, h = float(params["distance_m"]), float(params["height_m"])
    if not d > 0:
        raise InputError(f"dataset.distance_m={d}: expected > 0 (metres)")
    az = math.radians(float(params["azimuth_deg"]))
    top = indoor.TABLE_TOP_Z_M
    centre = np.array([d * math.cos(az), d * math.sin(az), top + h])
    target = np.array([0.0, 0.0, top + float(params["look_at_height_m"])])
    base = look_at(centre, target)
    R = base[:, :3]
    rows, cols = _int_param(params, "rows", 1), _int_param(params, "cols", 1)
    offsets = (rc - np.array([(rows - 1) / 2, (cols - 1) / 2])) * b  # (N, 2) metres: row, col
    centres = centre + offsets[:, 1:2] * R[0] + offsets[:, 0:1] * R[1]
    poses = np.stack([compose(R, -R @ c) for c in centres])
    return intrinsics(fx, fy, cx, cy), poses


def build_rig(params, scene: DatasetMeta) -> ArrayRig:
    """The rig's :class:`ArrayRig` with ``scene``'s ground truth (mesh, objects, roi)."""
    names, rc, grid_names, held = rig_layout(params)
    K, poses = rig_cameras(params)
    W, H = int(params["width"]), int(params["height"])
    s = float(params["depth_scale"])
    if not 0.0 < s <= 1.0:
        raise InputError(f"dataset.depth_scale={s}: expected in (0, 1]")
    n = len(names)
    rig = ArrayRig(
        names=names,
        width=[W] * n,
        height=[H] * n,
        camera_group=["default"] * n,
        K=np.repeat(K[None], n, axis=0),
        cam_from_world=poses,
        calibration_fixed=True,
        poses_known=True,
        metric=True,
        gt_vertices=np.asarray(scene.gt_vertices),
        gt_faces=np.asarray(scene.gt_faces),
        gt_face_object=np.asarray(scene.gt_face_object),
        gt_objects=json.loads(json.dumps(scene.gt_objects)),
        scene_extent_m=scene.scene_extent_m,
        roi_min=list(scene.roi_min) if scene.roi_min is not None else None,
        roi_max=list(scene.roi_max) if scene.roi_max is not None else None,
        source="built-in array scene",
        rows=int(params["rows"]),
        cols=int(params["cols"]),
        baseline_m=float(params["baseline_m"]),
        grid_rc=rc,
        grid_names=grid_names,
        heldout_names=held,
        K_depth=scale_k(K, s),
        depth_width=int(round(W * s)),
        depth_height=int(round(H * s)),
    )
    log.info(
        "array scene: %d x %d grid, %.3f m spacing, %d held-out cameras (%s), %dx%d px",
        rig.rows,
        rig.cols,
        rig.baseline_m,
        len(held),
        ", ".join(f"{nm} at {rc[len(grid_names) + k].tolist()}" for k, nm in enumerate(held)),
        W,
        H,
    )
    return rig


def rig_scene(scene: SceneModel, rig: ArrayRig) -> SceneModel:
    """``scene`` with the rig's cameras (a view of it: arrays are shared, nothing copied);
    the stereo partner one grid step to the right."""
    return dataclasses.replace(
        scene,
        names=list(rig.names),
        width=list(rig.width),
        height=list(rig.height),
        camera_group=list(rig.camera_group),
        K=np.asarray(rig.K),
        cam_from_world=np.asarray(rig.cam_from_world),
        K_depth=np.asarray(rig.K_depth),
        depth_width=int(rig.depth_width),
        depth_height=int(rig.depth_height),
        stereo_baseline_m=float(rig.baseline_m),
    )


def render_rig_view(
    scene: SceneModel, rig: ArrayRig, index: int, params, partner: bool = True
) -> RenderedView:
    """Render view ``index`` of the rig (``params``: the :data:`RENDER_KEYS`; ``partner``: as
    :func:`tasks.datasets.render.render_view`)."""
    return render_view(rig_scene(scene, rig), index, params, partner=partner)


def scene_params(params) -> dict:
    """The indoor scene's build values for the array: the indoor defaults with the array's
    :data:`SCENE_KEYS` (what :func:`build_indoor_scene` takes)."""
    out = {k: indoor.DEFAULT_PARAMS[k] for k in indoor.BUILD_KEYS}
    out.update({k: params[k] for k in SCENE_KEYS})
    return out


def resolve_params(overrides: dict | None = None) -> dict:
    """Every value of the array scene (the config's defaults with ``overrides``), checked:
    for calling :func:`build_indoor_scene` (with :func:`scene_params`), :func:`build_rig` and
    :func:`render_rig_view` directly (tests, benchmarks).  Unknown names raise ValueError."""
    try:
        out = defaults(ArrayDatasetConfig, **(overrides or {}))
    except KeyError as exc:
        raise ValueError(f"unknown array-scene params: {exc.args[0]}") from None
    indoor.check_build_params(scene_params(out))
    rig_cameras(out)
    return {**out, **check_render_params(out)}


# ------------------------------------------------------------------------------------------
# Stage wiring
# ------------------------------------------------------------------------------------------

# render 2: the stereo partner is a task of its own (dataset.render_right), planned for stereo
VERSION = {"rig": "1", "render": "2", "render_right": "1"}

# ``dataset=array``: every key of DEFAULT_PARAMS (see its comments) is a config value.
ArrayDatasetConfig = schema("ArrayDatasetConfig", "tasks.datasets.array:plan_array", DEFAULT_PARAMS)
CONFIGS = {("dataset", "array"): ArrayDatasetConfig}


@task("dataset.scene", version=indoor.VERSION["build"], reads=SCENE_KEYS)
def _scene_task(params, marker=None) -> SceneModel:
    """The indoor scene's task (same name, version and values, hence the same key) declared
    with the values the array's config has; the planner hands it the indoor defaults of the
    others.  ``marker``: never given (the array's table has no marker)."""
    return build_indoor_scene(params, marker)


@task("dataset.array", version=VERSION["rig"], reads=RIG_KEYS)
def _rig_task(params, scene: SceneModel) -> ArrayRig:
    return build_rig(params, scene)


@task("dataset.render", version=VERSION["render"], reads=RENDER_KEYS)
def _render_task(params, scene: SceneModel, rig: ArrayRig) -> RenderedView:
    return render_rig_view(scene, rig, params["index"], params, partner=False)


@task("dataset.render_right", version=VERSION["render_right"], reads=RENDER_KEYS)
def _render_right_task(params, scene: SceneModel, rig: ArrayRig) -> ImageArtifact:
    """The rectified stereo partner of camera ``index`` (``stereo`` on the array scene)."""
    rs = rig_scene(scene, rig)
    rgb = render_partner(rs, params["index"], params)
    return ImageArtifact(name=str(rs.names[params["index"]]), source="render", ok=True, rgb=rgb)


def export_rig(rig: ArrayRig, run_dir: Path) -> dict:
    """``ground_truth/array.json``: the rig's layout and every camera (K, cam_from_world)."""
    out = Path(run_dir) / "ground_truth"
    out.mkdir(parents=True, exist_ok=True)
    doc = {
        "units": "m",
        "frame": "world: z up, origin at the floor centre below the table-top centre",
        "convention": "cam_from_world (3, 4), x right y down z forward, OpenCV pixel centres",
        "rows": rig.rows,
        "cols": rig.cols,
        "baseline_m": rig.baseline_m,
        "grid_names": list(rig.grid_names),
        "heldout_names": list(rig.heldout_names),
        "views": {
            name: {
                "grid_rc": [float(x) for x in rig.grid_rc[i]],
                "K": np.asarray(rig.K[i]).tolist(),
                "cam_from_world": np.asarray(rig.cam_from_world[i]).tolist(),
            }
            for i, name in enumerate(rig.names)
        },
    }
    (out / "array.json").write_text(json.dumps(doc, indent=2))
    return {"ground_truth_array": "ground_truth/array.json"}


def plan_array(cfg: dict, g) -> DatasetOutput:
    """The indoor scene (task ``dataset.scene``, shared), the rig (``dataset.array``), then
    one render task per camera, grid first, held-out cameras last."""
    names, _, _, _ = rig_layout(cfg)
    data = {k: v for k, v in scene_params(cfg).items() if k not in SCENE_KEYS}
    scene = g.task(
        _scene_task,
        params=data,
        exports=export_ground_truth,
        describes="built-in indoor scene (for the array)",
    )
    rig = g.task(_rig_task, inputs={"scene": scene}, exports=export_rig, describes="camera array")
    renders = g.map(
        _render_task,
        {
            name: {
                "params": {"index": i},
                "inputs": {"scene": scene, "rig": rig},
                "describes": f"array scene view {name}",
            }
            for i, name in enumerate(names)
        },
    )
    views = {name: ViewInput(name=name, render=renders[name]) for name in names}
    partners = indoor.plan_stereo_partners(
        g, _render_right_task, names, {"scene": scene, "rig": rig}
    )
    return DatasetOutput(
        meta=rig, views=views, ground_truth=True, renders=renders, stereo_partners=partners
    )
