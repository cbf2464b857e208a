"""Tests of tasks.datasets.stereo: both folder layouts, calibration, bad input, the pipeline
run on a folder of pairs (stereo.<pair>.bad1), and the Middlebury data when present."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pipeline.graph import GraphBuilder
from pipeline.taskdef import defaults
from tasks.core.artifacts import InputError
from tasks.datasets import stereo as DS
from tasks.dense import stereo as S
from tasks.sparse.ingest import IngestConfig
from tests.conftest import DATA, needs_data
from tests.tasks.planning import run_node

SGBM = defaults(S.SgbmStereoConfig)

H, W = 120, 160
SHIFT = 6  # right(x) = left(x + 6): disparity 6 px everywhere


def _texture(seed: int, width: int = W) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (H, width)).astype(np.float32), (0, 0), 1.2)
    tex = (tex - tex.min()) / (tex.max() - tex.min()) * 255.0
    return np.repeat(np.clip(tex + 0.5, 0, 255).astype(np.uint8)[:, :, None], 3, axis=2)


def write_pair(folder, name, seed=0, right_width=W):
    left = _texture(seed)
    right = np.roll(left, -SHIFT, axis=1)[:, :right_width]
    (folder / "left").mkdir(parents=True, exist_ok=True)
    (folder / "right").mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / "left" / f"{name}.png"), left)
    cv2.imwrite(str(folder / "right" / f"{name}.png"), right)
    return left


def plan(cfg: dict):
    """The dataset stage planned by the engine's graph builder (nothing runs)."""
    g = GraphBuilder(config={"dataset": {"impl": "tasks.datasets.stereo:plan_stereo", **cfg}})
    return g.stage("dataset")


run = run_node


def test_folders_layout_with_calibration_and_ground_truth(tmp_path):
    write_pair(tmp_path, "a", 0)
    write_pair(tmp_path, "b", 1)
    (tmp_path / "disparity").mkdir()
    gt16 = np.full((H, W), SHIFT * 256, np.uint16)
    gt16[:, :10] = 0  # unknown
    cv2.imwrite(str(tmp_path / "disparity" / "a.png"), gt16)
    calib = {
        "focal_px": 200.0,
        "baseline_m": 0.1,
        "cx": 80.0,
        "disparity_scale": 256,
        "pairs": {"b": {"baseline_m": 0.2}},
    }
    (tmp_path / "stereo.json").write_text(json.dumps(calib))
    out = plan({**DS.DEFAULT_PARAMS, "path": str(tmp_path)})
    labels = [n.label for n in out.stereo_pairs.values()]
    assert labels == ["dataset.stereo_pair[a]", "dataset.stereo_pair[b]"]
    assert list(out.views) == ["a", "b"] and not out.ground_truth
    assert out.views["a"].path.endswith("left/a.png")
    assert {v.camera_group for v in out.views.values()} == {"a", "b"}
    a = run(out.stereo_pairs["a"])
    assert a.left.shape == (H, W, 3) and a.right.shape == (H, W, 3)
    np.testing.assert_allclose(a.K, [[200, 0, 80], [0, 200, (H - 1) / 2], [0, 0, 1]])
    assert out.stereo_pairs["a"].files["gt"].endswith("disparity/a.png")
    assert a.baseline_m == 0.1 and a.gt_source == "file" and a.left_source == "file"
    assert np.isnan(a.gt_disparity_px[:, :10]).all()
    assert np.nanmin(a.gt_disparity_px) == np.nanmax(a.gt_disparity_px) == SHIFT
    b = run(out.stereo_pairs["b"])
    assert b.baseline_m == 0.2 and b.gt_disparity_px.size == 0 and b.gt_source == ""
    meta = run(out.meta)
    assert meta.names == ["a", "b"] and meta.width == [W, W] and not meta.poses_known
    np.testing.assert_allclose(meta.K[0], a.K)
    assert meta.source == "2 stereo pairs"
    # the stereo stage on it: depth z = b f / d, and scores against the ground truth
    sd = S._pair_task(SGBM, a)
    inner = sd.disparity_px[10:-10, 20:-20]
    assert np.mean(np.abs(inner - SHIFT) <= 0.25) > 0.95
    np.testing.assert_allclose(
        np.nanmedian(sd.depth_z_m[10:-10, 20:-20]), 0.1 * 200 / SHIFT, rtol=0.01
    )
    m = S._pair_metrics_task({}, [sd, S._pair_task(SGBM, b)], [a, b]).values
    assert m["stereo.a.bad1"] < 0.05 and m["stereo.views"] == 1
    assert "stereo.b.bad1" not in m and m["stereo.b.valid_share"] > 0.9


