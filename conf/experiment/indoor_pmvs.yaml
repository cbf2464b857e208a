# @package _global_
# The built-in indoor scene densified by PMVS-style patches (the patch cloud is the result:
# no depth-map fusion).  python -m pipeline +experiment=indoor_pmvs
defaults:
  - override /dataset: indoor
  - override /sfm: colmap
  - override /views: default
  - override /densify: pmvs
  - override /fuse: null

experiment: indoor_pmvs
