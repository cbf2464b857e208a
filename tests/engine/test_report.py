"""The run report (pipeline/report.py): building it from a run folder, the app hook, sweeps,
the sparse-points picture of the sfm stage, and the pages in headless Chromium."""

from __future__ import annotations

import json
import logging
import re
import time
from dataclasses import dataclass
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline import report
from pipeline.app import RunError, run
from pipeline.taskdef import task
from tasks.core.artifacts import ImageArtifact, SparseModel
from tasks.core.geometry import look_at
from tests.conftest import cli, manifest, shared_cache
from tests.engine import toy

# ------------------------------------------------------------------------------------------
# Helpers
# ------------------------------------------------------------------------------------------


class _Page(HTMLParser):
    """The <img> sources, <a> targets, section ids and text of a page."""

    def __init__(self):
        super().__init__()
        self.images, self.links, self.sections, self.text = [], [], [], []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.images.append(a["src"])
        elif tag == "a" and "href" in a:
            self.links.append(a["href"])
        elif tag == "section":
            self.sections.append(a.get("id"))

    def handle_data(self, data):
        self.text.append(data)


def parse(path: Path) -> _Page:
    page = _Page()
    page.feed(Path(path).read_text())
    page.body = " ".join(page.text)
    return page


def png(path: Path, w: int = 40, h: int = 30, colour=(200, 30, 30)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", (w, h), colour).save(path)


def _task(label: str, stage: str, status: str, seconds: float) -> dict:
    name = label.split("[")[0]
    key = f"{name}-{abs(hash(label)) % 10**8:08d}"
    return {"name": label, "task": name, "stage": stage, "key": key, "status": status,
            "seconds": seconds}  # fmt: skip


def fake_run(tmp_path: Path) -> Path:
    """A run folder as app.run() leaves it, written by hand: every kind of export."""
    run_dir = tmp_path / "run"
    png(run_dir / "depth" / "v0_depth.png", 64, 48)
    png(run_dir / "views" / "a.png")  # an exported folder with pictures
    png(run_dir / "views" / "sub" / "b.png")
    depth_mm = np.tile(np.arange(1000, 1640, 10, dtype=np.uint16), (48, 1))  # 16-bit data
    depth_mm[:, :8] = 0  # no value
    Image.fromarray(depth_mm).save(run_dir / "depth" / "v0_depth_mm.png")
    (run_dir / "dense.ply").write_text("ply\n")
    (run_dir / "measurements.json").write_text(
        json.dumps(
            {
                "units": "m",
                "scale_source": "depth camera",
                "objects": [
                    {"name": "box", "dims_m": [0.3, 0.2, 0.1], "volume_m3": 0.006},
                    {"name": "sphere<script>", "volume_m3": 0.0042, "fit": {"rms_m": 0.001}},
                ],
            }
        )
    )
    (run_dir / "metrics.json").write_text(
        json.dumps({"sfm.registered_views": 24, "dense.fscore": 0.9123456, "dense.tau_m": 0.005})
    )
    tasks = [
        _task("sfm.map", "sfm", "computed", 2.5),
        _task("densify.depth[v0]", "densify", "cached", 0.0),
        _task("fuse.points", "fuse", "computed", 1.25),
    ]
    exports = {
        "depth_v0": "depth/v0_depth.png",
        "depth_mm_v0": "depth/v0_depth_mm.png",
        "views": "views",
        "dense": "dense.ply",
        "measurements": "measurements.json",
        "gone": "gone.png",  # listed but not on disk: must not become a broken <img>
        "outside": "../elsewhere.png",  # outside the run folder: never shown
        "metrics": "metrics.json",
    }
    stages = {
        "depth_v0": "densify",
        "depth_mm_v0": "densify",
        "views": "views",
        "dense": "fuse",
        "measurements": "measure",
    }
    man = {"tasks": tasks, "exports": exports, "export_stages": stages, "seconds": 4.2}
    man["config"] = {"experiment": "fake", "cache": {"root": "outputs/cache"}, "fuse": {"a": 1}}
    png(tmp_path / "elsewhere.png")
    (run_dir / "run.json").write_text(json.dumps(man))
    return run_dir


def resolved_images(page_path: Path) -> list[Path]:
    """The files the page's <img> elements point at; fails on any that does not exist."""
    out = []
    for src in parse(page_path).images:
        assert not src.startswith(("http:", "https:", "//", "data:")), src
        f = (page_path.parent / src).resolve()
        assert f.is_file(), f"{page_path}: <img src={src!r}> does not resolve"
        out.append(f)
    return out


# ------------------------------------------------------------------------------------------
# Building the report from a run folder
# ------------------------------------------------------------------------------------------


def test_report_of_a_fake_run_folder(tmp_path):
    run_dir = fake_run(tmp_path)
    path = report.write_report(run_dir)
    assert path == run_dir.resolve() / "report.html"
    page = parse(path)
    assert page.sections == [
        "metrics", "pictures", "measurements", "files", "tasks", "config"
    ]  # fmt: skip
    imgs = resolved_images(path)
    rel = sorted(p.relative_to(run_dir.resolve()).as_posix() for p in imgs)
    preview = "report_files/data/depth__v0_depth_mm.png"
    assert rel == ["depth/v0_depth.png", preview, "views/a.png", "views/sub/b.png"]
    # the 16-bit picture is data: the page shows a colour preview and links the original
    assert (
        "depth/v0_depth_mm.png" in page.links
        and "I;16 values 1080 (blue) to 1630 (red)" in page.body
    )
    with Image.open(run_dir / preview) as im:
        rgb = np.asarray(im.convert("RGB")).astype(int)
    assert (rgb[:, :8] == 0).all()  # no value: black
    assert rgb[0, 8, 2] > rgb[0, 8, 0] and rgb[0, -1, 0] > rgb[0, -1, 2]  # blue to red
    text = path.read_text()
    # pictures grouped by the stage that exported them, in export order
    assert (
        text.index("<h3>densify</h3>")
        < text.index("depth/v0_depth.png")
        < text.index("<h3>views</h3>")
    )
    # metrics grouped by prefix, 4 significant digits
    assert "<h3>dense</h3>" in text and "<h3>sfm</h3>" in text and "0.9123" in text
    assert "0.9123456" not in text
    # task table: statuses, keys and totals (2 computed, 1 cached, 3.75 task seconds)
    man = json.loads((run_dir / "run.json").read_text())
    assert all(t["key"] in text for t in man["tasks"])
    total_row = text[text.index("<tr class='total'>") :].split("</tr>")[0]
    cells = re.findall(r"<td[^>]*>([^<]*)</td>", total_row)
    assert cells == ["all", "3", "2", "1", "0", "0", "0", "3.75"]  # computed, cached, waited, ...
    # measurements: one row per object, nested fields flattened, markup escaped
    heads = re.findall(r"<th[^>]*>([^<]*)</th>", text)
    assert {"fit.rms_m", "volume_m3"} <= set(heads) and "dims_m" not in heads
    assert '"dims_m": [' in text.replace("&quot;", '"')  # vectors: in the JSON below
    assert "sphere&lt;script&gt;" in text and "<script>" not in text
    assert "scale_source" in text and "depth camera" in text
    # non-picture exports are links; a missing one is said to be missing
    assert "dense.ply" in page.links and "measurements.json" in page.links
    assert "gone.png" not in page.links and "missing" in page.body
    assert not any("elsewhere" in s for s in page.images + page.links)
    # the configuration as YAML
    assert "experiment: fake" in text and "fuse:\n  a: 1" in text
    assert "report.html" not in page.links  # the page does not list itself


def test_report_of_a_failed_run_shows_the_paragraph(tmp_path):
    run_dir = tmp_path / "failed"
    run_dir.mkdir()
    (run_dir / "error.log").write_text("Traceback ...")
    man = {
        "tasks": [{"name": "t", "stage": "s", "key": "t-1", "status": "failed", "seconds": 0.0}],
        "exports": {},
        "config": {},
        "error": "Task t failed on view_003: <bad> input",
    }
    text = report.write_report(run_dir, man).read_text()
    assert "The run failed" in text and "view_003: &lt;bad&gt; input" in text
    assert "href='error.log'" in text and "failed" in text
    assert parse(run_dir / "report.html").sections[0] == "failure"


def test_report_needs_a_manifest(tmp_path):
    with pytest.raises(FileNotFoundError, match="run.json"):
        report.write_report(tmp_path)


def test_metric_groups_split_long_groups_by_second_part():
    names = [f"dense.m{i}" for i in range(20)] + [f"dense.mvs_only.m{i}" for i in range(6)]
    names += ["dense.box.fscore", "dense.box.completeness", "sfm.points"]
    groups = report.metric_groups(names)
    assert list(groups) == ["dense", "dense.mvs_only", "sfm"]
    assert len(groups["dense.mvs_only"]) == 6 and len(groups["dense"]) == 22
    assert "dense.box.fscore" in groups["dense"]  # 2 names: stays in its parent group
    assert report.metric_groups(["a.b", "a.c.d"]) == {"a": ["a.b", "a.c.d"]}


# ------------------------------------------------------------------------------------------
# The sparse-points picture of the sfm stage
# ------------------------------------------------------------------------------------------


def synthetic_model(n_views: int = 8, metric: bool = False) -> SparseModel:
    """Points on a flat 4 x 2 x 0.2 slab, cameras on a ring above it looking at its centre."""
    rng = np.random.default_rng(0)
    pts = rng.uniform([-2, -1, -0.1], [2, 1, 0.1], size=(3000, 3))
    poses = []
    for k in range(n_views):
        a = 2 * np.pi * k / n_views
        poses.append(look_at(np.array([3 * np.cos(a), 3 * np.sin(a), 1.5]), np.zeros(3)))
    poses = np.stack(poses)
    reg = np.ones(n_views, bool)
    reg[-1] = False
    poses[-1] = np.nan
    return SparseModel(
        names=[f"v{k}" for k in range(n_views)],
        width=[64] * n_views,
        height=[48] * n_views,
        registered=reg,
        K=np.tile(np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]), (n_views, 1, 1)),
        dist=np.zeros((n_views, 4)),
        cam_from_world=poses,
        points_xyz=pts,
        points_rgb=np.full((len(pts), 3), 90, np.uint8),
        points_error_px=np.zeros(len(pts)),
        metric=metric,
    )


