"""tasks.core.array_selection: the adaptive choice of an array's views, on closed-form scenes."""

from __future__ import annotations

import numpy as np
import pytest

from tasks.core.array_selection import (
    choose_views,
    coarse_view,
    corner_views,
    farthest_first,
    fixed_pattern,
    grid_positions,
    prediction_error,
)
from tasks.core.artifacts import InputError
from tasks.core.warp import Source
from tests.tasks import test_warp as tw

STEP_M = 0.04


def grid_views(planes) -> tuple[dict, dict]:
    views, rc = {}, {}
    for r in range(5):
        for c in range(5):
            name = f"grid_r{r}_c{c}"
            centre = ((c - 2) * STEP_M, (r - 2) * STEP_M, 0.0)
            views[name] = tw.source_at(centre, planes, name)
            rc[name] = (r, c)
    return views, rc


def test_corners_of_a_grid():
    rc = {f"v{r}{c}": (r, c) for r in range(3) for c in range(4)}
    assert corner_views(rc) == ["v00", "v03", "v20", "v23"]


def test_a_flat_scene_is_predicted_from_the_corners_alone():
    views, rc = grid_views([(2.0, -10, 10, -10, 10)])
    chosen, history = choose_views(views, rc, n_max=11, tol=2.0)
    assert sorted(chosen) == ["grid_r0_c0", "grid_r0_c4", "grid_r4_c0", "grid_r4_c4"]
    assert history[-1]["worst_error"] <= 2.0


# a wall 0.6 m away with a 6 cm window onto the background 3 m away: through the window each
# view sees its own patch of the background, 16 px apart from the nearest corner's
HOLE_M = 0.03
WINDOW = [
    (0.6, -10, -HOLE_M, -10, 10),
    (0.6, HOLE_M, 10, -10, 10),
    (0.6, -10, 10, -10, -HOLE_M),
    (0.6, -10, 10, HOLE_M, 10),
    tw.BACKGROUND,
]


def test_a_window_onto_the_background_needs_more_than_the_corners():
    """The corners see the wall but not what the other views see through the window: the
    choice goes on, the view it adds first (``criterion=worst``) is the one predicted worst,
    and the views it adds bring the worst prediction error down."""
    views, rc = grid_views(WINDOW)
    flat_views, _ = grid_views([(2.0, -10, 10, -10, 10)])
    _, flat_history = choose_views(flat_views, rc, n_max=4, tol=0.0)
    chosen, history = choose_views(views, rc, n_max=9, tol=2.0, criterion="worst")
    assert history[0]["worst_error"] > 5 * max(flat_history[0]["worst_error"], 0.2)
    assert len(chosen) > 4 and set(corner_views(rc)) <= set(chosen)
    assert chosen[4] == history[0]["worst"]
    # measured: worst 7.84 -> 4.03 grey levels RMS, mean 5.31 -> 3.34 with 9 views
    assert history[-1]["worst_error"] < 0.6 * history[0]["worst_error"]
    assert history[-1]["mean_error"] < 0.75 * history[0]["mean_error"]


def test_the_mean_criterion_adds_the_view_that_lowers_the_mean_error_most():
    """criterion=mean tries every left-out view (candidates=0) and adds the one whose
    addition predicts the others best on average: its mean error is the least of all tried,
    and no more than the worst-predicted view's addition gives (here less: the view predicted
    worst only fixes itself)."""
    views, rc = grid_views(WINDOW)
    chosen, history = choose_views(views, rc, n_max=5, tol=0.0, criterion="mean")
    tried = history[0]["tried"]
    assert len(tried) == 21 and chosen[4] == min(tried, key=lambda c: (tried[c], c))
    worst_first, worst_history = choose_views(views, rc, n_max=5, tol=0.0, criterion="worst")
    assert worst_first[4] == history[0]["worst"] != chosen[4]
    assert history[1]["mean_error"] == pytest.approx(tried[chosen[4]], abs=1e-3)
    assert history[1]["mean_error"] < worst_history[1]["mean_error"]


