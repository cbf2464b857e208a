"""Next-frame prediction (tasks/core/motion.py, tasks/synthesis/future.py) on a scene traced
here: a textured wall 3 m away and a textured square card 1.8 m away that slides at constant
velocity, seen by a camera that moves sideways.  Every pixel is traced analytically, so the
true motion and the true next frame are known."""

from __future__ import annotations

import numpy as np
import pytest

from tasks.core.geometry import intrinsics, look_at
from tasks.core.motion import Frame, estimate_motions, extrapolate, fit_rigid
from tasks.synthesis.future import DEFAULT_PARAMS, predict_frame, scores

W, H = 200, 150
K = intrinsics(170.0, 170.0, (W - 1) / 2, (H - 1) / 2)
WALL_Y = 3.0  # the wall is the plane y = 3 (world: x right, y forward, z up)
CARD_Y = 1.8
CARD_HALF = 0.22
CARD_START = np.array([-0.25, CARD_Y, 0.0])
CARD_VELOCITY = np.array([0.03, 0.0, 0.01])  # m per frame
CAMERA_STEP = np.array([0.02, 0.0, 0.0])  # m per frame

PARAMS = {**DEFAULT_PARAMS, "n_planes": 48, "min_pixels": 100}


def _texture(x: np.ndarray, y: np.ndarray, phase: float) -> np.ndarray:
    """Smooth colour texture (sRGB 0..255) of plane coordinates x, y in metres."""
    r = 0.5 + 0.25 * np.sin(23 * x + phase) + 0.2 * np.sin(31 * y + 2 * x)
    g = 0.5 + 0.25 * np.sin(17 * y - phase) + 0.2 * np.cos(29 * x - 3 * y)
    b = 0.5 + 0.3 * np.sin(13 * (x + y) + 0.7 * phase)
    return np.clip(np.stack([r, g, b], axis=-1) * 255, 0, 255)


def camera(t: float) -> np.ndarray:
    eye = np.array([0.0, 0.0, 0.0]) + t * CAMERA_STEP
    return look_at(eye, eye + np.array([0.0, 1.0, 0.0]))


def trace(t: float, card_moves: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb uint8, depth_z_m, on_card bool) of frame t."""
    pose = camera(t)
    R, tt = pose[:, :3], pose[:, 3]
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    rays = rays_cam @ R  # world directions (z-depth 1 along the optical axis)
    centre = -R.T @ tt
    card = CARD_START + (t * CARD_VELOCITY if card_moves else 0.0)
    s_card = (CARD_Y - centre[1]) / rays[..., 1]
    p_card = centre + s_card[..., None] * rays
    local = p_card - card
    on = (np.abs(local[..., 0]) < CARD_HALF) & (np.abs(local[..., 2]) < CARD_HALF)
    s_wall = (WALL_Y - centre[1]) / rays[..., 1]
    p_wall = centre + s_wall[..., None] * rays
    rgb = _texture(p_wall[..., 0], p_wall[..., 2], 0.0)
    rgb[on] = _texture(local[on][:, 0] * 2.0, local[on][:, 2] * 2.0, 1.3)
    depth = np.where(on, s_card, s_wall).astype(np.float32)  # rays have z = 1: z-depth
    return np.rint(rgb).astype(np.uint8), depth, on


def frame(t: float, card_moves: bool = True) -> Frame:
    rgb, d, _ = trace(t, card_moves)
    return Frame(f"f{t:g}", rgb, d, K, camera(t), float(t))


def test_a_static_scene_is_predicted_by_the_static_warp_up_to_resampling():
    a, b = frame(0, card_moves=False), frame(2, card_moves=False)
    real, _, _ = trace(3, card_moves=False)
    pred = predict_frame(a, b, K, camera(3), 3.0, W, H, "mpi", PARAMS)
    assert pred.segments == []  # nothing moved, nothing found moving
    inner = np.zeros((H, W), bool)
    inner[4:-4, 4:-12] = True  # the strip the camera's motion reveals at the right edge
    assert scores(pred.rgb, real, inner & pred.covered, 7)["psnr_db"] > 35.0
    # f(n - 2) only fills what f(n) does not see: the static warp exactly
    alone = predict_frame(a, b, K, camera(3), 3.0, W, H, "mpi", {**PARAMS, "blend": 0.0})
    assert np.array_equal(alone.rgb, alone.static_rgb)
    # mixed in where both see the wall: on noise-free frames there is nothing to average, and
    # f(0)'s warp over three frames of motion resamples a little worse than f(2)'s over one
    # (measured 45.99 against 46.28 dB)
    blended = scores(pred.rgb, real, inner, 7)["psnr_db"]
    assert blended > scores(alone.rgb, real, inner, 7)["psnr_db"] - 0.6


def test_blending_two_noisy_frames_of_a_static_scene_halves_nearly_the_noise():
    """Independent sensor noise of sigma 3 grey levels on f(0) and f(2): f(2) warped alone
    carries all of its noise to the prediction, f(0) mixed in with weight w (at most
    ``blend``) leaves (1 - w)^2 + w^2 of its variance, 0.55 at w = 0.35: 2.6 dB, where the
    static warp's resampling error is small against the noise."""
    rng = np.random.default_rng(3)

    def noisy(t):
        rgb, d, _ = trace(t, card_moves=False)
        n = rng.normal(0.0, 3.0, rgb.shape)
        return Frame(f"f{t:g}", np.clip(np.rint(rgb + n), 0, 255).astype(np.uint8), d, K,
                     camera(t), float(t))  # fmt: skip

    a, b = noisy(0), noisy(2)
    real, _, _ = trace(3, card_moves=False)  # the noise-free truth: what is predicted
    inner = np.zeros((H, W), bool)
    inner[4:-4, 4:-12] = True
    pred = predict_frame(a, b, K, camera(3), 3.0, W, H, "dibr", PARAMS)
    gain = scores(pred.rgb, real, inner, 7)["psnr_db"] - scores(pred.static_rgb, real, inner,
                                                                7)["psnr_db"]  # fmt: skip
    assert 1.0 < gain < 3.0, gain


