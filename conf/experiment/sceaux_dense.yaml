# @package _global_
# Sceaux castle at 1600 px on the long side through the dense stages (plane sweep + fusion):
#   python -m pipeline +experiment=sceaux_dense
# Measured on 2 cores: 11/11 registered, 2.34 M fused points, about 7 min, 3.4 GB peak.
defaults:
  - override /dataset: folder
  - override /sfm: colmap
  - override /views: default
  - override /densify: planesweep
  - override /fuse: depth

experiment: sceaux_dense
dataset:
  path: ../shared/data/sceaux_castle
  calibration: auto    # K.txt (scaled with the images)
ingest:
  max_size: 1600
sfm:
  max_image_size: 1600
