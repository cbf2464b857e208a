# @package _global_
# The Middlebury templeRing (47 photos, its calibrated metric cameras) through the whole
# pipeline: 5 views held out, plane-sweep depth maps of the other 42 inside the README's
# bounding box, fusion, screened Poisson, the temple measured in metres, MRF texture, and the
# held-out views rendered and compared with their photos:
#   python -m pipeline +experiment=temple
# SfM points and dense cloud only: +experiment=temple_known_poses
defaults:
  - temple_known_poses
  - override /mesh: poisson
  - override /measure: default
  - override /texture: mrf
  - override /evaluate: heldout

views:
  holdout: 5

# Poisson octree depth 8 (0.7 mm cells) and 25k faces: the fused cloud of these 640 x 480
# depth maps is noisier than depth 9 resolves, and a finer mesh carries that noise as bumps
# through which each view's texture lands differently (benchmarks/texture_mesh_resolution.py:
# MRF held-out PSNR 18.0 dB at depth 9 / 200k faces, 21.6 dB at depth 8 / 25k); extents stay
# within 2.2 % of the README box, and the mesh closes, so the volume is measured
mesh:
  depth: 8
  target_faces: 25000

experiment: temple
