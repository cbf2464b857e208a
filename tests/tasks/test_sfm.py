"""Tests of tasks.sparse.sfm: readers, writers, metrics, and SfM on ../shared/data.

Fast by default; the real-data runs are marked ``slow`` (and ``data``) and print their
numbers (run with ``-s`` to see them).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from pipeline.graph import GraphBuilder
from pipeline.taskdef import Params, defaults
from tasks.core.artifacts import (
    DatasetMeta,
    ImageArtifact,
    InputError,
    SparseModel,
)
from tasks.core.geometry import camera_center, compose, intrinsics, look_at, project
from tasks.io import colmap_text as ct
from tasks.io.ply import read_ply
from tasks.sparse import sfm
from tasks.sparse.ingest import IngestConfig

SFM = defaults(sfm.ColmapSfmConfig)  # every sfm value, as a run passes them


def only(keys, **overrides) -> Params:
    """The params of one task: exactly the values it declares (reading another one fails)."""
    values = {**SFM, **overrides}
    return Params({k: values[k] for k in keys}, "test")


DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
TEMPLE = DATA / "temple_ring"

log = logging.getLogger(__name__)


def _rot(axis, deg):
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    R, _ = cv2.Rodrigues(axis * np.radians(deg))
    return R


def load_image(path: Path) -> ImageArtifact:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert bgr is not None, path
    return ImageArtifact(
        name=path.stem, source="file", ok=True, rgb=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    )


def ring_poses(n: int, radius: float = 2.0, height: float = 0.5) -> np.ndarray:
    poses = []
    for k in range(n):
        a = 2 * np.pi * k / n
        poses.append(look_at([radius * np.cos(a), radius * np.sin(a), height], [0, 0, 0]))
    return np.stack(poses)


def meta_for(names, size, K=None, poses=None, fixed=False, metric=False, extent=None):
    n = len(names)
    return DatasetMeta(
        names=list(names),
        width=[size[0]] * n,
        height=[size[1]] * n,
        camera_group=["cam"] * n,
        K=np.full((n, 3, 3), np.nan) if K is None else np.asarray(K, np.float64),
        cam_from_world=np.full((n, 3, 4), np.nan) if poses is None else np.asarray(poses),
        calibration_fixed=fixed,
        poses_known=poses is not None,
        metric=metric,
        scene_extent_m=extent,
    )


def temple_meta(names, *, with_k=True, fixed=True):
    par = ct.read_middlebury_par(TEMPLE / "templeR_par.txt")
    K = np.stack([par[n][0] for n in names]) if with_k else None
    poses = np.stack([par[n][1] for n in names])
    return meta_for(names, (640, 480), K=K, poses=poses, fixed=fixed and with_k, metric=True)


needs_data = pytest.mark.skipif(not TEMPLE.is_dir(), reason="needs ../shared/data/temple_ring")


# ------------------------------------------------------------------------------------------
# Readers
# ------------------------------------------------------------------------------------------


def test_read_middlebury_par(tmp_path):
    R = _rot([0.2, 1.0, -0.3], 30)
    t = np.array([0.1, -0.2, 0.5])
    K = intrinsics(1520.4, 1525.9, 302.32, 246.87)
    row = " ".join(f"{v:.17g}" for v in [*K.ravel(), *R.ravel(), *t])
    path = tmp_path / "x_par.txt"
    path.write_text(f"2\nimg0001.png {row}\nimg0002.png {row}\n")
    cams = ct.read_middlebury_par(path)
    assert sorted(cams) == ["img0001", "img0002"]
    K1, pose1 = cams["img0001"]
    np.testing.assert_allclose(K1, K)
    np.testing.assert_allclose(pose1, compose(R, t))


@pytest.mark.parametrize(
    "file, text, problem",
    [
        ("bad_par.txt", "2\nimg.png 1 2 3\n", "22 fields"),
        ("bad_par.txt", "1\nimg.png " + " ".join(["1"] * 20) + " x\n", "not a number"),
        ("bad_par.txt", "3\nimg.png 1 0 0 0 1 0 0 0 1 1 0 0 0 1 0 0 0 1 0 0 0\n", "header says 3"),
        ("bad_par.txt", "1\nimg.png 1 0 0 0 1 0 0 0 1 1 0 0 0 2 0 0 0 1 0 0 0\n", "not a rotation"),
        ("bad_par.txt", "one\n", "image count"),
        ("K_bad.txt", "1 0 0\n0 1 0\n", "3 rows"),
        ("K_bad.txt", "1 0 0\n0 1 0\n0 5 1\n", "not an intrinsics"),
        ("K_bad.txt", "1 0 a\n0 1 0\n0 0 1\n", "not a number"),
    ],
)
def test_malformed_calibration_files_are_named(tmp_path, file, text, problem):
    """Middlebury *_par.txt and K.txt: the error names the file and the problem."""
    path = tmp_path / file
    path.write_text(text)
    reader = ct.read_middlebury_par if file.endswith("_par.txt") else ct.read_k_txt
    with pytest.raises(InputError, match=problem) as e:
        reader(path)
    assert file in str(e.value)


def test_read_k_txt_crlf(tmp_path):
    path = tmp_path / "K.txt"
    path.write_bytes(b"2905.88 0 1416 \r\n0 2905.88 1064\r\n0 0 1")  # as Sceaux's K.txt
    np.testing.assert_allclose(ct.read_k_txt(path), intrinsics(2905.88, 2905.88, 1416, 1064))


def test_read_colmap_text_model_malformed(tmp_path):
    (tmp_path / "cameras.txt").write_text("# comment\n1 PINHOLE 640 480 500 500 320\n")
    (tmp_path / "images.txt").write_text("")
    with pytest.raises(InputError, match="needs 4 parameters") as e:
        ct.read_colmap_text_model(tmp_path)
    assert "cameras.txt" in str(e.value)
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 640 480 500 500 320 240\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 7 a.png\n\n")
    with pytest.raises(InputError, match="camera 7 not in") as e:
        ct.read_colmap_text_model(tmp_path)
    assert "images.txt" in str(e.value)
    with pytest.raises(InputError, match="cannot read"):
        ct.read_colmap_text_model(tmp_path / "missing")


# ------------------------------------------------------------------------------------------
# Writers
# ------------------------------------------------------------------------------------------


def _synthetic_model(n_views=4, n_points=30, seed=0) -> SparseModel:
    rng = np.random.default_rng(seed)
    K = intrinsics(500.0, 510.0, 319.5, 239.5)
    poses = ring_poses(n_views)
    pts = rng.uniform(-0.5, 0.5, (n_points, 3))
    ov, op, ouv = [], [], []
    for v in range(n_views):
        uv, _ = project(K, poses[v], pts)
        ov += [v] * n_points
        op += list(range(n_points))
        ouv.append(uv)
    registered = np.ones(n_views, bool)
    registered[-1] = False
    cam = poses.copy()
    cam[-1] = np.nan
    obs_view = np.array(ov, np.int32)
    keep = obs_view != n_views - 1
    return SparseModel(
        names=[f"v{k}" for k in range(n_views)],
        width=[640] * n_views,
        height=[480] * n_views,
        registered=registered,
        K=np.repeat(K[None], n_views, 0),
        dist=np.zeros((n_views, 4)),
        cam_from_world=cam,
        points_xyz=pts,
        points_rgb=rng.integers(0, 255, (n_points, 3), dtype=np.uint8),
        points_error_px=np.zeros(n_points),
        obs_view=obs_view[keep],
        obs_point=np.array(op, np.int32)[keep],
        obs_uv=np.concatenate(ouv)[keep],
    )


def test_colmap_text_round_trip(tmp_path):
    model = _synthetic_model()
    ct.write_colmap_text(model, tmp_path / "sparse")
    back = ct.read_colmap_text_model(tmp_path / "sparse")
    assert sorted(back) == ["v0", "v1", "v2"]  # the unregistered view is not written
    for i, name in enumerate(model.names[:3]):
        K, pose, w, h = back[name]
        np.testing.assert_allclose(K, model.K[i], atol=1e-9)
        np.testing.assert_allclose(pose, model.cam_from_world[i], atol=1e-9)
        assert (w, h) == (640, 480)
    # COLMAP's files hold COLMAP's principal point: ours + 0.5.
    line = [
        s for s in (tmp_path / "sparse" / "cameras.txt").read_text().splitlines() if s[0] != "#"
    ]
    assert line[0].split()[1] == "PINHOLE"
    np.testing.assert_allclose([float(x) for x in line[0].split()[4:]], [500, 510, 320, 240])
    # pycolmap reads the files back; its observations are ours + 0.5, reprojection error ~0.
    rec = pycolmap.Reconstruction()
    rec.read_text(str(tmp_path / "sparse"))
    assert rec.num_reg_images() == 3 and rec.num_points3D() == 30
    assert rec.compute_mean_reprojection_error() < 1e-6
    img = rec.find_image_with_name("v0")
    np.testing.assert_allclose(img.points2D[0].xy, model.obs_uv[0] + 0.5, atol=1e-9)


def test_export_writes_the_sparse_ply(tmp_path):
    """sparse.ply: binary little-endian float x, y, z and uchar colours (tasks.io.ply)."""
    model = _synthetic_model(n_points=2)
    xyz = np.array([[0.0, 1.0, 2.0], [-1.5, 2.5, 1e3]])
    rgb = np.array([[255, 0, 10], [1, 2, 3]], np.uint8)
    model.points_xyz, model.points_rgb = xyz, rgb
    exports = sfm.export_model(model, tmp_path)
    path = tmp_path / exports["sparse_ply"]
    assert read_ply(path)["colors"].tolist() == rgb.tolist()
    raw = path.read_bytes()
    head, body = raw.split(b"end_header\n")
    assert b"binary_little_endian" in head and b"element vertex 2" in head
    rec = np.frombuffer(
        body,
        dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")],
    )
    np.testing.assert_allclose(np.stack([rec["x"], rec["y"], rec["z"]], 1), xyz)
    np.testing.assert_array_equal(np.stack([rec["r"], rec["g"], rec["b"]], 1), rgb)


# ------------------------------------------------------------------------------------------
# Metrics
# ------------------------------------------------------------------------------------------


def test_sfm_metrics_similarity_recovered():
    rng = np.random.default_rng(1)
    n = 10
    gt = ring_poses(n)
    s0, R0, t0 = 3.7, _rot([1, 2, 3], 40), np.array([5.0, -2.0, 1.0])  # x_est = s0 R0 x_gt + t0
    est = []
    for P in gt:
        R_est = P[:, :3] @ R0.T @ _rot(rng.normal(size=3), 0.05)  # 0.05 deg rotation noise
        c_est = s0 * R0 @ camera_center(P) + t0 + rng.normal(scale=1e-4 * s0, size=3)
        est.append(compose(R_est, -R_est @ c_est))
    est = np.stack(est)
    est[3] = np.nan  # one unregistered view
    registered = np.ones(n, bool)
    registered[3] = False
    model = SparseModel(
        names=[f"v{k}" for k in range(n)],
        width=[640] * n,
        height=[480] * n,
        registered=registered,
        cam_from_world=est,
        mean_reprojection_error_px=0.5,
    )
    m = sfm.sfm_metrics(model, meta_for(model.names, (640, 480), poses=gt)).values
    assert m["sfm.registered_views"] == 9 and m["sfm.total_views"] == 10
    assert m["sfm.scale"] == pytest.approx(1 / s0, rel=1e-3)
    assert m["sfm.camera_center_rmse_m"] < 5e-4
    assert m["sfm.extent_from_cameras"] == 1
    c = camera_center(gt)
    assert m["sfm.extent_m"] == pytest.approx(np.linalg.norm(c.max(0) - c.min(0)))
    assert m["sfm.camera_center_rmse_rel"] == pytest.approx(
        m["sfm.camera_center_rmse_m"] / m["sfm.extent_m"]
    )
    assert m["sfm.rotation_error_deg"] < 0.1 and m["sfm.rotation_error_max_deg"] < 0.1
    # A given scene extent is used as is.
    m2 = sfm.sfm_metrics(model, meta_for(model.names, (640, 480), poses=gt, extent=10.0)).values
    assert m2["sfm.extent_m"] == 10.0 and m2["sfm.extent_from_cameras"] == 0
    # Exactly transformed poses give zero error.
    exact = []
    for P in gt:
        R_est = P[:, :3] @ R0.T
        exact.append(compose(R_est, -R_est @ (s0 * R0 @ camera_center(P) + t0)))
    model.cam_from_world = np.stack(exact)
    model.registered[:] = True
    m3 = sfm.sfm_metrics(model, meta_for(model.names, (640, 480), poses=gt)).values
    assert m3["sfm.camera_center_rmse_m"] < 1e-9 and m3["sfm.rotation_error_max_deg"] < 1e-6


def test_sfm_metrics_without_poses():
    model = SparseModel(names=["a", "b"], width=[1, 1], height=[1, 1], registered=np.ones(2, bool))
    m = sfm.sfm_metrics(model, meta_for(["a", "b"], (1, 1))).values
    assert m["sfm.registered_views"] == 2 and "sfm.rotation_error_deg" not in m


# ------------------------------------------------------------------------------------------
# Extraction, pairs, errors
# ------------------------------------------------------------------------------------------


def _texture(w, h, seed=0):
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (h // 8, w // 8, 3), dtype=np.uint8)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(img, (0, 0), 1.5)


def test_extract_features_matches_colmap_database_route(tmp_path):
    rgb = _texture(900, 600)
    image = ImageArtifact(name="tex", source="file", ok=True, rgb=rgb)
    params = only(sfm.EXTRACT_KEYS, max_image_size=450, max_num_features=2000)
    f = sfm.extract_features(image, None, params)
    assert (f.width, f.height, f.extraction_width, f.extraction_height) == (900, 600, 450, 300)
    assert f.keypoints.dtype == np.float32 and f.keypoints.shape[1] == 6
    assert f.descriptors.dtype == np.uint8 and f.descriptors.shape == (len(f.keypoints), 128)
    assert len(f.keypoints) > 100
    assert f.keypoints[:, 0].max() > 450  # scaled back to full resolution
    # Same as pycolmap.extract_features on a one-image database (bit for bit).
    (tmp_path / "img").mkdir()
    cv2.imwrite(str(tmp_path / "img" / "tex.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    opts = sfm._extraction_options(params)
    pycolmap.extract_features(
        str(tmp_path / "db.db"),
        str(tmp_path / "img"),
        extraction_options=opts,
        device=pycolmap.Device.cpu,
    )
    with pycolmap.Database.open(str(tmp_path / "db.db")) as db:
        iid = db.read_all_images()[0].image_id
        np.testing.assert_array_equal(db.read_keypoints(iid), f.keypoints)
        np.testing.assert_array_equal(db.read_descriptors(iid).data, f.descriptors)


def test_extract_features_rejects_bad_image():
    bad = ImageArtifact(name="x", source="file", ok=False, problem="truncated file")
    with pytest.raises(InputError, match="truncated file"):
        sfm.extract_features(bad, None, only(sfm.EXTRACT_KEYS))
    # a misspelt value fails (the schema knows every value) ...
    with pytest.raises(KeyError, match="max_image_sise"):
        defaults(sfm.ColmapSfmConfig, max_image_sise=3)
    # ... and a missing one is an error, not its default
    good = ImageArtifact(name="y", source="file", ok=True, rgb=_texture(64, 48))
    with pytest.raises(KeyError, match="max_image_size"):
        sfm.extract_features(good, None, {})


def test_image_pairs():
    def pairs(n, **kw):
        return sfm.image_pairs(n, only(sfm.MATCH_KEYS, **kw))

    assert pairs(4) == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    seq = pairs(10, method="sequential", overlap=2, quadratic_overlap=False)
    assert seq == sorted({(i, i + s) for i in range(10) for s in (1, 2) if i + s < 10})
    quad = pairs(20, method="sequential", overlap=4)
    assert (0, 8) in quad and (0, 5) not in quad and (0, 4) in quad
    ring = pairs(6, method="sequential", overlap=1, loop=True, quadratic_overlap=False)
    assert (0, 5) in ring and len(ring) == 6
    with pytest.raises(ValueError, match="method"):
        pairs(3, method="vocab")


def test_spatial_pairs_join_each_known_camera_to_its_nearest():
    """A 5 x 5 grid of known cameras 4 cm apart, in any list order, 4 neighbours each: the 40
    pairs one grid step apart, and for the border views, whose 4 nearest reach farther, the
    diagonals and two-step pairs: nothing farther than 2 steps, no view in fewer than 4."""
    rc = [(r, c) for r in range(5) for c in range(5)]
    order = np.random.default_rng(3).permutation(25)
    centres = np.array([[0.04 * rc[k][1], 0.04 * rc[k][0], 0.0] for k in order])
    params = only(sfm.MATCH_KEYS, method="spatial", spatial_neighbors=4)
    pairs = sfm.image_pairs(25, params, centres=centres)
    steps = [float(np.linalg.norm(centres[i] - centres[j])) / 0.04 for i, j in pairs]
    assert sum(abs(s - 1) < 1e-9 for s in steps) == 40 and max(steps) <= 2 + 1e-9
    assert min(np.bincount(np.ravel(pairs), minlength=25)) >= 4 and len(pairs) <= 100
    assert len(sfm.image_pairs(25, {**params, "spatial_neighbors": 100}, centres=centres)) == 300
    with pytest.raises(ValueError, match="known camera centres"):
        sfm.image_pairs(25, params)


def ring_features(n: int, order=None, per_landmark: int = 8, seed: int = 0) -> list:
    """Features of n views on a ring: view i sees landmarks i-2 .. i+2 (mod n), each landmark
    ``per_landmark`` SIFT-like descriptors (uint8), with a little noise per view.  Ring
    neighbours at distance 1 share 4 landmarks, at 2 share 3, ..., at 5 or more none.
    ``order``: the list position of each ring view (unordered photos)."""
    rng = np.random.default_rng(seed)
    landmarks = np.clip(rng.normal(40, 30, (n, per_landmark, 128)), 0, 255)
    feats = [None] * n
    for i in range(n):
        seen = landmarks[[(i + d) % n for d in range(-2, 3)]].reshape(-1, 128)
        desc = np.clip(seen + rng.normal(0, 2, seen.shape), 0, 255).astype(np.uint8)
        k = i if order is None else order[i]
        feats[k] = sfm.Features(
            name=f"v{k:03d}",
            width=64,
            height=48,
            keypoints=np.zeros((len(desc), 6), np.float32),
            descriptors=desc,
        )
    return feats


def ring_distance(pair, n: int, order=None) -> int:
    """Ring distance of a pair of list positions (``order``: list position of each ring view)."""
    ring = dict(enumerate(range(n))) if order is None else {int(k): i for i, k in enumerate(order)}
    d = abs(ring[pair[0]] - ring[pair[1]])
    return min(d, n - d)


def ring_pairs(n: int, distances, order=None) -> set:
    pos = list(range(n)) if order is None else [int(k) for k in order]
    return {tuple(sorted((pos[i], pos[(i + d) % n]))) for i in range(n) for d in distances}


def test_auto_matching_is_exhaustive_up_to_the_threshold_and_retrieval_above():
    assert SFM["method"] == "auto" and SFM["exhaustive_max_views"] == 50
    # today's data sets stay exhaustive: Sceaux 11, the built-in scene 24, the temple 47
    for n in (3, 11, 24, 47, 50):
        assert sfm.resolve_method(n, only(sfm.MATCH_KEYS)) == "exhaustive"
        assert len(sfm.image_pairs(n, only(sfm.MATCH_KEYS))) == n * (n - 1) // 2
    assert sfm.resolve_method(51, only(sfm.MATCH_KEYS)) == "retrieval"
    assert sfm.resolve_method(9, only(sfm.MATCH_KEYS, exhaustive_max_views=8)) == "retrieval"
    for m in ("exhaustive", "sequential", "retrieval"):
        assert sfm.resolve_method(500, only(sfm.MATCH_KEYS, method=m)) == m
    with pytest.raises(ValueError, match="method"):
        sfm.resolve_method(3, only(sfm.MATCH_KEYS, method="vocab"))


def test_auto_pair_count_is_quadratic_up_to_the_threshold_then_linear():
    """Threshold 30, 4 neighbours: n (n - 1) / 2 pairs up to 30 views; above, each view with
    its ring neighbours and nothing farther than ring distance 3 (views 5 apart share
    nothing), 2 n to 2.2 n pairs: doubling the views doubles the pairs.  (A vocabulary of half
    as many words as the test's 8 n distinct descriptors: with more words than distinct
    descriptors, the copies of one descriptor would fall on different words.)"""
    counts = {}
    for n in (20, 30, 31, 60, 120):
        params = only(
            sfm.MATCH_KEYS, exhaustive_max_views=30, retrieval_neighbors=4, retrieval_words=4 * n
        )
        pairs = sfm.image_pairs(n, params, ring_features(n))
        counts[n] = len(pairs)
        if n <= 30:
            assert counts[n] == n * (n - 1) // 2
            continue
        assert ring_pairs(n, (1,)) <= set(pairs)
        assert max(ring_distance(q, n) for q in pairs) <= 3
        assert 2 * n <= counts[n] <= 2.2 * n <= 4 * n
    assert counts[20] == 190 and counts[30] == 435
    assert 1.9 < counts[120] / counts[60] < 2.1
    with pytest.raises(ValueError, match="features"):
        sfm.image_pairs(40, only(sfm.MATCH_KEYS, exhaustive_max_views=30))  # no descriptors


def test_retrieval_pairs_find_each_views_neighbours_in_any_order():
    """The coarse pass does not rely on the view order: the ring's views listed in a random
    order still get their ring neighbours and no stranger (sequential matching would pair
    strangers)."""
    n = 40
    order = np.random.default_rng(3).permutation(n)
    feats = ring_features(n, order=order)
    for k in (2, 4):
        pairs = sfm.retrieval_pairs(feats, k, 160, seed=0)
        assert ring_pairs(n, (1,), order) <= set(pairs)
        assert max(ring_distance(q, n, order) for q in pairs) <= (2 if k == 2 else 3)
        assert len(pairs) <= n * k
    # the similarity falls with the shared landmarks (ring distance 1, 2, 3, 4); views that
    # share none are similar only by chance (words merged by the quantisation), well below
    sim = sfm.view_similarity(feats, 160, seed=0)
    a, b = order[0], order
    assert sim[a, b[1]] > sim[a, b[2]] > sim[a, b[3]] > sim[a, b[4]]
    assert sim[a, b[4]] > 2 * max(sim[a, b[d]] for d in range(5, 21))
    assert sim[a, a] == 0
    # a view without descriptors is paired with none; the others keep their neighbours
    gone = int(order[7])
    feats[gone] = sfm.Features(name=feats[gone].name, width=64, height=48)
    pairs = sfm.retrieval_pairs(feats, 4, 160, seed=0)
    assert not [q for q in pairs if gone in q]
    assert {q for q in ring_pairs(n, (1,), order) if gone not in q} <= set(pairs)


def test_map_task_with_fewer_than_three_registered_views_stops_the_run():
    """Three views without a verified match: the mapper finds no model, and sfm.map stops
    the run saying how many registered of how many and what to do (not exit 0 with an
    empty model)."""
    names = ["a", "b", "c"]
    feats = [sfm.Features(name=n, width=64, height=48) for n in names]
    images = [ImageArtifact(name=n, source="file", ok=True, rgb=_texture(64, 48)) for n in names]
    with pytest.raises(
        InputError,
        match=r"^sfm: only 0 of 3 views registered, at least 3 are needed to go on \(0 view "
        r"pairs with 15 or more verified matches; incremental mapping found no model",
    ) as err:
        sfm._map_task(
            only(sfm.MAP_KEYS), feats, sfm.Matches(names=names), meta_for(names, (64, 48)), images
        )
    assert "sfm.init_min_num_inliers=100" in str(err.value)  # the advice quotes the values
    # A model of 2 of 5 views (a pair of 40 verified matches) is no reconstruction either.
    model = SparseModel(
        names=list("vwxyz"),
        width=[64] * 5,
        height=[48] * 5,
        registered=np.array([True, True, False, False, False]),
        notes=["views left out of the model (3): x, y, z"],
    )
    matches = sfm.Matches(
        names=list("vwxyz"),
        pair_ids=np.array([[0, 1]], np.int32),
        offsets=np.array([0, 40], np.int64),
        inliers=np.zeros((40, 2), np.uint32),
    )
    with pytest.raises(InputError, match=r"only 2 of 5 views registered.*x, y, z\)\. The photos"):
        sfm.require_registered_views(model, matches, only(sfm.MAP_KEYS))
    model.registered[2] = True
    sfm.require_registered_views(model, matches, only(sfm.MAP_KEYS))  # 3 of 5: goes on


def test_triangulate_needs_poses():
    f = sfm.Features(name="a", width=10, height=10)
    with pytest.raises(InputError, match="known poses"):
        sfm.triangulate_known_poses(
            [f], sfm.Matches(names=["a"]), meta_for(["a"], (10, 10)), only(sfm.TRIANGULATE_KEYS)
        )


# ------------------------------------------------------------------------------------------
# Stage wiring: what each task reads, per-view tasks, keys
# ------------------------------------------------------------------------------------------


def test_every_value_is_read_by_a_task_and_the_log_level_by_none():
    keys = [*sfm.EXTRACT_KEYS, *sfm.MATCH_KEYS, *sfm.MAP_KEYS]
    assert set(keys) == set(sfm.DEFAULT_PARAMS) == set(SFM)
    assert not set(sfm.EXTRACT_KEYS) & set(sfm.MATCH_KEYS) & set(sfm.MAP_KEYS)
    assert set(sfm.TRIANGULATE_KEYS) == set(sfm.MAP_KEYS) - {"refine_intrinsics", "given_poses"}
    assert sfm.KnownPosesSfmConfig.__inert__ == ("refine_intrinsics", "given_poses")
    assert "colmap_log_level" not in SFM  # verbosity is no config value, in no key
    assert sfm._colmap_log_level() == 1  # WARNING unless the logger is at DEBUG


def _sfm_graph(option="colmap", **sfm_values):
    from tasks.datasets import indoor

    scene = indoor.resolve_params({"n_views": 3, "width": 64, "height": 48, "texture_size": 16})
    config = {
        "dataset": {"impl": "tasks.datasets.indoor:plan_indoor", **scene},
        "ingest": {
            "impl": "tasks.sparse.ingest:plan_ingest",
            **defaults(IngestConfig, min_images=3),
        },
        "sfm": {"impl": f"tasks.sparse.sfm:plan_{option}", **SFM, **sfm_values},
    }
    g = GraphBuilder(config=config)
    return g.stage("sfm")


def test_plan_one_extract_per_view_and_declared_reads():
    out = _sfm_graph()
    assert list(out.features) == ["view_000", "view_001", "view_002"]
    f = out.features["view_001"]
    assert f.label == "sfm.extract[view_001]" and f.view == "view_001"
    assert f.reads == tuple(f"sfm.{k}" for k in sfm.EXTRACT_KEYS)
    assert out.matches.reads == tuple(f"sfm.{k}" for k in sfm.MATCH_KEYS)
    assert out.model.label == "sfm.map" and out.model.name == "sfm.map"
    assert out.model.inputs["features"] == list(out.features.values())
    # a matching value re-matches but does not re-extract; a mapping value only re-maps
    ratio = _sfm_graph(max_ratio=0.7)
    assert [n.key for n in ratio.features.values()] == [n.key for n in out.features.values()]
    assert ratio.matches.key != out.matches.key
    mapping = _sfm_graph(init_min_tri_angle=8.0)
    assert mapping.matches.key == out.matches.key and mapping.model.key != out.model.key
    known = _sfm_graph("known_poses")
    assert known.model.name == "sfm.triangulate" and known.model.label == "sfm.map"
    assert _sfm_graph("known_poses", refine_intrinsics=True).model.key == known.model.key


# ------------------------------------------------------------------------------------------
# Real data: a quick pipeline on 6 temple views (a few seconds), then the slow runs
# ------------------------------------------------------------------------------------------

TEMPLE_SUBSET = [f"templeR{k:04d}" for k in range(13, 25)]  # 12 views, a gap-free arc


def _extract_all(images, **overrides):
    return [sfm.extract_features(im, None, only(sfm.EXTRACT_KEYS, **overrides)) for im in images]


def _match(feats, K, **overrides):
    return sfm.match_features(feats, only(sfm.MATCH_KEYS, **overrides), K)


MAP = only(sfm.MAP_KEYS)


@needs_data
@pytest.mark.data
def test_temple_quick_pipeline():
    names = TEMPLE_SUBSET[:6]
    images = [load_image(TEMPLE / f"{n}.png") for n in names]
    feats = _extract_all(images)
    lines: list[str] = []
    matches = sfm.match_features(feats, only(sfm.MATCH_KEYS), None, progress=lines.append)
    assert lines[-1] == "matching 15/15 pairs"
    assert (
        matches.pair_ids.dtype == np.int32
        and (matches.pair_ids[:, 0] < matches.pair_ids[:, 1]).all()
    )
    assert matches.offsets[-1] == len(matches.inliers)
    assert (matches.config[np.diff(matches.offsets) > 0] == 3).all()  # UNCALIBRATED: no K
    # Inlier matches index real keypoints and satisfy their fundamental matrix.
    p = int(np.argmax(np.diff(matches.offsets)))
    i, j = matches.pair_ids[p]
    m = matches.pair(p)
    x1 = np.hstack([feats[i].keypoints[m[:, 0], :2], np.ones((len(m), 1))])
    x2 = np.hstack([feats[j].keypoints[m[:, 1], :2], np.ones((len(m), 1))])
    Fx1 = x1 @ matches.F[p].T
    d = np.abs(np.sum(x2 * Fx1, 1)) / np.linalg.norm(Fx1[:, :2], axis=1)
    assert np.median(d) < 1.0
    meta = temple_meta(names, with_k=False)
    model = sfm.map_incremental(feats, matches, meta, MAP, images=images, progress=lines.append)
    assert model.registered.all(), model.notes
    assert model.mean_reprojection_error_px < 1.0
    assert model.points_rgb.any()
    # obs_uv are in our convention: re-projection with our K reproduces them.
    k = model.obs_view == 0
    uv, _ = project(model.K[0], model.cam_from_world[0], model.points_xyz[model.obs_point[k]])
    assert np.median(np.linalg.norm(uv - model.obs_uv[k], axis=1)) < 1.0
    # Two camera groups: a known K held fixed for the first, a refined guess for the second.
    mixed = temple_meta(names)
    mixed.camera_group = ["a"] * 3 + ["b"] * 3
    mixed.K[3:] = np.nan
    model2 = sfm.map_incremental(feats, _match(feats, mixed.K), mixed, MAP)
    assert model2.registered.all(), model2.notes
    np.testing.assert_array_equal(model2.K[:3], mixed.K[:3])
    assert model2.K[3, 0, 0] != model2.K[3, 1, 1] or model2.K[3, 0, 0] != 768.0  # refined
    assert any("fixed only for the camera groups" in s for s in model2.notes)


@pytest.fixture(scope="module")
def temple_subset():
    """The 12 temple views of TEMPLE_SUBSET: images, SIFT features, verified matches."""
    images = [load_image(TEMPLE / f"{n}.png") for n in TEMPLE_SUBSET]
    feats = _extract_all(images)
    return images, feats, _match(feats, None)


@needs_data
@pytest.mark.data
@pytest.mark.slow
def test_temple_subset_mapping_against_par_poses(temple_subset):
    images, feats, matches = temple_subset
    meta = temple_meta(TEMPLE_SUBSET, with_k=False)
    t0 = time.perf_counter()
    model = sfm.map_incremental(feats, matches, meta, MAP, images=images)
    dt = time.perf_counter() - t0
    m = sfm.sfm_metrics(model, meta).values
    print(
        f"\ntemple 12 views, unknown K: {m['sfm.registered_views']}/12 registered in {dt:.1f} s, "
        f"{m['sfm.points']} points, {m['sfm.mean_reprojection_error_px']:.3f} px, "
        f"rmse_rel {m['sfm.camera_center_rmse_rel']:.2e}, "
        f"rotation {m['sfm.rotation_error_deg']:.3f} deg "
        f"(max {m['sfm.rotation_error_max_deg']:.3f}), f = {model.K[0, 0, 0]:.1f} px "
        f"(par 1520.4 / 1525.9)"
    )
    assert m["sfm.registered_views"] == 12
    assert m["sfm.camera_center_rmse_rel"] < 0.01
    assert m["sfm.rotation_error_deg"] < 1.0
    # With the par calibration held fixed.
    meta_k = temple_meta(TEMPLE_SUBSET)
    model_k = sfm.map_incremental(feats, _match(feats, meta_k.K), meta_k, MAP)
    mk = sfm.sfm_metrics(model_k, meta_k).values
    print(
        f"temple 12 views, K fixed: {mk['sfm.registered_views']}/12, "
        f"{mk['sfm.mean_reprojection_error_px']:.3f} px, rmse_rel "
        f"{mk['sfm.camera_center_rmse_rel']:.2e}, rotation {mk['sfm.rotation_error_deg']:.3f} deg"
    )
    np.testing.assert_allclose(model_k.K, meta_k.K)
    assert mk["sfm.registered_views"] == 12 and mk["sfm.rotation_error_deg"] < 1.0


@needs_data
@pytest.mark.data
@pytest.mark.slow
def test_mapping_is_deterministic(temple_subset):
    _, feats, matches = temple_subset
    matches2 = _match(feats, None, pairs_per_batch=7)
    for key in ("pair_ids", "offsets", "inliers", "config", "F", "H"):
        np.testing.assert_array_equal(getattr(matches, key), getattr(matches2, key))
    meta = temple_meta(TEMPLE_SUBSET, with_k=False)
    a = sfm.map_incremental(feats, matches, meta, MAP)
    b = sfm.map_incremental(feats, matches, meta, MAP)
    np.testing.assert_array_equal(a.registered, b.registered)
    np.testing.assert_allclose(a.cam_from_world, b.cam_from_world, atol=1e-6)
    np.testing.assert_allclose(a.points_xyz, b.points_xyz, atol=1e-6)
    diff = np.nanmax(np.abs(a.cam_from_world - b.cam_from_world))
    print(f"\ndeterminism: max pose difference {diff}")


def test_align_to_given_poses_moves_the_model_onto_them_keeping_every_projection():
    rng = np.random.default_rng(5)
    K = intrinsics(500.0, 500.0, 319.5, 239.5)
    n = 6
    eyes = [(3 * np.cos(a), 0.5 * np.sin(3 * a), 3 * np.sin(a)) for a in np.linspace(0, 5, n)]
    given = np.stack([look_at(e, (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0)) for e in eyes])
    X_world = rng.uniform(-0.5, 0.5, (50, 3))
    # the SfM frame: x_sfm = (R0^T (x_world - t0)) / s0, any similarity
    s0, t0 = 0.37, np.array([0.2, -1.0, 4.0])
    R0, _ = cv2.Rodrigues(np.array([0.3, -1.1, 0.4]))
    X_sfm = (X_world - t0) @ R0 / s0
    sfm_poses = given.copy()
    sfm_poses[:, :, :3] = given[:, :, :3] @ R0
    sfm_poses[:, :, 3] = (given[:, :, 3] + np.einsum("nij,j->ni", given[:, :, :3], t0)) / s0
    noise = rng.normal(0, 1e-3, (n, 3))
    sfm_poses[:, :, 3] += noise / s0  # the mapper's poses differ a little from the given ones
    reg = np.ones(n, bool)
    reg[2] = False
    sfm_poses[2] = np.nan
    names = [f"v{i}" for i in range(n)]
    model = SparseModel(
        names=names,
        width=[640] * n,
        height=[480] * n,
        registered=reg,
        K=np.repeat(K[None], n, 0),
        cam_from_world=sfm_poses,
        points_xyz=X_sfm,
        notes=["mapped"],
    )
    meta = DatasetMeta(
        names=names,
        width=[640] * n,
        height=[480] * n,
        camera_group=["a"] * n,
        K=np.repeat(K[None], n, 0),
        cam_from_world=given,
        poses_known=True,
        metric=True,
    )
    out = sfm.align_to_given_poses(model, meta)
    assert out.metric and not model.metric and out.notes[0] == "mapped"
    assert "aligned to the given poses of 5 views" in out.notes[-1]
    np.testing.assert_allclose(out.points_xyz, X_world, atol=5e-3)
    c_out = camera_center(out.cam_from_world[reg])
    np.testing.assert_allclose(c_out, camera_center(given[reg]), atol=5e-3)
    assert np.isnan(out.cam_from_world[2]).all()
    for i in np.flatnonzero(reg):  # every point projects where it did, in every view
        before, z0 = project(K, sfm_poses[i], X_sfm)
        after, z1 = project(K, out.cam_from_world[i], out.points_xyz)
        np.testing.assert_allclose(after, before, atol=1e-6)
        np.testing.assert_allclose(z1, s0 * z0, rtol=0.01)  # depths in the given units
    # too few given poses among the registered views: unchanged, with a note
    few = dataclasses.replace(model, registered=np.array([1, 1, 0, 0, 0, 0], bool), notes=[])
    kept = sfm.align_to_given_poses(few, meta)
    assert kept.points_xyz is few.points_xyz and "not aligned" in kept.notes[-1]


def test_given_poses_value_is_checked():
    with pytest.raises(InputError, match="sfm.given_poses='yes': give ignore or align"):
        sfm._given_poses_mode("yes")
