"""The built-in ``dynamic`` scene: an RGB-D sequence of the indoor room in which objects move.

Reads: nothing but its ``params`` (see :data:`DEFAULT_PARAMS`).  The room, the table and its
four objects are the built-in indoor scene's (:func:`tasks.datasets.indoor.build_indoor_scene`,
task ``dataset.scene`` with the same key as ``dataset=indoor`` and ``dataset=array`` for the
same ``seed``, ``texture_size`` and segment counts): that scene is frame 0.  From frame to
frame the camera moves along an arc around the table and three of the objects move rigidly:

* the **box** slides over the table top at ``slide_speed_mps`` in the direction
  ``slide_dir_deg`` (a pure translation);
* the **sphere** rolls without slipping at ``roll_speed_mps`` in the direction
  ``roll_dir_deg``: its centre moves at that velocity and it turns about the horizontal axis
  through its centre perpendicular to the motion (axis z x d for the direction d), by the
  distance over its radius (so the point touching the table has zero velocity and its
  texture visibly turns over);
* the **cylinder** turns in place about its vertical axis at ``turn_rate_dps`` (positive:
  counter-clockwise seen from above; 0: it stands still);
* the textureless **block** never moves.

A speed (rate) of 0 makes that object static.  The builder refuses (ValueError naming the
values) a sequence in which an object's footprint leaves the table top or two footprints
come closer than :data:`MIN_GAP_M` at any time up to the last frame.

Writes
    * ``dataset.dynamic``: a :class:`DynamicScene`, the run's dataset metadata: one view per
      frame (``frame_000``, ``frame_001``, ... in time order), ``K``, ``cam_from_world``,
      the frame times, the ground-truth mesh *at frame 0* and ``gt_objects`` with each
      object's motion (below);
    * ``dataset.render[<frame>]``: one :class:`~tasks.core.artifacts.RenderedView` per frame
      (:func:`render_frame`): the scene with the moving objects' vertices and shading normals
      moved rigidly to that frame's time, rendered by
      :func:`tasks.datasets.render.render_view` (colour, ground-truth z-depth, per-pixel
      object ids, a simulated depth-camera frame; no stereo partner).

Units and frames: metres, seconds, the indoor scene's world frame (z up, the origin on the
floor below the table-top centre, the table top at z = 0.75).  Frame ``i`` is at time
``t_i = i / fps``.  Cameras follow :mod:`tasks.core.geometry`: ``cam_from_world`` (3, 4),
x right y down z forward, OpenCV pixel centres, z-depth; one K for every frame,
``fx = fy = 525 * width / 640`` (the indoor scene's field of view at any image size), the
principal point at the image centre.

Camera path: a circle of radius ``camera_radius_m`` around the table centre,
``camera_height_m`` above the table top, travelled at the constant speed
``camera_speed_mps`` (positive: counter-clockwise seen from above) from the azimuth
``camera_start_deg`` (from +x towards +y) at frame 0, always looking at the point
``look_at_height_m`` above the table-top centre with the image's up along world +z
(:func:`tasks.core.geometry.look_at`).  The camera centre moves by the same chord from frame
to frame and turns by the same angle, ``camera_speed_mps / (fps * camera_radius_m)`` rad,
about the vertical.

Object motion (``gt_objects[k]``: the indoor entry plus ``moving``, ``motion`` ("slide",
"roll", "turn" or "static"), ``velocity_mps`` [3], ``angular_velocity_rad_s`` [3] (world
frame), ``pivot_m`` [3] (a frame-0 point on the rotation axis), ``speed_mps``,
``direction_deg``, ``turn_rate_dps`` and ``centers_m`` (the bounding-box centre per frame)).
The pose of object k at time t relative to frame 0 (:func:`object_pose`) is

    world_from_object(t) = [ R(w t) | p + v t - R(w t) p ]

with v its velocity, w its angular velocity, p its pivot and R the rotation of the rotation
vector w t: a point X of the object at frame 0 is at ``R X + p + v t - R p`` at time t.  Every
motion has constant velocity as a translation of the pivot (the object's centre) and a
rotation about it: the centre moves by the same step from frame to frame and
``R(t2) R(t1)^T`` depends on t2 - t1 alone.  For the sliding box and the turning cylinder the
world-frame motion ``object_pose(t2) @ inv(object_pose(t1))`` depends on t2 - t1 alone too (a
constant twist); for the rolling sphere it does not, as its rotation axis travels with it (a
constant twist whose rotation is perpendicular to the travel is a rotation about a fixed axis,
which moves the centre on a circle, not along a line).  Extrapolating the sphere
with a constant twist (``exp(s log M)`` of its motion M from frame n - 2 to n, s = 1/2) puts it
4.2 mm off at frame n + 1 at the defaults (0.5 mm behind, 4.2 mm down into the table), where a
constant velocity of the centre with a constant rotation about it is exact.

Defaults (640 x 480 at 10 fps, 14 frames, 1.3 s): the camera 0.9 m from the table centre,
0.45 m above the top, at 0.15 m/s (1.5 cm and 0.95 deg per frame); the box slides towards -x
at 0.10 m/s (1 cm per frame), the sphere rolls towards +x at 0.15 m/s (1.5 cm, 10.7 deg per
frame), the cylinder turns at 60 deg/s (6 deg per frame).  In the images (measured by
``benchmarks/dynamic_scene.py``, median over the object's pixels): the box's own motion is
5.5-5.7 px per frame, the sphere's 14 px, the cylinder's surface 2.7 px, and the camera's
motion moves the background by 6 px; nothing comes within 5 cm of the table's edge or of
another object by the last frame, so every speed can grow by a quarter.  ``width=160
height=120`` (and a small ``texture_size``) gives the same sequence small, for tests.

Hand-written here: the camera path, the object motions and their checks, moving the mesh to
a frame.  Everything else is reused: the scene from :mod:`tasks.datasets.indoor`, the
renderer (open3d ray casting, texture sampling, shading, the depth-camera model) from
:mod:`tasks.datasets.render`, whose texture atlas is shared by every frame (only the
ray-casting scene is rebuilt per frame), conventions from :mod:`tasks.core.geometry`, the
rotation of a rotation vector from SciPy (``Rotation.from_rotvec``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.artifacts import InputError
from pipeline.artifacts import empty as _empty
from pipeline.taskdef import defaults, schema, task
from tasks.core.artifacts import DatasetMeta, RenderedView
from tasks.core.geometry import intrinsics, look_at
from tasks.core.outputs import DatasetOutput, ViewInput
from tasks.datasets import indoor
from tasks.datasets.indoor import SceneModel, build_indoor_scene, export_ground_truth
from tasks.datasets.render import RENDER_KEYS, check_render_params, render_view, scale_k

log = logging.getLogger(__name__)

# The scene values the dynamic scene takes from its config; every other build value of the
# indoor scene is the indoor default, so that the scene task's key is the indoor scene's.
SCENE_KEYS = ("seed", "texture_size", "sphere_segments", "cylinder_segments")
FOCAL_PER_WIDTH = 525.0 / 640.0  # fx / width: the indoor scene's cameras
MIN_GAP_M = 0.005  # closest two objects' footprints may come
TABLE_HALF_XY_M = (indoor.TABLE_SIZE_M[0] / 2, indoor.TABLE_SIZE_M[1] / 2)
CHECK_STEPS = 16  # the footprints are checked at this many times per frame interval

DEFAULT_PARAMS: dict = {
    # --- scene (task dataset.scene, shared with dataset=indoor) ---
    "seed": 0,  # int: textures' noise, depth-camera noise (per frame: seed, index)
    "texture_size": 1024,  # every texture is S x S texels
    "sphere_segments": 160,
    "cylinder_segments": 128,
    # --- sequence (task dataset.dynamic) ---
    "n_frames": 14,  # frames, at t = i / fps (>= 3)
    "fps": 10.0,  # frames per second
    "width": 640,  # image size, pixels; fx = fy = 525 * width / 640, centred principal point
    "height": 480,
    "depth_scale": 0.5,  # depth-camera resolution / colour resolution
    # camera: an arc of a circle around the table centre at constant speed
    "camera_radius_m": 0.9,  # horizontal distance from the table centre (0.65 .. 2.2)
    "camera_height_m": 0.45,  # above the table top
    "camera_start_deg": -105.0,  # azimuth at frame 0 (from +x towards +y; -90: the -y side)
    "camera_speed_mps": 0.15,  # along the arc; positive: counter-clockwise seen from above
    "look_at_height_m": 0.05,  # the camera looks at this point above the table-top centre
    # objects: the box slides, the sphere rolls, the cylinder turns (0: it stays put)
    "slide_speed_mps": 0.10,  # box, >= 0
    "slide_dir_deg": 180.0,  # its direction on the table (from +x towards +y)
    "roll_speed_mps": 0.15,  # sphere's centre, >= 0; it turns by distance / radius
    "roll_dir_deg": 0.0,
    "turn_rate_dps": 60.0,  # cylinder about its vertical axis, + counter-clockwise from above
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

DYNAMIC_KEYS = (
    "n_frames",
    "fps",
    "width",
    "height",
    "depth_scale",
    "camera_radius_m",
    "camera_height_m",
    "camera_start_deg",
    "camera_speed_mps",
    "look_at_height_m",
    "slide_speed_mps",
    "slide_dir_deg",
    "roll_speed_mps",
    "roll_dir_deg",
    "turn_rate_dps",
)

# which indoor object does what, and the values that say how
ROLES = {"box": "slide", "sphere": "roll", "cylinder": "turn", "block": "static"}
ROLE_KEYS = {
    "slide": ("slide_speed_mps", "slide_dir_deg"),
    "roll": ("roll_speed_mps", "roll_dir_deg"),
    "turn": ("turn_rate_dps",),
    "static": (),
}


class DynamicParamError(InputError, ValueError):
    """A value of the dynamic scene a user can fix (both the engine's InputError and a
    ValueError, as the indoor scene's checks raise)."""


@dataclass
class DynamicScene(DatasetMeta, stored_as="dynamic_scene"):
    """The dynamic scene's metadata: one view per frame (``names`` in time order, ``K``,
    ``cam_from_world`` (N, 3, 4)), the ground-truth mesh at frame 0 (``gt_vertices``,
    ``gt_faces``, ``gt_face_object``) and ``gt_objects`` with each object's motion (see the
    module docstring; :func:`object_pose` evaluates it).

    ``fps``; ``frame_times_s`` (N,) seconds, ``i / fps``; ``moving_objects``: the indices of
    the objects that move; ``camera_path``: the path's values (radius, height, start, speed,
    look-at point, per-frame step and turn); ``K_depth`` (3, 3), ``depth_width`` /
    ``depth_height``: the simulated depth camera of every frame; ``build_params``: the
    resolved :data:`DYNAMIC_KEYS`.
    """

    fps: float = 10.0
    frame_times_s: np.ndarray = _empty(0)
    moving_objects: list = field(default_factory=list)
    camera_path: dict = field(default_factory=dict)
    K_depth: np.ndarray = _empty(3, 3)
    depth_width: int = 0
    depth_height: int = 0
    table_top_z_m: float = indoor.TABLE_TOP_Z_M
    build_params: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- params


def _bad(msg: str) -> DynamicParamError:
    return DynamicParamError(f"dataset=dynamic: {msg}")


def _int(p, key: str, lo: int) -> int:
    v = p[key]
    if not isinstance(v, int | np.integer) or isinstance(v, bool) or v < lo:
        raise _bad(f"{key}={v!r}: expected an int >= {lo}")
    return int(v)


def _float(p, key: str, lo: float | None = None, hi: float | None = None, open_lo=False):
    v = p[key]
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise _bad(f"{key}={v!r}: expected a number") from None
    if isinstance(v, bool) or not math.isfinite(x):
        raise _bad(f"{key}={v!r}: expected a finite number")
    if lo is not None and (x < lo or (open_lo and x == lo)):
        raise _bad(f"{key}={v!r}: expected {'>' if open_lo else '>='} {lo}")
    if hi is not None and x > hi:
        raise _bad(f"{key}={v!r}: expected <= {hi}")
    return x


def check_params(params: Mapping) -> dict:
    """The :data:`DYNAMIC_KEYS` of ``params`` checked, as int / float: DynamicParamError (a
    ValueError) naming the value that is wrong, including object motions that leave the
    table top or collide within the sequence (:func:`check_motions`)."""
    p = {k: params[k] for k in DYNAMIC_KEYS}
    p["n_frames"] = _int(p, "n_frames", 3)
    p["width"], p["height"] = _int(p, "width", 8), _int(p, "height", 8)
    p["fps"] = _float(p, "fps", 0.0, open_lo=True)
    p["depth_scale"] = _float(p, "depth_scale", 0.0, 1.0, open_lo=True)
    p["camera_radius_m"] = _float(p, "camera_radius_m", 0.65, 2.2)
    top = indoor.TABLE_TOP_Z_M
    room_z = indoor.ROOM_SIZE_M[2]
    p["camera_height_m"] = _float(p, "camera_height_m", 0.0, room_z - top - 0.1, open_lo=True)
    for key in ("camera_start_deg", "camera_speed_mps", "slide_dir_deg", "roll_dir_deg"):
        p[key] = _float(p, key)
    p["look_at_height_m"] = _float(p, "look_at_height_m", -top, room_z - top)
    p["slide_speed_mps"] = _float(p, "slide_speed_mps", 0.0)
    p["roll_speed_mps"] = _float(p, "roll_speed_mps", 0.0)
    p["turn_rate_dps"] = _float(p, "turn_rate_dps")
    check_motions(p)
    return p


def frame_names(n_frames: int) -> list[str]:
    """``frame_000``, ``frame_001``, ...: the views' names in time order."""
    return [f"frame_{i:03d}" for i in range(int(n_frames))]


def scene_params(params) -> dict:
    """The indoor scene's build values for the dynamic scene: the indoor defaults with its
    :data:`SCENE_KEYS` (what :func:`build_indoor_scene` takes)."""
    out = {k: indoor.DEFAULT_PARAMS[k] for k in indoor.BUILD_KEYS}
    out.update({k: params[k] for k in SCENE_KEYS})
    return out


def resolve_params(overrides: dict | None = None) -> dict:
    """Every value of the dynamic scene (the config's defaults with ``overrides``), checked:
    for calling :func:`build_indoor_scene` (with :func:`scene_params`),
    :func:`build_dynamic_scene` and :func:`render_frame` directly (tests, benchmarks).
    Unknown names raise ValueError."""
    try:
        out = defaults(DynamicDatasetConfig, **(overrides or {}))
    except KeyError as exc:
        raise ValueError(f"unknown dynamic-scene params: {exc.args[0]}") from None
    indoor.check_build_params(scene_params(out))
    return {**out, **check_params(out), **check_render_params(out)}


# ----------------------------------------------------------------------------- motion


def _rotation(rotvec) -> np.ndarray:
    """(3, 3) rotation of a rotation vector (axis times angle, radians)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(rotvec, np.float64)).as_matrix()


def _unit_xy(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([math.cos(a), math.sin(a), 0.0])


def object_motions(params: Mapping) -> list[dict]:
    """Each indoor object's motion from the values ``params`` (checked or not): a list in
    ``gt_objects`` order of dicts with ``index``, ``name``, ``shape``, ``moving``, ``motion``,
    ``velocity_mps``, ``angular_velocity_rad_s``, ``pivot_m``, ``speed_mps``,
    ``direction_deg``, ``turn_rate_dps``, and the frame-0 ``center_m`` and footprint
    (``half_xy_m`` of a box, ``radius_m`` of a round object)."""
    top = indoor.TABLE_TOP_Z_M
    out = []
    for k, (name, shape, size, (ox, oy), _, _) in enumerate(indoor.OBJECTS):
        role = ROLES[name]
        if shape == "box":
            height, footprint = size[2], {"half_xy_m": [size[0] / 2, size[1] / 2]}
        elif shape == "cylinder":
            height, footprint = size[1], {"radius_m": float(size[0])}
        else:
            height, footprint = 2 * size[0], {"radius_m": float(size[0])}
        centre = np.array([ox, oy, top + height / 2])
        v, w, pivot = np.zeros(3), np.zeros(3), centre.copy()
        speed = direction = rate = 0.0
        if role == "slide":
            speed, direction = float(params["slide_speed_mps"]), float(params["slide_dir_deg"])
            v = speed * _unit_xy(direction)
        elif role == "roll":
            speed, direction = float(params["roll_speed_mps"]), float(params["roll_dir_deg"])
            d = _unit_xy(direction)
            v = speed * d
            # rolling without slipping: w x (contact - centre) = -v, contact = centre - r z
            w = (speed / float(size[0])) * np.cross([0.0, 0.0, 1.0], d)
        elif role == "turn":
            rate = float(params["turn_rate_dps"])
            w = np.array([0.0, 0.0, math.radians(rate)])
        moving = bool(np.any(v != 0.0) or np.any(w != 0.0))
        out.append(
            {
                "index": k,
                "name": name,
                "shape": shape,
                "moving": moving,
                "motion": role if moving else "static",
                "velocity_mps": [float(x) for x in v],
                "angular_velocity_rad_s": [float(x) for x in w],
                "pivot_m": [float(x) for x in pivot],
                "speed_mps": speed,
                "direction_deg": direction,
                "turn_rate_dps": rate,
                "center_m": [float(x) for x in centre],
                **footprint,
            }
        )
    return out


def motion_pose(motion: Mapping, t_s) -> np.ndarray:
    """(4, 4) ``world_from_object`` at time ``t_s`` (seconds after frame 0) of one object's
    ``motion`` (a :func:`object_motions` / ``gt_objects`` entry): see the module docstring."""
    v = np.asarray(motion["velocity_mps"], np.float64)
    w = np.asarray(motion["angular_velocity_rad_s"], np.float64)
    p = np.asarray(motion["pivot_m"], np.float64)
    t = float(t_s)
    R = _rotation(w * t)
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = p + v * t - R @ p
    return out


def object_pose(scene_or_params, object_index: int, frame) -> np.ndarray:
    """(4, 4) float64 ``world_from_object`` of object ``object_index`` at ``frame``, relative to
    frame 0 (the identity at frame 0): a frame-0 point X of the object is at
    ``(T @ [X, 1])[:3]`` at that frame.

    ``scene_or_params``: a :class:`DynamicScene` (its ``gt_objects`` and ``fps``) or a mapping
    of the config's values (``fps`` and the object speeds, e.g. :func:`resolve_params`).
    ``frame``: a frame index, or any real number (the time ``frame / fps``); the motion is
    defined for every time, inside the sequence or not.
    """
    if isinstance(scene_or_params, DynamicScene):
        motions, fps = scene_or_params.gt_objects, float(scene_or_params.fps)
    elif isinstance(scene_or_params, Mapping):
        motions, fps = object_motions(scene_or_params), float(scene_or_params["fps"])
    else:
        raise TypeError(
            f"object_pose of a {type(scene_or_params).__name__}: expected the DynamicScene "
            "(task dataset.dynamic, the dataset's meta; ingest's metadata has no fps) or the "
            "config's values"
        )
    k = int(object_index)
    if not 0 <= k < len(motions):
        raise ValueError(f"object_index={object_index} but the scene has {len(motions)} objects")
    return motion_pose(motions[k], float(frame) / fps)


def _centres(motion: Mapping, times: np.ndarray) -> np.ndarray:
    """(T, 3) the object's frame-0 ``center_m`` moved to each of ``times`` (seconds): what
    :func:`motion_pose` gives, for many times at once."""
    from scipy.spatial.transform import Rotation

    v = np.asarray(motion["velocity_mps"], np.float64)
    w = np.asarray(motion["angular_velocity_rad_s"], np.float64)
    p = np.asarray(motion["pivot_m"], np.float64)
    c = np.asarray(motion["center_m"], np.float64)
    t = np.asarray(times, np.float64)
    return p + t[:, None] * v + Rotation.from_rotvec(t[:, None] * w).apply(c - p)


def check_motions(p: Mapping) -> None:
    """DynamicParamError when an object's footprint leaves the table top, or two footprints
    come closer than :data:`MIN_GAP_M`, at any time from frame 0 to the last frame (checked
    at :data:`CHECK_STEPS` times per frame interval).  Footprints: the axis-aligned rectangle
    of a box (boxes only slide), the disk of a round object (a turning one keeps it)."""
    motions = object_motions(p)
    n, fps = int(p["n_frames"]), float(p["fps"])
    times = np.linspace(0.0, (n - 1) / fps, CHECK_STEPS * (n - 1) + 1)
    centres = np.stack([_centres(m, times)[:, :2] for m in motions])  # (objects, times, 2)
    hx, hy = TABLE_HALF_XY_M

    def values(m: dict) -> str:
        keys = ROLE_KEYS[ROLES[m["name"]]]
        return ", ".join(f"dataset.{k}={p[k]}" for k in keys) or "(static)"

    def when(j: int) -> str:
        t = times[j]
        return f"at t = {t:.3f} s (frame {t * fps:.2f} of dataset.n_frames={n}, fps={fps})"

    for m, c in zip(motions, centres, strict=True):
        half = np.array(m.get("half_xy_m") or [m["radius_m"]] * 2)
        off = np.flatnonzero(np.any(np.abs(c) + half > [hx, hy], axis=1))
        if len(off):
            raise _bad(
                f"the {m['name']} ({m['motion']}, {values(m)}) leaves the {2 * hx} x {2 * hy} m "
                f"table top {when(off[0])}, at {np.round(c[off[0]], 3).tolist()}; lower the "
                "speed, change the direction or take fewer frames"
            )
    for a in range(len(motions)):
        for b in range(a + 1, len(motions)):
            gap = _footprint_gap(motions[a], centres[a], motions[b], centres[b])
            hit = np.flatnonzero(gap < MIN_GAP_M)
            if len(hit):
                ma, mb = motions[a], motions[b]
                raise _bad(
                    f"the {ma['name']} ({values(ma)}) and the {mb['name']} ({values(mb)}) "
                    f"collide {when(hit[0])}: their footprints are {gap[hit[0]]:.4f} m apart "
                    f"(at least {MIN_GAP_M} m needed); change a speed or a direction or "
                    "take fewer frames"
                )


def _footprint_gap(ma: dict, ca: np.ndarray, mb: dict, cb: np.ndarray) -> np.ndarray:
    """(T,) distance between two footprints (negative or 0 where they overlap) at centres
    ``ca``, ``cb`` (T, 2)."""
    d = cb - ca
    if "half_xy_m" in ma and "half_xy_m" in mb:  # rectangle - rectangle: the larger axis gap
        sep = np.abs(d) - np.add(ma["half_xy_m"], mb["half_xy_m"])
        return np.where(
            np.all(sep > 0, axis=1), np.linalg.norm(np.maximum(sep, 0), axis=1), sep.max(1)
        )
    if "half_xy_m" in mb:  # make a the rectangle
        return _footprint_gap(mb, cb, ma, ca)
    if "half_xy_m" in ma:  # rectangle - disk: disk centre to the rectangle, minus the radius
        outside = np.maximum(np.abs(d) - ma["half_xy_m"], 0.0)
        return np.linalg.norm(outside, axis=1) - mb["radius_m"]
    return np.linalg.norm(d, axis=1) - ma["radius_m"] - mb["radius_m"]


# ----------------------------------------------------------------------------- cameras


def camera_path(p: Mapping) -> tuple[np.ndarray, np.ndarray]:
    """``(K (3, 3), cam_from_world (N, 3, 4))`` of the frames, from checked values ``p``
    (:func:`check_params`): see the module docstring."""
    W, H = int(p["width"]), int(p["height"])
    f = FOCAL_PER_WIDTH * W
    K = intrinsics(f, f, (W - 1) / 2, (H - 1) / 2)
    n, fps, r = int(p["n_frames"]), float(p["fps"]), float(p["camera_radius_m"])
    t = np.arange(n) / fps
    az = math.radians(float(p["camera_start_deg"])) + float(p["camera_speed_mps"]) / r * t
    top = indoor.TABLE_TOP_Z_M
    z = top + float(p["camera_height_m"])
    target = (0.0, 0.0, top + float(p["look_at_height_m"]))
    poses = np.stack([look_at((r * math.cos(a), r * math.sin(a), z), target) for a in az])
    return K, poses


# ----------------------------------------------------------------------------- build


def build_dynamic_scene(params: Mapping, scene: SceneModel) -> DynamicScene:
    """The :class:`DynamicScene` of the values ``params`` (:data:`DYNAMIC_KEYS`, checked
    here) over ``scene``, the indoor scene at frame 0 (its mesh, objects and region of
    interest)."""
    p = check_params(params)
    motions = object_motions(p)
    if len(scene.gt_objects) != len(motions):
        raise ValueError(
            f"the scene has {len(scene.gt_objects)} objects but the dynamic scene moves "
            f"{len(motions)}: expected the built-in indoor scene"
        )
    K, poses = camera_path(p)
    n, fps = p["n_frames"], p["fps"]
    times = np.arange(n) / fps
    objects = []
    for obj, m in zip(scene.gt_objects, motions, strict=True):
        if obj["name"] != m["name"]:
            raise ValueError(f"object {obj['index']} is {obj['name']!r}, expected {m['name']!r}")
        centre = np.append(obj["center_m"], 1.0)
        centres = [(motion_pose(m, t) @ centre)[:3] for t in times]
        objects.append(
            {
                **json.loads(json.dumps(obj)),
                **{
                    k: m[k]
                    for k in (
                        "moving",
                        "motion",
                        "velocity_mps",
                        "angular_velocity_rad_s",
                        "pivot_m",
                        "speed_mps",
                        "direction_deg",
                        "turn_rate_dps",
                    )
                },
                "centers_m": [[float(x) for x in c] for c in centres],
            }
        )
    W, H, s = p["width"], p["height"], p["depth_scale"]
    r, v = p["camera_radius_m"], p["camera_speed_mps"]
    step_rad = v / (fps * r)
    out = DynamicScene(
        names=frame_names(n),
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
        gt_objects=objects,
        scene_extent_m=scene.scene_extent_m,
        roi_min=list(scene.roi_min) if scene.roi_min is not None else None,
        roi_max=list(scene.roi_max) if scene.roi_max is not None else None,
        source="built-in dynamic scene",
        fps=float(fps),
        frame_times_s=times,
        moving_objects=[m["index"] for m in motions if m["moving"]],
        camera_path={
            "radius_m": r,
            "height_m": p["camera_height_m"],
            "start_deg": p["camera_start_deg"],
            "speed_mps": v,
            "look_at_m": [0.0, 0.0, indoor.TABLE_TOP_Z_M + p["look_at_height_m"]],
            "step_m": float(2 * r * abs(math.sin(step_rad / 2))),
            "turn_deg_per_frame": float(math.degrees(abs(step_rad))),
        },
        K_depth=scale_k(K, s),
        depth_width=int(round(W * s)),
        depth_height=int(round(H * s)),
        table_top_z_m=indoor.TABLE_TOP_Z_M,
        build_params=dict(p),
    )
    log.info(
        "dynamic scene: %d frames at %g fps, %dx%d px; camera %.1f cm and %.2f deg per frame; "
        "moving: %s",
        n,
        fps,
        W,
        H,
        100 * out.camera_path["step_m"],
        out.camera_path["turn_deg_per_frame"],
        ", ".join(f"{o['name']} ({o['motion']})" for o in objects if o["moving"]) or "nothing",
    )
    return out


def _object_vertices(dyn: DynamicScene) -> list[np.ndarray]:
    """Per object, the indices of its mesh's vertices (the parts share no vertex)."""
    faces, fo = np.asarray(dyn.gt_faces), np.asarray(dyn.gt_face_object)
    return [np.unique(faces[fo == k]) for k in range(len(dyn.gt_objects))]


def frame_vertices(dyn: DynamicScene, frame) -> np.ndarray:
    """(V, 3) float64 ground-truth mesh vertices at ``frame`` (a copy; the faces are
    ``gt_faces``): each moving object's vertices moved by its :func:`object_pose`, the rest
    as at frame 0."""
    verts = np.array(dyn.gt_vertices, np.float64, copy=True)
    for k, idx in enumerate(_object_vertices(dyn)):
        if dyn.gt_objects[k]["moving"]:
            T = object_pose(dyn, k, frame)
            verts[idx] = verts[idx] @ T[:3, :3].T + T[:3, 3]
    return verts


def frame_scene(scene: SceneModel, dyn: DynamicScene, frame: int) -> SceneModel:
    """``scene`` (the indoor scene, frame 0) moved to ``frame``: the moving objects' vertices
    (:func:`frame_vertices`) and their per-corner shading normals (rotated), with the dynamic
    scene's cameras, for :func:`tasks.datasets.render.render_view` (view index = frame)."""
    if len(scene.gt_faces) != len(dyn.gt_faces) or not np.array_equal(
        scene.gt_face_object, dyn.gt_face_object
    ):
        raise ValueError("the dynamic scene was built over another mesh than this scene's")
    normals = np.array(scene.face_normals, copy=True)
    fo = np.asarray(scene.gt_face_object)
    for k, obj in enumerate(dyn.gt_objects):
        if obj["moving"]:
            R = object_pose(dyn, k, frame)[:3, :3]
            sel = fo == k
            normals[sel] = (normals[sel].astype(np.float64) @ R.T).astype(normals.dtype)
    return dataclasses.replace(
        scene,
        names=list(dyn.names),
        width=list(dyn.width),
        height=list(dyn.height),
        camera_group=list(dyn.camera_group),
        K=np.asarray(dyn.K),
        cam_from_world=np.asarray(dyn.cam_from_world),
        gt_vertices=frame_vertices(dyn, frame),
        face_normals=normals,
        K_depth=np.asarray(dyn.K_depth),
        depth_width=int(dyn.depth_width),
        depth_height=int(dyn.depth_height),
    )


def render_frame(scene: SceneModel, dyn: DynamicScene, index: int, params) -> RenderedView:
    """Render frame ``index`` (``params``: the :data:`RENDER_KEYS`): exactly
    ``render_view(frame_scene(scene, dyn, index), index, params, partner=False)``."""
    n = len(dyn.names)
    if not 0 <= int(index) < n:
        raise ValueError(f"index={index} but the dynamic scene has {n} frames")
    return render_view(frame_scene(scene, dyn, int(index)), int(index), params, partner=False)


# ------------------------------------------------------------------------------------------
# Stage wiring
# ------------------------------------------------------------------------------------------

VERSION = {"dynamic": "1", "render": "1"}

# ``dataset=dynamic``: every key of DEFAULT_PARAMS (see its comments) is a config value.
DynamicDatasetConfig = schema(
    "DynamicDatasetConfig", "tasks.datasets.dynamic:plan_dynamic", DEFAULT_PARAMS
)
CONFIGS = {("dataset", "dynamic"): DynamicDatasetConfig}


@task("dataset.scene", version=indoor.VERSION["build"], reads=SCENE_KEYS)
def _scene_task(params, marker=None) -> SceneModel:
    """The indoor scene's task (same name, version and values, hence the same key) declared
    with the values the dynamic scene's config has; the planner hands it the indoor defaults
    of the others.  ``marker``: never given."""
    return build_indoor_scene(params, marker)


@task("dataset.dynamic", version=VERSION["dynamic"], reads=DYNAMIC_KEYS)
def _dynamic_task(params, scene: SceneModel) -> DynamicScene:
    return build_dynamic_scene(params, scene)


@task("dataset.render", version=VERSION["render"], reads=RENDER_KEYS)
def _render_task(params, scene: SceneModel, dynamic: DynamicScene) -> RenderedView:
    return render_frame(scene, dynamic, params["index"], params)


def export_dynamic(dyn: DynamicScene, run_dir: Path) -> dict:
    """``ground_truth/dynamic.json``: per frame its time, K and ``cam_from_world`` and every
    object's ``world_from_object``; the objects' motions; the camera path."""
    out = Path(run_dir) / "ground_truth"
    out.mkdir(parents=True, exist_ok=True)
    doc = {
        "units": "m, s",
        "frame": "world: z up, origin at the floor centre below the table-top centre",
        "convention": "cam_from_world (3, 4), x right y down z forward, OpenCV pixel centres; "
        "world_from_object (4, 4) relative to frame 0",
        "fps": dyn.fps,
        "camera_path": dyn.camera_path,
        "objects": dyn.gt_objects,
        "frames": {
            name: {
                "t_s": float(dyn.frame_times_s[i]),
                "K": np.asarray(dyn.K[i]).tolist(),
                "cam_from_world": np.asarray(dyn.cam_from_world[i]).tolist(),
                "world_from_object": {
                    o["name"]: object_pose(dyn, k, i).tolist() for k, o in enumerate(dyn.gt_objects)
                },
            }
            for i, name in enumerate(dyn.names)
        },
    }
    (out / "dynamic.json").write_text(json.dumps(doc, indent=2))
    return {"ground_truth_dynamic": "ground_truth/dynamic.json"}


def plan_dynamic(cfg: dict, g) -> DatasetOutput:
    """The indoor scene (task ``dataset.scene``, shared: frame 0), the sequence
    (``dataset.dynamic``), then one render task per frame, in time order."""
    p = check_params(cfg)  # a bad value fails here, before anything runs
    names = frame_names(p["n_frames"])
    data = {k: v for k, v in scene_params(cfg).items() if k not in SCENE_KEYS}
    scene = g.task(
        _scene_task,
        params=data,
        exports=export_ground_truth,
        describes="built-in indoor scene (frame 0 of the dynamic scene)",
    )
    dyn = g.task(
        _dynamic_task,
        inputs={"scene": scene},
        exports=export_dynamic,
        describes="dynamic scene: camera path and object motions",
    )
    renders = g.map(
        _render_task,
        {
            name: {
                "params": {"index": i},
                "inputs": {"scene": scene, "dynamic": dyn},
                "describes": f"dynamic scene {name}",
            }
            for i, name in enumerate(names)
        },
    )
    views = {name: ViewInput(name=name, render=renders[name]) for name in names}
    return DatasetOutput(meta=dyn, views=views, ground_truth=True, renders=renders)
