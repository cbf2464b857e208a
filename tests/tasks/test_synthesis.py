"""tasks.synthesis.stage: the novel path's cameras and a novel frame of a known scene."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.graph import PlanError
from pipeline.taskdef import defaults
from tasks.core.geometry import camera_center, compose, look_at
from tasks.synthesis import stage
from tests.tasks.test_warp import BACKGROUND, H, K, W, pose_at, psnr, render_planes


def test_a_keypoint_offset_moves_the_camera_in_its_own_frame():
    pose = look_at([1.0, 0.0, 0.0], [1.0, 5.0, 0.0])  # looking along world +y
    cameras = {"a": (K, pose)}
    name, K_out, moved = stage.path_keypoint({"view": "a", "offset": [0.0, 0.0, 0.5]}, cameras)
    assert name == "a"
    np.testing.assert_allclose(K_out, K)
    np.testing.assert_allclose(camera_center(moved), [1.0, 0.5, 0.0], atol=1e-12)  # forward
    np.testing.assert_allclose(moved[:, :3], pose[:, :3])  # same orientation
    _, _, same = stage.path_keypoint("a", cameras)
    np.testing.assert_allclose(same, pose)


@pytest.mark.parametrize(
    ("item", "says"),
    [
        ("nope", "'nope' is not a registered view"),
        ({"view": "a", "offset": [1, 2]}, "offset of a must be 3 finite numbers"),
        ({"camera": "a"}, "give a view's name"),
    ],
)
def test_a_bad_keypoint_is_refused_with_its_name(item, says):
    with pytest.raises(PlanError, match=says):
        stage.path_keypoint(item, {"a": (K, pose_at([0, 0, 0]))})


def test_path_frames_are_uniform_in_distance_over_unequal_segments():
    keys = [(K, pose_at([0, 0, 0])), (K * 1.0, pose_at([1, 0, 0])), (K, pose_at([1, 3, 0]))]
    cams = stage.path_cameras(keys, 9)  # 4 m in all: a frame every 0.5 m
    centres = np.array([camera_center(p) for _, p in cams])
    np.testing.assert_allclose(centres[0], [0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(centres[2], [1, 0, 0], atol=1e-12)  # the corner is a frame
    np.testing.assert_allclose(centres[-1], [1, 3, 0], atol=1e-12)
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    np.testing.assert_allclose(steps, 0.5, atol=1e-12)
    assert len(stage.path_cameras(keys[:1], 9)) == 1  # one camera: one frame


def test_path_intrinsics_are_interpolated_with_the_pose():
    K2 = K.copy()
    K2[0, 0] = K2[1, 1] = 2 * K[0, 0]  # zoom in
    cams = stage.path_cameras([(K, pose_at([0, 0, 0])), (K2, pose_at([0, 0, 1]))], 3)
    assert cams[1][0][0, 0] == pytest.approx(1.5 * K[0, 0])


def test_a_novel_frame_between_two_sources_reproduces_the_scene():
    near = (2.0, -0.3, 0.3, -0.25, 0.25)
    planes = [near, BACKGROUND]

    def rendered(name, centre):
        rgb, depth = render_planes(centre, planes)
        return SimpleNamespace(name=name, rgb=rgb, K=K, depth_z_m=depth,
                               cam_from_world=pose_at(centre))  # fmt: skip

    sources = [rendered("l", [-0.1, 0, 0]), rendered("r", [0.1, 0, 0])]
    target = [0.03, 0.02, 0.1]  # between them and 10 cm forward: no photo of it exists
    params = {
        **defaults(stage.DibrConfig, depth="ground_truth"),
        "index": 0,
        "K": K.tolist(),
        "cam_from_world": pose_at(target).tolist(),
        "width": W,
        "height": H,
    }
    frame = stage._novel_frame("dibr", params, sources)
    truth, _ = render_planes(target, planes)
    assert frame.rgb.shape == (H, W, 3)
    assert frame.coverage > 0.97  # the sources see all but the slivers the near plane hides
    assert psnr(frame.rgb, truth, np.ones((H, W), bool)) > 33.0
    assert frame.sources == ["l", "r"]
    np.testing.assert_allclose(frame.cam_from_world, compose(np.eye(3), -np.array(target)))


def test_a_held_out_view_that_cannot_be_placed_says_why_and_builds_no_sources():
    from tasks.core.artifacts import ImageArtifact

    model = SimpleNamespace(names=["a", "b"], registered=np.array([True, False]))
    photo = np.zeros((4, 4, 3), np.uint8)
    ok_a = ImageArtifact(name="a", source="file", ok=True, rgb=photo)
    unread = ImageArtifact(name="a", source="file", ok=False, problem="bad")
    unregistered = ImageArtifact(name="b", source="file", ok=True, rgb=photo)
    elsewhere = ImageArtifact(name="c", source="file", ok=True, rgb=photo)
    assert stage._target_problem(ok_a, model) == ""
    assert stage._target_problem(unread, model) == "image unreadable"
    assert stage._target_problem(unregistered, model) == "not registered by sfm"
    assert stage._target_problem(elsewhere, model) == "not registered by sfm"
    params = {"depth": "densify"}
    # sources=None: building them would fail, so a result proves none were built
    out = stage._synthesise("dibr", params, unregistered, None, model, None)
    assert out.name == "b" and out.problem == "not registered by sfm" and out.method == "dibr"
