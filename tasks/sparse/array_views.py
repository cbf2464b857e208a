"""View selection for a camera array (``views=array``): the few grid views that do the work.

METHODS.md "Adaptive view selection for array cameras": a 5 x 5 array gives 25 views, and the
question is how few of them reproduce the result of all 25.  This option chooses the views
(``choice``) and hands the dense stages a :class:`~tasks.core.artifacts.ViewSelection` whose
subset is the chosen views, so that densify, fuse, mesh, texture and synthesize use those
alone (the held-out views of ``views.holdout`` stay out, as with ``views=default``):

* ``adaptive``: ``views.choose`` runs :func:`tasks.core.array_selection.choose_views` on
  every grid view at ``coarse_width`` pixels wide: from the grid's corners, add one view per
  step until ``n`` views are chosen or every left-out view is predicted within ``tol`` (DIBR
  from its ``n_sources`` nearest chosen views, RMS over its pixels, grey levels):
  ``criterion=mean`` (the default) the candidate, of the ``candidates`` farthest from the
  chosen views, whose addition lowers the mean error most; ``worst`` the view the chosen
  ones predict worst.  A chosen view's coarse depth is the multi-baseline matching of
  :mod:`tasks.core.multibaseline`, with ``coarse_depth=grid`` (the default) against every
  grid view along its rows and columns within ``coarse_max_steps`` grid steps, with
  ``subset`` against the subset's own views by the densify stage's rules (the result those
  views alone give).  The distance between the result from n views and from all of them is
  thus the synthesis error of the left-out views, which all-views results reproduce exactly.

  Measured on the built-in array at 640 x 480, the textured mesh at the held-out cameras
  over the pixels every run covers (README "Camera arrays"): ``mean`` came 0.02 dB below
  all 25 views with 5 views and 0.26 and 0.25 dB above them with 7 and 11 (0.07 below and
  0.35 and 0.20 above on the pixels each and all 25 cover); with the earlier window of 13
  px ``worst`` was 0.69, 0.11 and 0.26 dB below, and ``mean`` with ``subset`` depth added
  the centre for 5 views (0.2 dB below) and an edge-middle pattern for 7 (0.34 below), so
  the coarse depth stays the grid's.  The mean's choice costs each step up to 5
  candidates' syntheses of every left-out view whose nearest sources the candidate
  changes: 0.9 s for 5 views, 1.7 s for 7 and 2.1 s for 11 (``benchmarks/array_timing.py``;
  the 5 views' depth maps and checks take 3.8 to 4.3 s, all 25 views' 31 s);
* ``fixed``: the published patterns (:func:`tasks.core.array_selection.fixed_pattern`): 4
  corners; 7 (corners, centre, middle of the outer columns); 11; every view; and 5 (corners
  and centre), between the first two.

The candidates are the registered, not held-out views of ``views.subset`` (all by default);
their (row, column) on the grid comes from their poses
(:func:`tasks.core.array_selection.grid_positions`), so SfM poses work as well as a rig's.
The views must be one rectified array (rotations within ``max_rotation_deg``), else an
InputError names the two views.

Writes ``views.choose`` (:class:`ArrayChoice`: the chosen views in order, each step's worst
left-out view and errors; exported as ``views/choice.json`` and ``views/choice.png``, the
grid with the chosen views framed), ``views.select`` over the chosen views (the source
ranking, depth ranges and region of interest of ``views=default``) and metrics
``views.selected`` (count), ``views.candidates``, and for ``adaptive``
``views.adaptive.worst_error`` / ``views.adaptive.mean_error`` (grey levels RMS at the end)
and ``views.adaptive.seconds`` (the choice with its coarse pass, without reading the images).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from pipeline.artifacts import Artifact, Metrics, export_metrics
from pipeline.taskdef import schema, task
from tasks.core.array_selection import (
    choose_views,
    coarse_view,
    fixed_pattern,
    grid_positions,
)
from tasks.core.artifacts import (
    DatasetMeta,
    ImageArtifact,
    InputError,
    SparseModel,
    ViewSelection,
)
from tasks.core.geometry import camera_center
from tasks.core.image import undistort_rgb, write_picture
from tasks.core.multibaseline import (
    MATCHING_DEFAULTS,
    array_inverse_depth,
    array_neighbours,
    check_rectified,
    grid_step,
)
from tasks.core.outputs import ViewsOutput
from tasks.core.view_selection import DEFAULT_PARAMS as SELECTION_PARAMS
from tasks.core.view_selection import select_views
from tasks.core.warp import Source
from tasks.sparse.views import _select_task

log = logging.getLogger(__name__)

ARRAY_PARAMS: dict = {
    "choice": "adaptive",  # adaptive | fixed (module docstring)
    # adaptive: at most this many views; fixed: the pattern of this many (4, 5, 7, 11 or all)
    "n": 9,
    "tol": 3.0,  # adaptive: stop once every left-out view is predicted within this (RMS, 0..255)
    "n_sources": 4,  # adaptive: a left-out view is synthesised from its nearest this many
    "depth_tol": 0.02,  # adaptive: relative depth agreement of DIBR's visibility tests
    # adaptive: add the candidate whose addition lowers the mean prediction error most
    # (mean), or the view predicted worst (worst)
    "criterion": "mean",
    "candidates": 5,  # adaptive, mean: try the this many views farthest from the chosen ones
    "coarse_width": 160,  # adaptive: width of the coarse pass, pixels (the views' own if less)
    # adaptive: a chosen view's coarse depth is matched with its neighbours in the whole grid
    # (grid: every view along its rows and columns within coarse_max_steps grid steps), or in
    # the chosen views alone (subset: densify=multibaseline's rules, the nearest 2 per side
    # within coarse_max_steps of the subset's grid steps, or its nearest
    # coarse_min_neighbours in any direction if fewer): the result of those views alone
    "coarse_depth": "grid",
    "coarse_max_steps": 2,
    "coarse_min_neighbours": 3,
    "max_rotation_deg": 0.5,  # views rotated more than this relative to each other: InputError
}
CHOICES = ("adaptive", "fixed")

VERSION = {"choose": "4", "pattern": "1", "select": "1", "metrics": "1"}

ArrayViewsConfig = schema(
    "ArrayViewsConfig",
    "tasks.sparse.array_views:plan_array_views",
    {**SELECTION_PARAMS, **ARRAY_PARAMS},
)
CONFIGS = {("views", "array"): ArrayViewsConfig}


@dataclass
class ArrayChoice(Artifact, stored_as="array_choice"):
    """``views.choose``: the grid views chosen, in the order chosen.

    ``grid``: ``[[name, row, column], ...]`` of every candidate; ``history``: per step of the
    adaptive choice ``{"chosen": [...], "worst": name or None, "worst_error", "mean_error"}``
    (grey levels RMS; empty for a fixed pattern); ``thumbnails``: (K, h, w, 3) uint8 coarse
    pictures of the candidates in ``grid`` order (for the exported picture).
    """

    choice: str
    chosen: list = field(default_factory=list)
    grid: list = field(default_factory=list)
    history: list = field(default_factory=list)
    seconds: float = 0.0
    thumbnails: np.ndarray = field(default_factory=lambda: np.zeros((0, 1, 1, 3), np.uint8))


def _camera_data(model: SparseModel, name: str) -> dict:
    """A registered view's K, distortion and pose as planner data (plain lists)."""
    i = list(model.names).index(name)
    dist = np.asarray(model.dist)[i].tolist() if len(model.dist) else None
    return {"K": np.asarray(model.K[i], np.float64).tolist(), "dist": dist,
            "cam_from_world": np.asarray(model.cam_from_world[i], np.float64).tolist()}  # fmt: skip


