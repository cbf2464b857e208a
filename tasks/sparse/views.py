"""View selection stage (``views``): which views the dense stages use, and their neighbours.

Reads
    * the :class:`~tasks.core.artifacts.SparseModel` of ``sfm`` (poses, intrinsics, SfM points and
      their observations, model frame),
    * the ingest :class:`~tasks.core.artifacts.DatasetMeta` (known poses and the optional region of
      interest ``roi_min`` / ``roi_max``, given in the frame of the known poses).

Writes
    * one :class:`~tasks.core.artifacts.ViewSelection` (task ``views.select``): the run's subset of
      views (``views.subset``), for every used reference view its source views ranked best
      first with their global scores, its z-depth range (model units) and the region of
      interest mapped into the model frame; and the views held out for evaluation
      (``views.holdout``, ``held_out``): registered by SfM, but in no subset and no source list,
      so that densify, fuse, mesh and texture never see them (``evaluate=heldout`` renders the
      textured mesh at their poses).

The selection itself (scores, spread, depth ranges, region of interest; hand-written numpy)
is :func:`tasks.core.view_selection.select_views`, documented there; this module holds the
stage's config schema (built from the selection's
:data:`~tasks.core.view_selection.DEFAULT_PARAMS`), its task (``views.select`` reads every
value) and its planner.
"""

from __future__ import annotations

from pipeline.taskdef import schema, task
from tasks.core.artifacts import DatasetMeta, SparseModel, ViewSelection
from tasks.core.outputs import ViewsOutput

# Kept for modules that import these from here (they live in tasks.core now).
from tasks.core.view_selection import DEFAULT_PARAMS, select_views

VERSION = {"select": "3"}

DefaultViewsConfig = schema("DefaultViewsConfig", "tasks.sparse.views:plan_views", DEFAULT_PARAMS)
CONFIGS = {("views", "default"): DefaultViewsConfig}


@task("views.select", version=VERSION["select"], reads=tuple(DEFAULT_PARAMS))
def _select_task(params, model: SparseModel, meta: DatasetMeta) -> ViewSelection:
    return select_views(model, params, meta)


def plan_views(cfg: dict, g) -> ViewsOutput:
    """One ``views.select`` task over the SfM model."""
    selection = g.task(
        _select_task,
        inputs={"model": g.stage("sfm").model, "meta": g.stage("ingest").meta},
        describes="SfM model",
    )
    return ViewsOutput(selection=selection)