def test_candidates_are_the_views_farthest_from_the_chosen_ones():
    views, rc = grid_views([(2.0, -10, 10, -10, 10)])
    centres = {n: np.array([(c - 2) * STEP_M, (r - 2) * STEP_M, 0.0]) for n, (r, c) in rc.items()}
    corners = corner_views(rc)
    rest = [n for n in rc if n not in corners]
    # the centre is 2.83 steps from its nearest corner, r1_c2 and its like 2.24, r0_c2 2
    assert farthest_first(corners, rest, centres, 1) == ["grid_r2_c2"]
    assert farthest_first(corners, rest, centres, 5) == [
        "grid_r2_c2", "grid_r1_c2", "grid_r2_c1", "grid_r2_c3", "grid_r3_c2"
    ]  # fmt: skip
    assert len(farthest_first(corners, rest, centres, 0)) == 21


def test_a_view_predicts_itself_and_a_far_corner_predicts_it_worse():
    views, _ = grid_views(WINDOW)
    v = views["grid_r2_c2"]
    assert prediction_error([v], v) < 0.5
    assert prediction_error([views["grid_r0_c0"]], v) > 5 * prediction_error([v], v)


def test_grid_positions_from_poses_whatever_the_order_and_the_origin():
    names = [f"v{k}" for k in range(6)]
    rc_true = [(1, 2), (0, 0), (1, 0), (0, 2), (0, 1), (1, 1)]
    poses = np.stack([tw.pose_at(((c - 7) * STEP_M, (r + 3) * STEP_M, 0.0)) for r, c in rc_true])
    assert grid_positions(names, poses) == dict(zip(names, rc_true))


def test_two_views_on_one_grid_position_are_refused():
    xs = (0.0, STEP_M, 2 * STEP_M, 2.1 * STEP_M)  # the last two 0.1 step apart
    poses = np.stack([tw.pose_at((x, 0.0, 0.0)) for x in xs])
    with pytest.raises(InputError, match="c and d are on one grid position"):
        grid_positions(["a", "b", "c", "d"], poses)


def test_fixed_patterns_of_the_5x5_grid():
    rc = {f"grid_r{r}_c{c}": (r, c) for r in range(5) for c in range(5)}
    g = lambda *p: {f"grid_r{r}_c{c}" for r, c in p}  # noqa: E731
    corners = g((0, 0), (0, 4), (4, 0), (4, 4))
    assert set(fixed_pattern(rc, 4)) == corners
    assert set(fixed_pattern(rc, 5)) == corners | g((2, 2))
    assert set(fixed_pattern(rc, 7)) == corners | g((2, 2), (2, 0), (2, 4))
    eleven = g(*[(r, c) for r in (0, 2, 4) for c in (0, 2, 4)], (2, 1), (2, 3))
    assert set(fixed_pattern(rc, 11)) == eleven and len(fixed_pattern(rc, 11)) == 11
    assert fixed_pattern(rc, 25) == sorted(rc)
    with pytest.raises(InputError, match="4, 5, 7, 11 or all 25"):
        fixed_pattern(rc, 9)


def test_coarse_view_keeps_pixel_centres():
    """A point's pixel in the coarse grid is its full-resolution pixel scaled about the
    pixel corners (OpenCV centres: u + 0.5 scales)."""
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    rgb = np.zeros((480, 640, 3), np.uint8)
    small, K2 = coarse_view(rgb, K, 160)
    assert small.shape == (120, 160, 3)
    X = np.array([0.1, -0.05, 1.0])
    u_full = (K @ X)[:2] / X[2]
    u_small = (K2 @ X)[:2] / X[2]
    assert np.allclose(u_small + 0.5, (u_full + 0.5) / 4.0)
    same, K3 = coarse_view(rgb, K, 640)
    assert same is rgb and np.allclose(K3, K)