def _view_of(camera: dict, image: ImageArtifact):
    """(rgb undistorted, K, cam_from_world) of a view from its :func:`_camera_data`."""
    K = np.asarray(camera["K"], np.float64)
    dist = np.asarray(camera["dist"], np.float64) if camera["dist"] is not None else None
    return undistort_rgb(np.asarray(image.rgb), K, dist), K, np.asarray(camera["cam_from_world"])


CHOOSE_KEYS = ("choice", "n", "tol", "n_sources", "depth_tol", "criterion", "candidates",
               "coarse_width", "coarse_depth", "coarse_max_steps", "coarse_min_neighbours",
               "max_rotation_deg")  # fmt: skip
COARSE_DEPTHS = ("grid", "subset")


def coarse_neighbours(subset: list[str], views: dict, params) -> dict[str, list[str]]:
    """Each view of ``subset``'s neighbours on the coarse pass: with ``coarse_depth=grid``
    every view of ``views`` along its rows and columns within ``coarse_max_steps`` grid steps;
    with ``subset``, those of the subset by the rules of ``densify=multibaseline``
    (:func:`tasks.core.multibaseline.array_neighbours` with ``coarse_max_steps``, 2 per side,
    ``coarse_min_neighbours``).  InputError for a view with none."""
    mode = str(params["coarse_depth"])
    if mode not in COARSE_DEPTHS:
        raise InputError(f"views.coarse_depth={mode!r}: use one of {', '.join(COARSE_DEPTHS)}")
    names = list(views) if mode == "grid" else list(subset)
    poses = np.stack([np.asarray(views[n].cam_from_world, np.float64) for n in names])
    rules = {"neighbours_per_side": 0, "min_neighbours": 0}
    if mode == "subset":
        rules = {"neighbours_per_side": 2, "min_neighbours": params["coarse_min_neighbours"]}
    found = array_neighbours(
        names,
        poses,
        np.ones(len(names), bool),
        {
            "max_rotation_deg": params["max_rotation_deg"],
            "max_off_axis": 0.1,
            "max_steps": params["coarse_max_steps"],
            **rules,
        },
    )
    out = {n: [m for m, _, _ in found[n]] for n in subset}
    lone = [n for n in subset if not out[n]]
    if lone:
        raise InputError(
            f"views=array: {lone[0]} has no view to match with on the coarse pass within "
            f"views.coarse_max_steps={params['coarse_max_steps']} grid steps "
            f"(views.coarse_depth={mode})"
        )
    return out


