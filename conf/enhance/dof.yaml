# What depth makes possible on each photo (its depth from terrain=dem): dof.
# all: haze removed (the scattering model inverted with the depth; the dark channel prior as
# the baseline), depth of field (thin lens, layered; a Gaussian per pixel as the baseline),
# the focus distance (median depth of the sharpest pixels).  Pictures enhance/<view>_<kind>.png
# (input | depth | result | baseline); dehaze.*, dof.*, focus.* metrics on the built-in scene.
# Every value and its meaning: tasks/enhance/stage.py, e.g. enhance.beta=0.0005
defaults: [dof_schema, _self_]
impl: tasks.enhance.stage:plan_dof
