# @package _global_
# The built-in indoor scene with its simulated depth camera: MVS depth maps fused as in
# +experiment=indoor, then depth-camera points where MVS has none (the textureless block),
# evaluated per object against the ground truth (dense.*, dense.source.*, dense.mvs_only.*):
#   python -m pipeline +experiment=indoor_hybrid
# With the stereo pairs as well: python -m pipeline +experiment=indoor_hybrid stereo=sgbm
defaults:
  - override /dataset: indoor
  - override /sfm: colmap
  - override /views: default
  - override /densify: planesweep
  - override /depth_camera: default
  - override /fuse: hybrid

experiment: indoor_hybrid
