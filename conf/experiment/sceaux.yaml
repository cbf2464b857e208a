# @package _global_
# Sceaux castle (11 photos, 2832x2128) with the calibration in its K.txt held fixed:
#   python -m pipeline +experiment=sceaux
defaults:
  - override /dataset: folder
  - override /sfm: colmap

experiment: sceaux
dataset:
  path: ../shared/data/sceaux_castle
  calibration: auto    # K.txt
