"""The built-in ``array`` scene and ``densify=multibaseline``: known answers and one small run."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pipeline.artifacts import InputError
from pipeline.taskdef import defaults
from tasks.core.artifacts import DepthMap
from tasks.core.geometry import camera_center, compose, intrinsics, rotation_angle_deg
from tasks.datasets import array
from tasks.dense import multibaseline as mb
from tests.conftest import cli, manifest, metrics, shared_cache, statuses

MB = defaults(mb.MultibaselineDensifyConfig)
HELDOUT = "views.holdout=[between_0,between_1,outside_0,outside_1]"


# ----------------------------------------------------------------------------- the rig


def test_grid_poses_are_rectified_and_spaced_by_the_baseline():
    p = array.resolve_params({"width": 160, "height": 120})
    names, rc, grid, held = array.rig_layout(p)
    K, poses = array.rig_cameras(p)
    assert K[0, 0] == pytest.approx(525.0 / 4) and K[0, 2] == pytest.approx(79.5)
    assert len(grid) == 25 and names[:25] == grid
    R0 = poses[0][:, :3]
    for pose in poses:  # one rotation for every camera, held-out ones included
        assert rotation_angle_deg(pose[:, :3] @ R0.T) < 1e-9
    C = camera_center(poses)
    local = (C - C[12]) @ R0.T  # centres in the centre camera's frame
    assert np.abs(local[:, 2]).max() < 1e-12  # on the plane perpendicular to the optical axis
    b = p["baseline_m"]
    for i, (r, c) in enumerate(rc):  # image right = +col, image down = +row, b per step
        assert local[i, :2] == pytest.approx(((c - 2) * b, (r - 2) * b), abs=1e-12)
    # the optical axis looks at the table from the side and slightly above
    axis = R0[2]
    assert axis[2] < 0 and abs(axis[2]) < 0.5 and axis[1] > 0.8


def test_heldout_names_are_not_grid_names():
    p = array.resolve_params({})
    names, rc, grid, held = array.rig_layout(p)
    assert held == array.heldout_names(p) == ["between_0", "between_1", "outside_0", "outside_1"]
    assert not set(held) & set(grid) and len(set(names)) == len(names)
    assert all("." not in n for n in names)  # view names enter dotted metric names
    pos = dict(zip(names, rc.tolist()))
    for n in held:
        r, c = pos[n]
        inside = 0 <= r <= 4 and 0 <= c <= 4
        assert inside == n.startswith("between")
        if inside:  # between grid positions: a half-step offset
            assert not (r.is_integer() and c.is_integer())
    with pytest.raises(InputError, match="grid camera's position"):
        array.rig_layout({**p, "heldout_between": [[1.0, 2.0]]})
    with pytest.raises(InputError, match="inside the 5 x 5 grid"):
        array.rig_layout({**p, "heldout_outside": [[1.0, 2.5]]})
    with pytest.raises(InputError, match="outside the 5 x 5 grid"):
        array.rig_layout({**p, "heldout_between": [[-0.5, 1.5]]})


def test_the_scene_task_is_the_indoor_scenes(hydra_compose):
    """dataset=array plans the indoor scene's task with its key; the rig changes nothing of it."""
    from pipeline.graph import GraphBuilder

    def scene_key(overrides):
        g = GraphBuilder(config=hydra_compose(overrides))
        g.stage("dataset")
        (node,) = [n for n in g.nodes.values() if n.name == "dataset.scene"]
        return node.key, g

    k_indoor, _ = scene_key(["dataset=indoor"])
    small = ["dataset.rows=3", "dataset.cols=3", "dataset.heldout_between=[[0.5,1.5]]"]
    k_array, g = scene_key(["dataset=array", *small, "dataset.width=160"])
    assert k_array == k_indoor
    assert scene_key(["dataset=array", "dataset.seed=1"])[0] != k_indoor
    renders = [n for n in g.nodes.values() if n.name == "dataset.render"]
    assert [n.view for n in renders][:3] == ["grid_r0_c0", "grid_r0_c1", "grid_r0_c2"]
    assert len(renders) == 9 + 3  # the 3 x 3 grid and the held-out cameras


@pytest.fixture(scope="module")
def hydra_compose():
    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    from pipeline.config import register

    register()
    with initialize_config_module(config_module="conf", version_base="1.3"):
        yield lambda o: OmegaConf.to_container(compose(config_name="config", overrides=o))