def test_npy_ground_truth_and_options_as_calibration(tmp_path):
    write_pair(tmp_path, "p", 2)
    (tmp_path / "disparity").mkdir()
    gt = np.full((H, W), float(SHIFT), np.float32)
    gt[0] = np.nan
    np.save(tmp_path / "disparity" / "p.npy", gt)
    cfg = {**DS.DEFAULT_PARAMS, "path": str(tmp_path), "focal_px": 100, "baseline_m": 0.05}
    pair = run(plan(cfg).stereo_pairs["p"])
    assert pair.K[0, 0] == 100 and pair.baseline_m == 0.05
    assert np.isnan(pair.gt_disparity_px[0]).all() and np.nanmax(pair.gt_disparity_px) == SHIFT


def test_no_calibration_gives_disparity_only(tmp_path):
    write_pair(tmp_path, "p", 3)
    pair = run(plan({**DS.DEFAULT_PARAMS, "path": str(tmp_path)}).stereo_pairs["p"])
    assert np.isnan(pair.K).all() and np.isnan(pair.baseline_m)
    sd = S._pair_task(SGBM, pair)
    assert np.isnan(sd.depth_z_m).all()
    assert np.nanmedian(sd.disparity_px) == pytest.approx(SHIFT, abs=0.05)


def test_bad_input_names_the_file(tmp_path):
    write_pair(tmp_path, "a", 0)
    cfg = {**DS.DEFAULT_PARAMS, "path": str(tmp_path)}
    (tmp_path / "left" / "b.png").write_bytes((tmp_path / "left" / "a.png").read_bytes())
    with pytest.raises(InputError, match=r"right/b\.png: right image missing.*left/b\.png"):
        plan(cfg)
    (tmp_path / "left" / "b.png").unlink()
    write_pair(tmp_path, "c", 1, right_width=W - 10)
    with pytest.raises(
        InputError, match=r"different sizes: .*left/c\.png is 160x120, .*right/c\.png is 150x120"
    ):
        plan(cfg)
    for k in ("left", "right"):
        (tmp_path / k / "c.png").unlink()
    (tmp_path / "stereo.json").write_text(json.dumps({"focal_px": 500, "baseline_m": -0.1}))
    with pytest.raises(InputError, match=r"stereo\.json: baseline_m=-0\.1 must be > 0"):
        plan(cfg)
    (tmp_path / "stereo.json").write_text(json.dumps({"focal_px": 500, "pairs": {"a": {"x": 1}}}))
    with pytest.raises(InputError, match=r"stereo\.json: unknown keys \['x'\]"):
        plan(cfg)
    (tmp_path / "stereo.json").unlink()
    with pytest.raises(InputError, match=r"dataset\.baseline_m: baseline_m=0 must be > 0"):
        plan({**cfg, "baseline_m": 0})
    with pytest.raises(InputError, match=r"dataset\.pairs: \['zz'\] not found"):
        plan({**cfg, "pairs": ["zz"]})
    with pytest.raises(InputError, match="no such folder"):
        plan({**cfg, "path": str(tmp_path / "nope")})
    # Middlebury layout: a sub-folder with a left image but no right one
    mb = tmp_path / "mb"
    (mb / "teddy").mkdir(parents=True)
    cv2.imwrite(str(mb / "teddy" / "im2.png"), _texture(5))
    with pytest.raises(InputError, match=r"teddy/im6\.png: right image missing"):
        plan({**cfg, "path": str(mb)})
    # a ground truth of another size, read by the pair task
    write_pair(tmp_path, "a", 0)
    (tmp_path / "disparity").mkdir()
    cv2.imwrite(str(tmp_path / "disparity" / "a.png"), np.ones((H, W - 1), np.uint8))
    node = plan(cfg).stereo_pairs["a"]
    with pytest.raises(InputError, match=r"disparity/a\.png: ground truth is 159x120"):
        run(node)


