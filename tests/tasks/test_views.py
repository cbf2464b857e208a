"""Tests of the view selection (tasks.core.view_selection: subsets, source ranking (score,
spread), depth ranges, roi) and of its stage, tasks.sparse.views."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.graph import GraphBuilder
from pipeline.taskdef import Params, defaults
from tasks.core import view_selection as views
from tasks.core.artifacts import DatasetMeta, InputError, SparseModel
from tasks.core.geometry import intrinsics, look_at, project
from tasks.core.roi import points_in_box
from tasks.core.selection import held_out_of
from tasks.sparse import views as stage

VIEWS = defaults(stage.DefaultViewsConfig)  # every views value, as a run passes them


def P(**overrides) -> Params:
    """The views.select task's params: exactly its declared values."""
    return Params({**VIEWS, **overrides}, "views.select")


K = intrinsics(500.0, 500.0, 319.5, 239.5)


def ring_model(n: int = 12, radius: float = 2.0, n_points: int = 3000, seed: int = 0):
    """Cameras on a ring looking at the origin; points in a 0.6 m cube, observed where seen."""
    rng = np.random.default_rng(seed)
    poses = []
    for k in range(n):
        a = 2 * np.pi * k / n
        poses.append(look_at([radius * np.cos(a), radius * np.sin(a), 0.3], [0, 0, 0]))
    poses = np.stack(poses)
    pts = rng.uniform(-0.3, 0.3, (n_points, 3))
    obs_v, obs_p, obs_uv = [], [], []
    for i, P in enumerate(poses):
        uv, z = project(K, P, pts)
        centre = -P[:, :3].T @ P[:, 3]
        # a point is "seen" when it is on the camera's side of the cube's centre
        horizontal = np.array([centre[0], centre[1], 0.0])
        facing = pts @ horizontal > 0.0
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480)
        ok &= facing
        idx = np.flatnonzero(ok)
        obs_v.append(np.full(len(idx), i))
        obs_p.append(idx)
        obs_uv.append(uv[idx])
    return SparseModel(
        names=[f"v{k:02d}" for k in range(n)],
        width=[640] * n,
        height=[480] * n,
        registered=np.ones(n, bool),
        K=np.repeat(K[None], n, 0),
        dist=np.zeros((n, 4)),
        cam_from_world=poses,
        points_xyz=pts,
        points_rgb=np.zeros((n_points, 3), np.uint8),
        points_error_px=np.zeros(n_points),
        obs_view=np.concatenate(obs_v).astype(np.int32),
        obs_point=np.concatenate(obs_p).astype(np.int32),
        obs_uv=np.concatenate(obs_uv),
        metric=True,
    )


def meta_of(model: SparseModel, roi=None, transform=None) -> DatasetMeta:
    poses = np.asarray(model.cam_from_world).copy()
    if transform is not None:  # known frame = s R model + t
        s, R, t = transform
        for i, P in enumerate(poses):
            Rm, tm = P[:, :3], P[:, 3]
            c = -Rm.T @ tm
            c2 = s * R @ c + t
            R2 = Rm @ R.T
            poses[i] = np.hstack([R2, (-R2 @ c2)[:, None]])
    return DatasetMeta(
        names=list(model.names),
        width=list(model.width),
        height=list(model.height),
        camera_group=["default"] * len(model.names),
        K=np.asarray(model.K),
        cam_from_world=poses,
        poses_known=True,
        metric=True,
        roi_min=None if roi is None else list(roi[0]),
        roi_max=None if roi is None else list(roi[1]),
    )


def test_subsets():
    names = [f"v{k}" for k in range(10)]
    reg = np.ones(10, bool)
    reg[3] = False
    assert views.resolve_subset(None, names, reg).sum() == 9
    assert views.resolve_subset("all", names, reg).sum() == 9
    four = views.resolve_subset(4, names, reg)
    assert four.sum() == 4 and four[0] and four[9] and not four[3]
    assert views.resolve_subset("4", names, reg).sum() == 4
    assert views.resolve_subset(50, names, reg).sum() == 9
    pick = views.resolve_subset(["v1", "v5", "v3"], names, reg)
    assert np.flatnonzero(pick).tolist() == [1, 5]  # v3 not registered: skipped
    with pytest.raises(InputError, match="not views of the model"):
        views.resolve_subset(["v1", "nope"], names, reg)
    with pytest.raises(InputError, match="at least 2"):
        views.resolve_subset(1, names, reg)
    with pytest.raises(InputError, match="all"):
        views.resolve_subset("some", names, reg)


