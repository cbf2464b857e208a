# @package _global_
# The built-in array scene (dataset=array: the indoor room seen by a rectified 5 x 5 grid of
# cameras 4 cm apart, poses known as for a calibrated rig) through the whole pipeline:
# multi-baseline depth per grid view, fusion, Poisson, MRF texture, and the 4 held-out cameras
# (2 between grid positions, 2 beside the grid) rendered from the textured mesh
# (evaluate=heldout) and synthesised from the grid views' colour and depth (synthesize=dibr):
#   python -m pipeline +experiment=array
#   python -m pipeline +experiment=array synthesize=mpi                 # multi-plane images
#   python -m pipeline +experiment=array synthesize.depth=ground_truth  # with perfect depth
# and a novel camera path no view was taken on (synthesize/novel.gif): along the grid's
# diagonal, then 15 cm forward of the centre camera.
defaults:
  - override /dataset: array
  - override /sfm: known_poses
  - override /views: array
  - override /densify: multibaseline
  - override /fuse: depth
  - override /mesh: poisson
  - override /texture: mrf
  - override /evaluate: heldout
  - override /synthesize: dibr

sfm:
  method: spatial  # the rig's poses are known: each camera matched with its 10 nearest

fuse:
  # a point is kept where at least half the depth maps that see it agree: neighbouring grid
  # views share their errors near occluding edges, and 2 of them agreeing on a fragment that
  # the others see through kept it (all 25 views: held-out mesh 27.54 dB at min_share 0,
  # 28.87 at 0.5; README "Camera arrays")
  min_share: 0.5

views:
  holdout: [between_0, between_1, outside_0, outside_1]
  n: 11

synthesize:
  novel_path:
    - grid_r0_c0
    - grid_r4_c4
    - {view: grid_r2_c2, offset: [0.0, 0.0, 0.15]}
  novel_frames: 24

experiment: array
