"""The built-in ``outdoor`` scene: a landscape seen from the ground, in haze, with the coarse
elevation model a photographer could download for it.

Reads: nothing but its ``params`` (:data:`DEFAULT_PARAMS`).  Writes:

* ``dataset.dem``: the *coarse* elevation model (:class:`~tasks.core.artifacts.TerrainModel`,
  ``coarse_spacing_m`` cells): seeded fractal relief rising to mountains in the north, as a
  public DEM gives it (no trees, no buildings, no detail finer than its cells);
* ``dataset.scene``: an :class:`OutdoorScene`: the *detailed* terrain that the photos show
  (the DEM refined ``refine`` x with ``detail_m`` of fractal relief,
  :func:`tasks.core.terrain.refine`), trees (cones) and buildings (boxes) standing on it, and
  the cameras: ``n_views`` photographers near the southern edge looking north, eye height
  1.7 m, their true poses and the *given* ones, each angle off by N(0, ``pose_sigma_rad``)
  (what a phone's compass and gyroscope give; ``DatasetMeta.cam_from_world`` holds the given
  poses, ``true_cam_from_world`` the truth);
* ``dataset.render[<view>]``: an :class:`OutdoorView`: the hazy photo, the haze-free image,
  ground-truth z-depth (inf: sky) and, for depth of field, the same view through a thin lens
  (rays from ``aperture_samples`` points of the aperture through each pixel's point on the
  focus plane, colours averaged) focused at ``dof_focus_m``.

Image formation (linear light, then sRGB): the colour of a ground point is a palette by height
and slope (meadow, forest, rock, snow) times multi-octave value noise of its x, y (3 cm to
200 m), trees dark green, buildings light walls; Lambert shading under a sun from the south-
west plus sky light; the sky a blue gradient.  Noise octaves finer than twice a pixel's footprint
fade (a level of detail): the footprint's major axis for the photos, its minor axis at the
pinhole's sub-pixel for the depth-of-field set, whose jittered aperture samples antialias
(with the major axis the ground in focus, seen at grazing incidence, kept no detail finer
than 15 cm and a focus estimate found 456 m for 12 m).  Haze by the scattering model
(``haze_beta``, ``airlight``; :func:`tasks.core.haze.add_haze`).  Colour images
are rendered at ``supersample`` x and box-downsampled.  Ray casting: open3d
(:class:`tasks.core.raycast.RayCaster`); everything else hand-written.

Frames: the terrain frame of :func:`tasks.core.geometry.cam_from_ypr` (x east, y north, z up,
metres; the DEM's north-west cell centre at ``(0, extent_m)``); pixels and depth as
:mod:`tasks.core.geometry`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.artifacts import Artifact, InputError
from pipeline.artifacts import empty as _empty
from pipeline.taskdef import schema, task
from tasks.core.artifacts import DatasetMeta, TerrainModel
from tasks.core.geometry import cam_from_ypr, intrinsics
from tasks.core.haze import add_haze
from tasks.core.image import linear_to_srgb_u8, srgb_to_linear
from tasks.core.outputs import DatasetOutput, ViewInput
from tasks.core.raycast import RayCaster
from tasks.core.terrain import fractal_noise, refine, sample_height, terrain_mesh

log = logging.getLogger(__name__)

DEFAULT_PARAMS: dict = {
    "seed": 0,
    # --- the coarse elevation model (dataset.dem) ------------------------------------
    "extent_m": 3000.0,  # square side, metres
    "coarse_spacing_m": 30.0,  # the DEM's cells
    "relief_m": 400.0,  # height of the mountains in the north above the southern plain
    # or a real elevation model: a GSI tile (.png, heights packed in RGB; no data: the sea,
    # at 0 m) or a GeoTIFF, with its orthophoto for the colours; GSI tiles carry no spacing
    "dem_file": None,
    "dem_spacing_m": 3.9,  # a GSI tile's cells (zoom 15 at 35 deg north: 4.78 m x cos)
    "ortho_file": None,
    # --- the detailed scene (dataset.scene) ------------------------------------------
    "refine": 6,  # the photos' terrain: cells refine x finer than the DEM's
    "detail_m": 6.0,  # fractal relief finer than the DEM's cells
    "trees": 400,  # cones of 8-18 m in the southern half
    "buildings": 12,  # boxes of 8-25 m near the cameras
    "n_views": 3,
    "width": 640,
    "height": 480,
    "focal_mm": 35.0,  # on a 36 x 24 mm sensor
    "pose_sigma_rad": 0.01,  # the given poses: each angle off by N(0, sigma)
    "eye_height_m": 1.7,  # the cameras' height above the ground (known to the pipeline)
    # --- rendering (dataset.render) --------------------------------------------------
    "haze_beta": 0.0006,  # 1/m: transmission 0.55 at 1 km, 0.17 at 3 km
    "airlight": [0.80, 0.84, 0.90],  # linear RGB of the sky at infinity
    "supersample": 2,
    "dof_focal_mm": 85.0,  # the depth-of-field set: lens, f-number, focus distance
    "dof_f_number": 1.4,
    "dof_focus_m": 12.0,
    "aperture_samples": 48,  # rays per pixel over the aperture (a stratified disk)
    "dof_views": 1,  # the first dof_views views get the depth-of-field set
}

DEM_KEYS = ("seed", "extent_m", "coarse_spacing_m", "relief_m", "dem_spacing_m")
SCENE_KEYS = (
    "seed",
    "refine",
    "detail_m",
    "trees",
    "buildings",
    "n_views",
    "width",
    "height",
    "focal_mm",
    "pose_sigma_rad",
    "eye_height_m",
)
RENDER_KEYS = (
    "haze_beta",
    "airlight",
    "supersample",
    "dof_focal_mm",
    "dof_f_number",
    "dof_focus_m",
    "aperture_samples",
    "dof_views",
)
VERSION = {"dem": "1", "scene": "1", "render": "2"}

SENSOR_MM = (36.0, 24.0)
SUN = np.array([0.45, 0.55, 0.70]) / np.linalg.norm([0.45, 0.55, 0.70])  # from the south-west
MATERIALS = ("ground", "tree", "building")
NEAR_M = 100.0  # the terrain's detail fades in from NEAR_M to 2 NEAR_M from a camera
OBJECTS_AWAY_M = 250.0  # no tree or building nearer a camera


@dataclass
class OutdoorScene(DatasetMeta, stored_as="outdoor_scene"):
    """The outdoor scene: dataset metadata (given poses) plus the truth and what rendering
    needs.  ``gt_vertices`` / ``gt_faces``: the detailed terrain, trees and buildings."""

    true_cam_from_world: np.ndarray = _empty(0, 3, 4)  # (N, 3, 4) the cameras' real poses
    face_material: np.ndarray = _empty(0, dtype=np.int16)  # (F,) index into MATERIALS
    relief_m: float = 0.0
    # the ground's colours from an orthophoto over the DEM's grid (read DEMs), or empty
    ortho: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)
    ortho_origin_xy: list = field(default_factory=lambda: [0.0, 0.0])  # centre of (0, 0)
    ortho_spacing_m: float = 1.0


@dataclass
class OutdoorView(Artifact, stored_as="outdoor_view"):
    """One rendered outdoor view: sRGB uint8 images, z-depth in metres (inf: sky).

    The photo (``rgb``, hazy; ``rgb_clear`` without haze) is taken with ``K`` at the true
    pose ``cam_from_world``.  The depth-of-field set is the same pose through a longer lens
    (``dof_K``; ``dof_lens``: focal_mm, f_number, focus_m, sensor_diagonal_mm, whose thin-lens
    formulas give the blur in ``dof_K``'s pixels): ``dof_sharp`` (pinhole, haze-free),
    ``dof_depth_z_m`` and ``dof_reference`` (the thin-lens rays averaged).
    """

    name: str
    rgb: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)  # (H, W, 3) hazy photo
    rgb_clear: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)  # (H, W, 3) the same, no haze
    depth_z_m: np.ndarray = _empty(0, 0, dtype=np.float32)  # (H, W) inf: sky
    K: np.ndarray = _empty(3, 3)
    cam_from_world: np.ndarray = _empty(3, 4)  # the truth
    haze_beta: float = 0.0  # 1/m
    airlight: list = field(default_factory=list)  # linear RGB
    dof_sharp: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)  # (H, W, 3)
    dof_reference: np.ndarray = _empty(0, 0, 3, dtype=np.uint8)  # (H, W, 3)
    dof_depth_z_m: np.ndarray = _empty(0, 0, dtype=np.float32)  # (H, W)
    dof_K: np.ndarray = _empty(3, 3)
    dof_lens: dict = field(default_factory=dict)


def build_dem(p, dem_file=None, ortho_file=None) -> TerrainModel:
    """The coarse elevation model (module doc), or the one read from ``dem_file``."""
    if dem_file:
        from tasks.io.dem import read_geotiff, read_gsi_png

        path = str(dem_file)
        if path.lower().endswith((".tif", ".tiff")):
            t = read_geotiff(path, ortho_file)
        else:
            t = read_gsi_png(path, float(p["dem_spacing_m"]), (0.0, 0.0), ortho_file)
        h, w = t.height_m.shape
        t.origin_xy = [0.0, t.spacing_m * (h - 1)]  # the south-west corner at (0, 0)
        sea = np.isnan(t.height_m)
        if sea.any():  # no data: the sea, at sea level
            t.height_m = np.where(sea, 0.0, t.height_m)
            t.source += f" ({sea.mean():.0%} no data, set to 0 m: the sea)"
        return t
    extent, spacing = float(p["extent_m"]), float(p["coarse_spacing_m"])
    n = int(round(extent / spacing)) + 1
    if n < 8:
        raise InputError(f"dataset.extent_m / coarse_spacing_m: {n} cells a side, need 8+")
    noise = fractal_noise((n, n), 6, int(p["seed"]), persistence=0.5)
    north = np.linspace(1.0, 0.0, n)[:, None] * np.ones((1, n))  # row 0 is the north
    z = float(p["relief_m"]) * (0.75 * north**1.6 + 0.35 * (noise - noise.min()) * north)
    z += 15.0 * noise  # the plain's own gentle relief
    return TerrainModel(
        height_m=z - z.min(),
        spacing_m=spacing,
        origin_xy=[0.0, extent],
        source=f"built-in outdoor DEM (seed {p['seed']}, {spacing:g} m cells)",
    )


def _box(c, size, z0):
    """(V, F) of an axis-aligned box standing at ``z0`` (faces outwards)."""
    (x, y), (sx, sy, sz) = c, size
    X = np.array([[x - sx / 2, x + sx / 2]]).T
    Y = np.array([[y - sy / 2, y + sy / 2]]).T
    V = np.array([[X[i, 0], Y[j, 0], z0 + k * sz] for k in (0, 1) for j in (0, 1) for i in (0, 1)])
    F = np.array(
        [[0, 2, 3], [0, 3, 1], [4, 5, 7], [4, 7, 6], [0, 1, 5], [0, 5, 4],
         [2, 6, 7], [2, 7, 3], [0, 4, 6], [0, 6, 2], [1, 3, 7], [1, 7, 5]]
    )  # fmt: skip
    return V, F


def _cone(c, radius, h, z0, n=10):
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([c[0] + radius * np.cos(ang), c[1] + radius * np.sin(ang), np.full(n, z0)], 1)
    V = np.vstack([ring, [[c[0], c[1], z0 + h]]])
    F = np.array([[i, (i + 1) % n, n] for i in range(n)])
    return V, F


def build_scene(p, dem: TerrainModel) -> OutdoorScene:
    """The detailed terrain, trees, buildings and cameras (module doc)."""
    rng = np.random.default_rng(int(p["seed"]) + 1)
    extent = dem.spacing_m * (min(dem.height_m.shape) - 1)
    w, h = int(p["width"]), int(p["height"])
    fx = float(p["focal_mm"]) / SENSOR_MM[0] * w
    K = intrinsics(fx, fx, (w - 1) / 2.0, (h - 1) / 2.0)
    n = int(p["n_views"])
    x0 = dem.origin_xy[0]
    xs = x0 + extent * (np.linspace(0.4, 0.6, n) if n > 1 else np.array([0.5]))
    eye = float(p["eye_height_m"])
    y0 = dem.origin_xy[1] - dem.spacing_m * (dem.height_m.shape[0] - 1)  # the southern edge
    ys = y0 + min(120.0, 0.1 * extent) + min(40.0, 0.03 * extent) * np.arange(n)
    # the detail fades out within NEAR_M of the cameras: the ground at their feet is what
    # the model says (their height above it is known), the far terrain has its own relief
    factor = int(p["refine"])
    hf = (dem.height_m.shape[0] - 1) * factor + 1
    fx_grid = np.arange(hf) * dem.spacing_m / factor
    gx, gy = np.meshgrid(x0 + fx_grid, dem.origin_xy[1] - fx_grid)
    near = np.min([np.hypot(gx - x, gy - y) for x, y in zip(xs, ys)], axis=0)
    scale = np.clip((near - NEAR_M) / NEAR_M, 0.0, 1.0)
    fine = refine(dem, factor, float(p["detail_m"]), int(p["seed"]) + 2, detail_scale=scale)
    V, F = terrain_mesh(fine)
    parts_V, parts_F, mats = [V], [F], [np.zeros(len(F), np.int16)]
    eyes, true_poses, given = [], [], []
    for i, (x, y) in enumerate(zip(xs, ys)):
        z = float(sample_height(fine, np.array([x]), np.array([y]))[0]) + eye
        eyes.append((x, y, z))
        yaw = np.radians(-12.0 + 24.0 * i / max(n - 1, 1))
        pitch = np.radians(2.0)
        true_poses.append(cam_from_ypr((x, y, z), yaw, pitch, 0.0))
        e = rng.normal(0.0, float(p["pose_sigma_rad"]), 3)
        given.append(cam_from_ypr((x, y, z), yaw + e[0], pitch + e[1], e[2]))
    eyes = np.asarray(eyes)

    def clear_of_cameras(x, y, r):
        return np.min(np.hypot(eyes[:, 0] - x, eyes[:, 1] - y)) > r + OBJECTS_AWAY_M

    for _ in range(int(p["trees"])):
        x, y = rng.uniform(0.15, 0.85) * extent, rng.uniform(30.0, 0.45 * extent)
        r, ht = rng.uniform(2.0, 4.0), rng.uniform(8.0, 18.0)
        if not clear_of_cameras(x, y, r):
            continue
        z0 = float(sample_height(fine, np.array([x]), np.array([y]))[0]) - 0.5
        v, f = _cone((x, y), r, ht, z0)
        parts_F.append(f + sum(len(a) for a in parts_V))
        parts_V.append(v)
        mats.append(np.ones(len(f), np.int16))
    for _ in range(int(p["buildings"])):
        x = eyes[:, 0].mean() + rng.uniform(-500.0, 500.0)
        y = rng.uniform(300.0, 900.0)
        size = (rng.uniform(8.0, 25.0), rng.uniform(8.0, 25.0), rng.uniform(6.0, 15.0))
        if not clear_of_cameras(x, y, max(size[:2])):
            continue
        z0 = float(sample_height(fine, np.array([x]), np.array([y]))[0]) - 1.0
        v, f = _box((x, y), size, z0)
        parts_F.append(f + sum(len(a) for a in parts_V))
        parts_V.append(v)
        mats.append(np.full(len(f), 2, np.int16))
    names = [f"view_{i:03d}" for i in range(n)]
    return OutdoorScene(
        names=names,
        width=[w] * n,
        height=[h] * n,
        camera_group=["default"] * n,
        K=np.repeat(K[None], n, 0),
        cam_from_world=np.stack(given),
        calibration_fixed=True,
        poses_known=True,
        metric=True,
        gt_vertices=np.vstack(parts_V),
        gt_faces=np.vstack(parts_F).astype(np.int32),
        scene_extent_m=float(np.hypot(extent, extent)),
        source="built-in outdoor scene",
        true_cam_from_world=np.stack(true_poses),
        face_material=np.concatenate(mats),
        relief_m=float(np.nanmax(dem.height_m)),
        ortho=dem.colour,
        ortho_origin_xy=list(dem.origin_xy),
        ortho_spacing_m=dem.spacing_m
        * (dem.height_m.shape[1] - 1)
        / max(dem.colour.shape[1] - 1, 1)
        if dem.colour.size
        else 1.0,
    )


# ------------------------------------------------------------------------------------------
# Rendering
# ------------------------------------------------------------------------------------------


def _value_noise(x, y, scale, seed):
    """Value noise in [-1, 1] at world x, y with features of ``scale`` metres (a 256-cell
    periodic random grid, bilinear)."""
    g = np.random.default_rng(seed).uniform(-1.0, 1.0, (256, 256))
    u, v = np.asarray(x) / scale, np.asarray(y) / scale
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = u - u0, v - v0
    fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
    a, b = g[v0 % 256, u0 % 256], g[v0 % 256, (u0 + 1) % 256]
    c, d = g[(v0 + 1) % 256, u0 % 256], g[(v0 + 1) % 256, (u0 + 1) % 256]
    return (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv


NOISE_OCTAVES = ((0.03, 0.35), (0.15, 0.3), (0.6, 0.3), (2.5, 0.3), (12.0, 0.25), (200.0, 0.2))


def surface_colour(X, normal, material, relief_m, footprint_m, seed=0):
    """(N, 3) linear albedo of surface points ``X`` (N, 3) with unit normals (module doc);
    noise octaves finer than twice the pixel's ``footprint_m`` (N,) on the ground fade out
    (a level of detail: no aliasing far away)."""
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    detail = np.zeros(len(X))
    for k, (s, a) in enumerate(NOISE_OCTAVES):
        keep = np.clip(s / (2.0 * np.maximum(footprint_m, 1e-9)) - 1.0, 0.0, 1.0)
        if keep.any():
            detail += a * keep * _value_noise(x, y, s, seed + k)
    slope = 1.0 - np.clip(normal[:, 2], 0.0, 1.0)
    hrel = z / max(relief_m, 1.0)
    meadow, forest = np.array([0.16, 0.26, 0.07]), np.array([0.07, 0.13, 0.05])
    rock, snow = np.array([0.30, 0.28, 0.25]), np.array([0.85, 0.87, 0.90])
    mix = np.clip(0.5 + 0.8 * _value_noise(x, y, 80.0, seed + 9), 0, 1)[:, None]
    base = meadow * (1 - mix) + forest * mix
    rocky = np.clip((slope - 0.25) * 4.0, 0, 1)[:, None]
    base = base * (1 - rocky) + rock * rocky
    snowy = np.clip((hrel - 0.8) * 8.0, 0, 1)[:, None] * (1 - rocky * 0.7)
    base = base * (1 - snowy) + snow * snowy
    col = base * (1.0 + 0.6 * detail)[:, None]
    tree = material == 1
    col[tree] = np.array([0.04, 0.09, 0.03]) * (1.0 + 0.5 * detail[tree])[:, None]
    house = material == 2
    col[house] = np.array([0.55, 0.50, 0.42]) * (1.0 + 0.2 * detail[house])[:, None]
    return np.clip(col, 0.0, 1.0)


def _ortho_colour(scene: OutdoorScene, X: np.ndarray) -> np.ndarray:
    """(N, 3) linear colour of the orthophoto at the ground points X (bilinear)."""
    lin = srgb_to_linear(scene.ortho)
    h, w = lin.shape[:2]
    c = np.clip((X[:, 0] - scene.ortho_origin_xy[0]) / scene.ortho_spacing_m, 0, w - 1.001)
    r = np.clip((scene.ortho_origin_xy[1] - X[:, 1]) / scene.ortho_spacing_m, 0, h - 1.001)
    c0, r0 = c.astype(int), r.astype(int)
    fc, fr = (c - c0)[:, None], (r - r0)[:, None]
    return (
        lin[r0, c0] * (1 - fc) * (1 - fr)
        + lin[r0, c0 + 1] * fc * (1 - fr)
        + lin[r0 + 1, c0] * (1 - fc) * fr
        + lin[r0 + 1, c0 + 1] * fc * fr
    )


def _sky(dirs):
    """(N, 3) linear haze-free sky colour along world ray directions."""
    el = np.clip(dirs[:, 2], 0.0, 1.0)[:, None]
    return np.array([0.45, 0.60, 0.85]) * (1 - el) + np.array([0.18, 0.32, 0.70]) * el


def _rays(K, pose, w, h, ss, origin_offsets=None, focus_m=None, jitter=(0.0, 0.0)):
    """World origins and unit directions of ``ss`` x ``ss`` rays per pixel (pixel-centre
    offsets shifted by ``jitter``, pixels); with ``origin_offsets`` (camera-frame x, y on the
    lens) the rays go from there through each pixel's point at z-depth ``focus_m``."""
    R, t = pose[:, :3], pose[:, 3]
    C = -R.T @ t
    sub = (np.arange(ss) + 0.5) / ss - 0.5
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    u, v = u + jitter[0], v + jitter[1]
    shape = (h, w, ss, ss)  # pixel row, column, sub-row, sub-column
    uu = np.broadcast_to(u[..., None, None] + sub[None, None, None, :], shape).ravel()
    vv = np.broadcast_to(v[..., None, None] + sub[None, None, :, None], shape).ravel()
    d_cam = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], 1)
    if origin_offsets is None:
        o_cam = np.zeros_like(d_cam)
    else:
        o_cam = np.zeros_like(d_cam)
        o_cam[:, 0], o_cam[:, 1] = origin_offsets
        d_cam = d_cam * focus_m - o_cam
    origins = o_cam @ R + C
    dirs = d_cam @ R
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return origins, dirs


