"""Rendering the built-in indoor scene: colour (with its stereo partner), ground-truth depth and
object ids, and a simulated depth camera, by ray casting its mesh.

Plain functions over a scene (:class:`tasks.datasets.indoor.SceneModel`: the ground-truth
mesh, per-face materials, uv and shading normals, textures, lights, cameras), callable
without the engine: :func:`render_view` is the ``dataset.render`` task's work.  Render
options (:data:`RENDER_KEYS`, values of the ``dataset`` config) are taken as given.

Hand-written here: trilinear mip-mapped texture sampling, Lambertian shading with a
shadowing point light (albedo in linear light, ambient + directional + point lights),
supersampling and the depth-camera noise model.  From libraries: ray casting (open3d
``t.geometry.RaycastingScene``: ``create_rays_pinhole``, ``cast_rays``, ``test_occlusions``)
and image resizing (OpenCV).  Conventions: :mod:`tasks.core.geometry` (``k_to_colmap``
before open3d's ``create_rays_pinhole``, z-depth).
"""

from __future__ import annotations

import hashlib
import json
import math
import threading
from typing import TYPE_CHECKING

import numpy as np

from tasks.core.artifacts import RenderedView
from tasks.core.image import SRGB_TO_LINEAR, linear_to_srgb_u8
from tasks.core.raycast import pinhole_rays

if TYPE_CHECKING:
    from tasks.datasets.indoor import SceneModel

# The config values a render reads (the scene stays the same when they change).
RENDER_KEYS = (
    "supersample",  # colour images are rendered at this factor and box-downsampled
    "shadows",  # ray-traced hard shadows of the point light
    "lod_bias",  # added to the mip level (log2 of texels per sample)
    "depth_noise_k",  # depth-camera sigma = depth_noise_min_m + depth_noise_k * z^2
    "depth_noise_min_m",
    "depth_max_angle_deg",  # holes where normal vs viewing ray exceeds this
    "depth_dropout",  # fraction of random missing depth-camera pixels
    "depth_min_m",  # depth-camera working range; outside: 0 (missing)
    "depth_max_m",
)


def check_render_params(params) -> dict:
    """The :data:`RENDER_KEYS` of ``params``, checked (ValueError naming the value)."""
    p = {k: params[k] for k in RENDER_KEYS}
    ss = p["supersample"]
    if not isinstance(ss, (int, np.integer)) or isinstance(ss, bool):
        raise ValueError(f"supersample={ss!r} but expected an int")
    p["supersample"] = int(ss)
    if p["supersample"] < 1:
        raise ValueError(f"supersample={p['supersample']} but expected >= 1")
    if not 0.0 <= float(p["depth_dropout"]) < 1.0:
        raise ValueError(f"depth_dropout={p['depth_dropout']} but expected in [0, 1)")
    return p


_INVALID = np.uint32(0xFFFFFFFF)  # open3d's INVALID_ID


def scale_k(K: np.ndarray, s: float) -> np.ndarray:
    """K for an image scaled by ``s`` about pixel corners (our convention)."""
    out = np.array(K, np.float64, copy=True)
    out[0, 0] *= s
    out[1, 1] *= s
    out[0, 2] = s * (K[0, 2] + 0.5) - 0.5
    out[1, 2] = s * (K[1, 2] + 0.5) - 0.5
    return out