def test_a_constant_velocity_card_is_extrapolated_to_its_true_position():
    a, b = frame(0), frame(2)
    motions = estimate_motions(a, b, min_pixels=100)
    assert len(motions) == 1
    m = motions[0]
    # the motion over two frames is the card's translation, no rotation
    assert np.allclose(m.motion[:3, :3], np.eye(3), atol=5e-3)
    assert np.linalg.norm(m.motion[:3, 3] - 2 * CARD_VELOCITY) < 3e-3
    step = extrapolate(m.motion, 2.0, 1.0)
    card_next = CARD_START + 3 * CARD_VELOCITY
    card_now = CARD_START + 2 * CARD_VELOCITY
    assert np.linalg.norm(step[:3, :3] @ card_now + step[:3, 3] - card_next) < 2e-3
    # the segment is the card: nearly all its pixels, hardly any of the wall
    _, _, on_b = trace(2)
    assert (m.mask & on_b).sum() > 0.95 * on_b.sum()
    assert (m.mask & ~on_b).sum() < 0.04 * on_b.sum()  # a rim of the wall it uncovers


def test_the_prediction_moves_the_card_and_beats_the_static_warp_on_it():
    a, b = frame(0), frame(2)
    real, _, on_c = trace(3)
    pred = predict_frame(a, b, K, camera(3), 3.0, W, H, "mpi", PARAMS)
    s_pred = scores(pred.rgb, real, on_c, 7)
    s_static = scores(pred.static_rgb, real, on_c, 7)
    assert s_pred["psnr_db"] > s_static["psnr_db"] + 6.0
    assert s_pred["psnr_db"] > 30.0
    assert scores(pred.rgb, real, None, 7)["psnr_db"] > 30.0


@pytest.mark.parametrize("method", ["mpi", "dibr"])
def test_both_renderers_predict_the_moving_card(method):
    a, b = frame(0), frame(2)
    real, _, on_c = trace(3)
    pred = predict_frame(a, b, K, camera(3), 3.0, W, H, method, PARAMS)
    assert scores(pred.rgb, real, on_c, 7)["psnr_db"] > 28.0


