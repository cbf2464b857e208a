"""Varied synthetic training scenes for a learned multi-view stereo network
(``training_data=mvsnet``), rendered by the built-in scene's renderer.

Reads: nothing but its ``params`` (see :data:`DEFAULT_PARAMS`); photo textures come from
scikit-image's bundled sample images that the indoor scene does not use, the rest is seeded
procedural noise.
Writes: per scene one :class:`~tasks.core.artifacts.MvsTrainingScene` (task
``training_data.scene[scene_NNNN]``, reads :data:`BUILD_KEYS` and :data:`RENDER_KEYS`, the
scene index is a data parameter): its views' sRGB images, ground-truth z-depth, K, poses,
per-view depth range and the layout; and one contact sheet (``training_data.preview``,
exported as ``training_data/preview.png``: the first view of the first <= 8 scenes, image and
depth side by side).  ``n_scenes`` decides how many scene tasks are planned and enters no key:
scene 7 is the same task (and the same cached result) whether 10 or 100 scenes are asked for.

:func:`build_training_scene` (params, index) gives the :class:`~tasks.datasets.indoor.SceneModel`
of one scene, which :func:`tasks.datasets.render.render_view` renders; every random choice
comes from ``np.random.default_rng([seed, index, 7919])`` (textures from
``default_rng([seed, index, k, TEXTURE_SEED_TAG])`` per material ``k``), so a scene depends on
``(seed, index)`` and the build values only.

World frame (metres, z up): origin on the ground at the centre of the object disc.
A scene is:

* a closed room around it (nothing is ever missed: every pixel has a finite depth): the
  ground (a 3 x 3 grid of tiles, each with its own texture, the centre tile ``2 a`` wide,
  ``a`` in [0.6, 0.9] m, so the texels near the objects stay small), four walls ``hx``,
  ``hy`` in [r + 0.3, r + 1.5] m from the centre (r: the camera radius) and a ceiling at
  [1.8, 3.0] m;
* ``min_objects`` .. ``max_objects`` objects (boxes rotated about z, cylinders, spheres; each
  extent uniform in ``object_size_range_m``) standing on the ground, their footprints
  (bounding circles, 1 cm apart) inside the disc of radius ``placement_radius_m``; each has
  its own material, and with probability ``textureless_fraction`` that material is a uniform
  matte colour (no texture at all);
* a procedural texture per material (recipes: noise in a random palette, wood, marble, spots,
  checks or stripes, Voronoi cells, a photo crop of scikit-image's clock / text / Hubble deep
  field / retina / cell), each modulated by multi-octave luminance and colour noise for fine
  detail; the indoor scene's photos and seeds are never used, so no training texture equals
  one of the indoor scene's;
* lights around indoor's (:data:`tasks.datasets.indoor.LIGHTS`): ambient in [0.15, 0.40], one
  directional light (elevation 20-80 deg, irradiance [0.08, 0.35]), one shadowing point light
  0.4 m or more under the ceiling whose irradiance at the scene centre is in [0.3, 0.8];
* ``views_per_scene`` cameras on an arc around the centre, all looking at the point
  ``(0, 0, zt)`` (zt in [0, 0.15] m): radius drawn in ``radius_range_m``, height above the
  ground in ``height_range_m`` (both per scene), the azimuth gap between neighbours drawn in
  ``spacing_range_deg`` per pair (the arc turns either way), image up = world +z;
  ``width`` x ``height`` pixels, fx = fy drawn in ``fx_range_px`` (per scene), principal
  point at the image centre ((W - 1) / 2, (H - 1) / 2, :mod:`tasks.core.geometry`).

Rendering (:data:`RENDER_KEYS`: ``supersample``, ``shadows``, ``lod_bias``) is
:func:`tasks.datasets.render.render_view`'s (Lambertian, trilinear mip-mapped textures); its
simulated depth camera is rendered at 1/8 size without noise and dropped.  Ground-truth depth
is z-depth at the pixel centres; ``near_m`` / ``far_m`` are each view's 1st and 99.9th
percentiles of it.

About 3 s per scene of 5 views at 640 x 480 with texture_size 512 and supersample 1 on one
core (0.9 s to build it, textures mostly; 0.45 s a view).
"""

from __future__ import annotations

import colorsys
import functools
import logging
import math
from pathlib import Path

import numpy as np

from pipeline.artifacts import InputError
from pipeline.taskdef import schema, task
from tasks.core.artifacts import ImageArtifact, MvsTrainingScene
from tasks.core.geometry import intrinsics, look_at
from tasks.core.outputs import TrainingDataOutput
from tasks.datasets.indoor import (
    SceneModel,
    _atlas_3x2,
    _box,
    _cylinder,
    _fractal_noise,
    _MeshBuilder,
    _resize,
    _smooth_noise,
    _sphere,
    _wood,
    mesh_area_volume,
)
from tasks.datasets.render import render_view, scale_k