def test_picture_axes_put_the_thin_direction_last():
    from tasks.sparse.sfm import _picture_axes

    rng = np.random.default_rng(1)
    pts = rng.uniform([-2, -1, -0.1], [2, 1, 0.1], size=(2000, 3))
    rot = look_at(np.array([1.0, 2.0, 3.0]), np.zeros(3))[:, :3]  # any rotation
    axes, labels = _picture_axes(pts @ rot.T, metric=False)
    # rows are unit vectors of a right-handed frame along x, y, z of the slab (up to sign)
    np.testing.assert_allclose(axes @ axes.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(axes) == pytest.approx(1.0)
    back = np.abs(axes @ rot)  # in the slab's frame
    assert back[0, 0] > 0.99 and back[1, 1] > 0.99 and back[2, 2] > 0.99
    assert labels[2] == "axis 3 (least spread)"
    # The walls of a square room (isotropic in the floor plane: PCA alone picks any
    # direction there), turned by 30 degrees: axis 1 comes out along a wall.
    t = rng.uniform(-1, 1, 4000)
    side = rng.integers(0, 4, 4000)
    xy = np.where(side[:, None] < 2, np.c_[np.sign(side - 0.5) * 1.0, t], 0)
    xy = xy + np.where(side[:, None] >= 2, np.c_[t, np.sign(side - 2.5) * 1.0], 0)
    walls = np.c_[xy, rng.uniform(0, 0.6, 4000)]
    a = np.deg2rad(30.0)
    turn = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    axes, _ = _picture_axes(walls @ turn.T, metric=False)
    along = np.abs(axes[0] @ turn[:, :2])  # |cos| to the two wall directions
    assert along.max() > np.cos(np.deg2rad(1.5)), along
    assert abs(axes[2, 2]) > 0.99  # the vertical is the least spread
    axes, labels = _picture_axes(pts, metric=True)  # metric: world axes as they are
    assert labels == ["x", "y", "z"] and np.array_equal(axes, np.eye(3))


def test_sfm_export_writes_the_sparse_picture(tmp_path):
    from tasks.sparse.sfm import export_model

    exported = export_model(synthetic_model(), tmp_path)
    assert exported["sparse_points"] == "sparse_points.png"
    with Image.open(tmp_path / "sparse_points.png") as im:
        rgb = np.asarray(im.convert("RGB")).astype(int)
    assert rgb.shape[1] > 2 * rgb.shape[0]  # three panels side by side
    red = (np.abs(rgb - [214, 39, 40]).sum(axis=2) < 40).sum()  # camera markers (tab:red)
    grey = (np.abs(rgb - 90).sum(axis=2) < 40).sum()  # the points' colour
    assert red > 200 and grey > 2000, (red, grey)
    assert (tmp_path / "sparse" / "points3D.txt").is_file()  # the COLMAP model is unchanged


def test_sparse_picture_of_an_empty_model(tmp_path):
    from tasks.sparse.sfm import write_points_picture

    empty = SparseModel(names=["a"], width=[1], height=[1], registered=np.zeros(1, bool))
    empty.cam_from_world = np.full((1, 3, 4), np.nan)
    write_points_picture(empty, tmp_path / "p.png")
    with Image.open(tmp_path / "p.png") as im:
        assert im.size[0] > 0


# ------------------------------------------------------------------------------------------
# The hook in app.run(), with the toy stages and a stage that exports pictures
# ------------------------------------------------------------------------------------------


@task("pictures.make", version="1", reads=("blue",))
def _picture(params) -> ImageArtifact:
    h, w = 48, 64
    y, x = np.mgrid[0:h, 0:w]
    rgb = np.stack([x * 4, y * 5, np.full_like(x, params["blue"])], axis=-1).astype(np.uint8)
    return ImageArtifact(name=params["name"], source="synthetic", ok=True, rgb=rgb)


@task("pictures.sparse", version="1")
def _sparse(params) -> SparseModel:
    return synthetic_model()


def export_picture(image: ImageArtifact, run_dir: Path) -> dict:
    out = Path(run_dir) / "pictures"
    out.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image.rgb).save(out / f"{image.name}.png")
    Image.fromarray(image.rgb).save(out / f"{image.name}.jpg", quality=90)
    side = np.concatenate([image.rgb, 255 - image.rgb, image.rgb // 2], axis=1)  # a triptych
    (out / "heldout").mkdir(exist_ok=True)
    Image.fromarray(side).save(out / "heldout" / f"{image.name}.png")
    (Path(run_dir) / "measurements.json").write_text(
        json.dumps({"units": "m", "objects": {"box": {"dim_x_m": 0.25, "volume_m3": 0.01}}})
    )
    return {
        f"picture_{image.name}": f"pictures/{image.name}.png",
        f"photo_{image.name}": f"pictures/{image.name}.jpg",
        "heldout": "pictures/heldout",
        "measurements": "measurements.json",
    }


def export_sparse(model: SparseModel, run_dir: Path) -> dict:
    from tasks.sparse.sfm import export_model

    return export_model(model, run_dir)


@dataclass(frozen=True)
class PicturesOutput:
    picture: object
    sparse: object


def plan_pictures(cfg: dict, g) -> PicturesOutput:
    g.stage("ingest")  # after the toy sum, so that the run has metrics too
    pic = g.task(_picture, params={"name": "gradient"}, exports=export_picture)
    sparse = g.task(_sparse, exports=export_sparse)
    return PicturesOutput(picture=pic, sparse=sparse)


def toy_with_pictures(cache_root: Path, **overrides) -> dict:
    cfg = toy.config(cache_root, **overrides)
    cfg["pictures"] = {"impl": "tests.engine.test_report:plan_pictures", "blue": 100}
    return cfg


def test_run_writes_the_report_and_records_export_stages(tmp_path):
    man = run(toy_with_pictures(tmp_path / "cache"), tmp_path / "r1")
    assert man["exports"]["report"] == "report.html"
    on_disk = manifest(tmp_path / "r1")
    assert on_disk["exports"]["report"] == "report.html"
    st = on_disk["export_stages"]
    assert st["total"] == "ingest" and st["picture_gradient"] == "pictures"
    assert st["sparse_points"] == "pictures" and set(st) == set(on_disk["exports"])
    imgs = resolved_images(tmp_path / "r1" / "report.html")
    names = sorted(p.relative_to((tmp_path / "r1").resolve()).as_posix() for p in imgs)
    assert names == [
        "pictures/gradient.jpg",
        "pictures/gradient.png",
        "pictures/heldout/gradient.png",
        "sparse_points.png",
    ]
    text = (tmp_path / "r1" / "report.html").read_text()
    metrics = text[text.index("<section id='metrics'>") : text.index("<section id='pictures'>")]
    assert "<h3>toy</h3>" in metrics and "toy.total" not in metrics  # grouped by prefix
    assert '<td>total</td><td class="num">27</td>' in metrics
    assert re.search(r"<th[^>]*>dim_x_m</th>", text)  # measurements.json as a table
    assert "class='badge computed'" in text
    m2 = run(toy_with_pictures(tmp_path / "cache"), tmp_path / "r2")  # all cached
    assert {t["status"] for t in m2["tasks"]} == {"cached"}
    assert "class='badge computed'" not in (tmp_path / "r2" / "report.html").read_text()


def test_a_failing_report_never_fails_the_run(tmp_path, monkeypatch, caplog):
    def broken(run_dir, manifest=None):
        raise ValueError("injected")

    monkeypatch.setattr(report, "write_report", broken)
    with caplog.at_level(logging.WARNING, logger="pipeline"):
        man = run(toy.config(tmp_path / "cache"), tmp_path / "r")
    assert "report" not in man["exports"] and "report" not in manifest(tmp_path / "r")["exports"]
    assert any("injected" in r.getMessage() for r in caplog.records)
    assert not (tmp_path / "r" / "report.html").exists()


def test_failed_run_writes_a_report_with_the_paragraph(tmp_path):
    with pytest.raises(RunError) as err:
        run(toy.config(tmp_path / "cache", dataset__n=2, dataset__fail_item=1), tmp_path / "r")
    text = (tmp_path / "r" / "report.html").read_text()
    assert "The run failed" in text and "refusing on purpose" in text
    assert str(err.value).split(":")[0] in text
    assert manifest(tmp_path / "r")["exports"]["report"] == "report.html"


def test_failure_while_planning_writes_a_report_too(tmp_path):
    cfg = toy.config(tmp_path / "cache", dataset__n=2, dataset__fail_item=1)
    cfg["ingest"] = {"impl": "tests.engine.toy:plan_dynamic", "threshold": 0.5}  # g.value()
    with pytest.raises(RunError, match="refusing on purpose"):
        run(cfg, tmp_path / "r")
    text = (tmp_path / "r" / "report.html").read_text()
    assert "The run failed" in text and "refusing on purpose" in text
    man = manifest(tmp_path / "r")  # run.json too, with the tasks planned so far
    assert "refusing on purpose" in man["error"] and man["exports"]["report"] == "report.html"
    status = {t["name"]: t["status"] for t in man["tasks"]}
    assert "failed" in status.values() and "computed" in status.values()
    assert (tmp_path / "r" / "error.log").read_text()


# ------------------------------------------------------------------------------------------
# Sweeps: job folders of a Hydra multirun
# ------------------------------------------------------------------------------------------


def _multirun(sweep: Path, task_overrides: list[str]) -> None:
    """The parts of Hydra's multirun.yaml (and .hydra/overrides.yaml) the report reads."""
    from omegaconf import OmegaConf

    sweep.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(
        {"hydra": {"overrides": {"task": task_overrides}, "sweep": {"dir": str(sweep)}}},
        sweep / "multirun.yaml",
    )


def _job(sweep: Path, num: int, overrides: list[str]) -> Path:
    import yaml

    job = sweep / str(num)
    (job / ".hydra").mkdir(parents=True, exist_ok=True)
    (job / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    return job


def test_sweep_report_plots_metrics_against_the_swept_value(tmp_path):
    sweep = tmp_path / "sweep"
    _multirun(sweep, ["+experiment=toy", "ingest.offset=0.0,1.5,4.0", "~views"])
    cache = tmp_path / "cache"
    offsets = [0.0, 1.5, 4.0]
    for i, off in enumerate(offsets[:2]):
        job = _job(sweep, i, ["+experiment=toy", f"ingest.offset={off}", "~views"])
        run(toy_with_pictures(cache, ingest__offset=off), job)
        if i == 0:  # one finished job: nothing to plot yet, and the page says so
            assert "No plots yet" in (job / "report.html").read_text()
    _job(sweep, 2, ["+experiment=toy", "ingest.offset=4.0", "~views"])  # started, not done

    s = report.read_sweep(sweep)
    assert s.params == ["ingest.offset"] and s.expected_jobs == 3
    assert s.planned == {"ingest.offset": ["0.0", "1.5", "4.0"]}
    assert [j.status for j in s.jobs] == ["finished", "finished", "running"]
    assert [j.name for j in s.jobs] == ["0", "1", "2"]
    assert [j.values["ingest.offset"] for j in s.jobs] == offsets
    assert [j.metrics["toy.total"] for j in s.jobs[:2]] == [27.0, 28.5]  # 27 + offset
    figures = dict(report.sweep_figures(s))
    assert "toy.png" in figures and "run.png" in figures  # toy.total varies; run.seconds too
    with Image.open(sweep / "report_files" / "toy.png") as im:
        assert im.size[0] > 100
    page = parse(sweep / "report.html")
    assert page.sections == ["runs", "plots", "metrics"]
    assert "0/report.html" in page.links and "1/report.html" in page.links
    assert "2 of 3 runs finished" in page.body
    assert {Path(p).name for p in resolved_images(sweep / "report.html")} >= {"toy.png"}
    # the job's own report carries the sweep section with plots inside the run folder
    job_page = parse(sweep / "1" / "report.html")
    assert "sweep" in job_page.sections and "../report.html" in job_page.links
    job_imgs = resolved_images(sweep / "1" / "report.html")
    assert (sweep / "1" / "report_files" / "sweep_toy.png").resolve() in job_imgs
    assert all(p.is_relative_to((sweep / "1").resolve()) for p in job_imgs)


def test_sweep_plots_a_second_parameter_as_lines_and_categories(tmp_path):
    sweep = tmp_path / "sweep"
    _multirun(sweep, ["fuse=a,b", "x.y=1,2"])
    for n, (f, y) in enumerate([("a", 1), ("a", 2), ("b", 1), ("b", 2)]):
        job = _job(sweep, n, [f"fuse={f}", f"x.y={y}"])
        (job / "metrics.json").write_text(json.dumps({"m.v": n * 1.0, "m.const": 3}))
        (job / "run.json").write_text(json.dumps({"tasks": [], "exports": {}, "config": {}}))
    s = report.read_sweep(sweep)
    assert s.params == ["fuse", "x.y"] and s.expected_jobs == 4
    figures = report.sweep_figures(s)
    assert [f for f, _ in figures] == ["m.png"]  # m.const and run.computed_tasks do not vary
    path = report.write_sweep_report(sweep)
    assert "m.const" in path.read_text()  # still in the metrics table


# ------------------------------------------------------------------------------------------
# Headless Chromium: no console errors, every picture loads
# ------------------------------------------------------------------------------------------


def open_page(driver, path: Path) -> tuple[list[str], list[dict]]:
    """Load a page; returns (its SEVERE console messages, the state of each <img>)."""
    driver.get_log("browser")  # drop what earlier pages logged
    driver.get(Path(path).resolve().as_uri())  # returns after the load event: images done
    images = driver.execute_script(
        "return Array.from(document.images).map(i => ({src: i.currentSrc || i.src,"
        " complete: i.complete, w: i.naturalWidth, h: i.naturalHeight}));"
    )
    errors = [e["message"] for e in driver.get_log("browser") if e["level"] == "SEVERE"]
    return errors, images


def assert_page_ok(driver, path: Path, n_images: int) -> None:
    errors, images = open_page(driver, path)
    assert errors == [], errors
    assert len(images) == n_images, [i["src"] for i in images]
    bad = [i["src"] for i in images if not (i["complete"] and i["w"] > 0 and i["h"] > 0)]
    assert bad == [], bad
    assert all(i["src"].startswith("file://") for i in images)  # nothing from the network


def test_browser_check_catches_a_broken_picture(browser, tmp_path):
    """The check itself: a missing picture and a script error are both caught."""
    png(tmp_path / "ok.png")
    (tmp_path / "p.html").write_text(
        "<!DOCTYPE html><img src='ok.png'><img src='missing.png'><script>undefined_fn()</script>"
    )
    errors, images = open_page(browser, tmp_path / "p.html")
    assert [i["w"] > 0 for i in images] == [True, False]
    assert any("missing.png" in e for e in errors) and any("undefined_fn" in e for e in errors)


def test_reports_open_in_headless_chromium(browser, tmp_path):
    t0 = time.perf_counter()
    sweep = tmp_path / "sweep"
    _multirun(sweep, ["pictures.blue=10,200"])
    for i, blue in enumerate((10, 200)):
        job = _job(sweep, i, [f"pictures.blue={blue}"])
        cfg = toy_with_pictures(tmp_path / "cache")
        cfg["pictures"]["blue"] = blue
        run(cfg, job)
    built = time.perf_counter() - t0
    # 4 exported pictures + the sweep plots (toy.total does not vary; run.* does)
    n_plots = len(list((sweep / "1" / "report_files").glob("sweep_*.png")))
    assert n_plots >= 1
    assert_page_ok(browser, sweep / "1" / "report.html", 4 + n_plots)
    assert_page_ok(browser, sweep / "0" / "report.html", 4)  # written when 1 run had finished
    assert_page_ok(browser, sweep / "report.html", n_plots)
    checked = time.perf_counter() - t0 - built
    print(f"built 2 runs in {built:.1f} s; 3 pages checked in {checked:.1f} s")


@pytest.mark.slow
def test_reports_of_a_real_indoor_sweep_open_in_chromium(browser, tmp_path, tmp_path_factory):
    """A real Hydra multirun of SfM on the built-in scene (on the cache the end-to-end modules
    share: the second job, and the later SfM of the same scene, take it from the cache)."""
    sweep = tmp_path / "sweep"
    cli(
        "-m",
        "+experiment=indoor_dense",
        "~views",
        "~densify",
        "~fuse",
        "cluster.workers=1,2",  # changes no key
        f"hydra.sweep.dir={sweep}",
        f"cache.root={shared_cache(tmp_path_factory)}",
    )
    for job in ("0", "1"):
        man = manifest(sweep / job)
        assert man["exports"]["report"] == "report.html"
        assert man["export_stages"]["sparse_points"] == "sfm"
        imgs = resolved_images(sweep / job / "report.html")
        assert (sweep / job / "sparse_points.png").resolve() in imgs
        assert_page_ok(browser, sweep / job / "report.html", len(imgs))
        text = (sweep / job / "report.html").read_text()
        assert "<h3>sfm</h3>" in text and "registered_views" in text
    s = report.read_sweep(sweep)
    assert s.params == ["cluster.workers"]
    assert [j.values["cluster.workers"] for j in s.jobs] == [1, 2]
    assert [j.status for j in s.jobs] == ["finished", "finished"]
    assert_page_ok(browser, sweep / "report.html", len(resolved_images(sweep / "report.html")))
