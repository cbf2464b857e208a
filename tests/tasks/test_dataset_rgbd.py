"""dataset=rgbd: folder layout, intrinsics, trajectories (.log / TUM), bad input."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pipeline.graph import GraphBuilder
from tasks.core.artifacts import InputError
from tasks.core.geometry import compose, look_at
from tasks.datasets import rgbd as D
from tasks.io.trajectory import (
    quat_to_rot,
    read_log_trajectory,
    read_trajectory,
    read_tum_trajectory,
    rot_to_quat,
    write_log_trajectory,
    write_tum_trajectory,
)
from tests.conftest import DATA, needs_data
from tests.tasks.planning import run_node

W, H = 64, 48


def plan(cfg: dict):
    """The dataset stage planned by the engine's graph builder (nothing runs)."""
    g = GraphBuilder(config={"dataset": {"impl": "tasks.datasets.rgbd:plan_rgbd", **cfg}})
    return g.stage("dataset")


run = run_node


def _poses(n):
    return np.array([look_at([np.cos(a), np.sin(a), 0.3], [0, 0, 0]) for a in np.linspace(0, 1, n)])


def _make_seq(root, n=4, color_dir="color", traj=True, json_k=True):
    (root / color_dir).mkdir(parents=True)
    (root / "depth").mkdir()
    rng = np.random.default_rng(0)
    for i in range(n):
        cv2.imwrite(
            str(root / color_dir / f"{i:05d}.jpg"), rng.integers(0, 255, (H, W, 3), np.uint8)
        )
        depth = np.full((H, W), 1500, np.uint16)
        depth[:5] = 0
        cv2.imwrite(str(root / "depth" / f"{i:05d}.png"), depth)
    if json_k:
        K = [50.0, 0, 0, 0, 50.0, 0, 31.5, 23.5, 1]
        (root / "camera.json").write_text(
            json.dumps({"width": W, "height": H, "intrinsic_matrix": K})
        )
    if traj:
        write_log_trajectory(root / "trajectory.log", _poses(n))
    return root


def _cfg(path, **kw):
    return {**D.DEFAULT_PARAMS, "path": str(path), **kw}


def test_plan_reads_sequence(tmp_path):
    seq = _make_seq(tmp_path / "seq")
    out = plan(_cfg(seq))
    assert list(out.views) == ["00000", "00001", "00002", "00003"]
    assert out.views["00000"].path.endswith("color/00000.jpg") and not out.ground_truth
    meta = run(out.meta)
    assert meta.poses_known and meta.metric
    assert meta.source == "RGB-D sequence of 4 frames"  # no path in a content-keyed result
    np.testing.assert_allclose(meta.cam_from_world, _poses(4), atol=1e-12)
    np.testing.assert_allclose(meta.K[0], [[50, 0, 31.5], [0, 50, 23.5], [0, 0, 1]])
    node = out.depth_frames["00002"]
    assert node.label == "dataset.depth[00002]" and node.view == "00002"
    frame = run(node)
    assert frame.depth_raw.shape == (H, W) and frame.depth_raw.dtype == np.uint16
    assert np.isnan(frame.depth_m[0, 0]) and frame.depth_m[10, 10] == pytest.approx(1.5)
    np.testing.assert_allclose(frame.cam_from_world, _poses(4)[2], atol=1e-12)
    np.testing.assert_allclose(frame.K, meta.K[0])
    assert frame.source == "file" and str(seq) not in json.dumps(node.params)


def test_moving_the_sequence_keeps_every_key(tmp_path):
    seq = _make_seq(tmp_path / "seq")
    before = plan(_cfg(seq))
    moved = tmp_path / "moved"
    seq.rename(moved)
    after = plan(_cfg(moved))
    assert after.meta.key == before.meta.key
    assert [n.key for n in after.depth_frames.values()] == [
        n.key for n in before.depth_frames.values()
    ]
    assert str(moved) in after.meta.describes


def test_appending_frames_keeps_the_earlier_frames_keys(tmp_path):
    seq = _make_seq(tmp_path / "seq", n=4)
    short = plan(_cfg(seq, limit=3))
    full = plan(_cfg(seq))
    for name, node in short.depth_frames.items():
        assert full.depth_frames[name].key == node.key
    assert full.meta.key != short.meta.key


