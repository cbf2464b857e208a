"""Tests of tasks.analysis.heldout: the renderer's conventions, PSNR / SSIM / coverage, the
stage."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from pipeline.graph import GraphBuilder, PlanError
from pipeline.taskdef import defaults
from tasks.analysis import heldout as ho
from tasks.core.artifacts import ImageArtifact, SparseModel, TexturedMesh, ViewSelection
from tasks.core.geometry import intrinsics, look_at, project
from tasks.core.outputs import (
    EvaluateOutput,
    IngestOutput,
    SfmOutput,
    TextureOutput,
    ViewsOutput,
)
from tests.tasks.planning import stand_in

W, H = 160, 120
K = intrinsics(150.0, 150.0, 79.5, 59.5)
FRONT = look_at([0.0, 0.0, 3.0], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))


def quad_mesh(mode="atlas"):
    """Two triangles covering [-1, 1]^2 at z = 0; the atlas encodes its pixel position."""
    V = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float64)
    F = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    n = 64
    yy, xx = np.mgrid[0:n, 0:n]
    atlas = np.stack([xx * 4, yy * 4, np.full_like(xx, 100)], -1).astype(np.uint8)
    # vertex (x, y) -> atlas pixel ((x + 1) / 2 * 63, (1 - y) / 2 * 63)
    at = np.stack([(V[:, 0] + 1) / 2 * (n - 1), (1 - V[:, 1]) / 2 * (n - 1)], 1)
    return TexturedMesh(
        vertices=V,
        faces=F,
        mode=mode,
        atlas=atlas if mode == "atlas" else np.zeros((0, 0, 3), np.uint8),
        corner_px=at[F].astype(np.float32),
        vertex_colors=np.array([[0, 0, 0], [200, 0, 0], [200, 200, 0], [0, 200, 0]], np.uint8),
        face_view=np.zeros(2, np.int32),
        face_patch=np.zeros(2, np.int32),
        face_seen=np.ones(2, bool),
    )


def test_render_looks_up_the_texture_at_each_pixels_surface_point():
    tm = quad_mesh()
    rgb, covered, hit = ho.render_textured(tm, K, FRONT, W, H)
    assert covered.sum() == hit.sum() > 0.2 * W * H
    # the pixel's surface point, by back-projection onto z = 0, and its expected atlas colour
    vv, uu = np.nonzero(covered)
    x = (uu - K[0, 2]) / K[0, 0] * 3.0  # camera looks down -z from z = 3: x right
    y = -(vv - K[1, 2]) / K[1, 1] * 3.0  # image y down is world -y
    ax, ay = (x + 1) / 2 * 63, (1 - y) / 2 * 63
    assert np.allclose(rgb[vv, uu, 0], np.clip(ax * 4, 0, 255), atol=3)
    assert np.allclose(rgb[vv, uu, 1], np.clip(ay * 4, 0, 255), atol=3)
    assert np.all(rgb[~covered] == 0)


def test_render_interpolates_vertex_colours():
    tm = quad_mesh("vertex")
    rgb, covered, _ = ho.render_textured(tm, K, FRONT, W, H)
    uv, _ = project(K, FRONT, tm.vertices)
    for (u, v), c in zip(uv, tm.vertex_colors):  # near each corner: its colour
        u, v = int(np.clip(round(u), 1, W - 2)), int(np.clip(round(v), 1, H - 2))
        u += 1 if u < W / 2 else -1
        v += 1 if v < H / 2 else -1
        assert np.allclose(rgb[v, u], c, atol=12)
    centre = rgb[int(K[1, 2]), int(K[0, 2])].astype(float)
    assert np.allclose(centre, tm.vertex_colors.mean(0), atol=8)


def test_supersampled_render_averages_rays_and_keeps_pixel_centres():
    tm = quad_mesh()
    one, cov1, _ = ho.render_textured(tm, K, FRONT, W, H)
    three, cov3, hit3 = ho.render_supersampled(tm, K, FRONT, W, H, 3)
    inner = cov3 & (cv2_erode(cov1))
    # a linear texture: the mean of a pixel's rays is its centre's colour
    assert np.abs(three[inner].astype(int) - one[inner]).max() <= 2
    assert cov3.sum() <= cov1.sum() <= hit3.sum()  # edge pixels need all their rays inside


def cv2_erode(mask):
    import cv2

    return cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)


def test_unseen_faces_are_not_covered():
    tm = quad_mesh()
    tm.face_seen = np.array([True, False])
    rgb, covered, hit = ho.render_textured(tm, K, FRONT, W, H)
    assert 0.4 < covered.sum() / hit.sum() < 0.6


def test_unseen_faces_are_shown_in_empty_color_on_request():
    tm = quad_mesh("vertex")
    tm.face_seen = np.array([True, False])
    tm.vertex_colors[:] = 200
    rgb, covered, hit = ho.render_textured(tm, K, FRONT, W, H, unseen=True)
    assert np.all(rgb[~hit] == 0) and np.all(rgb[hit & ~covered] == 200)
    for s in (1, 2):
        shown, cov, on_mesh = ho.render_supersampled(tm, K, FRONT, W, H, s, unseen=True)
        _, cov_only, _ = ho.render_supersampled(tm, K, FRONT, W, H, s)
        assert np.array_equal(cov, cov_only) and cov.sum() < on_mesh.sum() <= hit.sum()
        assert np.all(shown[~on_mesh] == 0) and np.all(shown[on_mesh] == 200)


def test_leaving_faces_untextured_does_not_raise_the_mesh_psnr():
    """Textured-pixel PSNR rises when a face loses its texture; the mesh-pixel PSNR falls."""
    model = _model(["a"], FRONT)
    one = defaults(ho.HeldoutConfig, supersample=1)
    full_tm = quad_mesh("vertex")
    part_tm = quad_mesh("vertex")  # face 1 seen by no view: its own vertex in empty_color
    part_tm.face_seen = np.array([True, False])
    part_tm.vertex_colors[3] = part_tm.empty_color
    truth, _, _ = ho.render_textured(full_tm, K, FRONT, W, H)
    _, face0, _ = ho.render_textured(part_tm, K, FRONT, W, H)
    photo = truth.copy()  # differs from the texture on face 1 only
    photo[~face0] = np.clip(photo[~face0].astype(int) + 20, 0, 255)
    img = ImageArtifact(name="a", source="x", ok=True, rgb=photo)
    full = ho.evaluate_view(full_tm, img, model, one)
    part = ho.evaluate_view(part_tm, img, model, one)
    assert part.psnr_db == np.inf > full.psnr_db  # fewer covered pixels: a "better" PSNR
    assert part.coverage < full.coverage and part.mesh_coverage == full.mesh_coverage
    assert part.psnr_mesh_db < full.psnr_mesh_db == pytest.approx(full.psnr_db)
    m = ho.heldout_metrics([full])
    assert m["heldout.psnr_mesh"] == pytest.approx(full.psnr_mesh_db)
    assert m["heldout.a.psnr_mesh_db"] == full.psnr_mesh_db and "heldout.ssim_mesh" in m


def test_compare_known_answers():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (H, W, 3)).astype(np.uint8)
    all_ = np.ones((H, W), bool)
    m = ho.compare(a, a, all_)
    assert m["psnr_db"] == np.inf and m["ssim"] == pytest.approx(1.0) and m["coverage"] == 1
    b = np.clip(a.astype(int) + 10, 0, 255).astype(np.uint8)
    ok = (a < 246).all(axis=2)
    m = ho.compare(b, a, ok)
    assert m["psnr_db"] == pytest.approx(20 * np.log10(255 / 10), abs=1e-6)
    assert m["coverage"] == pytest.approx(ok.mean())
    half = np.zeros((H, W), bool)
    half[:, : W // 2] = True
    noisy = a.copy()
    noisy[:, W // 2 :] = 0  # errors outside the covered pixels do not count
    m = ho.compare(noisy, a, half)
    assert m["psnr_db"] == np.inf and m["coverage"] == 0.5 and m["ssim"] > 0.99
    assert np.isnan(ho.compare(a, a, np.zeros((H, W), bool))["psnr_db"])


def test_side_by_side_layout():
    a = np.full((H, W, 3), 100, np.uint8)
    b = np.full((H, W, 3), 110, np.uint8)
    cov = np.zeros((H, W), bool)
    cov[:10] = True
    panel = ho.side_by_side(a, b, cov, gain=4.0)
    assert panel.shape == (H, 3 * W, 3)
    assert np.all(panel[:10, 2 * W :] == 40) and np.all(panel[10:, 2 * W :] == (0, 0, 96))


def _model(names, pose):
    n = len(names)
    return SparseModel(
        names=names,
        width=[W] * n,
        height=[H] * n,
        registered=np.ones(n, bool),
        K=np.repeat(K[None], n, 0),
        dist=np.zeros((n, 4)),
        cam_from_world=np.repeat(pose[None], n, 0),
    )


def test_evaluate_view_and_metrics():
    tm = quad_mesh()
    truth, covered, _ = ho.render_textured(tm, K, FRONT, W, H)
    model = _model(["a", "b"], FRONT)
    one = defaults(ho.HeldoutConfig, supersample=1)
    good = ho.evaluate_view(tm, ImageArtifact(name="a", source="x", ok=True, rgb=truth), model, one)
    assert good.psnr_db == np.inf and good.coverage == pytest.approx(covered.mean())
    assert good.panel.shape == (H, 3 * W, 3)
    worse = truth.copy()
    worse[covered] = np.clip(worse[covered].astype(int) + 5, 0, 255)
    bad = ho.evaluate_view(tm, ImageArtifact(name="b", source="x", ok=True, rgb=worse), model, one)
    assert 30 < bad.psnr_db < 36
    m = ho.heldout_metrics([bad, bad])
    assert m["heldout.psnr"] == m["heldout.psnr_db"] == pytest.approx(bad.psnr_db)
    assert m["heldout.b.ssim"] == bad.ssim and m["heldout.views"] == 2
    assert {"heldout.ssim", "heldout.coverage", "heldout.mesh_coverage"} <= set(m)


def test_missing_held_out_image_is_reported_not_fatal(caplog):
    tm = quad_mesh()
    model = _model(["a"], FRONT)
    img = ImageArtifact(name="a", source="/photos/a.jpg", ok=False, problem="cannot decode")
    with caplog.at_level(logging.WARNING):
        v = ho.evaluate_view(tm, img, model, defaults(ho.HeldoutConfig))
    assert "cannot decode" in v.problem and "view a" in caplog.text
    m = ho.heldout_metrics([v])
    assert m["heldout.views"] == 0 and m["heldout.views_skipped"] == 1
    assert "heldout.psnr" not in m


_node = stand_in("test.node")


def _graph(held_out, images=("a", "b")):
    """A graph with the evaluate stage's upstream outputs given (a selection of views a, b
    whose ``held_out`` is given), as the engine would hand them to the planner."""

    class G(GraphBuilder):
        def value(self, node):
            return ViewSelection(
                names=["a", "b"], used=~np.asarray(held_out), held_out=np.asarray(held_out)
            )

    cfg = defaults(ho.HeldoutConfig)
    g = G(config={"evaluate": {"impl": "tasks.analysis.heldout:plan_heldout", **cfg}})
    g._current_stage = "evaluate"

    def n(name):
        return g.task(_node, params={"id": name}, view=name)

    g._outputs = {
        "texture": TextureOutput(textured=n("textured")),
        "sfm": SfmOutput(features={}, matches=n("matches"), model=n("model"), metrics=n("sfm")),
        "views": ViewsOutput(selection=n("selection")),
        "ingest": IngestOutput(images={v: n(f"image {v}") for v in images}, meta=n("meta")),
    }
    return g, cfg


def test_plan_refuses_a_run_without_held_out_views():
    g, cfg = _graph([False, False])
    with pytest.raises(PlanError, match="views.holdout"):
        ho.plan_heldout(cfg, g)
    with pytest.raises(PlanError, match="ssim_window"):
        ho.plan_heldout({**cfg, "ssim_window": 4}, g)


def test_plan_without_held_out_views_plans_nothing_when_told_to_skip(caplog):
    g, cfg = _graph([False, False])
    before = len(g.nodes)  # the stand-ins of the upstream outputs
    caplog.set_level("INFO", logger="tasks.analysis.heldout")
    out = ho.plan_heldout({**cfg, "without_holdout": "skip"}, g)
    assert out.views == {} and out.metrics is None and len(g.nodes) == before
    assert "nothing to evaluate" in caplog.text
    with pytest.raises(PlanError, match="without_holdout='never'"):
        ho.plan_heldout({**cfg, "without_holdout": "never"}, g)
    # with a view held out, skip evaluates as usual
    g, cfg = _graph([False, True])
    assert list(ho.plan_heldout({**cfg, "without_holdout": "skip"}, g).views) == ["b"]


def test_plan_maps_one_task_per_held_out_view():
    g, cfg = _graph([False, True], images=("a", "b"))
    out = ho.plan_heldout(cfg, g)
    assert isinstance(out, EvaluateOutput) and list(out.views) == ["b"]
    node = out.views["b"]
    assert node.label == "heldout.view[b]" and node.view == "b" and node.name == "heldout.view"
    # the schema's values but the planner's own, no more
    assert set(node.params) == set(ho.VIEW_KEYS) == set(cfg) - {"without_holdout"}
    ingest, texture = g.stage("ingest"), g.stage("texture")
    assert (
        node.inputs["image"] is ingest.images["b"] and node.inputs["textured"] is texture.textured
    )
    assert out.metrics.inputs["views"] == [node] and out.metrics.params == {}
    # a held-out view without an ingested image is left out with a warning, not an error
    g, cfg = _graph([False, True], images=("a",))
    assert ho.plan_heldout(cfg, g).views == {}


# ------------------------------------------------------------------------------------------
# End to end (slow): the acceptance numbers of the texture stage
# ------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_indoor_scene_with_true_geometry_four_held_out_views():
    """The built-in scene's own mesh and poses (no reconstruction error): 20 views texture it,
    the 4 held-out ones are rendered; the texture alone must reach 28 dB, 1.5 dB over vertex
    colours (with reconstructed meshes the geometry's errors dominate, see the e2e test)."""
    from tasks.datasets import indoor as S
    from tasks.surface import texture as tx
    from tasks.surface.meshops import split_long_faces

    params = S.resolve_params({"width": 320, "height": 240})
    scene = S.build_indoor_scene(params)
    renders = [S.render_view(scene, i, params) for i in range(len(scene.names))]
    held = {3, 9, 15, 21}
    views = [
        tx.TextureView(r.name, r.rgb, r.K, r.cam_from_world)
        for i, r in enumerate(renders)
        if i not in held
    ]
    V, F = split_long_faces(scene.gt_vertices, scene.gt_faces, 150_000)
    out = {}
    for mode, fn, schema in (
        ("mrf", tx.texture_mrf, tx.MrfTextureConfig),
        ("vertex", tx.texture_vertex, tx.VertexTextureConfig),
    ):
        tm = fn(V, F, views, defaults(schema))
        scores = []
        for i in sorted(held):
            r = renders[i]
            rgb, cov, _ = ho.render_supersampled(tm, r.K, r.cam_from_world, 320, 240, 2)
            scores.append(ho.compare(rgb, r.rgb, cov))
        out[mode] = {k: float(np.mean([s[k] for s in scores])) for k in ("psnr_db", "ssim")}
        out[mode]["coverage"] = float(np.mean([s["coverage"] for s in scores]))
    print(f"\ntrue geometry, 4 held out (320x240): {out}")
    assert out["mrf"]["psnr_db"] >= 28.0
    assert out["mrf"]["psnr_db"] >= out["vertex"]["psnr_db"] + 1.5
    assert out["mrf"]["ssim"] > out["vertex"]["ssim"] and out["mrf"]["coverage"] > 0.5
