"""The built-in ``indoor`` scene: a textured room, a table, four objects of known size.

Reads: nothing but its ``params`` (see :data:`DEFAULT_PARAMS`); the textures come from
scikit-image's bundled sample images (no download) and seeded noise.
Writes: a :class:`SceneModel` (the dataset metadata with ground truth, plus everything needed
to render) from :func:`build_indoor_scene` (task ``dataset.scene``, reads
:data:`BUILD_KEYS`), and one :class:`RenderedView` per view (task ``dataset.render[<view>]``,
reads :data:`~tasks.datasets.render.RENDER_KEYS`) from
:func:`tasks.datasets.render.render_view`: colour image, ground-truth z-depth and object ids,
and a simulated 320x240 depth-camera frame.  When the run configures ``stereo``, also the
views' rectified stereo partners (``dataset.render_right[<view>]``, an ImageArtifact each, the
output's ``stereo_partners``); other runs do not render them (as costly as the views).
:func:`scene_mesh_ply_bytes`, :func:`write_gt_mesh_ply` and :func:`gt_objects_json` give the
ground truth for export.  The planner's :class:`~tasks.core.outputs.DatasetOutput` has
``ground_truth=True``.

Hand-written here: the scene layout and tessellation (box, cylinder, UV sphere, with
per-corner texture coordinates and shading normals), the procedural textures and the
ground-truth PLY writer (double coordinates and a per-face ``object_id``, which
:func:`tasks.io.ply.write_ply` does not write).  The renderer (texture sampling, shading,
supersampling, the depth-camera noise model; open3d ray casting) is
:mod:`tasks.datasets.render`.  From libraries: image resizing (OpenCV), the sample images
(scikit-image).

World frame (metres, z up): the origin is the centre of the floor, directly below the centre
of the table top; the room spans x, y in [-2.5, 2.5], z in [0, 2.6]; the table top is at
z = 0.75 (``SceneModel.table_top_z_m``).  Cameras and pixels follow :mod:`tasks.core.geometry`:
``cam_from_world`` (3, 4), OpenCV pixel centres, ``k_to_colmap`` before open3d's
``create_rays_pinhole``, depth is z-depth.

Cameras: ``n_views`` colour cameras on a circle of radius ``orbit_radius_m`` around the table
centre, ``orbit_height_m`` (+- ``orbit_height_variation_m``, a smooth sinusoid) above the table
top, all looking at the point ``look_at_height_m`` above the table-top centre, image up = world
+z.  The stereo partner of view i has the same K and rotation; its centre is shifted by
``stereo_baseline_m`` along the left camera's +x axis, so ``t_right = t - (b, 0, 0)`` and a
point at z-depth z seen at column u in the left image is at column ``u - fx * b / z`` in the
right one.  The depth camera has the pose of the colour camera and ``K_depth`` = K scaled by
``depth_scale`` (0.5) about the pixel *corners*: ``fx_d = s fx``, ``cx_d = s (cx + 0.5) - 0.5``;
for 640x480 with cx = 319.5 this gives 320x240 with cx_d = 159.5 = (320 - 1) / 2.

Objects on the table top (z = 0.75), axis-aligned, apart from each other: a box 0.30 x 0.20 x
0.15 m, a cylinder r 0.06 m h 0.20 m (128 segments), a sphere r 0.08 m touching the table
(UV sphere, 160 x 80: mesh area / volume 0.03 % / 0.06 % below the analytic values) and a
matte uniform light-grey block 0.12 x 0.10 x 0.08 m (``textureless``).  ``gt_objects`` holds
per object ``name``, ``dims_m`` (axis-aligned extents), analytic ``area_m2`` / ``volume_m3``,
``center_m`` (bounding-box centre), ``textureless`` and the mesh-measured ``mesh_area_m2`` /
``mesh_volume_m3`` / ``mesh_dims_m``.  ``scene_extent_m`` is the diagonal of the bounding box
of the table (floor to table top) and the objects, the reconstructable region, which is also
``roi_min`` / ``roi_max``: x [-0.5, 0.5], y [-0.35, 0.35], z [0, 0.95], 1.547 m.

Textures (S = ``texture_size`` texels square, uint8 sRGB): every surface gets its own image,
stretched once over it (no repetition, so no repeated features): floor 4.9 mm texels, walls
4.9 x 2.5 mm, table top 1.0 x 0.7 mm, object faces 0.3-1 mm (at 1024).  The images are
scikit-image samples (gravel, moon, brick, rocket, motorcycle, camera/coins/grass/page,
immunohistochemistry, astronaut, coffee, chelsea) or procedural wood, each modulated by
seeded multi-octave noise for unique fine detail; the block is a constant grey.  Against
aliasing, textures are sampled trilinearly from mip-maps (area-based level of detail per
sample) and colour images are rendered at ``supersample`` x and box-downsampled.

Printed marker (``marker: true``; off by default, and then the scene, its keys and its
renders are exactly those without): a ChArUco board (OpenCV's ``cv2.aruco.CharucoBoard``:
``marker_squares_x`` x ``marker_squares_y`` squares of ``marker_square_m``, ArUco markers of
``marker_length_m`` with ``marker_bits`` x ``marker_bits`` bits from the smallest predefined
dictionary that holds the board's ids, e.g. ``DICT_4X4_50``) printed on white paper with a
``MARKER_PAPER_MARGIN_M`` margin, lying flat on the table top, centred at ``marker_center_m``
(world x, y), its image columns along world +x and its rows along world -y (upright seen from
above).  Task ``dataset.marker`` (reads :data:`MARKER_KEYS`) gives a :class:`TableMarker`: the
board and its ground truth (chessboard corners and marker corners in the world frame, metres);
the scene task takes it as an input only when ``marker`` is true and paints it into the table
top's texture: each texel's albedo is the area average (8 x 8 samples per texel, in linear
light) of the board image generated at 0.1 mm per pixel, paper 0.85 and ink 0.03 reflectance.
Default board: 4 x 4 squares of 50 mm (0.20 m), 37.5 mm markers, ``DICT_4X4_50``, centred at
(0.37, -0.05) in the free strip right of the cylinder and the sphere; the cameras of the near
side of the orbit see it (with :mod:`tasks.analysis.marker`'s detector: 14 of the 24 views
find one of its 8 markers at least, 8 views 4 or more of its 9 corners).

Shading is Lambertian and view-independent (albedo from the texture, in linear light; ambient
+ one directional fill light + one point light with ray-traced hard shadows), so a surface
point has the same colour in every view up to texture filtering.  Colours are sRGB uint8.
"""

from __future__ import annotations

import io
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.artifacts import Artifact
from pipeline.artifacts import empty as _empty
from pipeline.taskdef import defaults, schema, task
from tasks.core.artifacts import DatasetMeta, ImageArtifact, RenderedView
from tasks.core.geometry import intrinsics, look_at
from tasks.core.marker import charuco_board
from tasks.core.outputs import DatasetOutput, ViewInput
from tasks.datasets.render import (
    RENDER_KEYS,
    check_render_params,
    render_partner,
    render_view,
    scale_k,
)