def test_extrapolation_is_a_constant_velocity_screw():
    # a rotation of 10 degrees about the z axis through (1, 0, 0) plus 0.1 m up, over 2 frames
    a = np.radians(10.0)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    c = np.array([1.0, 0.0, 0.0])
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = Rz, c - Rz @ c + np.array([0.0, 0.0, 0.1])
    half = extrapolate(M, 2.0, 1.0)
    assert np.allclose(half @ half, M, atol=1e-12)
    p = np.array([2.0, 0.0, 0.0])  # on the circle of radius 1 about the axis
    q = half[:3, :3] @ p + half[:3, 3]
    assert np.isclose(np.linalg.norm(q[:2] - c[:2]), 1.0, atol=1e-12)
    assert np.isclose(q[2], 0.05, atol=1e-12)


def test_fit_rigid_ignores_outliers():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (200, 3))
    a = np.radians(7.0)
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    Y = X @ R.T + np.array([0.1, -0.2, 0.05])
    Y[:50] += rng.uniform(-0.5, 0.5, (50, 3))  # a quarter wrong
    M, inl = fit_rigid(X, Y, 0.01)
    assert np.allclose(M[:3, :3], R, atol=1e-9)
    assert inl[50:].all() and inl[:50].sum() < 5


def _off(pose: np.ndarray, shift_m, angle_deg: float) -> np.ndarray:
    """``pose`` (cam_from_world) with its camera moved by ``shift_m`` (camera frame) and turned
    by ``angle_deg`` about its x axis: the error of an estimated trajectory."""
    a = np.radians(angle_deg)
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    out = np.eye(4)
    out[:3] = pose
    err = np.eye(4)
    err[:3, :3], err[:3, 3] = R, -np.asarray(shift_m, float)
    return (err @ out)[:3]


def test_an_earlier_frame_off_its_pose_is_aligned_and_exact_poses_are_left_alone():
    """f(0)'s pose 3 cm and 0.6 degrees off (the card sliding as before): f(0)'s camera
    re-estimated from f(2)'s points and the flow is back within 5 mm and 0.1 degrees; with
    the exact poses nothing is corrected, though the card moves."""
    from tasks.core.motion import align_earlier, dense_flow

    a, b = frame(0), frame(2)
    flow = dense_flow(b.rgb, a.rgb)
    exact = align_earlier(a, b, flow)
    assert not exact.applied and exact.frame is a
    wrong = Frame(a.name, a.rgb, a.depth_z_m, a.K, _off(a.cam_from_world, [0.03, 0.0, 0.0], 0.6),
                  a.time)  # fmt: skip
    fit = align_earlier(wrong, b, flow)
    assert fit.applied and fit.aligned_share > fit.static_share + 0.3
    true, got = camera(0), fit.frame.cam_from_world
    centre = lambda p: -p[:, :3].T @ p[:, 3]  # noqa: E731
    assert np.linalg.norm(centre(got) - centre(true)) < 5e-3  # measured 3.1 mm
    cos = (np.trace(got[:, :3] @ true[:, :3].T) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 0.1


def test_a_wrong_pose_is_no_motion_once_aligned():
    """With f(0)'s pose off, without the alignment the whole wall seems to move (false
    segments, the prediction far below the static warp); with it the card alone moves and the
    prediction is as good as with the exact poses."""
    a, b = frame(0), frame(2)
    real, _, _ = trace(3)
    wrong = Frame(a.name, a.rgb, a.depth_z_m, a.K, _off(a.cam_from_world, [0.03, 0.0, 0.0], 0.6),
                  a.time)  # fmt: skip
    exact = predict_frame(a, b, K, camera(3), 3.0, W, H, "mpi", PARAMS)
    aligned = predict_frame(wrong, b, K, camera(3), 3.0, W, H, "mpi", PARAMS)
    plain = predict_frame(wrong, b, K, camera(3), 3.0, W, H, "mpi", {**PARAMS, "align": False})
    psnr = {k: scores(p.rgb, real, None, 7)["psnr_db"] for k, p in
            (("exact", exact), ("aligned", aligned), ("plain", plain))}  # fmt: skip
    print(psnr, len(exact.segments), len(aligned.segments), len(plain.segments))
    assert aligned.aligned and not exact.aligned
    assert len(aligned.segments) == len(exact.segments) == 1
    assert abs(psnr["aligned"] - psnr["exact"]) < 0.3
    assert psnr["aligned"] > psnr["plain"] + 1.0