def test_stride_limit_and_params_intrinsics(tmp_path):
    seq = _make_seq(tmp_path / "seq", n=6, color_dir="image", json_k=False)
    with pytest.raises(InputError, match="intrinsics"):
        plan(_cfg(seq))
    out = plan(_cfg(seq, fx=50, fy=50, cx=31.5, cy=23.5, stride=2, limit=2))
    assert list(out.views) == ["00000", "00002"]
    frame = run(out.depth_frames["00002"])
    np.testing.assert_allclose(frame.cam_from_world, _poses(6)[2], atol=1e-12)
    np.testing.assert_allclose(frame.K, [[50, 0, 31.5], [0, 50, 23.5], [0, 0, 1]])
    np.testing.assert_allclose(run(out.meta).K[1], frame.K)


def test_log_round_trip(tmp_path):
    poses = _poses(5)
    write_log_trajectory(tmp_path / "t.log", poses)
    np.testing.assert_allclose(read_log_trajectory(tmp_path / "t.log"), poses, atol=1e-12)


def test_tum_round_trip_and_timestamps(tmp_path):
    poses = _poses(5)
    stamps = 1305031102.175304 + 0.033 * np.arange(5)
    write_tum_trajectory(tmp_path / "gt.txt", stamps, poses)
    ts, back = read_tum_trajectory(tmp_path / "gt.txt")
    np.testing.assert_allclose(ts, stamps)
    np.testing.assert_allclose(back, poses, atol=1e-9)
    # frames named by timestamp are matched by time, not by order
    stems = [f"{t + 0.004:.6f}" for t in stamps[[3, 1]]]
    sel = read_trajectory(tmp_path / "gt.txt", "tum", stems)
    np.testing.assert_allclose(sel, poses[[3, 1]], atol=1e-9)


def test_quaternion_convention():
    # 90 degrees about z: (x, y, z, w) = (0, 0, sin 45, cos 45)
    R = quat_to_rot([0, 0, np.sqrt(0.5), np.sqrt(0.5)])
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(rot_to_quat(R), [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)


@pytest.mark.parametrize(
    "bad, match",
    [
        ("8bit", "uint8, expected 16-bit"),
        ("rgb", "3 channels"),
        ("size", "32x24, expected 64x48"),
        ("zero", "all zero"),
    ],
)
def test_bad_depth_png(tmp_path, bad, match):
    seq = _make_seq(tmp_path / "seq")
    p = seq / "depth" / "00001.png"
    img = {
        "8bit": np.full((H, W), 9, np.uint8),
        "rgb": np.full((H, W, 3), 9, np.uint16),
        "size": np.full((24, 32), 1000, np.uint16),
        "zero": np.zeros((H, W), np.uint16),
    }[bad]
    cv2.imwrite(str(p), img)
    out = plan(_cfg(seq))
    with pytest.raises(InputError, match=match) as exc:
        run(out.depth_frames["00001"])
    assert str(p) in str(exc.value)


def test_missing_depth_frame(tmp_path):
    seq = _make_seq(tmp_path / "seq")
    (seq / "depth" / "00002.png").unlink()
    with pytest.raises(InputError, match="depth frame missing") as exc:
        plan(_cfg(seq))
    assert "00002.png" in str(exc.value) and "color/00002.jpg" in str(exc.value)


def test_short_trajectory(tmp_path):
    seq = _make_seq(tmp_path / "seq")
    write_log_trajectory(seq / "trajectory.log", _poses(3))
    with pytest.raises(InputError, match="3 poses but the sequence has 4 frames") as exc:
        plan(_cfg(seq))
    assert "trajectory.log" in str(exc.value)


def test_malformed_files(tmp_path):
    seq = _make_seq(tmp_path / "seq")
    (seq / "trajectory.log").write_text("0 0 1\n1 0 0\n")
    with pytest.raises(InputError, match="trajectory.log"):
        plan(_cfg(seq))
    (seq / "camera.json").write_text("{not json")
    with pytest.raises(InputError, match="camera.json"):
        plan(_cfg(seq, trajectory=None))


@needs_data("redwood_rgbd5")
def test_redwood_plan():
    out = plan(_cfg(DATA / "redwood_rgbd5"))
    assert len(out.views) == 5
    meta = run(out.meta)
    assert meta.poses_known and meta.width == [640] * 5
    # world_from_cam of frame 0 from trajectory.log
    wfc = np.linalg.inv(np.vstack([meta.cam_from_world[0], [0, 0, 0, 1]]))
    assert wfc[0, 3] == pytest.approx(-0.31057997014702826)
    frame = run(next(iter(out.depth_frames.values())))
    assert 0.3 < frame.valid_fraction <= 1.0
    assert np.nanmedian(frame.depth_m) == pytest.approx(2.0, abs=1.0)
    assert compose(np.eye(3), np.zeros(3)).shape == (3, 4)