log = logging.getLogger(__name__)

DEFAULT_PARAMS: dict = {
    # --- build (task training_data.scene) ---
    "seed": 0,  # int: with the scene index, every random choice of a scene
    "views_per_scene": 5,  # cameras on the arc
    "width": 640,  # image size, pixels
    "height": 480,
    "fx_range_px": [450.0, 600.0],  # fx = fy drawn per scene (pixels)
    "radius_range_m": [0.7, 1.6],  # the arc's horizontal distance from the centre
    "height_range_m": [0.3, 0.8],  # the cameras' height above the ground
    "spacing_range_deg": [8.0, 20.0],  # azimuth gap between neighbouring cameras
    "min_objects": 3,
    "max_objects": 8,
    "object_size_range_m": [0.04, 0.40],  # each extent (box side, diameter, height)
    "placement_radius_m": 0.5,  # objects' footprints lie inside this disc
    "textureless_fraction": 0.25,  # probability that an object is a uniform matte colour
    "texture_size": 512,  # S: every texture is S x S texels (a power of two, <= 1024)
    "sphere_segments": 96,  # longitude segments (latitude rings: half of it)
    "cylinder_segments": 64,
    # --- render ---
    "supersample": 1,  # colour images rendered at this factor and box-downsampled
    "shadows": True,  # ray-traced hard shadows of the point light
    "lod_bias": 0.0,  # added to the mip level (log2 of texels per sample)
    # --- plan (enters no key) ---
    "n_scenes": 48,  # scene tasks scene_0000 ... ; more later computes only the new ones
}

BUILD_KEYS = (
    "seed",
    "views_per_scene",
    "width",
    "height",
    "fx_range_px",
    "radius_range_m",
    "height_range_m",
    "spacing_range_deg",
    "min_objects",
    "max_objects",
    "object_size_range_m",
    "placement_radius_m",
    "textureless_fraction",
    "texture_size",
    "sphere_segments",
    "cylinder_segments",
)
RENDER_KEYS = ("supersample", "shadows", "lod_bias")

# The renderer's depth-camera values: its frame is not kept (1/8 size, no noise, cheap).
_DEPTH_CAMERA = {
    "depth_noise_k": 0.0,
    "depth_noise_min_m": 0.0,
    "depth_max_angle_deg": 90.0,
    "depth_dropout": 0.0,
    "depth_min_m": 0.0,
    "depth_max_m": 1000.0,
}
_DEPTH_SCALE = 0.125

SCENE_SEED_TAG = 7919  # third word of a scene's seed: [seed, index, 7919]
# Fourth word of every texture seed, [seed, index, k, TAG]: the indoor scene seeds its textures
# with [seed, 0, k] (padded with a zero word), so no training texture seed equals an indoor one.
TEXTURE_SEED_TAG = 0x6D76736E  # "mvsn"
N_PREVIEW = 8  # scenes on the contact sheet
PREVIEW_TILE = (160, 120)  # width, height of each image and depth picture on it

TEXTURE_RECIPES = ("noise", "wood", "marble", "spots", "checks", "cells", "photo")
# scikit-image samples the indoor scene does not use (bundled: no download)
PHOTOS = ("clock", "text", "hubble_deep_field", "retina", "cell")
SHAPES = ("box", "cylinder", "sphere")


# ----------------------------------------------------------------------------- params


def _int(p, key: str, lo: int, hi: int | None = None) -> int:
    v = p[key]
    if not isinstance(v, int | np.integer) or isinstance(v, bool) or v < lo or (hi and v > hi):
        rng = f"in [{lo}, {hi}]" if hi else f">= {lo}"
        raise InputError(f"training_data.{key}={v!r}: expected an int {rng}")
    return int(v)


def _range(p, key: str, lo: float = 0.0) -> list[float]:
    v = p[key]
    try:
        a, b = (float(x) for x in v)
    except (TypeError, ValueError):
        raise InputError(f"training_data.{key}={v!r}: expected [min, max]") from None
    if not (math.isfinite(a) and math.isfinite(b) and lo <= a <= b):
        raise InputError(f"training_data.{key}={v!r}: expected {lo} <= min <= max, finite")
    return [a, b]


