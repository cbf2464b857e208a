# View selection for a camera array (dataset=array or any rectified grid of views): choose the
# grid views the dense stages use.  choice=adaptive: on the grid views views.coarse_width px
# wide, from the corners add the candidate that lowers the mean error of the other views'
# prediction most (DIBR from the chosen views' coarse depth, RMS grey levels) until views.n
# views or every other view within views.tol (views.criterion=worst: the view predicted
# worst; views.coarse_depth=subset: the chosen views' coarse depth from them alone);
# choice=fixed: the published patterns of views.n = 4 (corners), 7, 11 or all views.
# Pictures views/choice.png, views/choice.json; views.selected in metrics.json.
#   python -m pipeline +experiment=array views.n=7
#   python -m pipeline -m +experiment=array views.choice=fixed,adaptive views.n=4,7,11,25
# Every value and its meaning: ARRAY_PARAMS in tasks/sparse/array_views.py and the selection
# values of views=default (DEFAULT_PARAMS in tasks/core/view_selection.py).
defaults: [array_schema, _self_]
impl: tasks.sparse.array_views:plan_array_views
