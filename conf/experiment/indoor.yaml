# @package _global_
# The built-in indoor scene through the whole pipeline so far: render, ingest, SfM, view
# selection, plane-sweep depth maps, fusion, evaluation against the ground truth:
#   python -m pipeline +experiment=indoor
# Patches instead of depth maps: python -m pipeline +experiment=indoor_pmvs
defaults:
  - override /dataset: indoor
  - override /sfm: colmap
  - override /views: default
  - override /densify: planesweep
  - override /fuse: depth

experiment: indoor