# ----------------------------------------------------------------------------- synthetic planes

F, W, H = 200.0, 160, 120
K = intrinsics(F, F, (W - 1) / 2, (H - 1) / 2)


def _texture(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random((1200, 1200)).astype(np.float32), (0, 0), 6.0)
    return (tex - tex.min()) / (tex.max() - tex.min())


TEX = (_texture(0), _texture(1))
TEXELS_PER_M = 800.0  # the textures span [-0.75, 0.75] m


def _sample(tex, X, Y):
    mx = ((X + 0.75) * TEXELS_PER_M - 0.5).astype(np.float32)
    my = ((Y + 0.75) * TEXELS_PER_M - 0.5).astype(np.float32)
    return cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def plane_view(pose, z_back: float, square: tuple | None = None):
    """(H, W, 3) uint8 image and (H, W) z-depth of a textured plane z = z_back (world frame)
    and optionally a textured square ``(z, half side)`` in front of it, centred on the axis."""
    R, C = pose[:, :3], camera_center(pose)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ R  # world directions
    t = (z_back - C[2]) / rays[..., 2]
    img = _sample(TEX[0], C[0] + t * rays[..., 0], C[1] + t * rays[..., 1])
    depth = t.copy()  # z-depth: the camera-frame rays have z = 1
    if square is not None:
        zf, a = square
        tf = (zf - C[2]) / rays[..., 2]
        Xf, Yf = C[0] + tf * rays[..., 0], C[1] + tf * rays[..., 1]
        hit = (np.abs(Xf) < a) & (np.abs(Yf) < a)
        img = np.where(hit, _sample(TEX[1], Xf, Yf), img)
        depth = np.where(hit, tf, depth)
    rgb = np.repeat(np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)[..., None], 3, -1)
    return rgb, depth


