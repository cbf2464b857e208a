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

# quadric decimation of the Poisson mesh to 150k faces (from ~610k at depth 9): the same
# F-score (0.955), less surface roughness in the measured areas, and the texture carries the
# image detail (tasks/surface/mesh.py docstring: "Decimation")
mesh:
  target_faces: 150000

experiment: indoor
