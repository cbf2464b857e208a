"""The run report (pipeline/report.py): building it from a run folder, the app hook, sweeps,
the sparse-points picture of the sfm stage, and the pages in headless Chromium."""

from __future__ import annotations

import base64
import io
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
    # the result first (headline figures: the fake run has no model for the viewer), then the
    # pictures, then the folded tables
    assert page.sections == [
        "result", "pictures", "metrics", "measurements", "files", "tasks", "config"
    ]  # fmt: skip
    imgs = resolved_images(path)
    rel = sorted({p.relative_to(run_dir.resolve()).as_posix() for p in imgs})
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
    # the first screen's strip: the first picture of each stage, the last stage first, no
    # data preview
    strip = text[text.index("<div class='strip'>") : text.index("<nav>")]
    assert strip.index("views/a.png") < strip.index("depth/v0_depth.png")
    assert "views/sub/b.png" not in strip and "report_files/data" not in strip
    # pictures grouped by the stage that exported them, in export order
    pictures = text[text.index("<section id='pictures'>") :]
    assert (
        pictures.index("<h3>densify</h3>")
        < pictures.index("depth/v0_depth.png")
        < pictures.index("<h3>views</h3>")
    )
    # every table below the pictures is folded
    for anchor in ("metrics", "measurements", "files", "tasks", "config"):
        assert f"<section id='{anchor}'><details><summary>" in text, anchor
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
# The first screen: headline figures in words and units, the model for the 3D viewer
# ------------------------------------------------------------------------------------------

HEADLINE_METRICS = {
    "sfm.registered_views": 23,
    "sfm.total_views": 24,
    "sfm.points": 10608,
    "dense.points": 625277,
    "mesh.faces": 149985,
    "mesh.vertices": 77989,
    "mesh.area_m2": 2.044,
    "heldout.psnr_db": 28.9357,
    "heldout.ssim": 0.94544,
    "heldout.coverage": 0.3934,
    "heldout.view_003.psnr_db": 28.3,
    "heldout.view_009.psnr_db": 29.1,
}
MEASUREMENTS = {
    "units": "m",
    "metric": True,
    "scale": {"source": "marker (ArUco, 6 views)", "rel_uncertainty": 0.0012},
    "objects": [
        {
            "name": "object_0",
            "gt_name": "box",
            "dimensions": {"length": 0.299961, "width": 0.200069, "height": 0.150009},
            "uncertainty": {"length": 0.00066, "width": 0.00066, "height": 0.00066},
            "area": 0.272518,
            "volume": 0.00901223,
        },
        {"name": "sphere", "dims_m": [0.16, 0.16, 0.16], "area_m2": 0.0806, "volume_m3": 0.00212},
    ],
}


def test_headline_figures_in_words_and_units(tmp_path):
    run_dir = fake_run(tmp_path)
    (run_dir / "metrics.json").write_text(json.dumps(HEADLINE_METRICS))
    (run_dir / "measurements.json").write_text(json.dumps(MEASUREMENTS))
    content = report.read_run(run_dir)
    rows = {k: re.sub("<[^>]+>", "", v).replace("\u00a0", " ") for k, v in report.headline(content)}
    assert rows["Views"] == "23 of 24 registered, 2 held out"
    assert rows["Points"] == "10,608 sparse (SfM), 625,277 dense"
    assert rows["Mesh"] == "149,985 faces, 77,989 vertices, surface 2.04 m²"
    assert rows["Held-out views"] == "PSNR 28.94 dB, SSIM 0.945, 39 % of pixels covered"
    assert rows["Scale"] == "metres, from the marker (ArUco, 6 views), ± 0.12 %"
    assert rows["Time"] == "4.2 s, 3 tasks (2 computed, 1 cached)"
    # the objects: one unit per column, chosen for the sizes (cm, cm², litres)
    table = report._objects_table(MEASUREMENTS)
    cells = [re.sub("<[^>]+>", "", c) for c in re.findall(r"<t[hd][^>]*>.*?</t[hd]>", table)]
    assert cells[:5] == ["object", "dimensions (cm)", "", "area (cm²)", "volume (L)"]
    assert cells[5:10] == ["box", "30.0 × 20.0 × 15.0", "± 0.07", "2,725", "9.01"]
    assert cells[10:15] == ["sphere", "16.0 × 16.0 × 16.0", "", "806", "2.12"]
    # arbitrary units: the numbers as they are, the unit named
    doc = {"units": "arbitrary units", "objects": [{"name": "a", "dims": [1.5, 2.0, 0.25]}]}
    cells = re.findall(r"<t[hd][^>]*>([^<]*)</t[hd]>", report._objects_table(doc))
    assert cells[1] == "dimensions (arbitrary units)" and cells[6] == "1.50 × 2.00 × 0.250"
    # the first screen of the page: the figures before every table
    text = report.write_report(run_dir).read_text()
    assert text.index("id='headline'") < text.index("<section id='metrics'>")
    assert "23</b> of 24 registered" in text and "30.0 × 20.0 × 15.0" in text


