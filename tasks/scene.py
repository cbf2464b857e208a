"""The built-in ``indoor`` scene: a textured room, a table, four objects of known size.

Reads: nothing but its ``params`` (a plain dict, see :data:`DEFAULT_PARAMS`); the textures
come from scikit-image's bundled sample images (no download) and seeded noise.
Writes: a :class:`SceneModel` (the dataset metadata with ground truth, plus everything needed
to render) from :func:`build_indoor_scene`, and one :class:`RenderedView` per view from
:func:`render_view`: left/colour image, its rectified stereo partner, ground-truth z-depth and
object ids, and a simulated 320x240 depth-camera frame.  :func:`scene_mesh_ply_bytes`,
:func:`write_gt_mesh_ply` and :func:`gt_objects_json` give the ground truth for export.

Hand-written here: the scene layout and tessellation (box, cylinder, UV sphere, with
per-corner texture coordinates and shading normals), the procedural textures, trilinear
mip-mapped texture sampling, Lambertian shading with a shadowing point light, supersampling,
the depth-camera noise model and the PLY writer.  From libraries: ray casting
(open3d ``t.geometry.RaycastingScene``: ``create_rays_pinhole``, ``cast_rays``,
``test_occlusions``), image resizing (OpenCV), the sample images (scikit-image).

World frame (metres, z up): the origin is the centre of the floor, directly below the centre
of the table top; the room spans x, y in [-2.5, 2.5], z in [0, 2.6]; the table top is at
z = 0.75 (``SceneModel.table_top_z_m``).  Cameras and pixels follow :mod:`tasks.geometry`:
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

from tasks._config import schema, with_defaults
from tasks.artifacts import Artifact, DatasetMeta
from tasks.geometry import intrinsics, k_to_colmap, look_at

log = logging.getLogger(__name__)

# Scene and rendering options with their defaults.  Build keys shape the SceneModel; render
# keys are read by render_view only (the scene stays the same when they change).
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

RENDER_KEYS = frozenset(list(DEFAULT_PARAMS)[list(DEFAULT_PARAMS).index("supersample") :])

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

_INVALID = np.uint32(0xFFFFFFFF)  # open3d's INVALID_ID


def _empty(*shape, dtype=np.float64):
    return field(default_factory=lambda: np.zeros(shape, dtype=dtype))


@dataclass
class SceneModel(DatasetMeta):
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
class RenderedView(Artifact):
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


# ----------------------------------------------------------------------------- params


def resolve_params(params: dict | None) -> dict:
    """``DEFAULT_PARAMS`` updated with ``params``; unknown keys raise ValueError."""
    out = with_defaults(DEFAULT_PARAMS, params, "indoor-scene")
    for key in ("seed", "n_views", "width", "height", "texture_size", "supersample"):
        if not isinstance(out[key], (int, np.integer)) or isinstance(out[key], bool):
            raise ValueError(f"{key}={out[key]!r} but expected an int")
        out[key] = int(out[key])
    for key, lo in (("n_views", 1), ("width", 8), ("height", 8), ("supersample", 1)):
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
    if not 0.0 <= float(out["depth_dropout"]) < 1.0:
        raise ValueError(f"depth_dropout={out['depth_dropout']} but expected in [0, 1)")
    if float(out["orbit_radius_m"]) <= 0.3 or float(out["orbit_radius_m"]) > 2.2:
        raise ValueError(f"orbit_radius_m={out['orbit_radius_m']} but expected in (0.3, 2.2]")
    return out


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


# ----------------------------------------------------------------------------- build


def _scale_k(K: np.ndarray, s: float) -> np.ndarray:
    """K for an image scaled by ``s`` about pixel corners (our convention)."""
    out = np.array(K, np.float64, copy=True)
    out[0, 0] *= s
    out[1, 1] *= s
    out[0, 2] = s * (K[0, 2] + 0.5) - 0.5
    out[1, 2] = s * (K[1, 2] + 0.5) - 0.5
    return out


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


def build_indoor_scene(params: dict) -> SceneModel:
    """Build the indoor scene: geometry, textures, lights, cameras, ground truth.

    ``params``: see :data:`DEFAULT_PARAMS` (missing keys take their defaults, unknown keys
    raise ValueError).  Deterministic in ``params``.
    """
    p = resolve_params(params)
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
    K_depth = _scale_k(K, s)
    n = p["n_views"]
    poses = _orbit_poses(p)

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
        textures=_make_textures(p["texture_size"], p["seed"]),
        material_names=list(MATERIALS),
        lights=_json_copy(LIGHTS),
        K_depth=K_depth,
        depth_width=int(round(W * s)),
        depth_height=int(round(H * s)),
        stereo_baseline_m=float(p["stereo_baseline_m"]),
        room_size_m=list(ROOM_SIZE_M),
        table_top_z_m=TABLE_TOP_Z_M,
        seed=p["seed"],
        build_params={k: p[k] for k in DEFAULT_PARAMS if k not in RENDER_KEYS},
    )
    log.info(
        "indoor scene: %d views, %d vertices, %d faces, %d textures of %d px, extent %.3f m",
        n,
        len(verts),
        len(faces),
        len(MATERIALS),
        p["texture_size"],
        scene.scene_extent_m,
    )
    return scene


def _json_copy(obj):
    import json

    return json.loads(json.dumps(obj))


# ----------------------------------------------------------------------------- rendering


_SRGB_TO_LINEAR = np.where(
    (x := np.arange(256) / 255.0) <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4
).astype(np.float32)


def _linear_to_srgb_u8(lin: np.ndarray) -> np.ndarray:
    lin = np.clip(lin, 0.0, 1.0)
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * np.power(lin, 1 / 2.4) - 0.055)
    return np.round(srgb * 255.0).astype(np.uint8)


class _Renderer:
    """Per-scene render state: the ray-casting scene and a mip-mapped texture atlas."""

    def __init__(self, scene: SceneModel) -> None:
        import cv2

        o3d = _o3d()
        self.o3d = o3d
        verts = np.asarray(scene.gt_vertices, np.float32)
        faces = np.asarray(scene.gt_faces, np.uint32)
        self.rs = o3d.t.geometry.RaycastingScene()
        self.rs.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(faces))
        self.face_uv = np.asarray(scene.face_uv, np.float32)
        self.face_normals = np.asarray(scene.face_normals, np.float32)
        self.face_material = np.asarray(scene.face_material, np.int64)
        self.face_object = np.asarray(scene.gt_face_object, np.int16)
        tex = np.asarray(scene.textures)
        if tex.ndim != 4 or tex.shape[1] != tex.shape[2] or tex.shape[3] != 3:
            raise ValueError(f"{tex.shape=} but expected (T, S, S, 3) textures")
        n_tex, size = tex.shape[0], tex.shape[1]
        self.size = size
        self.n_levels = int(math.log2(size)) + 1
        # texel size (m) per face, from 3D area vs uv area
        a, b, c = (np.asarray(scene.gt_vertices)[scene.gt_faces[:, k]] for k in range(3))
        area3 = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        uva, uvb, uvc = (self.face_uv[:, k].astype(np.float64) for k in range(3))
        e1, e2 = uvb - uva, uvc - uva
        area_uv = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        self.texel_m = np.sqrt(area3 / np.maximum(area_uv * size * size, 1e-18)).astype(np.float32)
        self.inv_texel = (1.0 / self.texel_m).astype(np.float32)
        # faces whose corner normals differ from the face normal get interpolated normals
        fnorm = np.cross(b - a, c - a)
        fnorm /= np.maximum(np.linalg.norm(fnorm, axis=1, keepdims=True), 1e-300)
        self.face_smooth = np.any(
            np.einsum("fkj,fj->fk", self.face_normals.astype(np.float64), fnorm) < 1 - 1e-6, 1
        )
        # per face: uv0, uv1 - uv0, uv2 - uv0 (F, 6); a texture's row offset in the atlas
        fuv = self.face_uv
        self.face_uv_lin = np.hstack([fuv[:, 0], fuv[:, 1] - fuv[:, 0], fuv[:, 2] - fuv[:, 0]])
        self.face_row0 = (self.face_material * size).astype(np.float32)
        # atlas (uint16, linear light): texture t's mip chain in rows [t S, (t + 1) S), level 0
        # at column 0, level l >= 1 (size S / 2^l) at column S, row S (1 - 2^(1 - l))
        if n_tex * size >= 32767:
            raise ValueError(f"{n_tex} textures of {size} px exceed cv2.remap's 32767 rows")
        self.level_size = np.array([size >> lv for lv in range(self.n_levels)], np.float32)
        self.level_x = np.array([0] + [size] * (self.n_levels - 1), np.float32)
        self.level_y = np.array(
            [0] + [size - (size >> (lv - 1)) for lv in range(1, self.n_levels)], np.float32
        )
        atlas = np.zeros((n_tex * size, size + size // 2, 3), np.uint16)
        for t in range(n_tex):
            level = _SRGB_TO_LINEAR[tex[t]]
            for lv in range(self.n_levels):
                s = size >> lv
                if lv:
                    level = cv2.resize(level, (s, s), interpolation=cv2.INTER_AREA)
                x0, y0 = int(self.level_x[lv]), t * size + int(self.level_y[lv])
                atlas[y0 : y0 + s, x0 : x0 + s] = np.round(level * 65535.0).astype(np.uint16)
        self.atlas = atlas
        lights = scene.lights or LIGHTS
        self.ambient = float(lights.get("ambient", 0.0))
        self.directional = [
            (
                (
                    np.asarray(d["direction_to_light"], np.float64)
                    / np.linalg.norm(d["direction_to_light"])
                ).astype(np.float32),
                float(d["irradiance"]),
            )
            for d in lights.get("directional", [])
        ]
        self.point = [
            (
                np.asarray(d["position_m"], np.float32),
                float(d["intensity"]),
                bool(d.get("shadows", True)),
            )
            for d in lights.get("point", [])
        ]

    # -- ray casting
    def cast(self, K, pose, width, height):
        """Rays through our pixel centres and their first hits: numpy arrays."""
        o3d = self.o3d
        ext = np.vstack([pose, [0.0, 0.0, 0.0, 1.0]])
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            intrinsic_matrix=o3d.core.Tensor(k_to_colmap(K)),
            extrinsic_matrix=o3d.core.Tensor(ext),
            width_px=int(width),
            height_px=int(height),
        )
        ans = self.rs.cast_rays(rays)
        return (
            rays.numpy().reshape(-1, 6),
            ans["t_hit"].numpy().reshape(-1),
            ans["primitive_ids"].numpy().reshape(-1),
            ans["primitive_uvs"].numpy().reshape(-1, 2),
            ans["primitive_normals"].numpy().reshape(-1, 3),
        )

    # -- textures
    def _remap(self, x, y):
        """Bilinear lookup of (N,) atlas coordinates (texel centres at integers), (N, 3)."""
        import cv2

        n = len(x)
        cols = 1024
        rows = -(-n // cols)
        mx = np.zeros(rows * cols, np.float32)
        my = np.zeros(rows * cols, np.float32)
        mx[:n], my[:n] = x, y
        out = cv2.remap(
            self.atlas,
            mx.reshape(rows, cols),
            my.reshape(rows, cols),
            interpolation=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        return out.reshape(-1, 3)[:n]

    def _level_coords(self, row0, u, v, lv):
        s = self.level_size[lv]
        x = self.level_x[lv] + np.clip(u * s - 0.5, 0.0, s - 1.0)
        y = row0 + self.level_y[lv] + np.clip(v * s - 0.5, 0.0, s - 1.0)
        return x, y

    def sample(self, row0, u, v, lod):
        """Trilinear (mip-mapped bilinear) albedo, (N, 3) linear float32 in [0, 1]."""
        lod = np.clip(lod, 0.0, self.n_levels - 1.0)
        l0f = np.floor(lod)
        frac = lod - l0f  # float32, not promoted
        l0 = l0f.astype(np.int32)
        l1 = np.minimum(l0 + 1, self.n_levels - 1)
        c0 = self._remap(*self._level_coords(row0, u, v, l0)).astype(np.float32)
        c1 = self._remap(*self._level_coords(row0, u, v, l1)).astype(np.float32)
        c0 += (c1 - c0) * frac[:, None]
        c0 *= np.float32(1.0 / 65535.0)
        return c0

    # -- shading
    def shade(self, rays, t, prim, bary, ngeo, focal, shadows, lod_bias):
        """(N, 3) linear radiance of the hit rays (all rays must hit)."""
        d = rays[:, 3:]
        pos = rays[:, :3] + t[:, None] * d
        w1, w2 = bary[:, 0], bary[:, 1]
        f = self.face_uv_lin[prim]
        u = f[:, 0] + w1 * f[:, 2] + w2 * f[:, 4]
        v = f[:, 1] + w1 * f[:, 3] + w2 * f[:, 5]
        # shading normal: the face normal, interpolated corner normals on smooth faces
        n = ngeo.copy()
        sm = np.flatnonzero(self.face_smooth[prim])
        if len(sm):
            fn = self.face_normals[prim[sm]]
            a1, a2 = w1[sm, None], w2[sm, None]
            ns = fn[:, 0] + a1 * (fn[:, 1] - fn[:, 0]) + a2 * (fn[:, 2] - fn[:, 0])
            n[sm] = ns / np.sqrt(np.einsum("ij,ij->i", ns, ns))[:, None]
        cos_v = np.abs(np.einsum("ij,ij->i", d, ngeo))
        cos_v /= np.sqrt(np.einsum("ij,ij->i", d, d))
        # footprint of one sample on the surface (area-based, m) over the texel size (m)
        rho = t * (np.float32(1.0 / focal) * self.inv_texel[prim])
        rho /= np.sqrt(np.maximum(cos_v, np.float32(0.02)))
        lod = np.log2(np.maximum(rho, np.float32(1e-6)))
        lod += np.float32(lod_bias)
        albedo = self.sample(self.face_row0[prim], u, v, lod)
        irr = np.full(len(t), self.ambient, np.float32)
        for direction, e in self.directional:
            irr += np.float32(e) * np.maximum(n @ direction, 0.0)
        for lpos, intensity, casts in self.point:
            vec = lpos - pos
            d2 = np.einsum("ij,ij->i", vec, vec)
            e = np.einsum("ij,ij->i", n, vec)
            np.maximum(e, 0.0, out=e)
            e *= np.float32(intensity) / (d2 * np.sqrt(d2))
            if shadows and casts:  # most samples are lit: test all, no gathers
                srays = np.empty((len(t), 6), np.float32)
                np.multiply(ngeo, np.float32(2e-4), out=srays[:, :3])
                srays[:, :3] += pos
                np.subtract(lpos, srays[:, :3], out=srays[:, 3:])
                occ = self.rs.test_occlusions(
                    self.o3d.core.Tensor.from_numpy(srays), tnear=0.0, tfar=0.9999
                )
                e[occ.numpy()] = 0.0
            irr += e
        albedo *= irr[:, None]
        return albedo

    def render_rgb(self, K, pose, width, height, ss, shadows, lod_bias):
        """(H, W, 3) uint8 sRGB, rendered at ``ss`` x and box-downsampled."""
        import cv2

        rays, t, prim, bary, ngeo = self.cast(_scale_k(K, ss), pose, width * ss, height * ss)
        hit = prim != _INVALID
        focal = float(K[0, 0] * ss)
        if hit.all():  # the usual case inside the closed room: no copies
            rad = self.shade(rays, t, prim.astype(np.int64), bary, ngeo, focal, shadows, lod_bias)
        else:
            rad = np.zeros((len(t), 3), np.float32)
            if np.any(hit):
                rad[hit] = self.shade(
                    rays[hit], t[hit], prim[hit].astype(np.int64), bary[hit], ngeo[hit],
                    focal, shadows, lod_bias,
                )  # fmt: skip
        img = rad.reshape(height * ss, width * ss, 3)
        if ss > 1:
            img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
        return _linear_to_srgb_u8(img)


def _o3d():
    from tasks._o3d import import_open3d

    return import_open3d()


_RENDERERS: list = []  # [(content key, renderer)], most recent last


def _scene_key(scene: SceneModel) -> str:
    """Digest of everything the render state depends on (a reloaded scene hits the cache)."""
    import hashlib
    import json

    h = hashlib.blake2b(digest_size=20)
    for name in ("gt_vertices", "gt_faces", "gt_face_object", "face_material", "face_uv"):
        a = np.ascontiguousarray(getattr(scene, name))
        h.update(f"{name}{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    for name in ("face_normals", "textures"):
        a = np.ascontiguousarray(getattr(scene, name))
        h.update(f"{name}{a.dtype.str}{a.shape}".encode())
        h.update(memoryview(a).cast("B"))
    h.update(json.dumps(scene.lights, sort_keys=True).encode())
    return h.hexdigest()


def _renderer(scene: SceneModel) -> _Renderer:
    """The cached render state of ``scene`` (keyed by content; the two latest are kept)."""
    key = _scene_key(scene)
    for i, (k, r) in enumerate(_RENDERERS):
        if k == key:
            _RENDERERS.append(_RENDERERS.pop(i))
            return r
    r = _Renderer(scene)
    _RENDERERS.append((key, r))
    del _RENDERERS[:-2]
    return r


def render_view(scene: SceneModel, index: int, params: dict) -> RenderedView:
    """Render view ``index`` of ``scene``.

    ``params``: the render keys of :data:`DEFAULT_PARAMS` are used (build keys are accepted
    and ignored: the cameras come from ``scene``).  Per-view noise is seeded from
    ``(scene.seed, index)``.  The render state (BVH, mip-mapped texture atlas, about 0.1 GB
    for the default 12 textures of 1024 px) is cached for the two most recently rendered
    scenes, keyed by a digest of the scene's content, so a scene reloaded from storage reuses
    it.
    """
    p = resolve_params(params)
    n = len(scene.names)
    if not 0 <= int(index) < n:
        raise ValueError(f"index={index} but the scene has {n} views")
    index = int(index)
    r = _renderer(scene)
    K = np.asarray(scene.K[index], np.float64)
    pose = np.asarray(scene.cam_from_world[index], np.float64)
    W, H = int(scene.width[index]), int(scene.height[index])
    b = float(scene.stereo_baseline_m)
    pose_right = pose.copy()
    pose_right[0, 3] -= b

    # ground truth at the pixel centres
    _, t, prim, _, _ = r.cast(K, pose, W, H)
    hit = prim != _INVALID
    depth = np.where(hit, t, np.nan).astype(np.float32).reshape(H, W)
    obj = np.full(W * H, -1, np.int16)
    obj[hit] = r.face_object[prim[hit]]

    ss, sh, lb = p["supersample"], bool(p["shadows"]), float(p["lod_bias"])
    rgb = r.render_rgb(K, pose, W, H, ss, sh, lb)
    rgb_right = r.render_rgb(K, pose_right, W, H, ss, sh, lb)

    dcam = _depth_camera(r, scene, pose, p, np.random.default_rng([int(scene.seed), 1, index]))
    return RenderedView(
        name=str(scene.names[index]),
        index=index,
        rgb=rgb,
        rgb_right=rgb_right,
        depth_z_m=depth,
        depth_camera_mm=dcam,
        object_id=obj.reshape(H, W),
        K=K,
        K_depth=np.asarray(scene.K_depth, np.float64).copy(),
        cam_from_world=pose,
        cam_from_world_right=pose_right,
        stereo_baseline_m=b,
    )


def _depth_camera(r: _Renderer, scene: SceneModel, pose, p: dict, rng) -> np.ndarray:
    """Simulated depth-camera frame, (Hd, Wd) uint16 millimetres, 0 = no measurement.

    z-depth at the depth camera's pixel centres plus Gaussian noise of std
    ``depth_noise_min_m + depth_noise_k * z^2``, rounded to 1 mm; missing where nothing is
    hit, outside [depth_min_m, depth_max_m], where the angle between the surface normal and
    the viewing ray exceeds ``depth_max_angle_deg``, and at random dropouts.
    """
    Wd, Hd = int(scene.depth_width), int(scene.depth_height)
    rays, t, prim, _, ngeo = r.cast(np.asarray(scene.K_depth), pose, Wd, Hd)
    hit = prim != _INVALID
    t = np.where(hit, t, 0.0).astype(np.float64)
    d = rays[:, 3:]
    cos = np.abs(np.einsum("ij,ij->i", d, ngeo)) / np.linalg.norm(d, axis=1)
    sigma = float(p["depth_noise_min_m"]) + float(p["depth_noise_k"]) * t**2
    z = t + sigma * rng.standard_normal(t.shape)
    ok = hit & (cos >= math.cos(math.radians(float(p["depth_max_angle_deg"]))))
    ok &= (t >= float(p["depth_min_m"])) & (t <= float(p["depth_max_m"]))
    ok &= rng.random(t.shape) >= float(p["depth_dropout"])
    mm = np.where(ok, np.clip(np.round(z * 1000.0), 1, 65535), 0)
    return mm.astype(np.uint16).reshape(Hd, Wd)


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

VERSION = {"build": "1", "render": "1"}


# ``dataset=indoor``: every key of DEFAULT_PARAMS (see its comments) is a config value.
IndoorDatasetConfig = schema("IndoorDatasetConfig", "tasks.scene:plan_indoor", DEFAULT_PARAMS)
CONFIGS = {("dataset", "indoor"): IndoorDatasetConfig}


def _build_task(params: dict) -> SceneModel:
    return build_indoor_scene(params)


def _render_task(params: dict, scene: SceneModel) -> RenderedView:
    index = params["index"]
    return render_view(scene, index, {k: v for k, v in params.items() if k != "index"})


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


def plan_indoor(cfg: dict, g) -> dict:
    """One scene task, then one render task per view."""
    build = {k: v for k, v in cfg.items() if k in DEFAULT_PARAMS and k not in RENDER_KEYS}
    render = {k: v for k, v in cfg.items() if k in RENDER_KEYS}
    scene = g.task(
        _build_task,
        name="dataset.scene",
        version=VERSION["build"],
        params=build,
        exports=export_ground_truth,
        describes="built-in indoor scene",
    )
    views = []
    for i in range(int(cfg["n_views"])):
        name = f"view_{i:03d}"
        node = g.task(
            _render_task,
            name="dataset.render",
            version=VERSION["render"],
            params={**render, "index": i},
            inputs={"scene": scene},
            label=f"dataset.render[{name}]",
            describes=f"indoor scene view {name}",
        )
        views.append({"name": name, "node": node, "camera_group": "default"})
    return {"meta": scene, "views": views, "renders": [v["node"] for v in views]}