def grid_poses(step: float = 0.03, n: int = 5, tilt_deg: float = 0.0) -> dict:
    """Rectified poses (identity rotation, centres on z = 0) of an n x n grid by (row, col);
    ``tilt_deg``: every other camera turned by that much about its y axis (not rectified)."""
    out = {}
    for r in range(n):
        for c in range(n):
            a = np.radians(tilt_deg) * ((r + c) % 2)
            R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
            C = np.array([(c - n // 2) * step, (r - n // 2) * step, 0.0])
            out[(r, c)] = compose(R, -R @ C)
    return out


def _cross(poses, centre=(2, 2), steps=2):
    r0, c0 = centre
    return [
        poses[(r, c)]
        for (r, c) in poses
        if (r == r0) != (c == c0) and abs(r - r0) + abs(c - c0) <= steps
    ]


def test_multibaseline_recovers_a_fronto_parallel_plane():
    z0 = 1.13  # between hypotheses
    poses = grid_poses()
    ref_rgb, _ = plane_view(poses[(2, 2)], z0)
    nbs = [(plane_view(p, z0)[0], K, p) for p in _cross(poses)]
    assert len(nbs) == 8
    depth, conf, normals = mb.multibaseline_depth(ref_rgb, K, poses[(2, 2)], nbs, 0.5, 3.0, MB)
    ok = np.isfinite(depth)
    assert ok.mean() > 0.97
    rel = np.abs(depth[ok] / z0 - 1)
    assert np.median(rel) < 0.003 and rel.mean() < 0.005  # measured 0.0014, 0.0020
    assert (conf[ok] > 0).all() and (conf[~ok] == 0).all()
    n = normals[ok]
    assert np.median(n[:, 2]) < -0.99  # facing the camera
    # a single pair recovers it too, but less precisely
    d1, _, _ = mb.multibaseline_depth(ref_rgb, K, poses[(2, 2)], nbs[2:3], 0.5, 3.0, MB)
    rel1 = np.abs(d1[np.isfinite(d1)] / z0 - 1)
    assert rel1.mean() > rel.mean()


def test_diagonal_neighbours_recover_the_plane_too():
    """The fallback neighbours of a sparse subset lie on diagonals: the warp is the same."""
    z0 = 1.13
    poses = grid_poses()
    ref_rgb, _ = plane_view(poses[(2, 2)], z0)
    nbs = [(plane_view(poses[rc], z0)[0], K, poses[rc]) for rc in ((0, 0), (4, 4), (1, 3))]
    depth, _, _ = mb.multibaseline_depth(ref_rgb, K, poses[(2, 2)], nbs, 0.5, 3.0, MB)
    ok = np.isfinite(depth)
    rel = np.abs(depth[ok] / z0 - 1)
    assert ok.mean() > 0.9 and np.median(rel) < 0.003


def _hypotheses(ref_rgb, pose, nbs, **kw) -> tuple[int, np.ndarray]:
    """The number of inverse-depth hypotheses one map took (from its progress lines), and
    the map."""
    lines = []
    depth, _, _ = mb.multibaseline_depth(ref_rgb, K, pose, nbs, 0.5, 3.0, MB,
                                         progress=lines.append, **kw)  # fmt: skip
    return int(lines[-1].rsplit("/", 1)[1]), depth


def test_a_subset_samples_the_arrays_inverse_depths():
    """The hypotheses are spaced hypothesis_step_px = 0.5 px of one step of the whole array:
    a corner of the 5-view subset, whose neighbours are 2.8 to 4 steps away, takes as many as
    a corner of the full grid (largest baseline 2 steps, 1 px a hypothesis), 2 px of its own
    widest pair; without the array's step (its nearest neighbour's baseline, the centre 2.8
    steps away, taken for one step) it would take 2.6 times as many.  It still finds the
    plane between hypotheses, less precisely on this smooth texture than the fine spacing
    (median 1.1 % against 0.12 %, measured; on the built-in array's 5 views AbsRel 0.0054
    against 0.0057: densify=multibaseline's docstring, "Subsets")."""
    z0, step = 1.13, 0.03
    poses = grid_poses(step=step)
    ref_rgb, _ = plane_view(poses[(0, 0)], z0)
    full = [(plane_view(poses[rc], z0)[0], K, poses[rc]) for rc in ((0, 1), (0, 2), (1, 0), (2, 0))]
    sub = [(plane_view(poses[rc], z0)[0], K, poses[rc]) for rc in ((2, 2), (0, 4), (4, 0))]
    n_full, _ = _hypotheses(ref_rgb, poses[(0, 0)], full, array_step=step)
    n_sub, depth = _hypotheses(ref_rgb, poses[(0, 0)], sub, array_step=step)
    n_own, _ = _hypotheses(ref_rgb, poses[(0, 0)], sub)
    # (1 / 0.5 - 1 / 3) m^-1 x 200 px x 0.03 m / 0.5 px = 20 steps: 21 and one beyond each end
    assert n_full == n_sub == 23
    assert n_own == 60  # 56.6 steps, rounded up
    ok = np.isfinite(depth)
    assert ok.mean() > 0.9 and np.median(np.abs(depth[ok] / z0 - 1)) < 0.02


def test_small_residual_rotations_are_warped_exactly():
    """SfM poses are rectified only up to small rotations: they are warped, not ignored."""
    z0 = 0.9
    poses = grid_poses(tilt_deg=0.3)
    ref_rgb, _ = plane_view(poses[(2, 2)], z0)
    nbs = [(plane_view(p, z0)[0], K, p) for p in _cross(poses)]
    depth, _, _ = mb.multibaseline_depth(ref_rgb, K, poses[(2, 2)], nbs, 0.5, 3.0, MB)
    rel = np.abs(depth[np.isfinite(depth)] / z0 - 1)
    assert np.isfinite(depth).mean() > 0.95 and np.median(rel) < 0.003


def test_views_that_are_not_rectified_are_refused():
    poses = grid_poses(tilt_deg=3.0)
    ref_rgb, _ = plane_view(poses[(2, 2)], 1.0)
    nbs = [(plane_view(p, 1.0)[0], K, p) for p in _cross(poses, steps=1)]
    with pytest.raises(InputError, match="rectified camera array.*densify=planesweep"):
        mb.multibaseline_depth(ref_rgb, K, poses[(2, 2)], nbs, 0.5, 3.0, MB)
    names = [f"v{i}" for i in range(25)]
    with pytest.raises(InputError, match="differ by 3 deg"):
        mb.array_neighbours(names, np.stack(list(poses.values())), np.ones(25, bool), MB)


def test_neighbours_lie_along_rows_and_columns():
    poses = grid_poses()
    names = [f"r{r}c{c}" for r, c in poses]
    found = mb.array_neighbours(names, np.stack(list(poses.values())), np.ones(25, bool), MB)
    centre = found["r2c2"]
    assert {n for n, _, _ in centre} == {"r2c0", "r2c1", "r2c3", "r2c4", "r0c2", "r1c2"} | {
        "r3c2",
        "r4c2",
    }
    sides = {n: s for n, s, _ in centre}
    assert sides["r2c3"] == "right" and sides["r2c1"] == "left" and sides["r1c2"] == "up"
    assert mb.nearest_per_side(centre) == ["r2c1", "r2c3", "r1c2", "r3c2"]
    corner = {n for n, _, _ in found["r0c0"]}
    assert corner == {"r0c1", "r0c2", "r1c0", "r2c0"}


def test_a_chosen_subset_finds_its_nearest_chosen_neighbours_however_far():
    """views=array hands densify a sparse subset: the 4 corners and the centre.  Each corner's
    neighbours are the two corners along its row and column, 4 grid positions away, and, to
    have min_neighbours = 3, the centre on its diagonal; the centre, on no corner's row or
    column, takes the nearest three in any direction, and none without that fallback."""
    poses = grid_poses()
    names = [f"r{r}c{c}" for r, c in poses]
    used = np.array([n in {"r0c0", "r0c4", "r4c0", "r4c4", "r2c2"} for n in names])
    stack = np.stack(list(poses.values()))
    found = mb.array_neighbours(names, stack, used, MB)
    assert MB["min_neighbours"] == 3
    axial = mb.array_neighbours(names, stack, used, {**MB, "min_neighbours": 2})
    assert {(n, s) for n, s, _ in axial["r0c0"]} == {("r0c4", "right"), ("r4c0", "down")}
    assert {(n, s) for n, s, _ in axial["r4c4"]} == {("r4c0", "left"), ("r0c4", "up")}
    assert [n for n, _, _ in found["r0c0"]] == ["r2c2", "r0c4", "r4c0"]  # nearest first
    assert [n for n, _, _ in found["r4c4"]] == ["r2c2", "r4c0", "r0c4"]
    centre = found["r2c2"]
    assert len(centre) == 3 and {n for n, _, _ in centre} <= {"r0c0", "r0c4", "r4c0", "r4c4"}
    assert not mb.array_neighbours(names, stack, used, {**MB, "min_neighbours": 0})["r2c2"]
    # the task accepts the diagonal pair it was planned with, not one beside row neighbours
    step = mb.grid_step(camera_center(stack[used]))
    pairs = [(n, poses[(int(n[1]), int(n[3]))]) for n, _, _ in centre]
    mb.check_neighbours("r2c2", poses[(2, 2)], pairs, step, MB)
    given = [(n, poses[(int(n[1]), int(n[3]))]) for n in ("r0c4", "r4c0", "r4c4")]
    mb.check_neighbours("r0c0", poses[(0, 0)], given, step, MB)  # 2 on its axes, 3 wanted
    with pytest.raises(InputError, match="not on a row or column of r0c0"):
        mb.check_neighbours("r0c0", poses[(0, 0)], given, step, {**MB, "min_neighbours": 2})
    # on the full grid, the nearest per side: the 4 adjacent views
    full = mb.array_neighbours(names, np.stack(list(poses.values())), np.ones(25, bool),
                               {**MB, "neighbours_per_side": 1})  # fmt: skip
    assert {n for n, _, _ in full["r2c2"]} == {"r2c1", "r2c3", "r1c2", "r3c2"}


def test_occlusion_handling_recovers_the_background_beside_an_occluder():
    """Next to a foreground square, the background is hidden from the views on one side:
    the best half of the neighbours' costs keeps the depth there, the plain sum does not."""
    poses = grid_poses(step=0.04)
    scene = dict(z_back=1.6, square=(0.7, 0.12))
    ref_rgb, gt = plane_view(poses[(2, 2)], **scene)
    nbs = [(plane_view(p, **scene)[0], K, p) for p in _cross(poses)]
    fg = (gt < 1.0).astype(np.uint8)
    band = (cv2.dilate(fg, np.ones((15, 15), np.uint8)) > 0) & (fg == 0)  # background by it

    def bad_in_band(mode):
        p = dict(MB, occlusion=mode, min_uniqueness=0.0)
        d, _, _ = mb.multibaseline_depth(ref_rgb, K, poses[(2, 2)], nbs, 0.5, 3.0, p)
        err = np.abs(F * 0.04 / d - F * 0.04 / gt)  # disparity error at one step
        return float(np.mean(~(err[band] <= 1.0)))

    best_half, plain = bad_in_band("best_half"), bad_in_band("all")
    assert best_half < 0.02 and plain > 0.04  # measured: 0.0 and 0.068 (sides: 0.003)


def test_winner_is_the_first_minimum_with_its_runner_up_two_steps_away():
    from tasks.core.multibaseline import winner

    # one pixel per case: a clear minimum, a tie (the first wins, as argmin), the minimum
    # at the first hypothesis, and a runner-up next to the winner (not counted)
    volume = np.array(
        [[5.0, 1.0, 0.5, 5.0], [2.0, 3.0, 3.0, 1.0], [1.0, 1.0, 4.0, 0.9], [3.0, 4.0, 4.0, 4.0],
         [4.0, 4.0, 4.0, 2.0]], np.float32,
    )[:, None, :]  # fmt: skip
    before = volume.copy()
    best, frac, uniq = winner(volume, "parabola")
    assert np.array_equal(volume, before)  # changed while the runner-up is found, restored
    assert best[0].tolist() == [2, 0, 0, 2]
    assert frac[0, 0] == pytest.approx(2 + (2.0 - 3.0) / (2 * (2.0 - 2 * 1.0 + 3.0)))
    # runner-ups at least 2 steps away: 4 (not the 3 beside it), 1 (the tie itself), 4, 2
    # (not the 1.0 beside it)
    assert uniq[0].tolist() == pytest.approx([(4 - 1) / 4, 0.0, (4 - 0.5) / 4, (2 - 0.9) / 2])


def test_lowest_sorted_is_what_sorting_all_gives():
    from tasks.core.warp import lowest_sorted

    rng = np.random.default_rng(3)
    for n in range(1, 11):
        k = (n + 1) // 2
        z = rng.integers(0, 4, (n, 6, 5)).astype(np.float32)  # ties
        assert np.array_equal(lowest_sorted(z.copy(), k), np.sort(z, axis=0)[:k]), n


def test_plane_gradients_of_an_inverse_depth_plane_are_its_coefficients():
    h, w = 30, 40
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rho = 0.5 + 0.01 * u - 0.02 * v
    valid = np.ones((h, w), bool)
    valid[10:13, 10:13] = False  # holes the window fits around
    valid[20:, 30:] = False
    a, gu, gv = mb.plane_gradients(rho, valid, 7)
    inside = np.zeros((h, w), bool)
    inside[3:-3, 3:-3] = True  # the whole window in the image
    fit = inside & np.isfinite(a)
    assert fit.sum() > 0.9 * (inside & valid).sum()
    assert np.allclose(a[fit], rho[fit]) and np.allclose(gu[fit], 0.01)
    assert np.allclose(gv[fit], -0.02)
    assert np.isnan(a[25:, 35:]).all()  # no valid pixel in the window


def test_lr_check_drops_what_the_neighbours_contradict():
    poses = grid_poses()
    z = np.full((H, W), 1.0, np.float32)

    def dm(name, pose, depth):
        return DepthMap(
            name=name,
            depth_z_m=depth,
            confidence=np.ones((H, W), np.float32),
            K=K,
            cam_from_world=pose,
            units="m",
        )

    ref = dm("ref", poses[(2, 2)], z.copy())
    # wrong on the left: the partners see the plane at 1.0 there, f b |1 - 1 / 1.6| = 2.25 px
    # of disparity away at one step (f 200 px, b 0.03 m), more than lr_max_diff_px = 2
    ref.depth_z_m[:, :40] = 1.6
    right, left = dm("right", poses[(2, 3)], z), dm("left", poses[(2, 1)], z)
    assert MB["lr_max_diff_px"] == 2.0
    out = mb.lr_check(ref, [left, right], MB)
    kept = np.isfinite(out.depth_z_m)
    assert not kept[:, :40].any() and kept[:, 50:110].all()
    # within a 2.5 px tolerance it agrees
    loose = mb.lr_check(ref, [left, right], {**MB, "lr_max_diff_px": 2.5})
    assert np.isfinite(loose.depth_z_m[:, 5:35]).all()
    assert out.method.endswith("+lrcheck")
    # one partner that agrees is enough (min_consistent = 1): the other may be occluded
    wrong = dm("wrong", poses[(2, 3)], np.full((H, W), 2.0, np.float32))
    assert np.isfinite(
        mb.lr_check(dm("ref", poses[(2, 2)], z), [left, wrong], MB).depth_z_m[:, 50:110]
    ).all()


def test_bad1_of_a_subset_takes_the_whole_arrays_grid_step():
    """The disparity of densify.bad1 is f b / z with b one step of the whole grid, so that
    the corners of the 5 x 5 grid (4 steps apart) and all 25 views score alike: a depth
    error of 0.6 px at one step is 2.4 px at the corners' own spacing."""
    from types import SimpleNamespace

    poses = grid_poses()  # step 0.03 m
    z0, step = 1.0, 0.03
    dz = 1.0 / (1.0 / z0 - 0.6 / (F * step)) - z0  # 0.6 px of one-step disparity
    gt = {rc: np.full((H, W), z0, np.float32) for rc in poses}
    renders = [SimpleNamespace(name=f"v{r}{c}", K=K, cam_from_world=poses[(r, c)],
                               depth_z_m=gt[(r, c)]) for r, c in poses]  # fmt: skip
    corners = [(0, 0), (0, 4), (4, 0), (4, 4)]
    maps = [DepthMap(f"v{r}{c}", gt[(r, c)] + dz, np.ones((H, W), np.float32), K=K,
                     cam_from_world=poses[(r, c)], units="m") for r, c in corners]  # fmt: skip
    model = SimpleNamespace(metric=True)
    meta = SimpleNamespace(roi_min=None, roi_max=None)
    whole = mb.depth_map_metrics(maps, maps, renders, model, meta)
    assert whole["densify.step_m"] == pytest.approx(step)
    assert whole["densify.bad1"] == 0.0 and whole["densify.mae_px"] == pytest.approx(0.6, rel=0.01)
    mine = [r for r in renders if r.name in {dm.name for dm in maps}]
    own = mb.depth_map_metrics(maps, maps, mine, model, meta)  # the corners' own spacing
    assert own["densify.step_m"] == pytest.approx(4 * step) and own["densify.bad1"] == 1.0


# ----------------------------------------------------------------------------- end to end

# Measured at 160 x 120 (the run below): densify.absrel 0.0121, bad1 6.4 %, coverage 94.5 %.
E2E = [
    "dataset=array",
    "dataset.width=160",
    "dataset.height=120",
    "sfm=known_poses",
    "views=default",
    "densify=multibaseline",
    "fuse=depth",
    HELDOUT,
]


@pytest.mark.slow
def test_array_multibaseline_end_to_end(tmp_path, tmp_path_factory):
    # the cache the e2e modules and tests/test_config_keys.py share (its "array" base is this
    # graph): renders, SfM and views computed once per session
    run_dir, cache = tmp_path / "run", shared_cache(tmp_path_factory)
    cli(*E2E, f"hydra.run.dir={run_dir}", f"cache.root={cache}", timeout=300)
    m = metrics(run_dir)
    assert m["densify.views"] == 25  # every grid view, no held-out one
    assert m["densify.absrel"] < 0.02 and m["densify.coverage"] > 0.85
    assert m["densify.bad1"] < 0.12
    assert m["sfm.registered_views"] == 29 and m["dense.fscore"] > 0.5
    st = statuses(manifest(run_dir))
    views = {n[n.index("[") + 1 : -1] for n in st if n.startswith("densify.multibaseline[")}
    assert views == {f"grid_r{r}_c{c}" for r in range(5) for c in range(5)}
    rig = json.loads((run_dir / "ground_truth" / "array.json").read_text())
    assert rig["heldout_names"] == ["between_0", "between_1", "outside_0", "outside_1"]


def test_the_default_window_follows_the_image_size():
    """densify.window=0: 7 px at 640 x 480 (the measured default, auto_window's docstring),
    5 px at 320 x 240 and below (the coarse pass of views=array at 160 px keeps 5), odd."""
    from tasks.core.multibaseline import auto_window, window_of

    assert auto_window(640, 480) == auto_window(480, 640) == 7
    assert auto_window(320, 240) == auto_window(160, 120) == auto_window(32, 24) == 5
    assert auto_window(1280, 960) == 13
    assert all(auto_window(w, 3 * w // 4) % 2 == 1 for w in range(16, 4000, 37))
    assert window_of({"window": 0}, 640, 480) == 7 and window_of({"window": 9}, 640, 480) == 9
    with pytest.raises(InputError, match="odd"):
        window_of({"window": 8}, 640, 480)
