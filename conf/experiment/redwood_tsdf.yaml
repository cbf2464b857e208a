# @package _global_
# RGB-D frames with known poses integrated into a TSDF mesh (no SfM):
#   python -m pipeline +experiment=redwood_tsdf
#   python -m pipeline +experiment=redwood_tsdf dataset.path=../shared/data/livingroom1_micro
defaults:
  - override /dataset: rgbd
  - override /sfm: null
  - override /fuse: tsdf

experiment: redwood_tsdf
dataset:
  path: ../shared/data/redwood_rgbd5