class _Textures:
    """A scene's textures as a mip-mapped atlas (uint16, linear light): the part of the render
    state that depends on the textures alone, shared by every scene with the same textures
    (:func:`_texture_state`; the frames of a moving scene differ only in geometry).

    Texture t's mip chain lies in rows [t S, (t + 1) S), level 0 at column 0, level l >= 1
    (size S / 2^l) at column S, row S (1 - 2^(1 - l)).
    """

    def __init__(self, textures: np.ndarray) -> None:
        import cv2

        tex = np.asarray(textures)
        if tex.ndim != 4 or tex.shape[1] != tex.shape[2] or tex.shape[3] != 3:
            raise ValueError(f"{tex.shape=} but expected (T, S, S, 3) textures")
        n_tex, size = tex.shape[0], tex.shape[1]
        self.size = size
        self.n_levels = int(math.log2(size)) + 1
        if n_tex * size >= 32767:
            raise ValueError(f"{n_tex} textures of {size} px exceed cv2.remap's 32767 rows")
        self.level_size = np.array([size >> lv for lv in range(self.n_levels)], np.float32)
        self.level_x = np.array([0] + [size] * (self.n_levels - 1), np.float32)
        self.level_y = np.array(
            [0] + [size - (size >> (lv - 1)) for lv in range(1, self.n_levels)], np.float32
        )
        atlas = np.zeros((n_tex * size, size + size // 2, 3), np.uint16)
        for t in range(n_tex):
            level = SRGB_TO_LINEAR[tex[t]]
            for lv in range(self.n_levels):
                s = size >> lv
                if lv:
                    level = cv2.resize(level, (s, s), interpolation=cv2.INTER_AREA)
                x0, y0 = int(self.level_x[lv]), t * size + int(self.level_y[lv])
                atlas[y0 : y0 + s, x0 : x0 + s] = np.round(level * 65535.0).astype(np.uint16)
        self.atlas = atlas


class _Renderer:
    """Per-scene render state: the ray-casting scene, per-face shading data and the
    mip-mapped texture atlas (a :class:`_Textures`, possibly shared with other scenes)."""

    def __init__(self, scene: SceneModel, textures: _Textures | None = None) -> None:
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
        if textures is None:
            textures = _Textures(scene.textures)
        self.textures = textures
        size = textures.size
        self.size = size
        self.n_levels = textures.n_levels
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
        self.level_size = textures.level_size
        self.level_x = textures.level_x
        self.level_y = textures.level_y
        self.atlas = textures.atlas
        lights = scene.lights
        if not lights:
            raise ValueError("the scene has no lights (SceneModel.lights is empty)")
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
        rays = pinhole_rays(self.o3d, K, pose, width, height)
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

        rays, t, prim, bary, ngeo = self.cast(scale_k(K, ss), pose, width * ss, height * ss)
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
        return linear_to_srgb_u8(img)


def _o3d():
    from tasks.core.o3d import import_open3d

    return import_open3d()


def _texture_key(scene: SceneModel) -> str:
    """Digest of the scene's textures (what :class:`_Textures` depends on)."""
    h = hashlib.blake2b(digest_size=20)
    a = np.ascontiguousarray(scene.textures)
    h.update(f"textures{a.dtype.str}{a.shape}".encode())
    h.update(memoryview(a).cast("B"))
    return h.hexdigest()


def _scene_key(scene: SceneModel, texture_key: str) -> str:
    """Digest of everything the render state depends on (a reloaded scene hits the cache):
    the geometry, materials, uv, shading normals and lights, and ``texture_key``
    (:func:`_texture_key` of the scene)."""
    h = hashlib.blake2b(digest_size=20)
    for name in ("gt_vertices", "gt_faces", "gt_face_object", "face_material", "face_uv"):
        a = np.ascontiguousarray(getattr(scene, name))
        h.update(f"{name}{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    a = np.ascontiguousarray(scene.face_normals)
    h.update(f"face_normals{a.dtype.str}{a.shape}".encode())
    h.update(memoryview(a).cast("B"))
    h.update(texture_key.encode())
    h.update(json.dumps(scene.lights, sort_keys=True).encode())
    return h.hexdigest()


# Render states, most recent last: [(content key, renderer)] and [(texture key, textures)].
# A scene whose geometry changed but not its textures (a frame of tasks.datasets.dynamic)
# gets a renderer of its own around the cached atlas: only the ray-casting scene and the
# per-face arrays are built again (about 0.1 s for the indoor room instead of 0.8 s).
_RENDERERS: list = []
_TEXTURES: list = []
_KEEP = 2  # of each
_RENDERERS_LOCK = threading.Lock()  # render tasks of one process run in threads


def _texture_state(scene: SceneModel, key: str) -> _Textures:
    """The cached :class:`_Textures` of ``scene`` (``key``: its :func:`_texture_key`);
    call with ``_RENDERERS_LOCK`` held."""
    for i, (k, t) in enumerate(_TEXTURES):
        if k == key:
            _TEXTURES.append(_TEXTURES.pop(i))
            return t
    t = _Textures(scene.textures)
    _TEXTURES.append((key, t))
    del _TEXTURES[:-_KEEP]
    return t


def _renderer(scene: SceneModel) -> _Renderer:
    """The cached render state of ``scene`` (keyed by content; the two latest are kept, and
    the two latest texture atlases, shared by scenes with the same textures)."""
    tkey = _texture_key(scene)
    key = _scene_key(scene, tkey)
    with _RENDERERS_LOCK:
        for i, (k, r) in enumerate(_RENDERERS):
            if k == key:
                _RENDERERS.append(_RENDERERS.pop(i))
                return r
        r = _Renderer(scene, _texture_state(scene, tkey))
        _RENDERERS.append((key, r))
        del _RENDERERS[:-_KEEP]
        return r


def _partner_pose(scene: SceneModel, index: int) -> np.ndarray:
    """(3, 4) ``cam_from_world`` of view ``index``'s rectified stereo partner: the same
    rotation, ``stereo_baseline_m`` to the right along the camera's x axis."""
    pose = np.asarray(scene.cam_from_world[index], np.float64).copy()
    pose[0, 3] -= float(scene.stereo_baseline_m)
    return pose


def render_partner(scene: SceneModel, index: int, params: dict) -> np.ndarray:
    """(H, W, 3) uint8 sRGB: view ``index``'s rectified stereo partner (what
    :func:`render_view` puts in ``rgb_right``; the same pixels).  ``params``: the
    :data:`RENDER_KEYS`."""
    p = check_render_params(params)
    index = int(index)
    r = _renderer(scene)
    K = np.asarray(scene.K[index], np.float64)
    W, H = int(scene.width[index]), int(scene.height[index])
    ss, sh, lb = p["supersample"], bool(p["shadows"]), float(p["lod_bias"])
    return r.render_rgb(K, _partner_pose(scene, index), W, H, ss, sh, lb)


def render_view(scene: SceneModel, index: int, params: dict, partner: bool = True) -> RenderedView:
    """Render view ``index`` of ``scene``; ``partner=False`` leaves ``rgb_right`` empty
    ((0, 0, 3): the stereo partner costs as much as the view, and only ``stereo`` uses it;
    :func:`render_partner` renders it alone).

    ``params``: a mapping with the :data:`RENDER_KEYS` (other keys are ignored: the cameras
    come from ``scene``), e.g. ``tasks.datasets.indoor.resolve_params({})``; nothing is filled
    in.  Per-view noise is seeded from
    ``(scene.seed, index)``.  The render state (BVH, mip-mapped texture atlas, about 0.1 GB
    for the default 12 textures of 1024 px) is cached for the two most recently rendered
    scenes, keyed by a digest of the scene's content, so a scene reloaded from storage reuses
    it; the atlas alone is cached by a digest of the textures, so scenes that differ only in
    geometry (the frames of :mod:`tasks.datasets.dynamic`) share it.
    """
    p = check_render_params(params)
    n = len(scene.names)
    if not 0 <= int(index) < n:
        raise ValueError(f"index={index} but the scene has {n} views")
    index = int(index)
    r = _renderer(scene)
    K = np.asarray(scene.K[index], np.float64)
    pose = np.asarray(scene.cam_from_world[index], np.float64)
    W, H = int(scene.width[index]), int(scene.height[index])
    b = float(scene.stereo_baseline_m)
    pose_right = _partner_pose(scene, index)

    # ground truth at the pixel centres
    _, t, prim, _, _ = r.cast(K, pose, W, H)
    hit = prim != _INVALID
    depth = np.where(hit, t, np.nan).astype(np.float32).reshape(H, W)
    obj = np.full(W * H, -1, np.int16)
    obj[hit] = r.face_object[prim[hit]]

    ss, sh, lb = p["supersample"], bool(p["shadows"]), float(p["lod_bias"])
    rgb = r.render_rgb(K, pose, W, H, ss, sh, lb)
    rgb_right = render_partner(scene, index, p) if partner else np.zeros((0, 0, 3), np.uint8)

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
