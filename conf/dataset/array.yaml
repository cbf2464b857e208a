# The built-in indoor room (tasks/datasets/indoor.py: the same scene, the same cached task)
# seen by a 5 x 5 grid of rectified cameras 4 cm apart (one rotation, one K, 640x480,
# fx=fy=525 px), 0.8 m from the table and 0.35 m above it, plus 4 held-out cameras: between_0
# and between_1 between grid positions, outside_0 and outside_1 beside the grid.  Poses are
# known (a calibrated rig): e.g.
#   python -m pipeline dataset=array sfm=known_poses views=default densify=multibaseline \
#     fuse=depth 'views.holdout=[between_0,between_1,outside_0,outside_1]'
# Every value and its meaning: DEFAULT_PARAMS in tasks/datasets/array.py, e.g.
#   dataset.width=320 dataset.height=240 (fx follows the width) dataset.rows=3 dataset.cols=3
defaults: [array_schema, _self_]
impl: tasks.datasets.array:plan_array
