"""Tests of the mesh stage (tasks.surface.mesh and its modules): Poisson, trimming, Delaunay,
ball pivoting, cleaning, errors, declared values; e2e (slow)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.graph import GraphBuilder, PlanError
from pipeline.taskdef import defaults, taskdef
from tasks.core.artifacts import DepthMap, InputError, PointCloud, SparseModel, TriangleMesh
from tasks.core.geometry import camera_center, intrinsics, look_at
from tasks.core.mesh_topology import topology
from tasks.core.outputs import (
    DensifyOutput,
    DepthCameraOutput,
    FuseOutput,
    IngestOutput,
    MeshOutput,
    SfmOutput,
    ViewsOutput,
)
from tasks.surface import clean, delaunay, exports, meshops, normals, pictures, quality
from tasks.surface import mesh as M
from tasks.surface.bpa import bpa_mesh
from tasks.surface.poisson import poisson_mesh
from tests.tasks.planning import stand_in


def poisson_p(**overrides) -> dict:
    return defaults(M.PoissonMeshConfig, **overrides)


def delaunay_p(**overrides) -> dict:
    return defaults(M.DelaunayMeshConfig, **overrides)


def bpa_p(**overrides) -> dict:
    return defaults(M.BpaMeshConfig, **overrides)


CAMS = np.array([[3, 0, 0], [-3, 0, 0], [0, 3, 0], [0, -3, 0], [0, 0, 3], [0, 0, -3]], np.float64)


def fibonacci_sphere(n: int, radius: float, centre=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(n, 3) nearly uniform points on a sphere (unit directions times radius, plus centre)."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + 5**0.5) * k
    r = np.sqrt(1 - z * z)
    d = np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    return d * radius + np.asarray(centre)


def sphere_cloud(n=12000, radius=0.5, keep=None, seed=0) -> PointCloud:
    """A sphere cloud with normals of random sign and, per point, the CAMS views facing it."""
    rng = np.random.default_rng(seed)
    P = fibonacci_sphere(n, radius)
    if keep is not None:
        P = P[keep(P)]
    d = P / np.linalg.norm(P, axis=1, keepdims=True)
    sign = np.where(rng.random(len(P)) < 0.5, 1.0, -1.0)
    vis = [np.flatnonzero((CAMS / 3.0) @ di > 0.3) for di in d]
    off = np.concatenate([[0], np.cumsum([len(v) for v in vis])]).astype(np.int64)
    colors = np.clip(128 + 100 * d, 0, 255).astype(np.uint8)
    return PointCloud(
        points_xyz=P.astype(np.float32),
        normals=(d * sign[:, None]).astype(np.float32),
        colors=colors,
        vis_offsets=off,
        vis_views=np.concatenate(vis).astype(np.int32),
        units="m",
    )


def camera_model() -> SparseModel:
    """CAMS as a SparseModel looking at the origin (for normal orientation)."""
    K = intrinsics(300.0, 300.0, 159.5, 119.5)
    poses = [look_at(c, [0, 0, 0], up=(0, 1, 0) if abs(c[2]) > 0 else (0, 0, 1)) for c in CAMS]
    n = len(CAMS)
    return SparseModel(
        names=[f"c{i}" for i in range(n)],
        width=[320] * n,
        height=[240] * n,
        registered=np.ones(n, bool),
        K=np.stack([K] * n),
        dist=np.zeros((n, 4)),
        cam_from_world=np.stack(poses),
    )


# ------------------------------------------------------------------------------ Poisson


def test_poisson_of_a_sphere_is_watertight_with_its_area_and_volume():
    r = 0.5
    cloud = sphere_cloud(radius=r)
    mesh = poisson_mesh(cloud, poisson_p(depth=7), camera_model())
    assert isinstance(mesh, TriangleMesh) and mesh.method == "poisson" and mesh.units == "m"
    topo = topology(mesh.faces, len(mesh.vertices))
    assert topo["watertight"] and topo["components"] == 1
    area = meshops.surface_area(mesh.vertices, mesh.faces)
    volume = meshops.signed_volume(mesh.vertices, mesh.faces)  # > 0: faces wound outwards
    assert abs(area / (4 * np.pi * r * r) - 1) < 0.02
    assert abs(volume / (4 / 3 * np.pi * r**3) - 1) < 0.02
    radii = np.linalg.norm(mesh.vertices, axis=1)
    assert np.abs(radii - r).max() < 0.01
    # outward vertex normals, colours from the nearest points (x > 0 is redder)
    assert np.all(np.einsum("ij,ij->i", mesh.vertex_normals, mesh.vertices) > 0)
    right = mesh.vertices[:, 0] > 0.3
    assert mesh.vertex_colors[right, 0].mean() > mesh.vertex_colors[~right, 0].mean() + 40
    assert mesh.vertex_colors.dtype == np.uint8 and mesh.faces.dtype == np.int32
    # a cached result holds no wall-clock time (the same input gives the same stored mesh)
    assert not any("built in" in n for n in mesh.notes)


def test_auto_depth_follows_the_spacing_and_the_noise():
    """A 1 m square grid of spacing 1/256 m: cells of 2 spacings -> depth log2(1.1 * 128) ~ 7;
    the same grid with 12 mm of noise off the plane: cells of 2 (estimated) noise sigmas ->
    depth 6 (the floor); noise below the spacing changes nothing; the sentence names the
    figures."""
    from tasks.surface.poisson import auto_depth

    g = np.arange(256) / 256.0
    u, v = np.meshgrid(g, g)
    plane = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], 1)
    depth, why = auto_depth(plane, 1.1)
    assert depth == 7 and "point spacing 0.0039" in why and "surface noise 0" in why
    rng = np.random.default_rng(0)
    quiet = plane + np.c_[np.zeros((len(plane), 2)), rng.normal(0, 1e-4, len(plane))]
    assert auto_depth(quiet, 1.1)[0] == 7
    noisy = plane + np.c_[np.zeros((len(plane), 2)), rng.normal(0, 4e-3, len(plane))]
    assert meshops.surface_noise(noisy) == pytest.approx(4e-3, rel=0.15)
    assert auto_depth(noisy, 1.1)[0] == 7  # 2 sigmas ~ 2 spacings: the same cell
    noisier = plane + np.c_[np.zeros((len(plane), 2)), rng.normal(0, 12e-3, len(plane))]
    assert auto_depth(noisier, 1.1)[0] == 6
    # finer sampling of the same square: one level deeper
    g2 = np.arange(512) / 512.0
    u2, v2 = np.meshgrid(g2, g2)
    fine = np.stack([u2.ravel(), v2.ravel(), np.zeros(u2.size)], 1)
    assert auto_depth(fine, 1.1)[0] == 8


def test_auto_target_faces_is_a_quarter_and_bad_values_are_clear():
    notes: list = []
    assert clean.target_face_count("auto", 600_000, notes) == 150_000
    assert "target_faces=auto: 150000" in notes[0]
    # with an area and an edge: equilateral triangles of that edge over the area, at most all
    assert clean.target_face_count("auto", 600_000, None, 1.0, 0.01) == 23094
    assert clean.target_face_count("auto", 20_000, None, 1.0, 0.01) == 20_000
    assert clean.target_face_count(0, 10) == 0 and clean.target_face_count(None, 10) == 0
    assert clean.target_face_count(25000, 10) == 25000
    with pytest.raises(InputError, match="target_faces='many'"):
        clean.target_face_count("many", 10)
    with pytest.raises(InputError, match="mesh.depth='deep'"):
        poisson_mesh(sphere_cloud(), poisson_p(depth="deep"), camera_model())


def test_orientation_by_visibility_makes_normals_face_the_cameras():
    cloud = sphere_cloud(3000)
    centres = CAMS
    N, flipped = normals.orient_normals(
        cloud.points_xyz, cloud.normals, centres, cloud.vis_offsets, cloud.vis_views
    )
    assert 1000 < flipped < 2000  # about half had the wrong sign
    assert np.all(np.einsum("ij,ij->i", N, cloud.points_xyz) > 0)
    # without visibility lists: the cameras the points project into
    model = camera_model()
    cams = [(model.K[i], model.cam_from_world[i], 320, 240) for i in range(len(CAMS))]
    N2, _ = normals.orient_normals(cloud.points_xyz, cloud.normals, cameras=cams)
    assert np.mean(np.einsum("ij,ij->i", N2, cloud.points_xyz) > 0) > 0.99


def test_trimming_removes_surface_far_from_a_half_sphere():
    r = 0.5
    cloud = sphere_cloud(16000, r, keep=lambda P: P[:, 2] > 0)
    model = camera_model()
    untrimmed = poisson_mesh(
        cloud,
        poisson_p(depth=7, max_dist_spacing=0, density_quantile=0, close_holes_max_edges=0),
        model,
    )
    # Poisson closes the open half sphere with invented surface below z = 0
    assert (untrimmed.vertices[:, 2] < -0.1).sum() > 100
    by_distance = poisson_mesh(
        cloud, poisson_p(depth=7, max_dist_spacing=3, close_holes_max_edges=0), model
    )
    spacing = meshops.median_spacing(cloud.points_xyz)
    assert by_distance.vertices[:, 2].min() > -3 * spacing  # nothing beyond the trim distance
    assert topology(by_distance.faces)["boundary_edges"] > 0  # open where the data ends
    area = meshops.surface_area(by_distance.vertices, by_distance.faces)
    assert abs(area / (2 * np.pi * r * r) - 1) < 0.08
    by_density = poisson_mesh(
        cloud,
        poisson_p(depth=7, max_dist_spacing=0, density_quantile=0.3, close_holes_max_edges=0),
        model,
    )
    assert (by_density.vertices[:, 2] < -0.1).sum() < 0.2 * (untrimmed.vertices[:, 2] < -0.1).sum()


def test_roi_crop_keeps_the_mesh_inside_the_region_of_interest():
    cloud = sphere_cloud(8000)
    identity = np.hstack([np.eye(3), np.zeros((3, 1))])
    roi = (identity, np.array([-1, -1, -1.0]), np.array([1, 1, 0.2]))
    mesh = poisson_mesh(cloud, poisson_p(depth=6, roi_margin=0.0), camera_model(), roi)
    assert mesh.vertices[:, 2].max() <= 0.2 + 1e-9
    assert mesh.vertices[:, 2].min() < -0.45


def test_missing_normals_are_estimated_and_oriented():
    cloud = sphere_cloud(8000)
    cloud.normals = np.zeros((0, 3), np.float32)
    mesh = poisson_mesh(cloud, poisson_p(depth=6), camera_model())
    assert any("normals estimated" in n for n in mesh.notes)
    assert meshops.signed_volume(mesh.vertices, mesh.faces) > 0.9 * 4 / 3 * np.pi * 0.5**3


# ------------------------------------------------------------------------------ Delaunay

W, H = 160, 120
K = intrinsics(140.0, 140.0, 79.5, 59.5)


def plane_map(pose: np.ndarray, name: str) -> DepthMap:
    """Depth map of the world plane z = 0 (only where 0 <= x, y ... any)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    R = pose[:, :3]
    c = camera_center(pose)
    d = rays @ R
    lam = -c[2] / d[..., 2]
    depth = np.where(lam > 0, lam, np.nan).astype(np.float32)
    return DepthMap(
        name=name,
        depth_z_m=depth,
        confidence=np.ones((H, W), np.float32),
        K=K,
        cam_from_world=pose,
        units="m",
    )


