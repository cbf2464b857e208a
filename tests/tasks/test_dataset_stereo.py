"""Tests of tasks.dataset_stereo: both folder layouts, calibration, bad input, the pipeline
run on a folder of pairs (stereo.<pair>.bad1), and the Middlebury data when present."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from tasks import dataset_stereo as DS
from tasks import stereo as S
from tasks.artifacts import InputError
from tests.conftest import DATA, needs_data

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


class _G:
    """Records the declared tasks; runs nothing."""

    def __init__(self):
        self.tasks = []

    def task(self, fn, **kw):
        self.tasks.append((fn, kw))
        return kw.get("label") or kw["name"]


def _run(fn, kw):
    return fn(kw.get("params") or {}, **(kw.get("files") or {}))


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
    g = _G()
    out = DS.plan_stereo({**DS.DEFAULT_PARAMS, "path": str(tmp_path)}, g)
    assert out["stereo_pairs"] == ["dataset.stereo_pair[a]", "dataset.stereo_pair[b]"]
    assert [v["name"] for v in out["views"]] == ["a", "b"]
    assert out["views"][0]["path"].endswith("left/a.png")
    assert {v["camera_group"] for v in out["views"]} == {"a", "b"}
    a = _run(*g.tasks[0])
    assert a.left.shape == (H, W, 3) and a.right.shape == (H, W, 3)
    np.testing.assert_allclose(a.K, [[200, 0, 80], [0, 200, (H - 1) / 2], [0, 0, 1]])
    assert a.baseline_m == 0.1 and a.gt_source.endswith("disparity/a.png")
    assert np.isnan(a.gt_disparity_px[:, :10]).all()
    assert np.nanmin(a.gt_disparity_px) == np.nanmax(a.gt_disparity_px) == SHIFT
    b = _run(*g.tasks[1])
    assert b.baseline_m == 0.2 and b.gt_disparity_px.size == 0
    meta = _run(*g.tasks[2])
    assert meta.names == ["a", "b"] and meta.width == [W, W] and not meta.poses_known
    # the stereo stage on it: depth z = b f / d, and scores against the ground truth
    sd = S._pair_task(dict(S.DEFAULT_PARAMS), a)
    inner = sd.disparity_px[10:-10, 20:-20]
    assert np.mean(np.abs(inner - SHIFT) <= 0.25) > 0.95
    np.testing.assert_allclose(
        np.nanmedian(sd.depth_z_m[10:-10, 20:-20]), 0.1 * 200 / SHIFT, rtol=0.01
    )
    m = S._pair_metrics_task({}, [sd, S._pair_task(dict(S.DEFAULT_PARAMS), b)], [a, b]).values
    assert m["stereo.a.bad1"] < 0.05 and m["stereo.views"] == 1
    assert "stereo.b.bad1" not in m and m["stereo.b.valid_share"] > 0.9


def test_npy_ground_truth_and_options_as_calibration(tmp_path):
    write_pair(tmp_path, "p", 2)
    (tmp_path / "disparity").mkdir()
    gt = np.full((H, W), float(SHIFT), np.float32)
    gt[0] = np.nan
    np.save(tmp_path / "disparity" / "p.npy", gt)
    g = _G()
    cfg = {**DS.DEFAULT_PARAMS, "path": str(tmp_path), "focal_px": 100, "baseline_m": 0.05}
    DS.plan_stereo(cfg, g)
    pair = _run(*g.tasks[0])
    assert pair.K[0, 0] == 100 and pair.baseline_m == 0.05
    assert np.isnan(pair.gt_disparity_px[0]).all() and np.nanmax(pair.gt_disparity_px) == SHIFT


def test_no_calibration_gives_disparity_only(tmp_path):
    write_pair(tmp_path, "p", 3)
    g = _G()
    DS.plan_stereo({**DS.DEFAULT_PARAMS, "path": str(tmp_path)}, g)
    pair = _run(*g.tasks[0])
    assert np.isnan(pair.K).all() and np.isnan(pair.baseline_m)
    sd = S._pair_task(dict(S.DEFAULT_PARAMS), pair)
    assert np.isnan(sd.depth_z_m).all()
    assert np.nanmedian(sd.disparity_px) == pytest.approx(SHIFT, abs=0.05)


def test_bad_input_names_the_file(tmp_path):
    write_pair(tmp_path, "a", 0)
    cfg = {**DS.DEFAULT_PARAMS, "path": str(tmp_path)}
    (tmp_path / "left" / "b.png").write_bytes((tmp_path / "left" / "a.png").read_bytes())
    with pytest.raises(InputError, match=r"right/b\.png: right image missing.*left/b\.png"):
        DS.plan_stereo(cfg, _G())
    (tmp_path / "left" / "b.png").unlink()
    write_pair(tmp_path, "c", 1, right_width=W - 10)
    with pytest.raises(
        InputError, match=r"different sizes: .*left/c\.png is 160x120, .*right/c\.png is 150x120"
    ):
        DS.plan_stereo(cfg, _G())
    for k in ("left", "right"):
        (tmp_path / k / "c.png").unlink()
    (tmp_path / "stereo.json").write_text(json.dumps({"focal_px": 500, "baseline_m": -0.1}))
    with pytest.raises(InputError, match=r"stereo\.json: baseline_m=-0\.1 must be > 0"):
        DS.plan_stereo(cfg, _G())
    (tmp_path / "stereo.json").write_text(json.dumps({"focal_px": 500, "pairs": {"a": {"x": 1}}}))
    with pytest.raises(InputError, match=r"stereo\.json: unknown keys \['x'\]"):
        DS.plan_stereo(cfg, _G())
    (tmp_path / "stereo.json").unlink()
    with pytest.raises(InputError, match=r"dataset\.baseline_m: baseline_m=0 must be > 0"):
        DS.plan_stereo({**cfg, "baseline_m": 0}, _G())
    with pytest.raises(InputError, match=r"dataset\.pairs: \['zz'\] not found"):
        DS.plan_stereo({**cfg, "pairs": ["zz"]}, _G())
    with pytest.raises(InputError, match="no such folder"):
        DS.plan_stereo({**cfg, "path": str(tmp_path / "nope")}, _G())
    # Middlebury layout: a sub-folder with a left image but no right one
    mb = tmp_path / "mb"
    (mb / "teddy").mkdir(parents=True)
    cv2.imwrite(str(mb / "teddy" / "im2.png"), _texture(5))
    with pytest.raises(InputError, match=r"teddy/im6\.png: right image missing"):
        DS.plan_stereo({**cfg, "path": str(mb)}, _G())
    # a ground truth of another size, read by the pair task
    write_pair(tmp_path, "a", 0)
    (tmp_path / "disparity").mkdir()
    cv2.imwrite(str(tmp_path / "disparity" / "a.png"), np.ones((H, W - 1), np.uint8))
    g = _G()
    DS.plan_stereo(cfg, g)
    with pytest.raises(InputError, match=r"disparity/a\.png: ground truth is 159x120"):
        _run(*g.tasks[0])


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
    g = _G()
    out = DS.plan_stereo({**DS.DEFAULT_PARAMS, "path": str(tmp_path)}, g)
    assert [v["name"] for v in out["views"]] == ["cones", "venus"]
    cones = _run(*g.tasks[0])
    assert np.nanmax(cones.gt_disparity_px) == SHIFT and cones.gt_source.endswith("disp2.png")
    assert _run(*g.tasks[1]).gt_disparity_px.size == 0
    # the folder itself may be the pair
    g = _G()
    out = DS.plan_stereo({**DS.DEFAULT_PARAMS, "path": str(tmp_path / "venus")}, g)
    assert [v["name"] for v in out["views"]] == ["venus"]


def test_pipeline_run_on_a_folder_of_pairs(tmp_path):
    from pipeline.app import run

    data = tmp_path / "pairs"
    for k in range(3):
        write_pair(data, f"p{k}", k)
    (data / "disparity").mkdir()
    for k in range(3):
        np.save(data / "disparity" / f"p{k}.npy", np.full((H, W), float(SHIFT), np.float32))
    (data / "stereo.json").write_text(json.dumps({"focal_px": 200, "baseline_m": 0.1}))
    config = {
        "dataset": {"impl": "tasks.dataset_stereo:plan_stereo", **DS.DEFAULT_PARAMS},
        "ingest": {"impl": "tasks.ingest:plan_ingest", "max_size": None, "min_images": 1},
        "stereo": {"impl": "tasks.stereo:plan_sgbm", **S.DEFAULT_PARAMS},
        "cache": {"root": str(tmp_path / "cache")},
        "cluster": {"kind": "threads", "workers": 2},
    }
    config["dataset"]["path"] = str(data)
    man = run(config, tmp_path / "run")
    labels = {t["name"] for t in man["tasks"]}
    assert {"stereo.sgbm[p0]", "dataset.stereo_pair[p2]", "stereo.metrics"} <= labels
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["stereo.views"] == 3 and m["stereo.bad1"] < 0.1, m
    assert (tmp_path / "run" / "stereo" / "p0_disparity.png").is_file()


@needs_data("middlebury_stereo")
def test_middlebury_folder_scales_as_the_benchmark():
    g = _G()
    out = DS.plan_stereo(
        {**DS.DEFAULT_PARAMS, "path": str(DATA / "middlebury_stereo"), "pairs": ["tsukuba"]}, g
    )
    assert [v["name"] for v in out["views"]] == ["tsukuba"]
    pair = _run(*g.tasks[0])
    _, _, gt, _ = S.read_middlebury_pair(DATA / "middlebury_stereo" / "tsukuba")
    np.testing.assert_array_equal(pair.gt_disparity_px, gt)  # disp3.pgm at 16 per px
    assert np.nanmax(pair.gt_disparity_px) == 14.0
