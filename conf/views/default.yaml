# View selection: the views the dense stages use (views.subset) and, per reference view, its
# source views ranked by the global score of METHODS.md (shared SfM points weighted by
# triangulation angle and footprint ratio, with a spread term) and its depth range.
# Every value and its meaning: DEFAULT_PARAMS in tasks/sparse/views.py, e.g.
#   views.num_sources=6, views.subset=12, views.subset=[view_000,view_002,view_004]
defaults: [default_schema, _self_]
impl: tasks.sparse.views:plan_views
subset: all            # all | a count (evenly spread) | a list of view names
