# @package _global_
# The built-in landscape in haze (dataset=outdoor): absolute depth of each photo from the
# coarse elevation model at the phone's pose, aligned to the photo (terrain=dem), scored over
# random pose distortions against the rendered truth:
#   python -m pipeline +experiment=outdoor
defaults:
  - override /dataset: outdoor
  - override /sfm: null
  - override /terrain: dem
  - override /enhance: all

experiment: outdoor