log = logging.getLogger(__name__)

# Scene and rendering options with their defaults.  Build keys (BUILD_KEYS) shape the
# SceneModel; render keys (RENDER_KEYS, tasks.datasets.render) are read by render_view only
# (the scene stays the same when they change).
DEFAULT_PARAMS: dict = {
    # --- build ---
    "seed": 0,  # int: textures' noise, depth-camera noise (per view: seed, index)
    "n_views": 24,
    "width": 640,  # colour image size, pixels
    "height": 480,
    "fx": 525.0,  # pixels
    "fy": 525.0,
    "cx": None,  # None: image centre (W - 1) / 2 in our convention
    "cy": None,  # None: (H - 1) / 2
    "orbit_radius_m": 1.0,  # horizontal distance of the cameras from the table centre
    "orbit_height_m": 0.5,  # camera height above the table top
    "orbit_height_variation_m": 0.05,  # amplitude of the sinusoidal height variation
    "orbit_phase_deg": 20.0,  # azimuth of view 0 (degrees, from +x towards +y)
    "look_at_height_m": 0.05,  # the cameras look at this point above the table-top centre
    "stereo_baseline_m": 0.10,
    "depth_scale": 0.5,  # depth-camera resolution / colour resolution (640x480 -> 320x240)
    "texture_size": 1024,  # S: every texture is S x S texels
    "sphere_segments": 160,  # longitude segments (latitude rings: half of it)
    "cylinder_segments": 128,
    # --- marker (task dataset.marker; see the module docstring) ---
    "marker": False,  # true: a printed ChArUco board lies on the table top
    "marker_bits": 4,  # its ArUco markers' bits per side (4: the DICT_4X4_* dictionaries)
    "marker_squares_x": 4,  # chessboard squares along world x
    "marker_squares_y": 4,  # ... along world y
    "marker_square_m": 0.05,  # chessboard square side, metres
    "marker_length_m": 0.0375,  # ArUco marker side (< marker_square_m), metres
    "marker_center_m": [0.37, -0.05],  # board centre on the table top, world x, y (metres)
    # --- render ---
    "supersample": 2,  # colour images are rendered at this factor and box-downsampled
    "shadows": True,  # ray-traced hard shadows of the point light
    "lod_bias": 0.0,  # added to the mip level (log2 of texels per sample)
    "depth_noise_k": 0.0015,  # depth-camera sigma = depth_noise_min_m + depth_noise_k * z^2
    "depth_noise_min_m": 0.0005,
    "depth_max_angle_deg": 75.0,  # holes where normal vs viewing ray exceeds this
    "depth_dropout": 0.015,  # fraction of random missing depth-camera pixels
    "depth_min_m": 0.2,  # depth-camera working range; outside: 0 (missing)
    "depth_max_m": 6.0,
}

BUILD_KEYS = (
    "seed",
    "n_views",
    "width",
    "height",
    "fx",
    "fy",
    "cx",
    "cy",
    "orbit_radius_m",
    "orbit_height_m",
    "orbit_height_variation_m",
    "orbit_phase_deg",
    "look_at_height_m",
    "stereo_baseline_m",
    "depth_scale",
    "texture_size",
    "sphere_segments",
    "cylinder_segments",
)

MARKER_KEYS = (
    "marker",
    "marker_bits",
    "marker_squares_x",
    "marker_squares_y",
    "marker_square_m",
    "marker_length_m",
    "marker_center_m",
)
MARKER_PAPER_MARGIN_M = 0.01  # white paper around the board
MARKER_PX_PER_M = 10_000  # the board image's resolution before it is painted into texels
MARKER_ALBEDO = (0.03, 0.85)  # ink, paper (linear reflectance)

ROOM_SIZE_M = (5.0, 5.0, 2.6)
TABLE_TOP_Z_M = 0.75
TABLE_SIZE_M = (1.0, 0.7, 0.04)  # top slab x, y, thickness
TABLE_LEG_M = 0.05  # square legs, side length
TABLE_LEG_INSET_M = 0.05  # from the slab's edges to the leg's outer faces

# name, shape, size (box: dims; cylinder: radius, height; sphere: radius), xy centre on the
# table, material, textureless
OBJECTS = (
    ("box", "box", (0.30, 0.20, 0.15), (-0.17, 0.09), "box", False),
    ("cylinder", "cylinder", (0.06, 0.20), (0.16, 0.12), "cylinder", False),
    ("sphere", "sphere", (0.08,), (0.10, -0.14), "sphere", False),
    ("block", "box", (0.12, 0.10, 0.08), (-0.30, -0.20), "block", True),
)

MATERIALS = (
    "floor",
    "ceiling",
    "wall_north",  # y = +2.5
    "wall_east",  # x = +2.5
    "wall_south",  # y = -2.5
    "wall_west",  # x = -2.5
    "table_top",
    "table_wood",
    "box",
    "cylinder",
    "sphere",
    "block",
)

LIGHTS: dict = {
    "ambient": 0.28,  # irradiance added everywhere (linear units)
    "directional": [{"direction_to_light": [-0.35, 0.5, 0.8], "irradiance": 0.22}],
    "point": [{"position_m": [0.6, -0.5, 2.3], "intensity": 1.5, "shadows": True}],
}


@dataclass
class SceneModel(DatasetMeta, stored_as="indoor_scene"):
    """The indoor scene: dataset metadata and ground truth plus what rendering needs.

    The render mesh is the ground-truth mesh ``gt_vertices`` (V, 3) float64 m /
    ``gt_faces`` (F, 3) int32 (outward-facing triangles; the room's faces point inwards);
    ``gt_face_object`` (F,) int16 indexes ``gt_objects`` (-1: room and table).
    """

    face_material: np.ndarray = _empty(0, dtype=np.int16)  # (F,) index into textures
    face_uv: np.ndarray = _empty(0, 3, 2, dtype=np.float32)  # (F, 3, 2) per-corner (u, v)
    # in [0, 1]: u along texture columns, v along rows; texel (c, r) has its centre at
    # ((c + 0.5) / S, (r + 0.5) / S)
    face_normals: np.ndarray = _empty(0, 3, 3, dtype=np.float32)  # (F, 3, 3) per-corner unit
    # shading normals, world frame (smooth on the sphere and the cylinder's side)
    textures: np.ndarray = _empty(0, 0, 0, 3, dtype=np.uint8)  # (T, S, S, 3) sRGB albedo
    material_names: list = field(default_factory=list)  # [T]
    lights: dict = field(default_factory=dict)  # see LIGHTS; linear-light units
    K_depth: np.ndarray = _empty(3, 3)  # (3, 3) depth camera, our convention
    depth_width: int = 0  # pixels
    depth_height: int = 0
    stereo_baseline_m: float = 0.10
    room_size_m: list = field(default_factory=list)  # [x, y, z]
    table_top_z_m: float = TABLE_TOP_Z_M
    seed: int = 0
    build_params: dict = field(default_factory=dict)  # the resolved build parameters