def test_headline_leaves_out_what_a_run_lacks(tmp_path):
    run_dir = tmp_path / "r"
    run_dir.mkdir()
    (run_dir / "metrics.json").write_text(json.dumps({"sfm.registered_views": 5}))
    man = {"tasks": [], "exports": {"metrics": "metrics.json"}, "config": {}}
    rows = dict(report.headline(report.read_run(run_dir, man)))
    assert list(rows) == ["Views"] and "5</b> registered" in rows["Views"]
    # no scale: the units say so, and what to set
    doc = {"units": "arbitrary units", "metric": False, "how_to_fix": "print a marker",
           "scale": {"source": None, "rel_uncertainty": 0.0}}  # fmt: skip
    (run_dir / "measurements.json").write_text(json.dumps(doc))
    man["exports"]["measurements"] = "measurements.json"
    rows = dict(report.headline(report.read_run(run_dir, man)))
    assert rows["Scale"] == "<b>arbitrary units</b> <span class='muted'>(print a marker)</span>"


def _grid(n: int):
    """A flat n x n grid of squares over [0, 1]^2 at z = 0: (vertices, faces)."""
    y, x = np.mgrid[0 : n + 1, 0 : n + 1] / n
    V = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    i = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]).ravel()
    F = np.r_[np.c_[i, i + 1, i + n + 2], np.c_[i, i + n + 2, i + n + 1]]
    return V, F


def write_textured_glb(path: Path, V, F, uv, image) -> None:
    """A textured mesh as the texture stage exports it (trimesh, uv in the OBJ convention)."""
    import trimesh

    path.parent.mkdir(parents=True, exist_ok=True)
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(image))
    visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    trimesh.Trimesh(V, F, visual=visual, process=False).export(str(path), file_type="glb")


def write_ply_mesh(path: Path, V, F=None, colors=None) -> None:
    from plyfile import PlyData, PlyElement

    fields = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vert = np.empty(len(V), fields)
    vert["x"], vert["y"], vert["z"] = V.T
    if colors is not None:
        vert["red"], vert["green"], vert["blue"] = np.asarray(colors).T
    elements = [PlyElement.describe(vert, "vertex")]
    if F is not None:
        face = np.empty(len(F), [("vertex_indices", "i4", (3,))])
        face["vertex_indices"] = F
        elements.append(PlyElement.describe(face, "face"))
    path.parent.mkdir(parents=True, exist_ok=True)
    PlyData(elements).write(str(path))