def check_build_params(params) -> dict:
    """The :data:`BUILD_KEYS` of ``params``, checked (InputError naming the value)."""
    p = {k: params[k] for k in BUILD_KEYS}
    p["seed"] = _int(p, "seed", 0)
    p["views_per_scene"] = _int(p, "views_per_scene", 2)
    p["width"] = _int(p, "width", 8)
    p["height"] = _int(p, "height", 8)
    p["min_objects"] = _int(p, "min_objects", 1, 16)
    p["max_objects"] = _int(p, "max_objects", p["min_objects"], 16)
    p["sphere_segments"] = _int(p, "sphere_segments", 8)
    p["cylinder_segments"] = _int(p, "cylinder_segments", 8)
    s = _int(p, "texture_size", 16, 1024)
    if s & (s - 1):
        raise InputError(f"training_data.texture_size={s}: expected a power of two in [16, 1024]")
    for key in ("fx_range_px", "spacing_range_deg", "height_range_m", "object_size_range_m"):
        p[key] = _range(p, key, 1e-6)
    p["radius_range_m"] = _range(p, "radius_range_m", 1e-6)
    pr = float(p["placement_radius_m"])
    if not 0.0 < pr < p["radius_range_m"][0]:
        raise InputError(
            f"training_data.placement_radius_m={pr}: expected > 0 and below the cameras' "
            f"smallest radius (radius_range_m {p['radius_range_m']})"
        )
    if p["object_size_range_m"][1] > pr:
        raise InputError(
            f"training_data.object_size_range_m={p['object_size_range_m']}: the largest "
            f"object must fit the disc of placement_radius_m={pr}"
        )
    p["placement_radius_m"] = pr
    tf = float(p["textureless_fraction"])
    if not 0.0 <= tf <= 1.0:
        raise InputError(f"training_data.textureless_fraction={tf}: expected in [0, 1]")
    p["textureless_fraction"] = tf
    return p


def check_render_params(params) -> dict:
    """The :data:`RENDER_KEYS` of ``params``, checked, plus the renderer's depth-camera values
    (fixed): what :func:`tasks.datasets.render.render_view` takes."""
    p = {k: params[k] for k in RENDER_KEYS}
    p["supersample"] = _int(p, "supersample", 1, 8)
    p["shadows"] = bool(p["shadows"])
    p["lod_bias"] = float(p["lod_bias"])
    return {**p, **_DEPTH_CAMERA}


def resolve_params(overrides: dict | None = None) -> dict:
    """Every value (the config's defaults with ``overrides``), for calling
    :func:`build_training_scene` / :func:`render_training_scene` directly (tests, notebooks).
    Unknown names raise KeyError."""
    from pipeline.taskdef import defaults

    return defaults(MvsScenesConfig, **(overrides or {}))


# ----------------------------------------------------------------------------- textures


