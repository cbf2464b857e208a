# @package _global_
# The built-in indoor scene, full pipeline so far (render, ingest, SfM, evaluation):
#   python -m pipeline +experiment=indoor
defaults:
  - override /dataset: indoor
  - override /sfm: colmap

experiment: indoor
