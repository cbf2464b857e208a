# The built-in indoor scene: a room, a table, a box 0.30x0.20x0.15 m, a cylinder r 0.06 m
# h 0.20 m, a sphere r 0.08 m and a matte textureless block; 24 views at 640x480, fx=fy=525.
# All values are in tasks/datasets/indoor.py (IndoorDatasetConfig); e.g. dataset.n_views=12.
defaults: [indoor_schema, _self_]
impl: tasks.datasets.indoor:plan_indoor