def _shade(caster, scene: OutdoorScene, origins, dirs, pixel_rad: float, minor_axis=False):
    """(N, 3) linear haze-free colour and (N,) ray length (inf: sky) of each ray;
    ``pixel_rad``: the angle a pixel (or a sub-pixel sample) spans.  The texture's level of
    detail follows the pixel's footprint on the surface: its major axis, stretched by 1 / cos
    at grazing incidence (no aliasing along it, but the detail across it is lost too), or
    with ``minor_axis`` its minor axis (the detail across the view kept; for renders whose
    many jittered samples per pixel antialias along it)."""
    import open3d as o3d

    rays = np.concatenate([origins, dirs], 1).astype(np.float32)
    ans = caster.scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy().astype(np.float64)
    prim = ans["primitive_ids"].numpy()
    hit = np.isfinite(t)
    col = _sky(dirs)
    if hit.any():
        X = origins[hit] + dirs[hit] * t[hit, None]
        n = ans["primitive_normals"].numpy()[hit].astype(np.float64)
        n *= np.where((n * dirs[hit]).sum(1) > 0, -1.0, 1.0)[:, None]  # face the ray
        mat = scene.face_material[prim[hit].astype(np.int64)]
        cos = np.clip(-(n * dirs[hit]).sum(1), 0.05, 1.0)
        footprint = t[hit] * pixel_rad / (1.0 if minor_axis else cos)
        albedo = surface_colour(X, n, mat, scene.relief_m, footprint)
        if scene.ortho.size:  # a read DEM: the ground's colour from its orthophoto
            ground = mat == 0
            albedo[ground] = _ortho_colour(scene, X[ground]) * (
                albedo[ground].mean(axis=1, keepdims=True) / 0.2
            ).clip(0.6, 1.4)
        light = 0.25 + 0.85 * np.clip(n @ SUN, 0.0, 1.0)
        col[hit] = albedo * light[:, None]
    return col, t