def test_find_model_prefers_the_texture_then_colours_then_a_plain_mesh_then_points(tmp_path):
    from pipeline.viewer import find_model

    V, F = _grid(4)
    rgb = np.full((len(V), 3), 90, np.uint8)
    rgb[::2] = 200
    write_ply_mesh(tmp_path / "dense.ply", V)  # points only
    write_ply_mesh(tmp_path / "mesh.ply", V, F, np.full((len(V), 3), 180))
    write_ply_mesh(tmp_path / "textured" / "mesh.ply", V, F, rgb)
    write_ply_mesh(tmp_path / "ground_truth" / "scene.ply", V, F, rgb)  # never the result
    write_textured_glb(
        tmp_path / "textured" / "mesh.glb", V, F, V[:, :2], np.zeros((4, 4, 3), np.uint8)
    )
    exports = {
        "ground_truth_mesh": "ground_truth/scene.ply",
        "dense": "dense.ply",
        "mesh": "mesh.ply",
        "textured_ply": "textured/mesh.ply",
        "textured_glb": "textured/mesh.glb",
    }
    order = []
    while exports:
        src = find_model(tmp_path, exports)
        order.append(None if src is None else (src.rel, src.kind))
        if src is None:
            break
        exports.pop(src.name)
    assert order == [
        ("textured/mesh.glb", "textured"),
        ("textured/mesh.ply", "mesh"),  # red / green / blue
        ("mesh.ply", "mesh"),
        ("dense.ply", "points"),
        None,  # the ground truth is left
    ]


def test_viewer_model_caps_faces_and_keeps_texture_coordinates(tmp_path, monkeypatch):
    """A flat grid whose texture coordinates are its x, y: after the viewer's decimation every
    vertex must still carry its own x, y as coordinates (image rows downwards)."""
    from pipeline import viewer

    V, F = _grid(60)  # 7200 faces
    image = np.zeros((64, 64, 3), np.uint8)
    write_textured_glb(tmp_path / "m.glb", V, F, V[:, :2].copy(), image)
    monkeypatch.setattr(viewer, "MAX_FACES", 1000)
    src = viewer.ModelSource("textured_glb", "m.glb", tmp_path / "m.glb", "textured")
    model = viewer.viewer_model(src)
    assert model.mode == "texture" and model.faces_total == 7200
    assert 900 <= model.faces_shown <= 1000
    assert f"{model.faces_shown:,} of 7,200 faces (decimated for the viewer only" in (
        model.describe()
    )
    d = model.data
    q = np.frombuffer(base64.b64decode(d["positions"]), "<u2").reshape(-1, 3)
    pos = d["box_min"] + q / 65535 * (np.array(d["box_max"]) - d["box_min"])
    uv = np.frombuffer(base64.b64decode(d["uvs"]), "<u2").reshape(-1, 2) / 65535
    idx = np.frombuffer(base64.b64decode(d["indices"]), "<u4").reshape(-1, 3)
    assert idx.max() < len(pos) and len(idx) == model.faces_shown
    np.testing.assert_allclose(uv[:, 0], pos[:, 0], atol=2e-3)
    np.testing.assert_allclose(uv[:, 1], 1 - pos[:, 1], atol=2e-3)  # v runs down the image
    assert d["texture"].startswith("data:image/jpeg;base64,")


def test_viewer_model_of_a_coloured_mesh_and_of_points(tmp_path, monkeypatch):
    from pipeline import viewer

    V, F = _grid(40)
    rgb = (V * 255).astype(np.uint8)
    write_ply_mesh(tmp_path / "c.ply", V, F, rgb)
    monkeypatch.setattr(viewer, "MAX_FACES", 500)
    monkeypatch.setattr(viewer, "MAX_POINTS", 100)
    m = viewer.viewer_model(viewer.ModelSource("c", "c.ply", tmp_path / "c.ply", "mesh"))
    assert m.mode == "colour" and m.faces_total == 3200 and m.faces_shown <= 500
    cols = np.frombuffer(base64.b64decode(m.data["colors"]), np.uint8)
    assert len(cols) == 3 * len(np.frombuffer(base64.b64decode(m.data["positions"]), "<u2")) // 3
    write_ply_mesh(tmp_path / "g.ply", V, F, np.full((len(V), 3), 180))  # one colour: shaded
    m = viewer.viewer_model(viewer.ModelSource("g", "g.ply", tmp_path / "g.ply", "mesh"))
    assert m.mode == "plain" and "colors" not in m.data
    write_ply_mesh(tmp_path / "p.ply", V, colors=rgb)
    m = viewer.viewer_model(viewer.ModelSource("p", "p.ply", tmp_path / "p.ply", "points"))
    assert m.mode == "points" and (m.points_total, m.points_shown) == (len(V), 100)
    assert "100 of 1,681 points" in m.describe()


