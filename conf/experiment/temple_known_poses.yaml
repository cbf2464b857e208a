# @package _global_
# Middlebury templeRing (47 views) with its calibrated cameras; points triangulated from SIFT
# matches.  Run from the repository root:
#   python -m pipeline +experiment=temple_known_poses
defaults:
  - override /dataset: folder
  - override /sfm: known_poses
  - override /views: default
  - override /densify: planesweep
  - override /fuse: depth

experiment: temple_known_poses
dataset:
  path: ../shared/data/temple_ring
  poses: auto          # templeR_par.txt
  poses_metric: true
  # the tight bounding box from the data set's README.txt
  roi_min: [-0.023121, -0.038009, -0.091940]
  roi_max: [0.078626, 0.121636, -0.017395]
