# @package _global_
# The built-in indoor scene, SfM and dense only: render, ingest, SfM, view
# selection, plane-sweep depth maps, fusion, evaluation against the ground truth:
#   python -m pipeline +experiment=indoor_dense
# Patches instead of depth maps: python -m pipeline +experiment=indoor_pmvs
defaults:
  - override /dataset: indoor
  - override /sfm: colmap
  - override /views: default
  - override /densify: planesweep
  - override /fuse: depth

experiment: indoor_dense
