# @package _global_
# The built-in indoor scene through the whole pipeline: render, ingest, SfM (arbitrary units),
# view selection with 4 views held out, plane-sweep depth maps, the depth camera (metric scale
# and the surfaces MVS misses), hybrid fusion, screened Poisson, measurement of the objects in
# metres, MRF texture, and the held-out views rendered and compared with their photos:
#   python -m pipeline +experiment=indoor
# Dense only (no depth camera, mesh, measure or texture): +experiment=indoor_dense
defaults:
  - override /dataset: indoor
  - override /sfm: colmap
  - override /views: default
  - override /densify: planesweep
  - override /depth_camera: default
  - override /fuse: hybrid
  - override /mesh: poisson
  - override /measure: default
  - override /texture: mrf
  - override /evaluate: heldout

views:
  holdout: 4

experiment: indoor