def coarse_depth(name: str, nbs: list[str], views: dict, params, array_step: float):
    """(h, w) float32 depth of grid view ``name`` on the coarse pass: the multi-baseline
    matching of :mod:`tasks.core.multibaseline` with the views ``nbs`` (``views``: name -> its
    :class:`~tasks.core.warp.Source` at the coarse width), in its depth range
    ``params["ranges"][name]``, hypotheses spaced by the array's grid step ``array_step``."""
    near, far = params["ranges"][name]
    p = {**params["matching"], "max_rotation_deg": params["max_rotation_deg"]}
    ref, *rest = ((v.rgb, v.K_image, v.cam_from_world) for v in (views[n] for n in [name, *nbs]))
    depth, _, _, _ = array_inverse_depth(*ref, rest, float(near), float(far), p,
                                         names=[name, *nbs], array_step=array_step)  # fmt: skip
    return depth


@task("views.choose", version=VERSION["choose"], reads=CHOOSE_KEYS)
def _choose_task(params, images: list) -> ArrayChoice:
    """The adaptive choice over the candidates, with its coarse pass; planner data: ``grid``,
    ``cameras`` (name -> K, distortion and pose from the SfM model), ``ranges`` (name -> its
    depth range), ``matching`` (the matching values).  A view's coarse depth
    (:func:`coarse_neighbours`: from the whole grid, or from the subset tried) is computed
    when a subset holding it is tried and kept per view and neighbours: one task, not one
    per view, because reading a stored image costs 0.02-0.05 s whatever its size (25 coarse
    tasks reading their 5 to 9 views each took 4.3 s, their matching 2 s)."""
    t0 = time.perf_counter()
    width = int(params["coarse_width"])
    if width < 16:
        raise InputError(f"views.coarse_width={width}: expected at least 16 pixels")
    cameras = params["cameras"]
    views = {}  # colour, K and pose at the coarse width; the depth comes per subset
    for im in images:
        rgb, K, pose = _view_of(cameras[im.name], im)
        rgb_c, K_c = coarse_view(rgb, K, width)
        views[im.name] = Source(im.name, rgb_c, K_c, np.zeros((0, 0), np.float32), K_c, pose)
    array_step = grid_step(
        camera_center(np.stack([np.asarray(v.cam_from_world, np.float64) for v in views.values()]))
    )
    depths: dict[tuple, Source] = {}  # (view, its neighbours) -> the view with that depth
    # the grid's neighbours are the same whatever the subset: found once (6 ms a search)
    grid_nbs = None
    if params["coarse_depth"] == "grid":
        grid_nbs = coarse_neighbours(list(views), views, params)

    def sources_of(subset: list[str]) -> list[Source]:
        nbs = grid_nbs if grid_nbs is not None else coarse_neighbours(subset, views, params)
        out = []
        for name in subset:
            key = (name, tuple(nbs.get(name, ())))
            if key not in depths:
                d = coarse_depth(name, list(key[1]), views, params, array_step)
                depths[key] = replace(views[name], depth_z_m=d)
            out.append(depths[key])
        return out

    grid_rc = {name: (int(r), int(c)) for name, r, c in params["grid"]}
    chosen, history = choose_views(
        views,
        grid_rc,
        n_max=int(params["n"]),
        tol=float(params["tol"]),
        depth_tol=float(params["depth_tol"]),
        n_sources=int(params["n_sources"]),
        progress=lambda line: log.info("views.choose: %s", line),
        sources_of=sources_of,
        criterion=str(params["criterion"]),
        candidates=int(params["candidates"]),
    )
    thumbnails = np.stack([views[name].rgb for name, _, _ in params["grid"]]).astype(np.uint8)
    log.info("views.choose: %d coarse depth maps in %.2f s", len(depths), time.perf_counter() - t0)
    return ArrayChoice(
        choice="adaptive",
        chosen=chosen,
        grid=params["grid"],
        history=history,
        seconds=time.perf_counter() - t0,
        thumbnails=thumbnails,
    )