def _palette(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) random sRGB colours in [0, 1]: a base hue with neighbours or complements."""
    h0 = rng.random()
    out = []
    for _ in range(n):
        h = (h0 + rng.choice([0.0, 0.08, -0.08, 0.5]) + rng.normal(0, 0.03)) % 1.0
        s = rng.uniform(0.05, 0.85)
        v = rng.uniform(0.15, 0.95)
        out.append(colorsys.hsv_to_rgb(h, s, v))
    return np.asarray(out, np.float32)


def _lerp(t: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a + (b - a) * np.clip(t, 0.0, 1.0)[..., None]


def _coords(rng: np.random.Generator, size: int):
    """Texel coordinates in [0, 1), rotated by a random angle: (along, across)."""
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size
    th = rng.uniform(0, np.pi)
    c, s = np.float32(math.cos(th)), np.float32(math.sin(th))
    return c * x + s * y, -s * x + c * y


@functools.cache
def _photo_image(name: str) -> np.ndarray:
    """(H, W, 3) float32 sRGB in [0, 1] of scikit-image sample ``name`` (read-only)."""
    from skimage import data

    img = np.asarray(getattr(data, name)(), np.float32) / 255.0
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    img = np.ascontiguousarray(img[..., :3])
    img.flags.writeable = False
    return img


def _photo(rng: np.random.Generator, size: int) -> np.ndarray:
    img = _photo_image(PHOTOS[int(rng.integers(len(PHOTOS)))])
    h, w = img.shape[:2]
    side = int(min(h, w) * rng.uniform(0.4, 1.0))
    r0, c0 = rng.integers(0, h - side + 1), rng.integers(0, w - side + 1)
    img = np.rot90(img[r0 : r0 + side, c0 : c0 + side], int(rng.integers(4)))
    if rng.random() < 0.5:
        img = img[:, ::-1]
    img = _resize(np.ascontiguousarray(img), size)
    if rng.random() < 0.5:  # recoloured: grey levels through a palette
        a, b = _palette(rng, 2)
        img = _lerp(img.mean(-1), a, b)
    return img * rng.uniform(0.7, 1.15)


def _cells(rng: np.random.Generator, size: int) -> np.ndarray:
    """Voronoi cells of random colours with darker borders (terrazzo, gravel, tiles)."""
    import cv2
    from scipy.spatial import cKDTree

    n = int(rng.integers(12, 400))
    pts = rng.random((n, 2))
    pal = _palette(rng, 3)
    colours = pal[rng.integers(3, size=n)] * rng.uniform(0.75, 1.25, (n, 1))
    s = min(size, 256)  # computed at most at 256 and enlarged (the fine noise comes after)
    y, x = (np.mgrid[0:s, 0:s].astype(np.float64) + 0.5) / s
    d, i = cKDTree(pts).query(np.stack([x.ravel(), y.ravel()], 1), k=2)
    border = (d[:, 1] - d[:, 0]).reshape(s, s) * math.sqrt(n)
    img = colours[i[:, 0]].reshape(s, s, 3)
    grout = np.clip(border / rng.uniform(0.05, 0.2), 0.0, 1.0)[..., None]
    img = (img * (0.35 + 0.65 * grout)).astype(np.float32)
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_LINEAR) if s < size else img


def _texture(rng: np.random.Generator, size: int, recipe: str) -> np.ndarray:
    """(S, S, 3) uint8 sRGB albedo of ``recipe`` (one of :data:`TEXTURE_RECIPES`)."""
    if recipe == "noise":
        a, b, c = _palette(rng, 3)
        cells = int(2 ** rng.integers(1, 5))
        t1 = 0.5 + rng.uniform(0.15, 0.35) * _fractal_noise(rng, size, cells)
        t2 = 0.5 + 0.3 * _fractal_noise(rng, size, 2 * cells)
        base = _lerp(t2, _lerp(t1, a, b), np.broadcast_to(c, (size, size, 3)))
    elif recipe == "wood":
        g = _wood(rng, size).mean(-1)
        g = (g - g.min()) / max(float(np.ptp(g)), 1e-6)
        if rng.random() < 0.5:
            g = g.T
        a, b = _palette(rng, 2)
        base = _lerp(g, a * 0.5, b)
    elif recipe == "marble":
        u, _ = _coords(rng, size)
        f = rng.uniform(2.0, 12.0)
        turb = _fractal_noise(rng, size, int(2 ** rng.integers(1, 4)))
        t = 0.5 + 0.5 * np.sin(2 * np.pi * f * u + rng.uniform(1.0, 4.0) * turb)
        a, b = _palette(rng, 2)
        base = _lerp(t ** rng.uniform(0.5, 3.0), a, b)
    elif recipe == "spots":
        n = _smooth_noise(rng, size, int(rng.integers(6, 48)))[..., 0]
        th = rng.normal(0.0, 0.5)
        t = np.clip((n - th) / rng.uniform(0.05, 0.4), 0.0, 1.0)
        a, b = _palette(rng, 2)
        base = _lerp(t, a, b)
    elif recipe == "checks":
        u, v = _coords(rng, size)
        warp = 0.02 * _smooth_noise(rng, size, 8, 2)
        fu, fv = rng.uniform(4, 40), rng.uniform(4, 40)
        iu = np.floor((u + warp[..., 0]) * fu)
        if rng.random() < 0.5:  # checks
            t = (iu + np.floor((v + warp[..., 1]) * fv)) % 2
        else:  # stripes
            t = iu % 2
        a, b = _palette(rng, 2)
        base = _lerp(t.astype(np.float32), a, b)
    elif recipe == "cells":
        base = _cells(rng, size)
    elif recipe == "photo":
        base = _photo(rng, size)
    else:  # pragma: no cover - TEXTURE_RECIPES and this list are edited together
        raise ValueError(f"no texture recipe {recipe!r}")
    # fine detail everywhere, as the indoor scene's textures have: luminance and colour noise
    lum = _fractal_noise(rng, size, int(2 ** rng.integers(1, 4)))[..., None]
    chroma = _smooth_noise(rng, size, int(rng.integers(8, 32)), 3)
    tex = np.asarray(base, np.float32) * (1.0 + rng.uniform(0.08, 0.3) * lum)
    tex += rng.uniform(0.0, 0.04) * chroma
    return np.round(np.clip(tex, 0.0, 1.0) * 255.0).astype(np.uint8)


def _uniform_colour(rng: np.random.Generator) -> list[int]:
    """A textureless object's sRGB albedo; never a pure grey (saturation >= 0.03 keeps its
    channels apart), so never the indoor scene's grey block."""
    r, g, b = colorsys.hsv_to_rgb(rng.random(), rng.uniform(0.03, 0.8), rng.uniform(0.25, 0.95))
    return [round(255 * c) for c in (r, g, b)]