@dataclass
class TableMarker(Artifact, stored_as="indoor_table_marker"):
    """``dataset.marker``: the printed board on the table top, or ``present=False``.

    ``board``: ``bits``, ``dictionary`` (OpenCV name), ``squares_x`` / ``squares_y``,
    ``square_m``, ``marker_m``, ``center_m`` [x, y], ``paper_m`` [x0, y0, x1, y1] (the paper,
    world x, y).  Ground truth, world frame, metres, on the table top (z = ``table_top_z_m``):
    ``corner_ids`` (C,) the ChArUco corner ids and ``corners_world`` (C, 3) their positions;
    ``marker_ids`` (M,) and ``marker_corners_world`` (M, 4, 3) each marker's corners in
    OpenCV's order (top-left, top-right, bottom-right, bottom-left of the board image).
    """

    present: bool = False
    board: dict = field(default_factory=dict)
    corner_ids: np.ndarray = _empty(0, dtype=np.int32)
    corners_world: np.ndarray = _empty(0, 3)
    marker_ids: np.ndarray = _empty(0, dtype=np.int32)
    marker_corners_world: np.ndarray = _empty(0, 4, 3)


# ----------------------------------------------------------------------------- params


def check_build_params(params) -> dict:
    """The :data:`BUILD_KEYS` of ``params``, checked (ValueError naming the value); ints as int."""
    out = {k: params[k] for k in BUILD_KEYS}
    for key in ("seed", "n_views", "width", "height", "texture_size"):
        if not isinstance(out[key], (int, np.integer)) or isinstance(out[key], bool):
            raise ValueError(f"{key}={out[key]!r} but expected an int")
        out[key] = int(out[key])
    for key, lo in (("n_views", 1), ("width", 8), ("height", 8)):
        if out[key] < lo:
            raise ValueError(f"{key}={out[key]} but expected >= {lo}")
    s = out["texture_size"]
    if s < 16 or s > 2048 or s & (s - 1):
        raise ValueError(f"texture_size={s} but expected a power of two in [16, 2048]")
    if out["sphere_segments"] < 16 or out["sphere_segments"] % 4:
        raise ValueError(
            f"sphere_segments={out['sphere_segments']} but expected a multiple of 4 >= 16"
        )
    if out["cylinder_segments"] < 16 or out["cylinder_segments"] % 4:
        raise ValueError(
            f"cylinder_segments={out['cylinder_segments']} but expected a multiple of 4 >= 16"
        )
    if not 0.0 < float(out["depth_scale"]) <= 1.0:
        raise ValueError(f"depth_scale={out['depth_scale']} but expected in (0, 1]")
    if float(out["orbit_radius_m"]) <= 0.3 or float(out["orbit_radius_m"]) > 2.2:
        raise ValueError(f"orbit_radius_m={out['orbit_radius_m']} but expected in (0.3, 2.2]")
    return out


def check_marker_params(params) -> dict:
    """The :data:`MARKER_KEYS` of ``params``, checked (ValueError naming the value)."""
    out = {k: params[k] for k in MARKER_KEYS}
    out["marker"] = bool(out["marker"])
    for key in ("marker_bits", "marker_squares_x", "marker_squares_y"):
        if not isinstance(out[key], (int, np.integer)) or isinstance(out[key], bool):
            raise ValueError(f"{key}={out[key]!r} but expected an int")
        out[key] = int(out[key])
    if out["marker_bits"] not in (4, 5, 6, 7):
        raise ValueError(f"marker_bits={out['marker_bits']} but expected 4, 5, 6 or 7")
    for key in ("marker_squares_x", "marker_squares_y"):
        if out[key] < 2:
            raise ValueError(f"{key}={out[key]} but expected >= 2")
    sq, mk = float(out["marker_square_m"]), float(out["marker_length_m"])
    if not 0.0 < mk < sq:
        raise ValueError(
            f"marker_length_m={mk} and marker_square_m={sq}: expected 0 < marker < square"
        )
    try:
        cx, cy = (float(v) for v in out["marker_center_m"])
    except (TypeError, ValueError):
        raise ValueError(
            f"marker_center_m={out['marker_center_m']!r} but expected [x, y] (metres)"
        ) from None
    out["marker_square_m"], out["marker_length_m"], out["marker_center_m"] = sq, mk, [cx, cy]
    half_x = out["marker_squares_x"] * sq / 2 + MARKER_PAPER_MARGIN_M
    half_y = out["marker_squares_y"] * sq / 2 + MARKER_PAPER_MARGIN_M
    tx, ty = TABLE_SIZE_M[0] / 2, TABLE_SIZE_M[1] / 2
    if out["marker"] and (abs(cx) + half_x > tx or abs(cy) + half_y > ty):
        raise ValueError(
            f"marker_center_m={[cx, cy]}: the {2 * half_x:.3f} x {2 * half_y:.3f} m paper "
            f"does not fit on the {2 * tx} x {2 * ty} m table top"
        )
    return out


def resolve_params(overrides: dict | None = None) -> dict:
    """Every value of the scene (the config's defaults with ``overrides``), checked: the
    params to call :func:`build_indoor_scene` and :func:`render_view` with directly (tests,
    notebooks, benchmarks).  Unknown names raise ValueError."""
    try:
        out = defaults(IndoorDatasetConfig, **(overrides or {}))
    except KeyError as exc:
        raise ValueError(f"unknown indoor-scene params: {exc.args[0]}") from None
    return {
        **out,
        **check_build_params(out),
        **check_marker_params(out),
        **check_render_params(out),
    }


# ----------------------------------------------------------------------------- geometry


class _MeshBuilder:
    """Accumulates triangle parts with per-corner uv / normals and per-face labels."""

    def __init__(self) -> None:
        self.verts: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.uv: list[np.ndarray] = []
        self.normals: list[np.ndarray] = []
        self.material: list[np.ndarray] = []
        self.obj: list[np.ndarray] = []
        self.n_verts = 0

    def add(self, verts, faces, uv, normals, material, obj) -> None:
        faces = np.asarray(faces, np.int64)
        n = faces.shape[0]
        self.verts.append(np.asarray(verts, np.float64))
        self.faces.append(faces + self.n_verts)
        self.uv.append(np.asarray(uv, np.float32).reshape(n, 3, 2))
        self.normals.append(np.asarray(normals, np.float32).reshape(n, 3, 3))
        self.material.append(np.broadcast_to(np.asarray(material, np.int16), (n,)))
        self.obj.append(np.full(n, obj, np.int16))
        self.n_verts += len(verts)

    def arrays(self):
        return (
            np.concatenate(self.verts),
            np.concatenate(self.faces).astype(np.int32),
            np.concatenate(self.uv),
            np.concatenate(self.normals),
            np.concatenate(self.material).astype(np.int16),
            np.concatenate(self.obj),
        )