@task("views.pattern", version=VERSION["pattern"], reads=("choice", "n"))
def _pattern_task(params) -> ArrayChoice:
    """A fixed pattern of the grid (planner data: ``grid``)."""
    grid_rc = {name: (int(r), int(c)) for name, r, c in params["grid"]}
    return ArrayChoice(choice="fixed", chosen=fixed_pattern(grid_rc, int(params["n"])),
                       grid=params["grid"])  # fmt: skip


@task("views.array_select", version=VERSION["select"], reads=tuple(SELECTION_PARAMS))
def _array_select_task(params, model: SparseModel, meta: DatasetMeta, choice: ArrayChoice):
    """``views.select`` over the chosen views: every selection value, the subset replaced."""
    return select_views(model, {**params, "subset": list(choice.chosen)}, meta)


@task("views.array_metrics", version=VERSION["metrics"])
def _metrics_task(params, choice: ArrayChoice, selection: ViewSelection) -> Metrics:
    values = {
        "views.selected": int(np.asarray(selection.used, bool).sum()),
        "views.candidates": len(choice.grid),
    }
    if choice.history:
        values["views.adaptive.worst_error"] = float(choice.history[-1]["worst_error"])
        values["views.adaptive.mean_error"] = float(choice.history[-1]["mean_error"])
        values["views.adaptive.seconds"] = float(choice.seconds)
    return Metrics(values=values)