# ----------------------------------------------------------------------------- layout


def _place_objects(rng: np.random.Generator, p: dict) -> list[dict]:
    """Objects on the ground, footprints (bounding circles) 1 cm apart inside the disc."""
    n = int(rng.integers(p["min_objects"], p["max_objects"] + 1))
    lo, hi = p["object_size_range_m"]
    disc = p["placement_radius_m"]
    placed: list[dict] = []
    for k in range(n):
        shape = SHAPES[int(rng.integers(len(SHAPES)))]
        scale = 1.0
        for attempt in range(400):
            if attempt and attempt % 50 == 0:
                scale *= 0.8  # a crowded disc: smaller objects fit
            ext = rng.uniform(lo, hi, 3) * scale
            if shape == "box":
                size = [float(e) for e in ext]
                foot = 0.5 * math.hypot(ext[0], ext[1])
            elif shape == "cylinder":
                size = [float(ext[0] / 2), float(ext[2])]  # radius, height
                foot = size[0]
            else:
                size = [float(ext[0] / 2)]  # radius
                foot = size[0]
            if foot >= disc:
                continue
            r = disc - foot
            rad, az = r * math.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
            xy = (rad * math.cos(az), rad * math.sin(az))
            if all(
                math.hypot(xy[0] - o["center_m"][0], xy[1] - o["center_m"][1])
                >= foot + o["footprint_radius_m"] + 0.01
                for o in placed
            ):
                break
        else:
            continue  # no room left (rare): fewer objects
        height = size[2] if shape == "box" else size[1] if shape == "cylinder" else 2 * size[0]
        placed.append(
            {
                "index": len(placed),
                "name": f"object_{k}",
                "shape": shape,
                "size_m": size,  # box: dx, dy, dz; cylinder: radius, height; sphere: radius
                "center_m": [float(xy[0]), float(xy[1]), float(height / 2)],
                "yaw_deg": float(rng.uniform(0.0, 360.0)),
                "footprint_radius_m": float(foot),
            }
        )
    return placed


def _rotate_z(v: np.ndarray, yaw_deg: float, centre) -> np.ndarray:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    centre = np.asarray(centre, np.float64)
    return (np.asarray(v, np.float64) - centre) @ R.T + centre


def _object_mesh(o: dict, p: dict):
    """verts, faces, uv, normals of object ``o`` (world frame), rotated by its yaw."""
    cx, cy, _ = o["center_m"]
    if o["shape"] == "box":
        dims = np.asarray(o["size_m"])
        lo = np.array([cx - dims[0] / 2, cy - dims[1] / 2, 0.0])
        v, f, uv, nr, _ = _box(lo, lo + dims, [0] * 6, _atlas_3x2())
    elif o["shape"] == "cylinder":
        r, h = o["size_m"]
        v, f, uv, nr = _cylinder((cx, cy), 0.0, r, h, p["cylinder_segments"])
    else:
        (r,) = o["size_m"]
        v, f, uv, nr = _sphere((cx, cy, r), r, p["sphere_segments"])
    centre = (cx, cy, 0.0)
    v = _rotate_z(v, o["yaw_deg"], centre)
    nr = _rotate_z(np.asarray(nr, np.float64).reshape(-1, 3), o["yaw_deg"], (0, 0, 0))
    return v, np.asarray(f), uv, nr.reshape(-1, 3, 3)


def _floor_tiles(hx: float, hy: float, a: float):
    """(lo, hi) xy rectangles of the 3 x 3 ground tiles, reaching 5 cm under the walls."""
    xs = (-hx - 0.05, -a, a, hx + 0.05)
    ys = (-hy - 0.05, -a, a, hy + 0.05)
    return [((xs[i], ys[j]), (xs[i + 1], ys[j + 1])) for j in range(3) for i in range(3)]


def _quad_up(lo, hi):
    """An upward-facing ground quad [lo, hi] at z = 0: verts, faces, uv, normals (texture
    upright seen from above, u along +x, v along -y)."""
    (x0, y0), (x1, y1) = lo, hi
    v = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    c_uv = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
    uv = c_uv[f]
    nr = np.broadcast_to([0.0, 0.0, 1.0], (2, 3, 3))
    return v, f, uv, nr


# ----------------------------------------------------------------------------- build


