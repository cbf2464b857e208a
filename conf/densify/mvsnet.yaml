# Learned multi-view stereo (MVSNet-style) on the CPU, one task per reference view
# (densify.mvsnet[<view>]): features at 1/4 resolution, a variance cost volume over
# fronto-parallel planes, a 3D U-Net, soft argmin, refinement with the image; onnxruntime.
# The network's depth is then refined photometrically as the plane sweep refines its own
# (densify.refine_iterations=0: the network's depth as it is), where NCC supports it; in
# textureless parts the network's depth stays.  Then the plane sweep's geometric-consistency
# filter (densify.filter[<view>]).
# Weights: shipped in tasks/dense/weights/ (training/train_mvsnet.py); densify.weights=DIR for
# your own.  Every value: DEFAULT_PARAMS in tasks/dense/mvsnet.py, e.g. densify.num_depths=96
defaults: [mvsnet_schema, _self_]
impl: tasks.dense.mvsnet:plan_mvsnet
