# @package _global_
# Training data for a learned multi-view stereo network, alone: generated scenes rendered into
# the cache (no dataset, ingest or SfM) and a contact sheet training_data/preview.png:
#   python -m pipeline +experiment=mvsnet_data
#   python -m pipeline +experiment=mvsnet_data training_data.n_scenes=3
defaults:
  - override /dataset: null
  - override /ingest: null
  - override /sfm: null
  - override /training_data: mvsnet

experiment: mvsnet_data