def arc_poses(radius: float, height: float, target, azimuth_deg) -> np.ndarray:
    """(N, 3, 4) cam_from_world of cameras at ``azimuth_deg`` (degrees, from +x towards +y)
    on the circle of ``radius`` (m) around the z axis, ``height`` (m) above the ground, all
    looking at ``target`` (x, y, z), image up = world +z."""
    return np.stack(
        [
            look_at(
                (radius * math.cos(math.radians(a)), radius * math.sin(math.radians(a)), height),
                target,
            )
            for a in azimuth_deg
        ]
    )


def build_training_scene(params: dict, index: int) -> SceneModel:
    """Training scene ``index``: room, objects, textures, lights, cameras (module docstring).

    ``params``: a mapping with the :data:`BUILD_KEYS` (e.g. :func:`resolve_params`; render
    keys are ignored).  Deterministic in (the build values, ``index``); the scene's random
    choices come from ``default_rng([seed, index, 7919])`` alone, so scene ``index`` does not
    depend on how many scenes are made.  ``SceneModel.gt_objects`` holds the objects (shape,
    size, pose, textureless, material); ``SceneModel.build_params`` the layout's other draws
    (room, cameras, texture recipes) under ``"layout"``.
    """
    p = check_build_params(params)
    index = int(index)
    if index < 0:
        raise InputError(f"training scene index={index}: expected >= 0")
    seed = p["seed"]
    rng = np.random.default_rng([seed, index, SCENE_SEED_TAG])
    S = p["texture_size"]

    # cameras first (the room's size depends on the arc's radius)
    V, W, H = p["views_per_scene"], p["width"], p["height"]
    radius = float(rng.uniform(*p["radius_range_m"]))
    cam_h = float(rng.uniform(*p["height_range_m"]))
    fx = float(rng.uniform(*p["fx_range_px"]))
    target = (0.0, 0.0, float(rng.uniform(0.0, 0.15)))
    gaps = rng.uniform(*p["spacing_range_deg"], size=V - 1)
    sign = 1.0 if rng.random() < 0.5 else -1.0
    az0 = float(rng.uniform(0.0, 360.0))
    az = az0 + sign * np.concatenate([[0.0], np.cumsum(gaps)])
    poses = arc_poses(radius, cam_h, target, az)
    K = intrinsics(fx, fx, (W - 1) / 2, (H - 1) / 2)

    # room
    hx = float(rng.uniform(radius + 0.3, radius + 1.5))
    hy = float(rng.uniform(radius + 0.3, radius + 1.5))
    hz = float(rng.uniform(1.8, 3.0))
    split = float(rng.uniform(0.6, 0.9))
    objects = _place_objects(rng, p)

    # materials: 9 ground tiles, 4 walls (+x, -x, +y, -y), ceiling, one per object
    material_names = [f"ground_{i}" for i in range(9)]
    material_names += ["wall_east", "wall_west", "wall_north", "wall_south", "ceiling"]
    material_names += [o["name"] for o in objects]
    recipes = [TEXTURE_RECIPES[int(rng.integers(len(TEXTURE_RECIPES)))] for _ in material_names]
    for o, k in zip(objects, range(14, len(material_names)), strict=True):
        o["textureless"] = bool(rng.random() < p["textureless_fraction"])
        o["material"] = k
        if o["textureless"]:
            recipes[k] = "uniform"
            o["albedo_srgb"] = _uniform_colour(rng)

    mb = _MeshBuilder()
    for t, (lo, hi) in enumerate(_floor_tiles(hx, hy, split)):
        mb.add(*_quad_up(lo, hi), t, -1)
    v, f, uv, nr, _ = _box((-hx, -hy, 0.0), (hx, hy, hz), [0] * 6, [(0, 0, 1, 1)] * 6, True)
    keep = np.arange(10)  # faces +x, -x, +y, -y, +z (2 triangles each): no floor
    mb.add(v, f[keep], uv[keep], nr[keep], np.repeat(np.arange(9, 14), 2), -1)
    gt_objects = []
    for o in objects:
        v, f, uv, nr = _object_mesh(o, p)
        mb.add(v, f, uv, nr, o["material"], o["index"])
        area, volume = mesh_area_volume(v, f)
        gt_objects.append(
            {
                **o,
                "dims_m": [float(d) for d in v.max(0) - v.min(0)],
                "bottom_z_m": 0.0,
                "mesh_area_m2": area,
                "mesh_volume_m3": volume,
                "n_faces": int(len(f)),
            }
        )
    verts, faces, face_uv, face_normals, face_material, face_obj = mb.arrays()

    textures = np.empty((len(material_names), S, S, 3), np.uint8)
    for k, recipe in enumerate(recipes):
        if recipe == "uniform":
            obj = next(o for o in objects if o["material"] == k)
            textures[k] = np.asarray(obj["albedo_srgb"], np.uint8)
        else:
            trng = np.random.default_rng([seed, index, k, TEXTURE_SEED_TAG])
            textures[k] = _texture(trng, S, recipe)

    # lights, in ranges around indoor's LIGHTS
    el, laz = math.radians(rng.uniform(20.0, 80.0)), rng.uniform(0.0, 2 * np.pi)
    lrad = rng.uniform(0.3, min(hx, hy) - 0.2)
    paz = rng.uniform(0.0, 2 * np.pi)
    lpos = np.array([lrad * math.cos(paz), lrad * math.sin(paz), rng.uniform(1.0, hz - 0.4)])
    d2 = float(np.sum((lpos - np.array(target)) ** 2))
    lights = {
        "ambient": float(rng.uniform(0.15, 0.40)),
        "directional": [
            {
                "direction_to_light": [
                    math.cos(el) * math.cos(laz),
                    math.cos(el) * math.sin(laz),
                    math.sin(el),
                ],
                "irradiance": float(rng.uniform(0.08, 0.35)),
            }
        ],
        "point": [
            {
                "position_m": [float(x) for x in lpos],
                "intensity": float(rng.uniform(0.3, 0.8) * d2),
                "shadows": True,
            }
        ],
    }

    region = face_obj >= 0
    used = np.unique(faces[region]) if region.any() else np.arange(len(verts))
    roi_lo, roi_hi = verts[used].min(0), verts[used].max(0)
    roi_lo[2] = 0.0
    layout = {
        "units": "m",
        "frame": "world: z up, origin on the ground at the centre of the object disc",
        "objects": [
            {k: o[k] for k in ("name", "shape", "size_m", "center_m", "yaw_deg", "textureless")}
            | {"material": o["material"], "footprint_radius_m": o["footprint_radius_m"]}
            | ({"albedo_srgb": o["albedo_srgb"]} if o["textureless"] else {})
            for o in objects
        ],
        "room": {"half_size_m": [hx, hy], "height_m": hz, "ground_split_m": split},
        "camera": {
            "radius_m": radius,
            "height_m": cam_h,
            "fx_px": fx,
            "target_m": list(target),
            "azimuth_deg": [float(a) for a in az],
            "gaps_deg": [float(g) for g in gaps],
        },
        "materials": material_names,
        "texture_recipes": recipes,
        "lights": lights,
    }
    Wd, Hd = max(int(round(W * _DEPTH_SCALE)), 1), max(int(round(H * _DEPTH_SCALE)), 1)
    return SceneModel(
        names=[f"view_{i:02d}" for i in range(V)],
        width=[W] * V,
        height=[H] * V,
        camera_group=["default"] * V,
        K=np.repeat(K[None], V, axis=0),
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
        source=f"MVS training scene {index} (seed {seed})",
        face_material=face_material,
        face_uv=face_uv,
        face_normals=face_normals,
        textures=textures,
        material_names=material_names,
        lights=lights,
        K_depth=scale_k(K, _DEPTH_SCALE),
        depth_width=Wd,
        depth_height=Hd,
        stereo_baseline_m=0.1,
        room_size_m=[2 * hx, 2 * hy, hz],
        table_top_z_m=0.0,
        seed=seed,
        build_params={**{k: p[k] for k in BUILD_KEYS}, "index": index, "layout": layout},
    )