def test_delaunay_of_two_depth_maps_of_a_plane_reproduces_the_plane_once():
    poses = [look_at([-0.15, 0.0, 1.0], [0, 0, 0]), look_at([0.15, 0.05, 1.0], [0, 0, 0])]
    maps = [plane_map(P, f"v{k}") for k, P in enumerate(poses)]
    colours = [(np.full((H, W, 3), 60 + 100 * k, np.uint8), K, P) for k, P in enumerate(poses)]
    half = 0.25  # both views see all of this square
    roi = (np.hstack([np.eye(3), np.zeros((3, 1))]), np.array([-half, -half, -1.0]))
    roi = (*roi, np.array([half, half, 1.0]))
    mesh = delaunay.delaunay_mesh(maps, colours, delaunay_p(stride_px=2, roi_margin=0.0), roi)
    assert mesh.method == "delaunay" and len(mesh.faces) > 500
    assert np.abs(mesh.vertices[:, 2]).max() < 1e-6  # on the plane
    n = meshops.face_normals(mesh.vertices, mesh.faces)
    assert np.all(n[:, 2] > 0)  # wound towards the cameras (above the plane)
    area = meshops.surface_area(mesh.vertices, mesh.faces)
    # one layer, not two: the overlap is owned by one view (gaps at the crop and seam only)
    assert 0.85 * (2 * half) ** 2 < area < 1.02 * (2 * half) ** 2
    # both views contribute, and their colours come from their images
    assert set(np.unique(mesh.vertex_colors[:, 0])) == {60, 160}