def test_middlebury_layout_one_folder_per_pair(tmp_path):
    for k, name in enumerate(("venus", "cones")):
        d = tmp_path / name
        d.mkdir()
        left = _texture(k)
        cv2.imwrite(str(d / "im2.png"), left)
        cv2.imwrite(str(d / "im6.png"), np.roll(left, -SHIFT, axis=1))
        if name == "cones":  # 2003: disp2.png at 4 per px
            cv2.imwrite(str(d / "disp2.png"), np.full((H, W), 4 * SHIFT, np.uint8))
    (tmp_path / "notes").mkdir()  # no pair: skipped with a warning
    out = plan({**DS.DEFAULT_PARAMS, "path": str(tmp_path)})
    assert list(out.views) == ["cones", "venus"]
    cones = run(out.stereo_pairs["cones"])
    assert out.stereo_pairs["cones"].files["gt"].endswith("disp2.png")
    assert np.nanmax(cones.gt_disparity_px) == SHIFT and cones.gt_source == "file"
    assert run(out.stereo_pairs["venus"]).gt_disparity_px.size == 0
    # the folder itself may be the pair
    out = plan({**DS.DEFAULT_PARAMS, "path": str(tmp_path / "venus")})
    assert list(out.views) == ["venus"]


def test_moving_the_folder_keeps_every_key_and_calibration_is_read_by_the_tasks(tmp_path):
    data = tmp_path / "pairs"
    for k in range(2):
        write_pair(data, f"p{k}", k)
    (data / "stereo.json").write_text(json.dumps({"focal_px": 200, "baseline_m": 0.1}))
    before = plan({**DS.DEFAULT_PARAMS, "path": str(data)})
    for n in before.stereo_pairs.values():  # data and declared values only: no K from the plan
        assert set(n.params) == {"name", "gt_scale", *DS.PAIR_KEYS}
    moved = tmp_path / "moved"
    data.rename(moved)
    after = plan({**DS.DEFAULT_PARAMS, "path": str(moved)})
    assert after.meta.key == before.meta.key
    assert [n.key for n in after.stereo_pairs.values()] == [
        n.key for n in before.stereo_pairs.values()
    ]
    # a dataset option the file does not give reaches the pairs through their declared reads
    cy = plan({**DS.DEFAULT_PARAMS, "path": str(moved), "cy": 50.0})
    assert all(cy.stereo_pairs[n].key != after.stereo_pairs[n].key for n in after.views)
    assert run(cy.stereo_pairs["p0"]).K[1, 2] == 50.0


def test_pipeline_run_on_a_folder_of_pairs(tmp_path):
    from pipeline.app import run as run_pipeline

    data = tmp_path / "pairs"
    for k in range(3):
        write_pair(data, f"p{k}", k)
    (data / "disparity").mkdir()
    for k in range(3):
        np.save(data / "disparity" / f"p{k}.npy", np.full((H, W), float(SHIFT), np.float32))
    (data / "stereo.json").write_text(json.dumps({"focal_px": 200, "baseline_m": 0.1}))
    config = {
        "dataset": {"impl": "tasks.datasets.stereo:plan_stereo", **DS.DEFAULT_PARAMS},
        "ingest": {
            "impl": "tasks.sparse.ingest:plan_ingest",
            **defaults(IngestConfig, min_images=1),
        },
        "stereo": {"impl": "tasks.dense.stereo:plan_sgbm", **SGBM},
        "cache": {"root": str(tmp_path / "cache")},
        "cluster": {"kind": "threads", "workers": 2},
    }
    config["dataset"]["path"] = str(data)
    man = run_pipeline(config, tmp_path / "run")
    labels = {t["name"] for t in man["tasks"]}
    assert {"stereo.sgbm[p0]", "dataset.stereo_pair[p2]", "stereo.metrics"} <= labels
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["stereo.views"] == 3 and m["stereo.bad1"] < 0.1, m
    assert (tmp_path / "run" / "stereo" / "p0_disparity.png").is_file()


@needs_data("middlebury_stereo")
def test_middlebury_folder_scales_as_the_benchmark():
    out = plan({**DS.DEFAULT_PARAMS, "path": str(DATA / "middlebury_stereo"), "pairs": ["tsukuba"]})
    assert list(out.views) == ["tsukuba"]
    pair = run(out.stereo_pairs["tsukuba"])
    _, _, gt, _ = S.read_middlebury_pair(DATA / "middlebury_stereo" / "tsukuba")
    np.testing.assert_array_equal(pair.gt_disparity_px, gt)  # disp3.pgm at 16 per px
    assert np.nanmax(pair.gt_disparity_px) == 14.0
