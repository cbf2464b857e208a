# @package _global_
# A generated scene that training never saw (dataset=generated), SfM from the known poses
# and dense only: render, ingest, triangulation with the known poses, view selection,
# plane-sweep depth maps, fusion, evaluation against the ground truth (dense.*):
#   python -m pipeline +experiment=generated_dense
# The learned MVS network's depth maps instead of the plane sweep's:
#   python -m pipeline +experiment=generated_dense densify=mvsnet
# Another unseen scene: dataset.scene_index=100001
defaults:
  - override /dataset: generated
  - override /sfm: known_poses
  - override /views: default
  - override /densify: planesweep
  - override /fuse: depth

experiment: generated_dense
