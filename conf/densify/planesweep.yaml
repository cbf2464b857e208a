# Plane-sweep depth maps on the CPU, one task per reference view (densify.depth[<view>]):
# NCC sweep over fronto-parallel planes, sub-plane parabola, softmax confidence, then
# propagation and local optimisation of depth and slant; a geometric-consistency filter per
# view (densify.filter[<view>]) against its source views' depth maps.
# Every value and its meaning: DEFAULT_PARAMS in tasks/dense/planesweep.py, e.g.
#   densify.num_depths=96, densify.refine_iterations=0 (sweep only), densify.min_consistent=1
defaults: [planesweep_schema, _self_]
impl: tasks.dense.planesweep:plan_planesweep
