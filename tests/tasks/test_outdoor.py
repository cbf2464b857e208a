"""The built-in outdoor scene and the terrain depth stage (terrain=dem), at 160 x 120."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.taskdef import defaults
from tasks.core.geometry import cam_from_ypr, camera_center, rotation_angle_deg, ypr_from_cam
from tasks.core.image import SRGB_TO_LINEAR
from tasks.core.raycast import RayCaster
from tasks.core.terrain import terrain_mesh
from tasks.datasets import outdoor as od
from tasks.dense import terrain as tr

P = defaults(od.OutdoorDatasetConfig, width=160, height=120, aperture_samples=4, dof_views=1)


@pytest.fixture(scope="module")
def scene():
    dem = od.build_dem(P)
    sc = od.build_scene(P, dem)
    views = [od.render_outdoor_view(sc, i, {**P, "index": i}) for i in range(2)]
    return dem, sc, views


def test_given_poses_are_the_true_ones_turned_by_about_sigma(scene):
    _, sc, _ = scene
    for given, true in zip(sc.cam_from_world, sc.true_cam_from_world):
        assert np.allclose(camera_center(given), camera_center(true))
        err = np.radians(rotation_angle_deg(given[:, :3] @ true[:, :3].T))
        assert 0.0 < err < 6 * P["pose_sigma_rad"]


def test_renders_follow_the_haze_model_and_the_depth(scene):
    _, sc, views = scene
    v = views[0]
    d = v.depth_z_m.astype(np.float64)
    sky = ~np.isfinite(d)
    assert 0.1 < sky.mean() < 0.6 and np.isfinite(d).any()
    # the hazy photo's sky is the airlight itself
    A = np.asarray(P["airlight"])
    assert np.allclose(SRGB_TO_LINEAR[v.rgb[sky]].mean(axis=0), A, atol=0.01)
    # on the ground, I = J t + A (1 - t) with t = exp(-beta d) (pixel centres' depth;
    # supersampling mixes a little at depth edges, hence the median)
    J = SRGB_TO_LINEAR[v.rgb_clear].astype(np.float64)
    hazy = SRGB_TO_LINEAR[v.rgb].astype(np.float64)
    t = np.exp(-P["haze_beta"] * d[~sky])[:, None]
    resid = np.abs(hazy[~sky] - (J[~sky] * t + A * (1 - t)))
    assert np.median(resid) < 0.01
    # the depth-of-field set: the reference is blurred where the sharp image has detail
    # away from the focus distance, and only the first dof_views views have it
    assert views[1].dof_reference.size == 0 and v.dof_reference.shape == v.rgb.shape
    far = np.isfinite(v.dof_depth_z_m) & (v.dof_depth_z_m > 4 * P["dof_focus_m"])
    diff = np.abs(v.dof_reference.astype(float) - v.dof_sharp.astype(float)).mean(axis=2)
    assert diff[far].mean() > 1.0


def test_the_model_depth_at_the_true_pose_is_close_to_the_truth(scene):
    dem, sc, views = scene
    caster = RayCaster(*terrain_mesh(dem))
    v = views[0]
    d = tr.render_depth(caster, v.K, v.cam_from_world, 160, 120)
    absolute, normalised = tr.e_absr(d, v.depth_z_m)
    # what the model lacks (relief finer than 30 m, trees, buildings), nothing else
    assert absolute < 0.1 and normalised < 0.1
    truth_sky = ~np.isfinite(v.depth_z_m)
    assert (tr.sky_mask(v.rgb) == truth_sky).mean() > 0.97


def test_orientation_refinement_corrects_the_pitch(scene):
    # (yaw and roll are only weakly pinned by this scene's smooth skyline: not asserted;
    # over the preset's 51 distortions the angle error goes from 0.0155 to 0.0083 rad)
    dem, sc, _ = scene
    p320 = {**P, "width": 320, "height": 240, "dof_views": 0, "index": 1}
    sc320 = od.build_scene(p320, dem)
    v = od.render_outdoor_view(sc320, 1, p320)
    caster = RayCaster(*terrain_mesh(dem))
    T = np.asarray(v.cam_from_world)
    ypr = np.array(ypr_from_cam(T))
    p = defaults(tr.TerrainConfig)
    given = cam_from_ypr(camera_center(T), ypr[0], ypr[1] + 0.012, ypr[2])
    d = tr.render_depth(caster, v.K, given, 320, 240)
    pose, cost = tr.refine_orientation(d, v.K, given, v.rgb, p)
    err = np.array(ypr_from_cam(pose)) - ypr
    assert cost[1] < cost[0]
    assert abs(err[1]) < 0.003, err  # from 0.012


def test_the_warp_moves_depth_edges_to_the_photos_and_keeps_the_smooth_relief():
    """A ground whose depth rises smoothly to the skyline, and an object 20 m away that the
    model puts 2 px right of where the photo shows it: the guided warp moves the object's
    edges to the photo's, and leaves every pixel away from the edges (the farthest ridge
    included) exactly as the model has it."""
    h, w = 60, 80
    rows = np.arange(h, dtype=np.float64)[:, None]
    ground = np.broadcast_to(3000.0 * np.exp(-0.03 * (rows - 10)), (h, w)).copy()
    model = ground.copy()
    model[:10] = np.inf  # the sky
    model[30:, 32:52] = 20.0  # the object, 2 px right of the photo's
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:10] = 230
    rgb[10:] = (110 + 20 * np.sin(np.arange(w) / 3.0))[None, :, None].astype(np.uint8)
    rgb[30:, 30:50] = 25
    out = tr.warp_to_photo(model, rgb, defaults(tr.TerrainConfig))
    assert np.isinf(out[:10]).all() and np.isfinite(out[10:]).all()
    away = np.ones((h, w), bool)
    away[:10] = False
    away[30 - 5 :, 30 - 5 : 52 + 5] = False
    assert np.array_equal(out[away], model[away])
    assert out[10:].max() == model[10:].max()
    # the two columns the photo shows as the object and the model as ground come nearer by
    # a factor of 5 (in log-depth the guided filter's transition is soft: measured 160 and
    # 108 m for 1050 m of ground), the two of the reverse go farther by as much (126, 166 m)
    assert (out[35:, 30:32] < 0.2 * ground[35:, 30:32]).all()
    assert (out[35:, 50:52] > 5 * 20.0).all()
    assert np.allclose(out[35:, 37:46], 20.0, rtol=0.05)  # its inside, the reach away


@pytest.mark.slow
def test_aligned_depth_at_the_true_poses_is_within_the_target_at_full_size():
    """The three 640 x 480 photos at their true poses: the warp to the photo leaves the
    model's far ridges as they are, so normalising by the maximum costs nothing (measured:
    0.043 normalised and absolute; with the guided filter everywhere the farthest depth came
    1-3 % short and the normalised E_absr was 0.061).  Over random pose distortions the
    preset measures 0.047; this is the floor the DEM allows, at most 0.05 required."""
    p = defaults(od.OutdoorDatasetConfig, dof_views=0)
    dem = od.build_dem(p)
    sc = od.build_scene(p, dem)
    caster = RayCaster(*terrain_mesh(dem))
    tp = defaults(tr.TerrainConfig)
    rows = []
    for i in range(3):
        v = od.render_outdoor_view(sc, i, {**p, "index": i})
        raw = tr.render_depth(caster, v.K, v.cam_from_world, 640, 480)
        rows.append(tr.e_absr(tr.warp_to_photo(raw, v.rgb, tp), v.depth_z_m))
    absolute, normalised = np.mean(rows, axis=0)
    assert normalised < 0.046 and normalised < 1.05 * absolute, rows


def test_e_absr_by_hand():
    truth = np.array([[10.0, 20.0], [np.inf, 40.0]])
    depth = np.array([[11.0, 18.0], [5.0, np.inf]])  # inf counts as the largest finite: 18
    absolute, normalised = tr.e_absr(depth, truth)
    assert absolute == pytest.approx((0.1 + 0.1 + 22 / 40) / 3)
    dn, tn = np.array([11, 18, 18]) / 18, np.array([10, 20, 40]) / 40
    assert normalised == pytest.approx(np.mean(np.abs(dn - tn) / tn))


@pytest.mark.slow
def test_the_focus_distance_of_the_thin_lens_view_is_found_within_10_percent():
    """The 85 mm f/1.4 view focused at 12 m, at 640 x 480: the median depth of the 2 %
    sharpest pixels is the focus distance.  The ground in focus is seen at grazing incidence;
    with the texture's level of detail at the footprint's major axis it had no detail finer
    than 15 cm, and the estimate found 456 m (the far mountains, blurred by 7.6 px, kept
    more detail than it)."""
    from tasks.core.image import srgb_to_linear
    from tasks.enhance.lens import focus_distance

    p = defaults(od.OutdoorDatasetConfig, aperture_samples=16, dof_views=1)
    sc = od.build_scene(p, od.build_dem(p))
    view = od.render_outdoor_view(sc, 0, {**p, "index": 0})
    est, _ = focus_distance(srgb_to_linear(view.dof_reference), view.dof_depth_z_m, 0.02, 1.0)
    assert abs(est / p["dof_focus_m"] - 1.0) < 0.1, est  # measured 12.6 m with 48 samples