def test_delaunay_drops_triangles_across_depth_discontinuities():
    pose = look_at([0.0, 0.0, 1.0], [0, 0, 0], up=(0, 1, 0))
    dm = plane_map(pose, "v0")
    depth = dm.depth_z_m.copy()
    depth[:, W // 2 :] *= 0.7  # a step: the right half is nearer
    dm.depth_z_m = depth
    tv = delaunay.view_triangles(dm, delaunay_p(stride_px=2))
    z = (tv["vertices"] @ pose[:, :3].T + pose[:, 3])[:, 2]
    zt = z[tv["faces"]]
    assert len(tv["faces"]) > 1000
    assert np.all((zt.max(1) - zt.min(1)) / zt.mean(1) < 0.03)


def test_delaunay_without_depth_is_a_clear_error():
    dm = plane_map(look_at([0.0, 0.0, 1.0], [0, 0, 0], up=(0, 1, 0)), "v0")
    dm.depth_z_m = np.full((H, W), np.nan, np.float32)
    with pytest.raises(InputError, match="empty"):
        delaunay.delaunay_mesh([dm], (), delaunay_p())
    with pytest.raises(InputError, match="no depth maps"):
        delaunay.delaunay_mesh([], (), delaunay_p())


# ------------------------------------------------------------------------------ BPA


def test_ball_pivoting_meshes_a_sphere_outwards():
    r = 0.5
    cloud = sphere_cloud(6000, r)
    mesh = bpa_mesh(cloud, bpa_p(radii=[1.5, 3.0]), camera_model())
    assert mesh.method == "bpa" and len(mesh.faces) > 0.8 * 2 * 6000
    assert np.abs(np.linalg.norm(mesh.vertices, axis=1) - r).max() < 1e-3  # input points
    area = meshops.surface_area(mesh.vertices, mesh.faces)
    assert 0.9 < area / (4 * np.pi * r * r) < 1.01
    assert meshops.signed_volume(mesh.vertices, mesh.faces) > 0.85 * 4 / 3 * np.pi * r**3


# ------------------------------------------------------------------------------ cleaning


def _sphere_mesh(radius=1.0, resolution=30, centre=(0, 0, 0)):
    from tasks.core.o3d import import_open3d

    o3d = import_open3d()
    s = o3d.geometry.TriangleMesh.create_sphere(radius, resolution)
    return np.asarray(s.vertices) + np.asarray(centre), np.asarray(s.triangles, np.int64)


def test_cleaning_removes_a_floating_component_and_a_duplicate_face():
    V, F = _sphere_mesh()
    # a small floating triangle pair far away, and one face repeated
    Vs = np.array([[5, 5, 5], [5.01, 5, 5], [5, 5.01, 5], [5.01, 5.01, 5]])
    Fs = np.array([[0, 1, 2], [1, 3, 2]]) + len(V)
    V2 = np.vstack([V, Vs])
    F2 = np.vstack([F, Fs, F[:1]])
    C2 = np.full((len(V2), 3), 200, np.uint8)
    params = {k: M.CLEAN_PARAMS[k] for k in M.CLEAN_KEYS}
    Vc, Fc, Cc, notes = clean.clean_mesh(V2, F2, C2, params)
    assert len(Fc) == len(F) and len(Vc) == len(V)
    assert np.linalg.norm(Vc, axis=1).max() < 1.0 + 1e-9
    assert Cc is not None and Cc.shape == (len(Vc), 3) and np.all(Cc == 200)
    assert any("duplicate faces" in n for n in notes) and any("components" in n for n in notes)
    assert topology(Fc, len(Vc))["watertight"]


def test_cleaning_closes_small_holes_and_decimates_to_a_budget():
    V, F = _sphere_mesh()
    F_holed = F[3:]  # a small hole at the pole
    params = {**{k: M.CLEAN_PARAMS[k] for k in M.CLEAN_KEYS}, "target_faces": 400}
    assert topology(F_holed)["boundary_edges"] > 0
    Vc, Fc, _, _ = clean.clean_mesh(V, F_holed, None, params)
    assert len(Fc) <= 400
    Fo, _ = clean.orient_outwards(Vc, Fc)
    assert topology(Fo, len(Vc))["watertight"]
    assert meshops.signed_volume(Vc, Fo) > 0.9 * 4 / 3 * np.pi


def test_coherent_orientation_repairs_random_flips():
    V, F = _sphere_mesh(1.0, 20)
    F2, F3 = F.copy(), F.copy()
    rng = np.random.default_rng(0)
    flip = rng.random(len(F)) < 0.4
    F2[flip] = F2[flip][:, [0, 2, 1]]
    assert topology(F2)["inconsistent_edges"] > 100
    F3[:] = F[:, [0, 2, 1]]  # all inward
    for bad in (F2, F3):
        Fo, _ = clean.orient_outwards(V, bad)
        assert topology(Fo)["watertight"] and meshops.signed_volume(V, Fo) > 0
        assert not clean.inconsistent_faces(Fo, len(V)).any()
    # a Moebius strip: no winding is consistent everywhere; the faces at the clash are found
    n = 12
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = [
        (
            np.cos(a) * (1 + w * np.cos(a / 2)),
            np.sin(a) * (1 + w * np.cos(a / 2)),
            w * np.sin(a / 2),
        )
        for a in t
        for w in (-0.3, 0.3)
    ]
    Vm = np.array(ring)
    Fm = []
    for k in range(n):
        a0, a1 = 2 * k, 2 * k + 1
        b0, b1 = (2 * (k + 1), 2 * (k + 1) + 1) if k < n - 1 else (1, 0)  # the half twist
        Fm += [[a0, b0, a1], [a1, b0, b1]]
    Fo, _ = clean.orient_coherently(np.array(Fm), len(Vm))
    assert topology(Fo, len(Vm))["inconsistent_edges"] >= 1  # non-orientable
    assert 1 <= clean.inconsistent_faces(Fo, len(Vm)).sum() <= 4


def test_pymeshlab_check_passes_here_and_fails_clearly_without_opengl(monkeypatch):
    assert clean.check_pymeshlab() is not None
    import ctypes

    real = ctypes.CDLL

    def fake(name, *a, **k):
        if "OpenGL" in str(name):
            raise OSError(f"{name}: cannot open shared object file")
        return real(name, *a, **k)

    monkeypatch.setattr(ctypes, "CDLL", fake)
    with pytest.raises(InputError, match="libopengl0"):
        clean.check_pymeshlab()


# ------------------------------------------------------------------------------ errors


def test_empty_cloud_is_a_clear_error():
    empty = PointCloud()
    for fn, p in ((poisson_mesh, poisson_p()), (bpa_mesh, bpa_p())):
        with pytest.raises(InputError, match="empty"):
            fn(empty, p)
    few = PointCloud(points_xyz=np.zeros((5, 3), np.float32))
    with pytest.raises(InputError, match="at least"):
        poisson_mesh(few, poisson_p())


def test_unknown_and_bad_params_are_clear_errors():
    cloud = sphere_cloud(2000)
    with pytest.raises(KeyError, match="depht"):  # the schema knows its values
        poisson_p(depht=8)
    with pytest.raises(InputError, match="mesh.depth"):
        poisson_mesh(cloud, poisson_p(depth=30))
    with pytest.raises(InputError, match="orient_normals"):
        poisson_mesh(cloud, poisson_p(orient_normals="sideways"))
    with pytest.raises(InputError, match="trim_spacing"):
        poisson_mesh(cloud, poisson_p(trim_spacing="nearest"))


def test_local_spacing_follows_the_density_and_local_trimming_keeps_sparse_parts():
    # a plane: a fine grid (1 mm) on x < 0, a coarse one (4 mm) on x > 0
    fine = np.stack(np.meshgrid(np.arange(-0.2, 0.0, 0.001), np.arange(0, 0.1, 0.001)), -1)
    coarse = np.stack(np.meshgrid(np.arange(0.002, 0.2, 0.004), np.arange(0, 0.1, 0.004)), -1)
    xy = np.concatenate([fine.reshape(-1, 2), coarse.reshape(-1, 2)])
    P = np.hstack([xy, np.zeros((len(xy), 1))])
    s = meshops.local_spacing(P, 8)
    inner = np.abs(P[:, 0]) > 0.02
    assert np.allclose(s[inner & (P[:, 0] < 0)], 0.001, rtol=0.05)
    assert np.allclose(s[inner & (P[:, 0] > 0)], 0.004, rtol=0.05)
    # a surface point 7 mm beside the coarse part: farther than 3 global (median 1 mm)
    # spacings, within 3 local (4 mm) ones
    V = np.array([[0.1, 0.05, 0.007], [-0.1, 0.05, 0.007]])
    from scipy.spatial import cKDTree

    d, i = cKDTree(P).query(V)
    g = meshops.median_spacing(P)
    assert g == pytest.approx(0.001, rel=0.05)
    unit = np.maximum(g, s[i])
    assert (d > 3 * g).all() and d[0] < 3 * unit[0] and d[1] > 3 * unit[1]


# ------------------------------------------------------------------------------ outputs


def test_metrics_of_a_closed_mesh_without_ground_truth():
    V, F = _sphere_mesh(0.5, 20)
    mesh = TriangleMesh(vertices=V, faces=F.astype(np.int32), units="m")
    m = quality.mesh_metrics(mesh)
    assert m["mesh.faces"] == len(F) and m["mesh.vertices"] == len(V)
    assert m["mesh.watertight"] == 1 and m["mesh.components"] == 1
    assert "mesh.seconds" not in m  # times are the run's (run.json), not the cached metrics'
    assert abs(m["mesh.area_m2"] / (4 * np.pi * 0.25) - 1) < 0.02


def test_render_shows_the_mesh_with_its_colours():
    V, F = _sphere_mesh(0.5, 20)
    C = np.tile(np.array([[200, 50, 50]], np.uint8), (len(V), 1))
    pose = look_at([0, -3, 0], [0, 0, 0])
    Kr = intrinsics(200.0, 200.0, 79.5, 59.5)
    img = pictures.render_mesh(V, F, C, Kr, pose, 160, 120)
    assert img.shape == (120, 160, 3)
    centre = img[60, 80].astype(int)
    assert centre[0] > 150 and centre[1] < 60  # lit red at the centre (facing the light)
    assert tuple(img[0, 0]) == (40, 40, 40)  # background
    assert img[60, 80, 0] > img[60, 80 + 30, 0]  # darker towards the limb (Lambert)


def test_mesh_ply_round_trip(tmp_path):
    from tasks.core.o3d import import_open3d

    V, F = _sphere_mesh(0.5, 10)
    mesh = TriangleMesh(
        vertices=V,
        faces=F.astype(np.int32),
        vertex_normals=meshops.vertex_normals(V, F),
        vertex_colors=np.full((len(V), 3), 7, np.uint8),
        units="m",
        method="poisson",
    )
    out = exports.export_mesh(mesh, tmp_path)
    assert out == {"mesh": "mesh.ply"}
    o3d = import_open3d()
    back = o3d.io.read_triangle_mesh(str(tmp_path / "mesh.ply"))
    assert np.allclose(np.asarray(back.vertices), V, atol=1e-6)
    assert np.array_equal(np.asarray(back.triangles), F)
    assert np.allclose(np.asarray(back.vertex_colors), 7 / 255)


def test_every_value_is_read_by_a_task_of_its_option():
    """Each option's schema values are exactly what its tasks declare (none is inert)."""
    tasks = (M.metrics_task, M.views_task)
    for schema, build in (
        (M.PoissonMeshConfig, M.poisson_task),
        (M.DelaunayMeshConfig, M.delaunay_task),
        (M.BpaMeshConfig, M.bpa_task),
    ):
        values = {f.name for f in dataclasses.fields(schema)} - {"impl"}
        reads = set().union(*(taskdef(t).reads for t in (build, *tasks)))
        assert reads == values and schema.__inert__ == ()
    assert taskdef(M.poisson_task).name == "mesh.poisson" and taskdef(M.metrics_task).version == "2"


# End to end on the built-in scene: tests/test_e2e_full.py


# ------------------------------------------------------------------------------ planners


_node = stand_in("test.node")


def _graph(cfg: dict, configured=()):
    """A graph planning the mesh stage with ``cfg``, the stages ``configured`` named in its
    config (their outputs are set by the test) and a node maker for upstream results."""
    config = {
        "mesh": {"impl": "x:y", **cfg},
        **{s: {"impl": f"tasks.{s}:plan"} for s in configured},
    }
    g = GraphBuilder(config=config)
    g._current_stage = "mesh"
    return g, lambda name: g.task(_node, params={"id": name}, view=name)


def _upstream(n) -> dict:
    return {
        "sfm": SfmOutput(features={}, matches=n("matches"), model=n("model"), metrics=n("sfm")),
        "views": ViewsOutput(selection=n("selection")),
        "ingest": IngestOutput(images={v: n(f"image {v}") for v in "abc"}, meta=n("meta")),
    }


def test_poisson_plan_meshes_the_fused_cloud_with_its_declared_values():
    cfg = poisson_p()
    g, n = _graph(cfg, configured=("fuse", "sfm", "views"))
    g._outputs = {**_upstream(n), "fuse": FuseOutput(cloud=n("cloud"))}
    out = M.plan_poisson(cfg, g)
    assert isinstance(out, MeshOutput) and out.mesh.name == "mesh.poisson"
    assert out.mesh.inputs == {
        "cloud": g.stage("fuse").cloud,
        "model": g.stage("sfm").model,
        "selection": g.stage("views").selection,
    }
    assert set(out.mesh.params) == set(M.POISSON_KEYS)  # config values only, no planner copy
    assert set(out.metrics.params) == set(M.EVAL_KEYS)
    assert out.metrics.inputs["meta"] is g.stage("ingest").meta
    assert set(out.views.params) == set(M.RENDER_KEYS)
    # without pictures no mesh.views task; a fuse stage without a cloud is a clear plan error
    g, n = _graph({**cfg, "render_views": 0}, configured=("fuse", "sfm", "views"))
    g._outputs = {**_upstream(n), "fuse": FuseOutput(cloud=n("cloud"))}
    assert M.plan_poisson({**cfg, "render_views": 0}, g).views is None
    g._outputs["fuse"] = FuseOutput(surface=n("surface"))
    with pytest.raises(PlanError, match="makes none"):
        M.plan_bpa(bpa_p(), g)


def test_delaunay_plan_takes_the_depth_maps_by_view_and_their_images():
    cfg = delaunay_p()
    g, n = _graph(cfg, configured=("densify", "sfm"))
    maps = {"a": n("depth a"), "c": n("depth c")}
    g._outputs = {**_upstream(n), "densify": DensifyOutput(selection=n("sel"), depth_maps=maps)}
    out = M.plan_delaunay(cfg, g)
    mesh = out.mesh
    assert mesh.inputs["depth_maps"] == [maps["a"], maps["c"]]
    images = g.stage("ingest").images
    assert mesh.inputs["images"] == [images["a"], images["c"]]
    assert mesh.inputs["selection"] is g.stage("densify").selection  # no views stage
    assert set(mesh.params) == set(M.DELAUNAY_KEYS)
    # the depth-camera frames, by source
    cfg = delaunay_p(source="depth_camera")
    g, n = _graph(cfg, configured=("depth_camera", "sfm"))
    frames = {"b": n("frame b")}
    dc = DepthCameraOutput(
        filtered={}, registrations={}, scale=n("scale"), frames=frames, metric=False
    )
    g._outputs = {**_upstream(n), "depth_camera": dc}
    assert M.plan_delaunay(cfg, g).mesh.inputs["depth_maps"] == [frames["b"]]
    with pytest.raises(PlanError, match="mesh.source"):
        M.plan_delaunay(delaunay_p(source="lidar"), g)