def test_first_view_looks_where_the_cameras_look():
    from pipeline.viewer import first_view

    rng = np.random.default_rng(0)
    V = rng.uniform([-1, -1, 0], [1, 1, 0.3], size=(500, 3))
    target = np.array([0.2, -0.1, 0.1])
    cams = []
    for a in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        c = target + [2 * np.cos(a), 2 * np.sin(a), 1.0]
        d = (target - c) / np.linalg.norm(target - c)
        right = np.cross(d, [0, 0, 1.0])
        up = np.cross(right / np.linalg.norm(right), d)
        cams.append((c, d, up))
    v = first_view(V, cams)
    np.testing.assert_allclose(v["target"], target, atol=1e-9)
    np.testing.assert_allclose(v["eye"], cams[0][0])
    assert np.dot(v["up"], [0, 0, 1]) / np.linalg.norm(v["up"]) > 0.9
    v = first_view(V, [])  # no cameras: the thinnest direction of the points is up
    assert abs(np.dot(v["up"], [0, 0, 1])) > 0.99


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
    names = sorted({p.relative_to((tmp_path / "r1").resolve()).as_posix() for p in imgs})
    assert names == [
        "pictures/gradient.jpg",
        "pictures/gradient.png",
        "pictures/heldout/gradient.png",
        "sparse_points.png",
    ]
    text = (tmp_path / "r1" / "report.html").read_text()
    start = text.index("<section id='metrics'>")
    metrics = text[start : text.index("<section id=", start + 1)]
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


def test_sweep_runs_table_shows_cost_and_quality_with_a_tradeoff_plot(tmp_path):
    """A sweep over view counts: the runs table holds, per job, the seconds its own tasks
    took (not the cache hits) and its cost on an empty cache (every task's compute seconds,
    the cache hits' from the job that computed them) beside the views used and the held-out
    PSNR / SSIM, and a plot sets the PSNR against that cost (the table of METHODS.md's view
    selection)."""
    sweep = tmp_path / "sweep"
    _multirun(sweep, ["+experiment=array", "views.n=4,7,25"])
    figures_in = [(4, 8.5, 27.1, 0.91), (7, 20.0, 27.6, 0.93), (25, 90.0, 27.5, 0.92)]
    for k, (n, secs, psnr, ssim) in enumerate(figures_in):
        job = _job(sweep, k, ["+experiment=array", f"views.n={n}"])
        m = {"views.selected": n, "heldout.psnr_db": psnr, "heldout.ssim": ssim}
        (job / "metrics.json").write_text(json.dumps(m))
        tasks = [
            {"name": "densify.a", "status": "computed", "seconds": secs - 0.5,
             "compute_seconds": secs - 0.5},
            {"name": "mesh.b", "status": "computed", "seconds": 0.5, "compute_seconds": 0.5},
            {"name": "dataset.render", "status": "cached", "seconds": 0.0,
             "compute_seconds": 40.0},
        ]  # fmt: skip
        (job / "run.json").write_text(
            json.dumps({"tasks": tasks, "exports": {}, "config": {}, "seconds": secs + 3})
        )
    s = report.read_sweep(sweep)
    assert [j.metrics["run.computed_seconds"] for j in s.jobs] == [8.5, 20.0, 90.0]
    assert [j.metrics["run.cost_seconds"] for j in s.jobs] == [48.5, 60.0, 130.0]
    names = [f for f, _ in report.sweep_figures(s)]
    assert names[0] == "tradeoff.png" and "heldout.png" in names
    page = report.write_sweep_report(sweep).read_text()
    runs = page[page.index("id='runs'") : page.index("id='plots'")]
    for head in ("computed s", "cost s", "views", "held-out dB", "held-out SSIM"):
        assert f'<th class="num">{head}</th>' in runs, head
    assert "synth dB" not in runs  # no job has it
    row = runs.split("<tr>")[3].split("</tr>")[0]  # header, job 0, job 1
    cells = [c.split(">", 1)[1] for c in row.split("</td>")[:-1]]
    assert cells[0] == "1"
    # computed s, cost s, tasks computed and cached, results
    assert cells[4:] == ["20", "60", "2", "1", "7", "27.6", "0.93"]


