# The built-in landscape: photographers near the southern edge of a 3 km square looking north
# at mountains, in haze; the coarse elevation model a public DEM would give (30 m cells, no
# trees or buildings) and each camera's pose with every angle off by N(0, 0.01 rad), as a
# phone measures it.  Renders: hazy photo, haze-free image, ground-truth depth, and an 85 mm
# f/1.4 view through a thin lens (rays averaged over the aperture) for depth of field.
# Every value and its meaning: DEFAULT_PARAMS in tasks/datasets/outdoor.py, e.g.
#   dataset.width=320 dataset.height=240 dataset.n_views=1 dataset.haze_beta=0.001
defaults: [outdoor_schema, _self_]
impl: tasks.datasets.outdoor:plan_outdoor