def test_depth_is_asked_for_the_chosen_views_and_each_subset_tried():
    """The choice reads depth through ``sources_of`` for the chosen views and each candidate
    subset (the chosen ones and one more: their depth is what that subset gives them), and a
    left-out view by its colour alone: the same choice as with every depth given."""
    views, rc = grid_views(WINDOW)
    asked = []

    def sources_of(subset):
        asked.append(list(subset))
        return [views[n] for n in subset]

    colour_only = {n: Source(v.name, v.rgb, v.K_image, np.zeros((0, 0), np.float32),
                                v.K_depth, v.cam_from_world) for n, v in views.items()}  # fmt: skip
    chosen, history = choose_views(colour_only, rc, n_max=6, tol=0.0, sources_of=sources_of,
                                   candidates=3)  # fmt: skip
    assert len(chosen) == 6
    assert asked[0] == chosen[:4]
    # per step: the 3 candidates, each the chosen views and one more
    assert len(asked) == 1 + 2 * 3
    for k, subset in enumerate(asked[1:]):
        assert subset[:-1] == chosen[: 4 + k // 3] and subset[-1] not in subset[:-1]
    assert (chosen, history) == choose_views(views, rc, n_max=6, tol=0.0, candidates=3)


def test_coarse_depth_neighbours_from_the_grid_or_from_the_subset():
    """views.coarse_depth=grid matches a chosen view with every grid view along its rows and
    columns within coarse_max_steps; subset with the chosen views alone, by the densify
    stage's rules (the axial ones, and the nearest others up to coarse_min_neighbours)."""
    from tasks.sparse.array_views import ARRAY_PARAMS, coarse_neighbours

    views, rc = grid_views([(2.0, -10, 10, -10, 10)])
    corners = corner_views(rc)
    p = {**ARRAY_PARAMS, "coarse_depth": "grid"}
    assert ARRAY_PARAMS["coarse_depth"] == "grid" and ARRAY_PARAMS["coarse_max_steps"] == 2
    grid = coarse_neighbours(corners, views, p)
    assert set(grid) == set(corners)
    assert set(grid["grid_r0_c0"]) == {"grid_r0_c1", "grid_r0_c2", "grid_r1_c0", "grid_r2_c0"}
    sub = coarse_neighbours(corners, views, {**p, "coarse_depth": "subset"})
    assert sub["grid_r0_c0"] == ["grid_r0_c4", "grid_r4_c0", "grid_r4_c4"]
    five = coarse_neighbours([*corners, "grid_r2_c2"], views, {**p, "coarse_depth": "subset"})
    assert five["grid_r0_c0"] == ["grid_r2_c2", "grid_r0_c4", "grid_r4_c0"]
    with pytest.raises(InputError, match="grid_r0_c0 has no view to match with"):
        coarse_neighbours(["grid_r0_c0"], views, {**p, "coarse_depth": "subset"})
    with pytest.raises(InputError, match="views.coarse_depth='all'"):
        coarse_neighbours(corners, views, {**p, "coarse_depth": "all"})


def test_kept_syntheses_give_the_errors_computed_afresh():
    """The choice keeps each left-out view's error per set of sources it is synthesised from
    (and each source's forward warp per view): every step's errors are those of a fresh
    synthesis from the chosen views' nearest n_sources, also when the depth a view gets
    depends on the subset (here: scaled by the subset's size, new sources each call)."""
    views, rc = grid_views(WINDOW)

    def sources_of(subset):
        s = 1.0 + 0.01 * (len(subset) - 4)
        return [Source(n, views[n].rgb, views[n].K_image, views[n].depth_z_m * s,
                       views[n].K_depth, views[n].cam_from_world) for n in subset]  # fmt: skip

    for of in (None, sources_of):
        chosen, history = choose_views(views, rc, n_max=7, tol=0.0, n_sources=2,
                                       sources_of=of, candidates=3)  # fmt: skip
        assert len(chosen) == 7
        for step in history[:-1]:
            subset = step["chosen"]
            srcs = (of or (lambda s: [views[n] for n in s]))(subset)
            fresh = {n: round(prediction_error(srcs, views[n], 0.02, 2), 3)
                     for n in views if n not in subset}  # fmt: skip
            assert step["errors"] == fresh