# ------------------------------------------------------------------------------------------
# Headless Chromium: no console errors, every picture loads
# ------------------------------------------------------------------------------------------


def open_page(driver, path: Path) -> tuple[list[str], list[dict]]:
    """Load a page; returns (its SEVERE console messages, the state of each <img>)."""
    driver.get_log("browser")  # drop what earlier pages logged
    url = Path(path).resolve().as_uri()
    for _ in range(3):  # a loaded machine once left the browser on the page before
        driver.get(url)  # returns after the load event: images done
        # ... or, on a loaded machine, while the page is still loading (a 2-core CI run saw
        # "loading" three times in a row): wait for it rather than restart the load
        deadline = time.monotonic() + 60.0
        state = driver.execute_script("return [document.URL, document.readyState];")
        while state[0] == url and state[1] != "complete" and time.monotonic() < deadline:
            time.sleep(0.5)
            state = driver.execute_script("return [document.URL, document.readyState];")
        if state == [url, "complete"]:
            break
        time.sleep(1.0)
    assert state == [url, "complete"], f"the browser did not load {url}: {state}"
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
    # 4 exported pictures, 1 of them again on the first screen (1 stage), + the sweep plots
    # (toy.total does not vary; run.* does)
    n_plots = len(list((sweep / "1" / "report_files").glob("sweep_*.png")))
    assert n_plots >= 1
    assert_page_ok(browser, sweep / "1" / "report.html", 5 + n_plots)
    assert_page_ok(browser, sweep / "0" / "report.html", 5)  # written when 1 run had finished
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


# ------------------------------------------------------------------------------------------
# Headless Chromium: the 3D viewer, offline, on the first screen
# ------------------------------------------------------------------------------------------

SCREEN = (1400, 900)  # the first screen: CSS pixels, device scale 1
BACKGROUND = (33, 38, 43)  # the viewer's clear colour (viewer.js, 0.13 0.15 0.17)


def textured_run(tmp_path: Path) -> Path:
    """A run folder (fake_run) with a textured square mesh, textured/mesh.glb, over
    [-1, 1]^2 at z = 0, and a COLMAP model of two cameras 2 above it looking down -z with
    image up = +y.  Its texture: top half red, bottom half blue, the left quarter green; so in
    the viewer's first view the top is red, the bottom blue and the left green."""
    run_dir = fake_run(tmp_path)
    V = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    F = np.array([[0, 1, 2], [0, 2, 3]])
    uv = (V[:, :2] + 1) / 2  # OBJ convention: v up, so y = +1 is the image's top row
    image = np.zeros((64, 64, 3), np.uint8)
    image[:32] = (220, 30, 30)
    image[32:] = (30, 30, 220)
    image[:, :16] = (30, 200, 30)
    write_textured_glb(run_dir / "textured" / "mesh.glb", V, F, uv, image)
    (run_dir / "sparse").mkdir()
    # cam_from_world: rotation diag(1, -1, -1) (quaternion w x y z = 0 1 0 0), t = -R C
    (run_dir / "sparse" / "images.txt").write_text(
        "# Image list with two lines of data per image:\n"
        "1 0 1 0 0 0 0 2 1 v0.png\n\n"
        "2 0 1 0 0 -0.1 0 2 1 v1.png\n\n"
    )
    (run_dir / "metrics.json").write_text(json.dumps(HEADLINE_METRICS))
    (run_dir / "measurements.json").write_text(json.dumps(MEASUREMENTS))
    man = json.loads((run_dir / "run.json").read_text())
    man["exports"]["sparse"] = "sparse"
    man["exports"]["textured_glb"] = "textured/mesh.glb"
    man["export_stages"].update(sparse="sfm", textured_glb="texture")
    (run_dir / "run.json").write_text(json.dumps(man))
    return run_dir


