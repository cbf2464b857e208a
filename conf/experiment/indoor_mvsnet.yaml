# @package _global_
# +experiment=indoor with the learned MVS network's depth maps instead of the plane sweep's
# (densify=mvsnet with the shipped weights; the same as +experiment=indoor densify=mvsnet):
# render, ingest, SfM (arbitrary units), view selection with 4 views held out, MVSNet depth
# maps, the depth camera (metric scale and the surfaces MVS misses), hybrid fusion, screened
# Poisson, measurement of the objects in metres, MRF texture, and the held-out views rendered
# and compared with their photos:
#   python -m pipeline +experiment=indoor_mvsnet
# MVS alone against the plane sweep: benchmarks/densify_mvsnet.py
defaults:
  - override /dataset: indoor
  - override /sfm: colmap
  - override /views: default
  - override /densify: mvsnet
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

experiment: indoor_mvsnet