# Box faces: outward normal, in-plane "right" and "up" axes with right x up = normal.
_BOX_FACES = (
    ((1, 0, 0), (0, 1, 0), (0, 0, 1)),  # +x
    ((-1, 0, 0), (0, -1, 0), (0, 0, 1)),  # -x
    ((0, 1, 0), (-1, 0, 0), (0, 0, 1)),  # +y
    ((0, -1, 0), (1, 0, 0), (0, 0, 1)),  # -y
    ((0, 0, 1), (1, 0, 0), (0, 1, 0)),  # +z
    ((0, 0, -1), (1, 0, 0), (0, -1, 0)),  # -z
)


def _box(lo, hi, materials, uv_rects, inward=False):
    """Closed box [lo, hi] (8 shared vertices, 12 triangles).

    ``materials``: 6 ids and ``uv_rects``: 6 (u0, v0, u1, v1), in the order of
    ``_BOX_FACES`` (+x, -x, +y, -y, +z, -z).  Each face's texture appears upright and
    unmirrored seen from the side its normal points to; ``inward=True`` turns the box inside
    out (a room).
    """
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    bits = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)])
    verts = np.where(bits == 1, hi, lo)
    faces, uvs, normals = [], [], []
    for (n, r, w), (u0, v0, u1, v1) in zip(_BOX_FACES, uv_rects, strict=True):
        n, r, w = (np.asarray(a, np.float64) for a in (n, r, w))
        if inward:
            n, r = -n, -r  # seen from inside: normal flips, "right" mirrors
        corners, cuv = [], []
        for sr, sw in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            p = centre + (-n if inward else n) * half + (sr * r + sw * w) * half
            b = (p > centre).astype(int)
            corners.append(int(b[0] + 2 * b[1] + 4 * b[2]))
            cuv.append((u0 + (u1 - u0) * (sr + 1) / 2, v0 + (v1 - v0) * (1 - sw) / 2))
        for tri in ((0, 1, 2), (0, 2, 3)):
            faces.append([corners[k] for k in tri])
            uvs.append([cuv[k] for k in tri])
            normals.append([n, n, n])
    return verts, np.array(faces), np.array(uvs), np.array(normals), np.asarray(materials)


def _box_materials(mat, uv_rect=(0.0, 0.0, 1.0, 1.0)):
    return [mat] * 6, [uv_rect] * 6


def _atlas_3x2():
    """Six face rectangles: a 3 x 2 grid over the texture."""
    return [(c / 3, r / 2, (c + 1) / 3, (r + 1) / 2) for r in range(2) for c in range(3)]


def _cylinder(centre_xy, z0, radius, height, n):
    """Closed cylinder, axis +z from z0; side in v [0, 0.8] of the texture, caps below."""
    th = 2 * np.pi * np.arange(n) / n
    ring = np.stack([np.cos(th), np.sin(th)], 1) * radius + np.asarray(centre_xy)
    bottom = np.hstack([ring, np.full((n, 1), z0)])
    top = np.hstack([ring, np.full((n, 1), z0 + height)])
    cb, ct = 2 * n, 2 * n + 1
    verts = np.vstack([bottom, top, [[*centre_xy, z0]], [[*centre_xy, z0 + height]]])
    j = np.arange(n)
    j1 = (j + 1) % n
    radial = np.hstack([np.stack([np.cos(th), np.sin(th)], 1), np.zeros((n, 1))])
    up = np.array([0.0, 0.0, 1.0])
    u_a, u_b = j / n, (j + 1) / n  # unmirrored seen from outside
    faces = np.concatenate(
        [
            np.stack([j, j1, n + j1], 1),
            np.stack([j, n + j1, n + j], 1),
            np.stack([np.full(n, ct), n + j, n + j1], 1),
            np.stack([np.full(n, cb), j1, j], 1),
        ]
    )
    side_v0, side_v1 = 0.8, 0.0  # bottom of the side at v = 0.8, top at v = 0
    uv_side1 = np.stack(
        [
            np.stack([u_a, np.full(n, side_v0)], 1),
            np.stack([u_b, np.full(n, side_v0)], 1),
            np.stack([u_b, np.full(n, side_v1)], 1),
        ],
        1,
    )
    uv_side2 = np.stack(
        [
            np.stack([u_a, np.full(n, side_v0)], 1),
            np.stack([u_b, np.full(n, side_v1)], 1),
            np.stack([u_a, np.full(n, side_v1)], 1),
        ],
        1,
    )

    def cap_uv(k, u_off, mirror):
        c, s = np.cos(th[k]), np.sin(th[k])
        return np.stack([u_off + 0.1 + 0.1 * (-c if mirror else c), 0.9 - 0.1 * s], -1)

    centre_top = np.broadcast_to([0.1 + 0.0, 0.9], (n, 2))
    centre_bot = np.broadcast_to([0.3 + 0.0, 0.9], (n, 2))
    uv_top = np.stack([centre_top, cap_uv(j, 0.0, False), cap_uv(j1, 0.0, False)], 1)
    uv_bot = np.stack([centre_bot, cap_uv(j1, 0.2, True), cap_uv(j, 0.2, True)], 1)
    uv = np.concatenate([uv_side1, uv_side2, uv_top, uv_bot])
    n_side1 = np.stack([radial[j], radial[j1], radial[j1]], 1)
    n_side2 = np.stack([radial[j], radial[j1], radial[j]], 1)
    n_top = np.broadcast_to(up, (n, 3, 3))
    normals = np.concatenate([n_side1, n_side2, n_top, -n_top])
    return verts, faces, uv, normals


def _sphere(centre, radius, n_lon):
    """Closed UV sphere: poles on the z axis, ``n_lon // 2`` latitude bands, equirect. uv."""
    m = n_lon // 2
    centre = np.asarray(centre, np.float64)
    th = 2 * np.pi * np.arange(n_lon) / n_lon
    ph = np.pi * np.arange(1, m) / m
    dirs = np.concatenate(
        [
            [[0.0, 0.0, 1.0]],
            np.stack(
                [
                    np.outer(np.sin(ph), np.cos(th)).ravel(),
                    np.outer(np.sin(ph), np.sin(th)).ravel(),
                    np.repeat(np.cos(ph), n_lon),
                ],
                1,
            ),
            [[0.0, 0.0, -1.0]],
        ]
    )
    verts = centre + radius * dirs
    south = len(dirs) - 1
    j = np.arange(n_lon)
    j1 = (j + 1) % n_lon
    u_a, u_b = j / n_lon, (j + 1) / n_lon  # unmirrored seen from outside
    faces, uv = [], []
    # north cap
    faces.append(np.stack([np.zeros(n_lon, int), 1 + j, 1 + j1], 1))
    uv.append(
        np.stack(
            [
                np.stack([(u_a + u_b) / 2, np.zeros(n_lon)], 1),
                np.stack([u_a, np.full(n_lon, 1 / m)], 1),
                np.stack([u_b, np.full(n_lon, 1 / m)], 1),
            ],
            1,
        )
    )
    for i in range(m - 2):
        up0, up1 = 1 + i * n_lon + j, 1 + i * n_lon + j1
        lo0, lo1 = up0 + n_lon, up1 + n_lon
        va, vb = np.full(n_lon, (i + 1) / m), np.full(n_lon, (i + 2) / m)
        faces.append(np.stack([up0, lo0, lo1], 1))
        uv.append(
            np.stack([np.stack([u_a, va], 1), np.stack([u_a, vb], 1), np.stack([u_b, vb], 1)], 1)
        )
        faces.append(np.stack([up0, lo1, up1], 1))
        uv.append(
            np.stack([np.stack([u_a, va], 1), np.stack([u_b, vb], 1), np.stack([u_b, va], 1)], 1)
        )
    last = 1 + (m - 2) * n_lon
    faces.append(np.stack([np.full(n_lon, south), last + j1, last + j], 1))
    uv.append(
        np.stack(
            [
                np.stack([(u_a + u_b) / 2, np.ones(n_lon)], 1),
                np.stack([u_b, np.full(n_lon, (m - 1) / m)], 1),
                np.stack([u_a, np.full(n_lon, (m - 1) / m)], 1),
            ],
            1,
        )
    )
    faces = np.concatenate(faces)
    return verts, faces, np.concatenate(uv), dirs[faces]