def choice_picture(choice: ArrayChoice) -> np.ndarray:
    """The grid of coarse thumbnails, the chosen views framed in green with their order, the
    others with their final prediction error (grey, RMS)."""
    rc = {name: (int(r), int(c)) for name, r, c in choice.grid}
    if not len(choice.thumbnails):
        return np.zeros((1, 1, 3), np.uint8)
    th, tw = choice.thumbnails.shape[1:3]
    scale = max(1, 120 // max(tw, 1)) if tw < 120 else 1
    th, tw = th * scale, tw * scale
    rows = 1 + max(r for r, _ in rc.values())
    cols = 1 + max(c for _, c in rc.values())
    pad = 6
    out = np.full((rows * (th + pad) + pad, cols * (tw + pad) + pad, 3), 255, np.uint8)
    order = {n: k + 1 for k, n in enumerate(choice.chosen)}
    errors = {}
    if choice.history:
        last = choice.history[-1]
        errors = last.get("errors", {})
    for k, (name, r, c) in enumerate(choice.grid):
        img = choice.thumbnails[k]
        if scale > 1:
            img = cv2.resize(img, (tw, th), interpolation=cv2.INTER_NEAREST)
        if name not in order:
            img = (0.45 * img + 0.55 * 255).astype(np.uint8)
        y, x = pad + int(r) * (th + pad), pad + int(c) * (tw + pad)
        out[y : y + th, x : x + tw] = img
        if name in order:
            cv2.rectangle(out, (x - 3, y - 3), (x + tw + 2, y + th + 2), (0, 170, 0), 3)
            label = str(order[name])
        else:
            label = f"{errors[name]:.1f}" if name in errors else ""
        if label:
            cv2.putText(out, label, (x + 4, y + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 2)
            cv2.putText(out, label, (x + 4, y + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255,) * 3, 1)
    return out


def export_choice(choice: ArrayChoice, run_dir: Path) -> dict:
    doc = {
        "choice": choice.choice,
        "chosen": list(choice.chosen),
        "grid": {name: [int(r), int(c)] for name, r, c in choice.grid},
        "history": choice.history,
        "seconds": choice.seconds,
    }
    out = Path(run_dir) / "views" / "choice.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1))
    return {
        "views_choice": "views/choice.json",
        "views_choice_picture": write_picture(choice_picture(choice), run_dir, "views/choice.png"),
    }


def plan_array_views(cfg: dict, g) -> ViewsOutput:
    """The coarse pass and the choice (adaptive) or the pattern (fixed), then the selection."""
    choice = str(cfg["choice"])
    if choice not in CHOICES:
        raise InputError(f"views.choice={choice!r}: use one of {', '.join(CHOICES)}")
    model_node = g.stage("sfm").model
    meta_node = g.stage("ingest").meta
    images = g.stage("ingest").images
    # every candidate's depth range and the held-out views: the selection over the candidates
    first = g.task(_select_task, inputs={"model": model_node, "meta": meta_node},
                   describes="SfM model")  # fmt: skip
    sel: ViewSelection = g.value(first)
    model: SparseModel = g.value(model_node)
    cand = np.asarray(sel.used, bool) & np.asarray(model.registered, bool)
    names = [str(n) for n in np.asarray(model.names)[cand]]
    if len(names) < 2:
        raise InputError(f"views=array: {len(names)} candidate view(s); at least 2 are needed")
    poses = np.asarray(model.cam_from_world, np.float64)
    check_rectified(names, poses[cand], float(cfg["max_rotation_deg"]))
    grid_rc = grid_positions(names, poses[cand])
    grid = [[n, *grid_rc[n]] for n in sorted(names, key=lambda n: (grid_rc[n], n))]
    if choice == "fixed":
        choice_node = g.task(_pattern_task, params={"grid": grid}, exports=export_choice,
                             describes=f"{len(grid)} grid views")  # fmt: skip
    else:
        index = {n: i for i, n in enumerate(sel.names)}
        ranges = {}
        for name, _, _ in grid:
            near, far = float(sel.depth_min_m[index[name]]), float(sel.depth_max_m[index[name]])
            if not (np.isfinite(near) and np.isfinite(far)):
                raise InputError(
                    f"views=array: view {name} has no depth range (too few SfM points)"
                )
            ranges[name] = [near, far]
        choice_node = g.task(
            _choose_task,
            params={
                "grid": grid,
                "cameras": {n: _camera_data(model, n) for n, _, _ in grid},
                "ranges": ranges,
                "matching": MATCHING_DEFAULTS,
            },
            inputs={"images": [images[n] for n, _, _ in grid]},
            exports=export_choice,
            describes=f"{len(grid)} grid views at {cfg['coarse_width']} px wide",
        )
    selection = g.task(
        _array_select_task,
        inputs={"model": model_node, "meta": meta_node, "choice": choice_node},
        describes="the chosen views",
    )
    g.task(
        _metrics_task,
        inputs={"choice": choice_node, "selection": selection},
        exports=export_metrics,
        describes="the choice",
    )
    return ViewsOutput(selection=selection)