def render_outdoor_view(scene: OutdoorScene, index: int, p) -> OutdoorView:
    """Hazy photo, haze-free image, z-depth and the depth-of-field set of view ``index``."""
    K = np.asarray(scene.K[index], np.float64)
    pose = np.asarray(scene.true_cam_from_world[index], np.float64)
    w, h = int(scene.width[index]), int(scene.height[index])
    ss = max(int(p["supersample"]), 1)
    caster = RayCaster(scene.gt_vertices, scene.gt_faces)
    A = np.asarray(p["airlight"], np.float64)
    beta = float(p["haze_beta"])

    def down(a):
        return a.reshape(h, w, ss * ss, -1).mean(axis=2).reshape(h, w, 3)

    def pinhole(Kc):
        o, d = _rays(Kc, pose, w, h, ss)
        col, t = _shade(caster, scene, o, d, 1.0 / (Kc[0, 0] * ss))
        zbuf, _, _ = caster.cast(Kc, pose, w, h)
        return col, t, np.where(np.isfinite(zbuf), zbuf, np.inf).astype(np.float32)

    col, t, depth = pinhole(K)
    # haze over the ray length of each sample (z-depth is for the pixel centre only)
    hazy = add_haze(col[:, None, :], t[:, None], beta, A)[:, 0, :]
    out = OutdoorView(
        name=scene.names[index],
        rgb=linear_to_srgb_u8(down(hazy)),
        rgb_clear=linear_to_srgb_u8(down(col)),
        depth_z_m=depth,
        K=K,
        cam_from_world=pose,
        haze_beta=beta,
        airlight=[float(a) for a in A],
    )
    if index < int(p["dof_views"]):
        _depth_of_field_set(out, caster, scene, pose, K, w, h, ss, p)
    return out


