# @package _global_
# The Middlebury templeRing (47 photos, its calibrated metric cameras) through the photos
# preset (+experiment=photos: the cameras beside the photos used, automatic Poisson depth and
# face count, blended MRF texture), with the data set's bounding box as the region of
# interest: 5 views held out, plane-sweep depth maps of the other 42 inside the README's box,
# fusion, screened Poisson, the temple measured in metres, the texture, and the held-out views
# rendered and compared with their photos:
#   python -m pipeline +experiment=temple
# The same without the box (the region of interest found from the cameras):
#   python -m pipeline +experiment=photos dataset.path=../shared/data/temple_ring views.holdout=5
# SfM points and dense cloud only: +experiment=temple_known_poses
defaults:
  - photos

experiment: temple
dataset:
  path: ../shared/data/temple_ring
  poses: auto          # templeR_par.txt
  poses_metric: true
  # the tight bounding box from the data set's README.txt
  roi_min: [-0.023121, -0.038009, -0.091940]
  roi_max: [0.078626, 0.121636, -0.017395]
views:
  roi: dataset
  holdout: 5
# SfM matches all 1081 pairs.  sfm.method=spatial (each view with its 10 nearest given cameras,
# 253 pairs) matched 4x faster and registered all 47 views, held out 23.52 dB (all pairs:
# 23.59), but the measured temple came out 4.6 % too tall (all pairs: 2.0 %)