def render_training_scene(params, index: int, progress=None) -> MvsTrainingScene:
    """Build scene ``index`` (:func:`build_training_scene`) and render all its views with
    :func:`tasks.datasets.render.render_view`; ``params``: the :data:`BUILD_KEYS` and
    :data:`RENDER_KEYS`."""
    import time

    t0 = time.perf_counter()
    scene = build_training_scene(params, index)
    rp = check_render_params(params)
    t1 = time.perf_counter()
    images, depths = [], []
    for i in range(len(scene.names)):
        rv = render_view(scene, i, rp, partner=False)
        images.append(rv.rgb)
        depths.append(rv.depth_z_m)
        if progress is not None:
            progress(f"scene {index}: view {i + 1} of {len(scene.names)}")
    depth = np.stack(depths).astype(np.float32)
    near, far = [], []
    for d in depth:
        fin = d[np.isfinite(d)]
        lo, hi = np.percentile(fin, [1.0, 99.9]) if fin.size else (np.nan, np.nan)
        near.append(lo)
        far.append(hi)
    n_missing = int(np.sum(~np.isfinite(depth)))
    if n_missing:  # a closed room: should never happen
        log.warning("training scene %d: %d pixels without depth", index, n_missing)
    pose4 = np.tile(np.eye(4), (len(scene.names), 1, 1))
    pose4[:, :3] = scene.cam_from_world
    log.debug(
        "training scene %d: build %.2f s, render %.2f s",
        index,
        t1 - t0,
        time.perf_counter() - t1,
    )
    return MvsTrainingScene(
        names=list(scene.names),
        images=np.stack(images),
        depth_z_m=depth,
        K=np.asarray(scene.K, np.float64),
        cam_from_world=pose4,
        near_m=np.asarray(near, np.float32),
        far_m=np.asarray(far, np.float32),
        seed=int(scene.seed),
        index=int(index),
        layout=scene.build_params["layout"],
    )


