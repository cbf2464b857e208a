"""tasks.core.array_selection: the adaptive choice of an array's views, on closed-form scenes."""

from __future__ import annotations

from tasks.core.array_selection import choose_views, corner_views, prediction_error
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
    choice goes on, the view it adds first is the one predicted worst, and the views it adds
    bring the worst prediction error down."""
    views, rc = grid_views(WINDOW)
    flat_views, _ = grid_views([(2.0, -10, 10, -10, 10)])
    _, flat_history = choose_views(flat_views, rc, n_max=4, tol=0.0)
    chosen, history = choose_views(views, rc, n_max=9, tol=2.0)
    assert history[0]["worst_error"] > 5 * max(flat_history[0]["worst_error"], 0.2)
    assert len(chosen) > 4 and set(corner_views(rc)) <= set(chosen)
    assert chosen[4] == history[0]["worst"]
    # measured: worst 7.84 -> 4.03 grey levels RMS, mean 5.31 -> 3.34 with 9 views
    assert history[-1]["worst_error"] < 0.6 * history[0]["worst_error"]
    assert history[-1]["mean_error"] < 0.75 * history[0]["mean_error"]


def test_a_view_predicts_itself_and_a_far_corner_predicts_it_worse():
    views, _ = grid_views(WINDOW)
    v = views["grid_r2_c2"]
    assert prediction_error([v], v) < 0.5
    assert prediction_error([views["grid_r0_c0"]], v) > 5 * prediction_error([v], v)