def open_report(driver, path: Path, timeout: float = 30.0) -> dict:
    """Open a report on a 1400 x 900 screen with the network off; wait for the viewer.

    Returns ``{"errors": SEVERE console messages, "images": <img> states, "viewer": {ready,
    error, faces}, "pixels": the canvas (H, W, 3) uint8, "boxes": {id: [left, top, right,
    bottom]}, "screen": [w, h], "resources": URLs the page loaded}``."""
    w, h = SCREEN
    driver.execute_cdp_cmd(
        "Emulation.setDeviceMetricsOverride",
        {"width": w, "height": h, "deviceScaleFactor": 1, "mobile": False},
    )
    driver.execute_cdp_cmd("Network.enable", {})
    offline = {"offline": True, "latency": 0, "downloadThroughput": 0, "uploadThroughput": 0}
    driver.execute_cdp_cmd("Network.emulateNetworkConditions", offline)
    try:
        errors, images = open_page(driver, path)
        deadline = time.monotonic() + timeout
        state = None
        while time.monotonic() < deadline:
            state = driver.execute_script(
                "const v = window.reconViewer;"
                "return v ? {ready: !!v.ready, error: v.error, faces: v.faces || 0} : null;"
            )
            if state and (state["ready"] or state["error"]):
                break
            time.sleep(0.1)
        out = driver.execute_script(
            "const c = document.getElementById('viewer-canvas');"
            "const box = id => { const e = document.getElementById(id); if (!e) return null;"
            "  const r = e.getBoundingClientRect(); return [r.left, r.top, r.right, r.bottom]; };"
            "return {png: c ? c.toDataURL('image/png') : null,"
            "  boxes: {canvas: box('viewer-canvas'), headline: box('headline')},"
            "  screen: [window.innerWidth, window.innerHeight],"
            "  resources: performance.getEntriesByType('resource').map(e => e.name)"
            "    .concat([location.href])};"
        )
        errors += [e["message"] for e in driver.get_log("browser") if e["level"] == "SEVERE"]
    finally:
        driver.execute_cdp_cmd(
            "Network.emulateNetworkConditions",
            {"offline": False, "latency": 0, "downloadThroughput": -1, "uploadThroughput": -1},
        )
        driver.execute_cdp_cmd("Emulation.clearDeviceMetricsOverride", {})
    pixels = None
    if out["png"]:
        raw = base64.b64decode(out["png"].split(",", 1)[1])
        with Image.open(io.BytesIO(raw)) as im:
            pixels = np.asarray(im.convert("RGB"))
    return {"errors": errors, "images": images, "viewer": state, "pixels": pixels, **out}


def assert_first_screen(res: dict) -> None:
    """The viewer and the headline figures lie inside the first 1400 x 900 screen."""
    w, h = SCREEN
    assert res["screen"] == [w, h], res["screen"]
    for name in ("canvas", "headline"):
        left, top, right, bottom = res["boxes"][name]
        assert right - left > 300 and bottom - top > 200, (name, res["boxes"][name])
        assert 0 <= left and 0 <= top and right <= w and bottom <= h, (name, res["boxes"][name])


def assert_offline(res: dict) -> None:
    bad = [u for u in res["resources"] if not u.startswith(("file:", "data:"))]
    assert bad == [], bad