def mesh_area_volume(vertices: np.ndarray, faces: np.ndarray) -> tuple[float, float]:
    """Surface area (m^2) and signed enclosed volume (m^3, divergence theorem) of a mesh."""
    a, b, c = (np.asarray(vertices, np.float64)[faces[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
    return float(area), float(volume)


# ----------------------------------------------------------------------------- textures


def _resize(img: np.ndarray, size: int) -> np.ndarray:
    import cv2

    h, w = img.shape[:2]
    interp = cv2.INTER_AREA if size < min(h, w) else cv2.INTER_CUBIC
    return np.clip(cv2.resize(img, (size, size), interpolation=interp), 0.0, 1.0)


def _fractal_noise(rng: np.random.Generator, size: int, min_cells: int = 4) -> np.ndarray:
    """(S, S) float32 multi-octave value noise, zero mean, unit std, 1/f^0.5 amplitudes."""
    import cv2

    out = np.zeros((size, size), np.float32)
    cells = min_cells
    while cells <= size // 2:
        grid = rng.standard_normal((cells, cells)).astype(np.float32)
        out += cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC) * cells**-0.5
        cells *= 2
    out -= out.mean()
    return out / max(float(out.std()), 1e-6)


def _smooth_noise(rng: np.random.Generator, size: int, cells: int, channels: int = 1):
    import cv2

    grid = rng.standard_normal((cells, cells, channels)).astype(np.float32)
    out = cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
    return out.reshape(size, size, channels)


def _gray(img) -> np.ndarray:
    img = np.asarray(img, np.float32) / 255.0
    return img if img.ndim == 2 else img[..., :3].mean(-1)


def _wood(rng: np.random.Generator, size: int) -> np.ndarray:
    """Procedural dark wood grain, (S, S, 3) float sRGB in [0, 1]."""
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size
    warp = _smooth_noise(rng, size, 6)[..., 0]
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * (14 * x + 1.5 * warp + 0.3 * y))
    t = (0.55 * rings + 0.45 * (0.5 + 0.18 * _fractal_noise(rng, size)))[..., None]
    dark, light = np.array([0.22, 0.12, 0.06]), np.array([0.55, 0.35, 0.19])
    return np.clip(dark + (light - dark) * t, 0.0, 1.0)


def _make_textures(size: int, seed: int) -> np.ndarray:
    """(T, S, S, 3) uint8 sRGB albedo textures in the order of ``MATERIALS``."""
    from skimage import data

    out = []
    for k, name in enumerate(MATERIALS):
        rng = np.random.default_rng([seed, 0, k])
        if name == "floor":  # terrazzo-like: gravel stretched over the 5 m floor, beige
            g = _resize(_gray(data.gravel()), size)
            base = (0.30 + 0.65 * g)[..., None] * np.array([0.92, 0.80, 0.64])
        elif name == "ceiling":
            g = _resize(_gray(data.moon()), size)
            base = (0.72 + 0.05 * (g - g.mean()) / max(float(g.std()), 1e-6))[..., None]
            base = base * np.array([0.97, 0.96, 0.93])
        elif name == "wall_north":  # brick, tiled twice horizontally so the 5 x 2.6 m wall
            g = _gray(data.brick())  # gets roughly square bricks
            base = _resize(np.hstack([g, g[:, ::-1]]), size)[..., None] * 1.25
            base = base * np.array([0.80, 0.48, 0.36])
        elif name == "wall_east":
            base = _resize(np.asarray(data.rocket(), np.float32) / 255.0, size)
        elif name == "wall_south":
            base = _resize(np.asarray(data.stereo_motorcycle()[0], np.float32) / 255.0, size)
        elif name == "wall_west":  # a 2 x 2 poster mosaic of grey sample images
            tiles = [_gray(im) for im in (data.camera(), data.coins(), data.grass(), data.page())]
            half = size // 2
            g = np.vstack(
                [
                    np.hstack([_resize(tiles[0], half), _resize(tiles[1], half)]),
                    np.hstack([_resize(tiles[2], half), _resize(tiles[3], half)]),
                ]
            )
            base = (0.08 + 0.9 * g)[..., None] * np.array([0.78, 0.92, 0.85])
        elif name == "table_top":  # granite-like
            base = _resize(np.asarray(data.immunohistochemistry(), np.float32) / 255.0, size)
        elif name == "table_wood":
            base = _wood(rng, size)
        elif name == "box":
            base = _resize(np.asarray(data.astronaut(), np.float32) / 255.0, size)
        elif name == "cylinder":
            base = _resize(np.asarray(data.coffee(), np.float32) / 255.0, size)
        elif name == "sphere":
            base = _resize(np.asarray(data.chelsea(), np.float32) / 255.0, size)
        elif name == "block":  # matte, uniform light grey: no texture at all
            out.append(np.full((size, size, 3), 200, np.uint8))
            continue
        else:  # pragma: no cover - MATERIALS and this list are edited together
            raise ValueError(f"no texture recipe for material {name!r}")
        # unique fine detail on top of every textured material: luminance and colour noise
        lum = _fractal_noise(rng, size)[..., None]
        chroma = _smooth_noise(rng, size, 16, 3)
        tex = np.asarray(base, np.float32) * (1.0 + 0.22 * lum) + 0.025 * chroma
        out.append(np.round(np.clip(tex, 0.0, 1.0) * 255.0).astype(np.uint8))
    return np.stack(out)


# ----------------------------------------------------------------------------- marker


def _charuco_board(m: dict):
    """``(dictionary name, board)`` of the table marker's values ``m``."""
    name, board, _ = charuco_board(
        m["marker_squares_x"],
        m["marker_squares_y"],
        m["marker_square_m"],
        m["marker_length_m"],
        m["marker_bits"],
    )
    return name, board


def build_table_marker(params) -> TableMarker:
    """The board of the :data:`MARKER_KEYS` of ``params`` and its ground truth (see
    :class:`TableMarker`); ``present=False`` when ``marker`` is false."""
    m = check_marker_params(params)
    if not m["marker"]:
        return TableMarker(present=False)
    name, board = _charuco_board(m)
    sq = m["marker_square_m"]
    w, h = m["marker_squares_x"] * sq, m["marker_squares_y"] * sq
    cx, cy = m["marker_center_m"]
    x0, y_top = cx - w / 2, cy + h / 2

    def world(board_xy: np.ndarray) -> np.ndarray:  # board frame: x right, y down the image
        b = np.asarray(board_xy, np.float64).reshape(-1, 3)
        return np.stack([x0 + b[:, 0], y_top - b[:, 1], np.full(len(b), TABLE_TOP_Z_M)], 1)

    corners = np.asarray(board.getChessboardCorners(), np.float64)
    obj = np.asarray(board.getObjPoints(), np.float64)  # (M, 4, 3)
    pm = MARKER_PAPER_MARGIN_M
    return TableMarker(
        present=True,
        board={
            "kind": "charuco",
            "bits": m["marker_bits"],
            "dictionary": name,
            "squares_x": m["marker_squares_x"],
            "squares_y": m["marker_squares_y"],
            "square_m": sq,
            "marker_m": m["marker_length_m"],
            "center_m": [cx, cy],
            "paper_m": [x0 - pm, y_top - h - pm, x0 + w + pm, y_top + pm],
        },
        corner_ids=np.arange(len(corners), dtype=np.int32),
        corners_world=world(corners),
        marker_ids=np.asarray(board.getIds(), np.int32).reshape(-1),
        marker_corners_world=world(obj).reshape(-1, 4, 3),
    )


def _paint_marker(texture: np.ndarray, marker: TableMarker) -> np.ndarray:
    """The table top's texture (S, S, 3) uint8 sRGB with the board painted in (a copy).

    The table top's uv: u = (x + tx / 2) / tx along columns, v = (ty / 2 - y) / ty along rows
    (``_box``'s +z face); each texel of the paper gets the area average of the board image
    (8 x 8 point samples, linear light) and keeps its own colour where the paper covers only
    part of it.
    """
    import cv2

    from tasks.core.image import SRGB_TO_LINEAR, linear_to_srgb_u8

    b = marker.board
    board = cv2.aruco.CharucoBoard(
        (b["squares_x"], b["squares_y"]),
        b["square_m"],
        b["marker_m"],
        cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, b["dictionary"])),
    )
    w, h = b["squares_x"] * b["square_m"], b["squares_y"] * b["square_m"]
    r = MARKER_PX_PER_M
    img = board.generateImage((round(w * r), round(h * r)), marginSize=0, borderBits=1)
    ink = img.astype(np.float32) / 255.0  # 1 white, 0 black
    cx, cy = b["center_m"]
    x0, y_top = cx - w / 2, cy + h / 2
    px0, py0, px1, py1 = b["paper_m"]
    size = texture.shape[0]
    tx, ty = TABLE_SIZE_M[0], TABLE_SIZE_M[1]
    c0 = max(int(math.floor((px0 + tx / 2) / tx * size)), 0)
    c1 = min(int(math.ceil((px1 + tx / 2) / tx * size)), size)
    r0 = max(int(math.floor((ty / 2 - py1) / ty * size)), 0)
    r1 = min(int(math.ceil((ty / 2 - py0) / ty * size)), size)
    cols, rows = np.meshgrid(np.arange(c0, c1), np.arange(r0, r1))
    k = 8
    refl = np.zeros(cols.shape, np.float64)
    cover = np.zeros(cols.shape, np.float64)
    for a in (np.arange(k) + 0.5) / k:
        x = -tx / 2 + (cols + a) / size * tx
        for bb in (np.arange(k) + 0.5) / k:
            y = ty / 2 - (rows + bb) / size * ty
            on_paper = (x > px0) & (x < px1) & (y > py0) & (y < py1)
            bx = np.round((x - x0) * r - 0.5).astype(np.int64)
            by = np.round((y_top - y) * r - 0.5).astype(np.int64)
            on_board = (bx >= 0) & (bx < ink.shape[1]) & (by >= 0) & (by < ink.shape[0])
            white = np.where(
                on_board,
                ink[np.clip(by, 0, ink.shape[0] - 1), np.clip(bx, 0, ink.shape[1] - 1)],
                1.0,
            )
            lo, hi = MARKER_ALBEDO
            refl += np.where(on_paper, lo + (hi - lo) * white, 0.0)
            cover += on_paper
    share = (cover / (k * k))[..., None]
    refl = (refl / np.maximum(cover, 1))[..., None]
    out = np.array(texture, copy=True)
    lin = SRGB_TO_LINEAR[out[r0:r1, c0:c1]].astype(np.float64)
    out[r0:r1, c0:c1] = linear_to_srgb_u8(lin * (1.0 - share) + refl * share)
    return out