def _depth_of_field_set(out: OutdoorView, caster, scene, pose, K, w, h, ss, p) -> None:
    """A longer lens at the same pose: its pinhole image and depth, and the thin-lens rays
    over a stratified disk of the aperture (diameter f / N) through each pixel's point on
    the focus plane, each aperture sample at its own offset within the pixel, averaged."""
    f_m = float(p["dof_focal_mm"]) / 1000.0
    s = float(p["dof_focus_m"])
    fx = float(p["dof_focal_mm"]) / SENSOR_MM[0] * w
    Kd = intrinsics(fx, fx, K[0, 2], K[1, 2])
    # the texture's detail at the footprint's minor axis and the pinhole's sub-pixel, in
    # both images: with the major axis, the ground in focus (at grazing incidence) loses
    # every octave finer than 15 cm and has less detail than mountains blurred by 7 px, so
    # neither the reference nor a focus estimate sees where the focus is
    o, d = _rays(Kd, pose, w, h, ss)
    sharp, _ = _shade(caster, scene, o, d, 1.0 / (fx * ss), minor_axis=True)
    zbuf, _, _ = caster.cast(Kd, pose, w, h)
    aperture = f_m / float(p["dof_f_number"])
    m = max(int(np.ceil(np.sqrt(int(p["aperture_samples"]) * 4 / np.pi))), 1)
    g = (np.arange(m) + 0.5) / m * 2 - 1
    gx, gy = np.meshgrid(g, g)
    inside = gx**2 + gy**2 <= 1.0
    rng = np.random.default_rng(0)
    acc = np.zeros((h * w, 3))
    for ax, ay in zip(gx[inside] * aperture / 2, gy[inside] * aperture / 2):
        jit = tuple(rng.uniform(-0.5, 0.5, 2))
        o, d = _rays(Kd, pose, w, h, 1, (ax, ay), s, jit)
        c, _ = _shade(caster, scene, o, d, 1.0 / (fx * ss), minor_axis=True)
        acc += c
    # the sensor diagonal whose pixels the thin-lens formulas must use: the image distance
    # f s / (s - f) spans fx pixels (the focus plane is where the pinhole grid is sharp)
    v_mm = float(p["dof_focal_mm"]) * s / (s - f_m)
    out.dof_sharp = linear_to_srgb_u8(sharp.reshape(h, w, ss * ss, 3).mean(axis=2))
    out.dof_reference = linear_to_srgb_u8((acc / inside.sum()).reshape(h, w, 3))
    out.dof_depth_z_m = np.where(np.isfinite(zbuf), zbuf, np.inf).astype(np.float32)
    out.dof_K = Kd
    out.dof_lens = {
        "focal_mm": float(p["dof_focal_mm"]),
        "f_number": float(p["dof_f_number"]),
        "focus_m": s,
        "sensor_diagonal_mm": v_mm * float(np.hypot(w, h)) / fx,
    }