def test_viewer_shows_the_textured_model_offline_on_the_first_screen(browser, tmp_path):
    run_dir = textured_run(tmp_path)
    path = report.write_report(run_dir)
    for name in ("viewer.js", "model.js"):
        assert (run_dir / "report_files" / name).is_file()
    text = path.read_text()
    assert "<script src='report_files/model.js'></script>" in text
    assert "textured mesh, textured/mesh.glb; 2 faces." in text
    res = open_report(browser, path)
    assert res["errors"] == [], res["errors"]
    assert res["viewer"] == {"ready": True, "error": None, "faces": 2}, res["viewer"]
    assert_first_screen(res)
    assert_offline(res)
    px = res["pixels"].astype(int)
    H, W = px.shape[:2]

    def colour(fx, fy):
        return px[int(fy * H), int(fx * W)]

    def near(a, b, tol=40):
        return bool(np.abs(np.asarray(a) - b).max() <= tol)

    # the texture the right way round: red above, blue below, green on the left
    assert near(colour(0.5, 0.25), (220, 30, 30)), colour(0.5, 0.25)
    assert near(colour(0.5, 0.75), (30, 30, 220)), colour(0.5, 0.75)
    assert near(colour(0.3, 0.5), (30, 200, 30)), colour(0.3, 0.5)
    assert near(colour(0.02, 0.5), BACKGROUND, 3)  # the square ends inside the canvas

    # a drag turns the model; the reset button brings the first view back
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    first = browser.execute_script("return document.getElementById('viewer-canvas').toDataURL()")
    canvas = browser.find_element(By.ID, "viewer-canvas")
    ActionChains(browser).click_and_hold(canvas).move_by_offset(120, 40).release().perform()
    time.sleep(0.3)
    turned = browser.execute_script("return document.getElementById('viewer-canvas').toDataURL()")
    browser.find_element(By.CSS_SELECTOR, "[data-viewer-reset]").click()
    back = browser.execute_script("return document.getElementById('viewer-canvas').toDataURL()")
    assert turned != first and back == first


def test_viewer_says_so_when_the_model_data_is_missing(browser, tmp_path):
    run_dir = textured_run(tmp_path)
    path = report.write_report(run_dir)
    (run_dir / "report_files" / "model.js").write_text("// nothing\n")
    res = open_report(browser, path, timeout=5)
    assert "no model data" in (res["viewer"] or {}).get("error", ""), res["viewer"]
    text = browser.find_element("id", "viewer-status").text
    assert "no model data" in text
    assert res["errors"] == [], res["errors"]  # said on the page, not thrown


@pytest.mark.slow
def test_report_of_a_real_indoor_run_shows_the_model_first(browser, tmp_path, tmp_path_factory):
    """The README's main job, ``+experiment=indoor`` (the run of tests/test_e2e_full.py, on the
    cache the end-to-end modules share: whichever module comes second takes it from there).
    Its report in headless Chromium, offline: the textured mesh drawn (many distinct colours,
    most of the canvas covered), no console error, viewer and figures on the first screen.
    ``RECON_REPORT_SCREENSHOT=path.png`` saves the first screen there."""
    import os
    import shutil

    run_dir = tmp_path / "indoor"
    cli(
        "+experiment=indoor",
        f"hydra.run.dir={run_dir}",
        f"cache.root={shared_cache(tmp_path_factory)}",
    )
    text = (run_dir / "report.html").read_text()
    assert "textured mesh, textured/mesh.glb" in text
    res = open_report(browser, run_dir / "report.html")
    assert res["errors"] == [], res["errors"]
    assert res["viewer"]["ready"] and res["viewer"]["error"] is None, res["viewer"]
    assert 0 < res["viewer"]["faces"] <= 100_000
    assert_first_screen(res)
    assert_offline(res)
    px = res["pixels"]
    model = np.abs(px.astype(int) - BACKGROUND).max(axis=2) > 12
    distinct = len(np.unique(px[model].reshape(-1, 3), axis=0))
    print(f"model pixels {model.mean():.0%}, distinct colours {distinct}")
    assert model.mean() > 0.15 and distinct > 5000, (model.mean(), distinct)
    for words in ("registered", "sparse (SfM)", "faces", "PSNR", "metres", "Measured objects"):
        assert words in text, words
    shot = tmp_path / "first_screen.png"
    w, h = SCREEN
    browser.execute_cdp_cmd(
        "Emulation.setDeviceMetricsOverride",
        {"width": w, "height": h, "deviceScaleFactor": 1, "mobile": False},
    )
    try:
        open_report(browser, run_dir / "report.html")
        browser.execute_cdp_cmd(
            "Emulation.setDeviceMetricsOverride",
            {"width": w, "height": h, "deviceScaleFactor": 1, "mobile": False},
        )
        browser.save_screenshot(str(shot))
    finally:
        browser.execute_cdp_cmd("Emulation.clearDeviceMetricsOverride", {})
    if os.environ.get("RECON_REPORT_SCREENSHOT"):
        shutil.copy(shot, os.environ["RECON_REPORT_SCREENSHOT"])