# ----------------------------------------------------------------------------- build


def _orbit_poses(p: dict) -> np.ndarray:
    n = p["n_views"]
    az = np.radians(p["orbit_phase_deg"]) + 2 * np.pi * np.arange(n) / n
    z = TABLE_TOP_Z_M + p["orbit_height_m"] + p["orbit_height_variation_m"] * np.sin(2 * az)
    r = p["orbit_radius_m"]
    target = (0.0, 0.0, TABLE_TOP_Z_M + p["look_at_height_m"])
    return np.stack(
        [
            look_at((r * math.cos(a), r * math.sin(a), zi), target)
            for a, zi in zip(az, z, strict=True)
        ]
    )


def build_indoor_scene(params: dict, marker: TableMarker | None = None) -> SceneModel:
    """Build the indoor scene: geometry, textures, lights, cameras, ground truth.

    ``params``: a mapping with the :data:`BUILD_KEYS` (e.g. :func:`resolve_params`; nothing is
    filled in, render keys are ignored).  ``marker``: a board to paint on the table top
    (:func:`build_table_marker`; None or not ``present``: none).  Deterministic in its inputs.
    """
    p = check_build_params(params)
    mb = _MeshBuilder()
    mid = {name: k for k, name in enumerate(MATERIALS)}

    # room: inward box; faces +x, -x, +y, -y, +z, -z -> east, west, north, south, ceiling, floor
    hx, hy, hz = ROOM_SIZE_M[0] / 2, ROOM_SIZE_M[1] / 2, ROOM_SIZE_M[2]
    room_mats = [mid[m] for m in ("wall_east", "wall_west", "wall_north", "wall_south")]
    room_mats += [mid["ceiling"], mid["floor"]]
    v, f, uv, nr, mat = _box((-hx, -hy, 0.0), (hx, hy, hz), room_mats, [(0, 0, 1, 1)] * 6, True)
    mb.add(v, f, uv, nr, mat[np.repeat(np.arange(6), 2)], -1)

    # table: slab + 4 legs
    tx, ty, tt = TABLE_SIZE_M
    mats = [mid["table_wood"]] * 6
    mats[4] = mid["table_top"]
    v, f, uv, nr, mat = _box(
        (-tx / 2, -ty / 2, TABLE_TOP_Z_M - tt),
        (tx / 2, ty / 2, TABLE_TOP_Z_M),
        mats,
        [(0, 0, 1, 1)] * 6,
    )
    mb.add(v, f, uv, nr, mat[np.repeat(np.arange(6), 2)], -1)
    for sx in (-1, 1):
        for sy in (-1, 1):
            x1 = sx * (tx / 2 - TABLE_LEG_INSET_M)
            y1 = sy * (ty / 2 - TABLE_LEG_INSET_M)
            lo = (min(x1, x1 - sx * TABLE_LEG_M), min(y1, y1 - sy * TABLE_LEG_M), 0.0)
            hi = (
                max(x1, x1 - sx * TABLE_LEG_M),
                max(y1, y1 - sy * TABLE_LEG_M),
                TABLE_TOP_Z_M - tt,
            )
            mats, rects = _box_materials(mid["table_wood"])
            v, f, uv, nr, mat = _box(lo, hi, mats, rects)
            mb.add(v, f, uv, nr, mat[np.repeat(np.arange(6), 2)], -1)

    gt_objects = []
    for oi, (name, shape, size, (ox, oy), mat_name, textureless) in enumerate(OBJECTS):
        z0 = TABLE_TOP_Z_M
        m = mid[mat_name]
        if shape == "box":
            dims = np.asarray(size, np.float64)
            lo = np.array([ox, oy, z0]) - np.array([dims[0] / 2, dims[1] / 2, 0.0])
            v, f, uv, nr, mat = _box(lo, lo + dims, [m] * 6, _atlas_3x2())
            area = 2 * (dims[0] * dims[1] + dims[1] * dims[2] + dims[0] * dims[2])
            volume = float(np.prod(dims))
            extra = {}
        elif shape == "cylinder":
            r, h = size
            v, f, uv, nr = _cylinder((ox, oy), z0, r, h, p["cylinder_segments"])
            dims = np.array([2 * r, 2 * r, h])
            area, volume = 2 * np.pi * r * h + 2 * np.pi * r**2, np.pi * r**2 * h
            extra = {"radius_m": r, "height_m": h}
        else:
            (r,) = size
            v, f, uv, nr = _sphere((ox, oy, z0 + r), r, p["sphere_segments"])
            dims = np.full(3, 2 * r)
            area, volume = 4 * np.pi * r**2, 4 / 3 * np.pi * r**3
            extra = {"radius_m": r}
        mb.add(v, f, uv, nr, m, oi)
        m_area, m_vol = mesh_area_volume(v, np.asarray(f))
        bb_lo, bb_hi = v.min(0), v.max(0)
        gt_objects.append(
            {
                "index": oi,
                "name": name,
                "shape": shape,
                "dims_m": [float(d) for d in dims],
                "area_m2": float(area),
                "volume_m3": float(volume),
                "center_m": [float(ox), float(oy), float(z0 + dims[2] / 2)],
                "bottom_z_m": float(z0),
                "textureless": bool(textureless),
                "material": mat_name,
                "mesh_area_m2": m_area,
                "mesh_volume_m3": m_vol,
                "mesh_dims_m": [float(d) for d in bb_hi - bb_lo],
                "n_faces": int(len(f)),
                **extra,
            }
        )

    verts, faces, face_uv, face_normals, face_material, face_obj = mb.arrays()

    # reconstructable region: table (floor to top) and objects
    region = (
        (face_obj >= 0) | (face_material == mid["table_top"]) | (face_material == mid["table_wood"])
    )
    used = np.unique(faces[region])
    roi_lo, roi_hi = verts[used].min(0), verts[used].max(0)

    W, H = p["width"], p["height"]
    cx = (W - 1) / 2 if p["cx"] is None else float(p["cx"])
    cy = (H - 1) / 2 if p["cy"] is None else float(p["cy"])
    K = intrinsics(float(p["fx"]), float(p["fy"]), cx, cy)
    s = float(p["depth_scale"])
    K_depth = scale_k(K, s)
    n = p["n_views"]
    poses = _orbit_poses(p)
    textures = _make_textures(p["texture_size"], p["seed"])
    if marker is not None and marker.present:
        textures[mid["table_top"]] = _paint_marker(textures[mid["table_top"]], marker)

    scene = SceneModel(
        names=[f"view_{i:03d}" for i in range(n)],
        width=[W] * n,
        height=[H] * n,
        camera_group=["default"] * n,
        K=np.repeat(K[None], n, axis=0),
        cam_from_world=poses,
        calibration_fixed=True,
        poses_known=True,
        metric=True,
        gt_vertices=verts,
        gt_faces=faces,
        gt_face_object=face_obj,
        gt_objects=gt_objects,
        scene_extent_m=float(np.linalg.norm(roi_hi - roi_lo)),
        roi_min=[float(x) for x in roi_lo],
        roi_max=[float(x) for x in roi_hi],
        source="built-in indoor scene",
        face_material=face_material,
        face_uv=face_uv,
        face_normals=face_normals,
        textures=textures,
        material_names=list(MATERIALS),
        lights=_json_copy(LIGHTS),
        K_depth=K_depth,
        depth_width=int(round(W * s)),
        depth_height=int(round(H * s)),
        stereo_baseline_m=float(p["stereo_baseline_m"]),
        room_size_m=list(ROOM_SIZE_M),
        table_top_z_m=TABLE_TOP_Z_M,
        seed=p["seed"],
        build_params={k: p[k] for k in BUILD_KEYS},
    )
    log.info(
        "indoor scene: %d views, %d vertices, %d faces, %d textures of %d px, extent %.3f m%s",
        n,
        len(verts),
        len(faces),
        len(MATERIALS),
        p["texture_size"],
        scene.scene_extent_m,
        f", marker {marker.board['dictionary']} on the table"
        if marker is not None and marker.present
        else "",
    )
    return scene