@task("dataset.dem", version=VERSION["dem"], reads=DEM_KEYS)
def _dem_task(params, dem_file=None, ortho_file=None) -> TerrainModel:
    return build_dem(params, dem_file, ortho_file)


@task("dataset.scene", version=VERSION["scene"], reads=SCENE_KEYS)
def _scene_task(params, dem: TerrainModel) -> OutdoorScene:
    return build_scene(params, dem)


@task("dataset.render", version=VERSION["render"], reads=RENDER_KEYS)
def _render_task(params, scene: OutdoorScene) -> OutdoorView:
    return render_outdoor_view(scene, int(params["index"]), params)


OutdoorDatasetConfig = schema(
    "OutdoorDatasetConfig", "tasks.datasets.outdoor:plan_outdoor", DEFAULT_PARAMS
)
CONFIGS = {("dataset", "outdoor"): OutdoorDatasetConfig}


def plan_outdoor(cfg: dict, g) -> DatasetOutput:
    """The coarse DEM, the scene on it, one render task per view."""
    files = {k: str(cfg[k]) for k in ("dem_file", "ortho_file") if cfg.get(k)}
    for k, f in files.items():
        if not Path(f).is_file():
            raise InputError(f"dataset.{k}={f}: no such file")
    dem = g.task(
        _dem_task,
        files=files,
        describes=f"elevation model {Path(files['dem_file']).name}"
        if files.get("dem_file")
        else "built-in outdoor elevation model (coarse)",
    )
    scene = g.task(_scene_task, inputs={"dem": dem}, describes="built-in outdoor scene")
    names = [f"view_{i:03d}" for i in range(int(cfg["n_views"]))]
    renders = g.map(
        _render_task,
        {
            n: {"params": {"index": i}, "inputs": {"scene": scene}, "describes": f"outdoor {n}"}
            for i, n in enumerate(names)
        },
    )
    views = {n: ViewInput(name=n, render=renders[n]) for n in names}
    return DatasetOutput(meta=scene, views=views, ground_truth=True, renders=renders, terrain=dem)