# ----------------------------------------------------------------------------- preview


def contact_sheet(scenes: list[MvsTrainingScene]) -> np.ndarray:
    """(H, W, 3) uint8 RGB: per scene its first view and its depth picture side by side
    (:data:`PREVIEW_TILE` each), two scenes a row, labelled."""
    import cv2

    from tasks.core.image import depth_picture

    tw, th = PREVIEW_TILE
    cols = 2 if len(scenes) > 1 else 1
    rows = max(-(-len(scenes) // cols), 1)
    sheet = np.full((rows * th, cols * 2 * tw, 3), 255, np.uint8)
    for k, sc in enumerate(scenes):
        r, c = divmod(k, cols)
        img = cv2.resize(sc.images[0], (tw, th), interpolation=cv2.INTER_AREA)
        dep = cv2.resize(depth_picture(sc.depth_z_m[0]), (tw, th), interpolation=cv2.INTER_AREA)
        tile = np.ascontiguousarray(np.hstack([img, dep]))
        label = f"scene_{sc.index:04d} {sc.near_m[0]:.2f}-{sc.far_m[0]:.2f} m"
        cv2.putText(tile, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 2)
        cv2.putText(tile, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
        sheet[r * th : (r + 1) * th, c * 2 * tw : (c + 1) * 2 * tw] = tile
    return sheet


def export_preview(preview: ImageArtifact, run_dir: Path) -> dict:
    """``training_data/preview.png``: the contact sheet."""
    from tasks.core.image import write_picture

    return {
        "training_data_preview": write_picture(preview.rgb, run_dir, "training_data/preview.png")
    }


# ------------------------------------------------------------------------------------------
# Stage wiring: config schema and planner (declarative; the engine runs the tasks)
# ------------------------------------------------------------------------------------------

VERSION = {"scene": "1", "preview": "1"}

# ``training_data=mvsnet``: every key of DEFAULT_PARAMS is a config value; n_scenes only
# decides how many scene tasks there are.
MvsScenesConfig = schema(
    "MvsScenesConfig",
    "tasks.datasets.mvs_scenes:plan_mvs_scenes",
    DEFAULT_PARAMS,
    inert=("n_scenes",),
)
CONFIGS = {("training_data", "mvsnet"): MvsScenesConfig}


@task("training_data.scene", version=VERSION["scene"], reads=BUILD_KEYS + RENDER_KEYS)
def _scene_task(params, progress=None) -> MvsTrainingScene:
    """Scene ``params["index"]`` built and rendered: images, depth, cameras, layout."""
    return render_training_scene(params, params["index"], progress)


@task("training_data.preview", version=VERSION["preview"])
def _preview_task(params, scenes: list) -> ImageArtifact:
    """The contact sheet of ``scenes`` (:func:`contact_sheet`)."""
    return ImageArtifact(name="preview", source="render", ok=True, rgb=contact_sheet(scenes))


def plan_mvs_scenes(cfg: dict, g) -> TrainingDataOutput:
    """One scene task per scene (``scene_0000`` ...; the index a data parameter, so
    ``n_scenes`` enters no key) and the contact sheet of the first <= 8."""
    n = _int(cfg, "n_scenes", 1)
    check_build_params(cfg)
    check_render_params(cfg)
    names = [f"scene_{i:04d}" for i in range(n)]
    scenes = g.map(
        _scene_task,
        {
            name: {"params": {"index": i}, "describes": f"MVS training scene {i}"}
            for i, name in enumerate(names)
        },
    )
    preview = g.task(
        _preview_task,
        inputs={"scenes": [scenes[name] for name in names[:N_PREVIEW]]},
        exports=export_preview,
        describes=f"contact sheet of the first {min(n, N_PREVIEW)} training scenes",
    )
    return TrainingDataOutput(scenes=scenes, preview=preview)