def _json_copy(obj):
    import json

    return json.loads(json.dumps(obj))


# ----------------------------------------------------------------------------- export


def scene_mesh_ply_bytes(scene: SceneModel) -> bytes:
    """The ground-truth mesh as binary little-endian PLY.

    Vertices: double x, y, z (metres, world frame); faces: ``vertex_indices`` (uchar count,
    int indices) and ``object_id`` (short, index into ``gt_objects``, -1 room and table).
    """
    verts = np.ascontiguousarray(scene.gt_vertices, dtype="<f8")
    faces = np.asarray(scene.gt_faces)
    if verts.ndim != 2 or verts.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"{verts.shape=} {faces.shape=} but expected (V, 3) and (F, 3)")
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment built-in indoor scene, metres, z up\n"
        f"element vertex {len(verts)}\nproperty double x\nproperty double y\nproperty double z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\n"
        "property short object_id\nend_header\n"
    )
    rec = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,)), ("o", "<i2")])
    rec["n"] = 3
    rec["i"] = faces
    rec["o"] = np.asarray(scene.gt_face_object, np.int16)
    buf = io.BytesIO()
    buf.write(header.encode("ascii"))
    buf.write(verts.tobytes())
    buf.write(rec.tobytes())
    return buf.getvalue()


def write_gt_mesh_ply(scene: SceneModel, path) -> Path:
    """Write :func:`scene_mesh_ply_bytes` to ``path``; returns the path."""
    path = Path(path)
    path.write_bytes(scene_mesh_ply_bytes(scene))
    return path