def test_sources_are_near_neighbours_on_both_sides():
    model = ring_model()
    sel = views.select_views(model, P(num_sources=2))
    n = len(model.names)
    for i in range(n):
        src = [j for j in sel.sources[i] if j >= 0]
        assert len(src) == 2
        steps = sorted(((j - i + n // 2) % n) - n // 2 for j in src)
        # one on each side of the reference, within two ring steps (30 deg each)
        assert steps[0] < 0 < steps[1] and max(abs(s) for s in steps) <= 2, (i, src)
        assert np.all(sel.scores[i, :2] > 0)
    assert sel.sources.shape == (n, 2) and sel.used.all()


def test_score_weights_angle_and_footprint():
    model = ring_model(n=24)
    used = np.ones(24, bool)
    p = P()
    scores = views.pair_scores(model, used, p)
    assert np.all(np.diag(scores) == 0)
    # 15 deg neighbours saturate w_N; a tiny baseline is down-weighted by the angle term
    assert scores[0, 1] > 0 and scores[0, 12] == 0  # opposite cameras share no points
    tiny = ring_model(n=360, n_points=1500)
    s2 = views.pair_scores(tiny, np.eye(360, dtype=bool)[0] | np.eye(360, dtype=bool)[1], p)
    shared = len(
        np.intersect1d(tiny.obs_point[tiny.obs_view == 0], tiny.obs_point[tiny.obs_view == 1])
    )
    assert 0 < s2[0, 1] < 0.05 * shared  # 1 deg apart: w_N about (1/10)^2
    r = np.array([0.25, 0.5, 1.0, 1.5, 2.0, 4.0])
    assert np.allclose(views._footprint_weight(r), [0.25, 0.5, 1.0, 1.0, 1.0, 0.5])


def test_depth_ranges_cover_the_points():
    model = ring_model()
    sel = views.select_views(model, P(depth_percentiles=[0.0, 100.0], depth_margin=0.1))
    for i in range(len(model.names)):
        ids = model.obs_point[model.obs_view == i]
        z = model.points_xyz[ids] @ model.cam_from_world[i, 2, :3] + model.cam_from_world[i, 2, 3]
        assert sel.depth_min_m[i] == pytest.approx(z.min() / 1.1)
        assert sel.depth_max_m[i] == pytest.approx(z.max() * 1.1)
    assert sel.units == "m" and sel.roi_min is None


def test_roi_clips_depth_ranges_and_is_mapped_to_the_model_frame():
    model = ring_model()
    roi = (np.array([-0.1, -0.1, -0.1]), np.array([0.1, 0.1, 0.1]))
    full = views.select_views(model, P())
    sel = views.select_views(model, P(), meta_of(model, roi))
    assert np.allclose(sel.roi_from_model, np.hstack([np.eye(3), np.zeros((3, 1))]), atol=1e-9)
    assert np.all(sel.depth_max_m <= full.depth_max_m + 1e-12)
    assert np.all(sel.depth_max_m - sel.depth_min_m < full.depth_max_m - full.depth_min_m)
    # the same box in a known frame that is a similarity of the model's
    from tasks.core.geometry import compose

    ang = np.radians(30)
    R = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
    s, t = 2.5, np.array([1.0, -2.0, 0.5])
    box = (s * R @ roi[0] + t, s * R @ roi[1] + t)  # not axis aligned in general: use corners
    lo, hi = np.minimum(*box), np.maximum(*box)
    sel2 = views.select_views(model, P(), meta_of(model, (lo, hi), (s, R, t)))
    A = sel2.roi_from_model
    assert np.allclose(A, compose(s * R, t), atol=1e-9)
    assert points_in_box(np.array([[0.0, 0.0, 0.0]]), A, lo, hi).all()
    assert not points_in_box(np.array([[5.0, 0.0, 0.0]]), A, lo, hi).any()


def test_roi_without_known_poses_is_ignored(caplog):
    model = ring_model()
    meta = meta_of(model, (np.full(3, -0.1), np.full(3, 0.1)))
    meta.poses_known = False
    sel = views.select_views(model, P(), meta)
    assert sel.roi_min is None and "ignored" in caplog.text


def test_bad_inputs():
    model = ring_model()
    model.registered[:] = False
    model.registered[0] = True
    with pytest.raises(InputError, match="at least 2"):
        views.select_views(model, P())
    with pytest.raises(KeyError, match="num_source"):  # a misspelt value: the schema refuses it
        defaults(stage.DefaultViewsConfig, num_source=3)
    with pytest.raises(KeyError, match="num_sources"):  # a missing one is not its default
        views.select_views(ring_model(), {k: v for k, v in VIEWS.items() if k != "num_sources"})
    with pytest.raises(InputError, match="min must be < max"):
        views.select_views(ring_model(), P(), meta_of(ring_model(), (np.ones(3), np.zeros(3))))


# ------------------------------------------------------------------------------------------
# views.holdout
# ------------------------------------------------------------------------------------------


def test_holdout_counts_are_spread_and_lists_are_exact():
    names = [f"v{k}" for k in range(12)]
    reg = np.ones(12, bool)
    for none in (None, 0, "0", "none", []):
        assert not views.resolve_holdout(none, names, reg).any()
    four = views.resolve_holdout(4, names, reg)
    assert np.flatnonzero(four).tolist() == [1, 4, 7, 10]  # (j + 1/2) * 12 / 4
    assert views.resolve_holdout("4", names, reg).sum() == 4
    reg[4] = False  # spread over the registered views only
    four = views.resolve_holdout(4, names, reg)
    assert four.sum() == 4 and not four[4]
    pick = views.resolve_holdout(["v2", "v4", "v9"], names, reg)
    assert np.flatnonzero(pick).tolist() == [2, 9]  # v4 not registered
    with pytest.raises(InputError, match="not views of the model"):
        views.resolve_holdout(["v2", "nope"], names, reg)
    with pytest.raises(InputError, match="at least 2 must"):
        views.resolve_holdout(10, names, reg)
    with pytest.raises(InputError, match=">= 0"):
        views.resolve_holdout(-1, names, reg)
    with pytest.raises(InputError, match="a count or a list"):
        views.resolve_holdout("some", names, reg)


def test_held_out_views_are_neither_used_nor_sources():
    model = ring_model()
    sel = views.select_views(model, P(holdout=3))
    held = held_out_of(sel)
    assert held.sum() == 3 and np.flatnonzero(held).tolist() == [2, 6, 10]
    assert not np.any(sel.used & held)
    assert sel.used.sum() == 12 - 3
    srcs = np.asarray(sel.sources)
    assert not np.isin(srcs[srcs >= 0], np.flatnonzero(held)).any()
    assert not np.any(sel.sources[held] >= 0)  # no depth maps for them either
    # without a hold-out the selection is as before
    base = views.select_views(model, P())
    assert not held_out_of(base).any() and base.used.sum() == 12
    # a list subset naming a held-out view: held out wins
    sel = views.select_views(model, P(holdout=["v02"], subset=["v01", "v02", "v03"]))
    assert np.flatnonzero(sel.used).tolist() == [1, 3]
    # a count subset is chosen among the views that are not held out
    sel = views.select_views(model, P(holdout=2, subset=5))
    assert sel.used.sum() == 5 and not np.any(sel.used & held_out_of(sel))


def test_held_out_of_an_old_selection_is_none():
    from tasks.core.artifacts import ViewSelection

    sel = ViewSelection(names=["a", "b"], used=np.ones(2, bool))  # made before views.holdout
    assert held_out_of(sel).tolist() == [False, False]


def test_no_holdout_selects_as_before_and_holdout_is_declared():
    """No hold-out (None, 0, "none", []) gives the selection views.holdout did not exist for;
    views.holdout is a declared value of views.select, so each setting has its own key."""
    model = ring_model()
    old = views.select_views(model, P(holdout=None))
    for none in (0, "none", []):
        sel = views.select_views(model, P(holdout=none))
        for f in ("used", "held_out", "sources", "scores", "depth_min_m", "depth_max_m"):
            np.testing.assert_array_equal(getattr(sel, f), getattr(old, f))

    def plan(holdout):
        g = GraphBuilder(
            config={"views": {"impl": "tasks.sparse.views:plan_views", **VIEWS, "holdout": holdout}}
        )
        up = SimpleNamespace(  # the upstream stages' outputs, as typed fields
            model=g.task(_dummy, params={"what": "model"}, label="sfm.map"),
            meta=g.task(_dummy, params={"what": "meta"}, label="ingest.summary"),
        )
        g._outputs = {"sfm": up, "ingest": up}
        return g.stage("views").selection

    node = plan(None)
    assert node.reads == tuple(f"views.{k}" for k in views.DEFAULT_PARAMS)
    assert node.params["holdout"] is None and plan(4).params["holdout"] == 4
    assert plan(4).key != node.key


def test_none_selects_with_the_defaults():
    """select_views(model, None): exactly the documented defaults (densify=pmvs calls it so)."""
    model = ring_model()
    a, b = views.select_views(model, None), views.select_views(model, P())
    np.testing.assert_array_equal(a.sources, b.sources)
    np.testing.assert_array_equal(a.depth_min_m, b.depth_min_m)


from pipeline.taskdef import task  # noqa: E402


@task("test.dummy", version="1")
def _dummy(params):
    return None


def test_auto_roi_boxes_what_the_cameras_look_at_and_not_the_walls_behind():
    """views.roi=auto without a dataset box: the cube every view looks at is inside, the wall
    points behind it (3 m from the centre, seen by as many views as the cube) are not; with a
    dataset box the dataset's wins; roi=none gives no region."""
    import dataclasses

    cube = ring_model(n=12, radius=2.0, n_points=3000)
    rng = np.random.default_rng(1)
    a = rng.uniform(0, 2 * np.pi, 1500)
    wall = np.stack([3.0 * np.cos(a), 3.0 * np.sin(a), rng.uniform(-0.5, 1.0, 1500)], 1)
    pts = np.vstack([cube.points_xyz, wall])
    obs_v, obs_p, obs_uv = [cube.obs_view], [cube.obs_point], [cube.obs_uv]
    for i, pose in enumerate(cube.cam_from_world):
        uv, z = project(K, pose, wall)
        idx = np.flatnonzero(z > 0)  # tracks as long as the cube's: only the distance tells
        obs_v.append(np.full(len(idx), i))
        obs_p.append(idx + len(cube.points_xyz))
        obs_uv.append(uv[idx])
    model = dataclasses.replace(
        cube,
        points_xyz=pts,
        points_rgb=np.zeros((len(pts), 3), np.uint8),
        points_error_px=np.zeros(len(pts)),
        obs_view=np.concatenate(obs_v).astype(np.int32),
        obs_point=np.concatenate(obs_p).astype(np.int32),
        obs_uv=np.concatenate(obs_uv),
    )
    sel = views.select_views(model, P(roi="auto"), meta_of(model))
    roi = (sel.roi_from_model, np.asarray(sel.roi_min), np.asarray(sel.roi_max))
    assert np.asarray(sel.roi_from_model).shape == (3, 4)
    assert points_in_box(cube.points_xyz, *roi).mean() > 0.95
    assert not points_in_box(wall, *roi).any()
    corners = np.asarray(roi[2]) - np.asarray(roi[1])
    assert np.prod(corners) < 2.0 * 0.6**3 * 1.2**3  # tight: about the cube grown by 10 %

    given = views.select_views(model, P(roi="auto"), meta_of(model, roi=([-0.1] * 3, [0.1] * 3)))
    np.testing.assert_allclose(given.roi_min, [-0.1] * 3)
    assert (
        views.select_views(model, P(roi="none"), meta_of(model, ([-0.1] * 3, [0.1] * 3))).roi_min
        is None
    )
    assert views.select_views(model, P(), meta_of(model)).roi_min is None  # default: dataset
    with pytest.raises(InputError, match="views.roi"):
        views.select_views(model, P(roi="box"), meta_of(model))


def test_auto_roi_of_a_walk_down_a_street_keeps_both_sides():
    """Cameras that do not converge (a walk along a street, looking ahead): the box holds
    every point seen by 3 views or more, both house fronts and the road, not a thin band."""
    import dataclasses

    from tasks.core.geometry import look_at

    cube = ring_model(n=14, radius=2.0, n_points=50)
    poses = [look_at((x, 0.0, 1.5), (x + 10.0, 0.0, 1.5)) for x in range(10)]
    # ... and four at the end turning to a doorway, as a walker does (their axes cross the
    # others': a point of closest approach that means nothing)
    poses += [look_at((x, 0.0, 1.5), (x + 3.0, 4.0, 1.5)) for x in (8.5, 9.5, 10.0, 11.0)]
    poses = np.stack(poses)
    rng = np.random.default_rng(2)
    n = 3000
    xs = rng.uniform(4.0, 40.0, n)
    side = rng.integers(0, 3, n)  # left front, right front, road
    pts = np.stack(
        [
            xs,
            np.where(side == 0, -4.0, np.where(side == 1, 4.0, rng.uniform(-4, 4, n))),
            np.where(side == 2, 0.0, rng.uniform(0.0, 7.0, n)),
        ],
        1,
    )
    obs_v, obs_p, obs_uv = [], [], []
    for i, pose in enumerate(poses):
        uv, z = project(K, pose, pts)
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480)
        idx = np.flatnonzero(ok)
        obs_v.append(np.full(len(idx), i))
        obs_p.append(idx)
        obs_uv.append(uv[idx])
    model = dataclasses.replace(
        cube,
        cam_from_world=poses,
        points_xyz=pts,
        points_rgb=np.zeros((n, 3), np.uint8),
        points_error_px=np.zeros(n),
        obs_view=np.concatenate(obs_v).astype(np.int32),
        obs_point=np.concatenate(obs_p).astype(np.int32),
        obs_uv=np.concatenate(obs_uv),
    )
    track = np.bincount(model.obs_point, minlength=n)
    sel = views.select_views(model, P(roi="auto"), meta_of(model))
    roi = (sel.roi_from_model, np.asarray(sel.roi_min), np.asarray(sel.roi_max))
    inside = points_in_box(pts, *roi)
    for s in range(3):
        seen = (track >= 3) & (side == s)
        assert seen.sum() > 200 and inside[seen].mean() > 0.9, s
