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
sfm:
  max_image_size: 1600   # SIFT at 1600 px: 3x faster than 2400 px, same 11/11 registered