def gt_objects_json(scene: SceneModel) -> dict:
    """Ground truth for export as JSON: objects, frame, table, cameras' region."""
    return {
        "source": scene.source,
        "units": "m",
        "frame": "world: z up, origin at the floor centre below the table-top centre",
        "room_size_m": list(scene.room_size_m),
        "table_top_z_m": float(scene.table_top_z_m),
        "scene_extent_m": scene.scene_extent_m,
        "scene_extent_definition": "diagonal of the bounding box of the table and objects",
        "roi_min": scene.roi_min,
        "roi_max": scene.roi_max,
        "objects": _json_copy(scene.gt_objects),
    }


# ------------------------------------------------------------------------------------------
# Stage wiring: config schema and planner (declarative; the engine runs the tasks)
# ------------------------------------------------------------------------------------------

# render 2: the stereo partner is a task of its own (dataset.render_right), planned for stereo
VERSION = {"build": "1", "render": "2", "render_right": "1", "marker": "1"}


# ``dataset=indoor``: every key of DEFAULT_PARAMS (see its comments) is a config value.
IndoorDatasetConfig = schema(
    "IndoorDatasetConfig", "tasks.datasets.indoor:plan_indoor", DEFAULT_PARAMS
)
CONFIGS = {("dataset", "indoor"): IndoorDatasetConfig}


@task("dataset.scene", version=VERSION["build"], reads=BUILD_KEYS)
def _build_task(params, marker: TableMarker | None = None) -> SceneModel:
    return build_indoor_scene(params, marker)


@task("dataset.marker", version=VERSION["marker"], reads=MARKER_KEYS)
def _marker_task(params) -> TableMarker:
    """The board, or ``present=False``.  Planned in every graph of the scene, so that its
    values enter a key (the key contract) while the scene without a marker keeps its key:
    the scene task takes it as an input only when ``marker`` is true."""
    return build_table_marker(params)


def export_marker(marker: TableMarker, run_dir: Path) -> dict:
    """``ground_truth/marker.json`` (board and corners, world frame, metres) and
    ``ground_truth/marker.png`` (the board, printable at 0.1 mm per pixel); nothing without
    a marker."""
    import json

    import cv2

    if not marker.present:
        return {}
    out = Path(run_dir) / "ground_truth"
    out.mkdir(parents=True, exist_ok=True)
    doc = {
        "units": "m",
        "frame": "world: z up, origin at the floor centre below the table-top centre",
        "board": _json_copy(marker.board),
        "corners": {
            str(int(i)): [float(v) for v in p]
            for i, p in zip(marker.corner_ids, marker.corners_world, strict=True)
        },
        "markers": {
            str(int(i)): [[float(v) for v in p] for p in c]
            for i, c in zip(marker.marker_ids, marker.marker_corners_world, strict=True)
        },
    }
    (out / "marker.json").write_text(json.dumps(doc, indent=2))
    _, board = _charuco_board(
        {
            "marker_squares_x": marker.board["squares_x"],
            "marker_squares_y": marker.board["squares_y"],
            "marker_bits": marker.board["bits"],
            "marker_square_m": marker.board["square_m"],
            "marker_length_m": marker.board["marker_m"],
        }
    )
    w = marker.board["squares_x"] * marker.board["square_m"]
    h = marker.board["squares_y"] * marker.board["square_m"]
    px = MARKER_PX_PER_M // 10  # 1 mm per pixel is plenty to look at
    cv2.imwrite(str(out / "marker.png"), board.generateImage((round(w * px), round(h * px))))
    return {
        "ground_truth_marker": "ground_truth/marker.json",
        "marker_board": "ground_truth/marker.png",
    }


@task("dataset.render", version=VERSION["render"], reads=RENDER_KEYS)
def _render_task(params, scene: SceneModel) -> RenderedView:
    return render_view(scene, params["index"], params, partner=False)


@task("dataset.render_right", version=VERSION["render_right"], reads=RENDER_KEYS)
def _render_right_task(params, scene: SceneModel) -> ImageArtifact:
    """The rectified stereo partner of view ``index`` (``stereo`` on the built-in scene)."""
    rgb = render_partner(scene, params["index"], params)
    return ImageArtifact(name=str(scene.names[params["index"]]), source="render", ok=True, rgb=rgb)


def plan_stereo_partners(g, fn, names: list, inputs: dict) -> dict:
    """``{view: Node}`` of ``fn`` (a render-right task) per view, when the run configures
    ``stereo`` (the only stage that reads them); empty otherwise."""
    if not g.configured("stereo"):
        return {}
    return g.map(
        fn,
        {
            name: {
                "params": {"index": i},
                "inputs": inputs,
                "describes": f"stereo partner of {name}",
            }
            for i, name in enumerate(names)
        },
    )


def export_ground_truth(scene: SceneModel, run_dir: Path) -> dict:
    import json

    out = Path(run_dir) / "ground_truth"
    out.mkdir(parents=True, exist_ok=True)
    write_gt_mesh_ply(scene, out / "scene.ply")
    (out / "objects.json").write_text(json.dumps(gt_objects_json(scene), indent=2))
    return {
        "ground_truth_mesh": "ground_truth/scene.ply",
        "ground_truth": "ground_truth/objects.json",
    }


def plan_indoor(cfg: dict, g) -> DatasetOutput:
    """The marker task, one scene task (with the marker as its input when there is one),
    then one render task per view."""
    marker = g.task(_marker_task, exports=export_marker, describes="printed marker on the table")
    scene = g.task(
        _build_task,
        inputs={"marker": marker} if cfg["marker"] else None,
        exports=export_ground_truth,
        describes="built-in indoor scene" + (" with a printed marker" if cfg["marker"] else ""),
    )
    return plan_rendered_views(g, scene, int(cfg["n_views"]), "indoor scene")


def plan_rendered_views(g, scene, n_views: int, what: str) -> DatasetOutput:
    """The dataset of a built scene (a :class:`SceneModel` node): one ``dataset.render`` task
    per view ``view_000`` ..., the stereo partners when the run has ``stereo``."""
    names = [f"view_{i:03d}" for i in range(n_views)]
    renders = g.map(
        _render_task,
        {
            name: {
                "params": {"index": i},
                "inputs": {"scene": scene},
                "describes": f"{what} view {name}",
            }
            for i, name in enumerate(names)
        },
    )
    views = {name: ViewInput(name=name, render=renders[name]) for name in names}
    partners = plan_stereo_partners(g, _render_right_task, names, {"scene": scene})
    return DatasetOutput(
        meta=scene, views=views, ground_truth=True, renders=renders, stereo_partners=partners
    )
