"""tasks.core.procpool: GIL-holding calls in worker processes, in place where that cannot be."""

from __future__ import annotations

import os

import numpy as np

from tasks.core import procpool


def _pid_and_sum(x: np.ndarray) -> tuple[int, float]:
    return os.getpid(), float(x.sum())


def test_a_call_runs_in_another_process_and_returns_its_result():
    pid, total = procpool.call(_pid_and_sum, np.arange(10.0))
    assert pid != os.getpid() and total == 45.0


def test_the_switch_runs_the_call_in_place(monkeypatch):
    monkeypatch.setenv("RECON_NO_PROCESS_POOL", "1")
    pid, total = procpool.call(_pid_and_sum, np.ones(3))
    assert pid == os.getpid() and total == 3.0


def test_sift_in_a_worker_is_bit_identical_to_sift_in_place(monkeypatch):
    from pipeline.taskdef import defaults
    from tasks.core.artifacts import ImageArtifact
    from tasks.sparse import sfm

    rng = np.random.default_rng(0)
    rgb = (rng.random((240, 320, 3)) * 255).astype(np.uint8)
    rgb = np.ascontiguousarray(np.repeat(np.repeat(rgb[::8, ::8], 8, 0), 8, 1))
    image = ImageArtifact(
        name="v", source="render", ok=True, problem="", rgb=rgb, camera_group="", scale=1.0
    )
    p = defaults(sfm.ColmapSfmConfig)
    pooled = sfm.extract_features(image, None, p)
    monkeypatch.setenv("RECON_NO_PROCESS_POOL", "1")
    in_place = sfm.extract_features(image, None, p)
    assert len(pooled.keypoints) > 50
    np.testing.assert_array_equal(pooled.keypoints, in_place.keypoints)
    np.testing.assert_array_equal(pooled.descriptors, in_place.descriptors)
