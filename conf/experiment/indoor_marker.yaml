# @package _global_
# The built-in indoor scene with a printed ChArUco board on the table (4 x 4 squares of 50 mm,
# 37.5 mm DICT_4X4_50 markers) and no depth camera: render, ingest, SfM from the photos alone
# (arbitrary units), view selection, plane-sweep depth maps, fusion, screened Poisson, and
# measurement of the objects in metres, the scale taken from the marker found in the photos and
# triangulated with the SfM cameras (measure/marker.json, marker.* in metrics.json):
#   python -m pipeline +experiment=indoor_marker
# Your own photos with a printed board: measure.marker=true and the board's measure.marker_*
# values (tasks/analysis/marker.py), e.g. measure.marker_squares_x=5 measure.marker_squares_y=7
# measure.marker_square_m=0.03 measure.marker_length_m=0.022 measure.marker_bits=5
defaults:
  - override /dataset: indoor
  - override /sfm: colmap
  - override /views: default
  - override /densify: planesweep
  - override /fuse: depth
  - override /mesh: poisson
  - override /measure: default

dataset:
  marker: true

# the same board, looked for in the photos
measure:
  marker: true
  marker_bits: ${dataset.marker_bits}
  marker_squares_x: ${dataset.marker_squares_x}
  marker_squares_y: ${dataset.marker_squares_y}
  marker_square_m: ${dataset.marker_square_m}
  marker_length_m: ${dataset.marker_length_m}

  # Without the depth camera the MVS surface is rougher: each object is smoothed over 4 plane
  # inlier distances (default 1.5) and the mesh decimated to 40k faces (+experiment=indoor:
  # 150k).  Relative errors, box / cylinder / sphere (worst dimension; area; volume):
  #   150k faces, smoothing 1.5: 0.07 / 0.97 / 0.21 %; 1.72 / 0.16 / 2.73 %; 0.50 / 0.46 / 0.30 %
  #   150k faces, smoothing 4:   0.11 / 0.49 / 0.23 %; 0.76 / 0.51 / 1.85 %; 0.51 / 0.35 / 0.45 %
  #   40k faces,  smoothing 1.5: 0.07 / 1.62 / 0.13 %; 1.60 / 0.07 / 1.91 %; 0.49 / 0.59 / 0.52 %
  #   40k faces,  smoothing 4:   0.10 / 0.59 / 0.15 %; 0.61 / 0.70 / 1.00 %; 0.53 / 0.48 / 0.38 %
  # (Poisson depth 8, fuse.min_views=3 or dataset.n_views=16 lose the sphere's underside:
  # +25 % area and volume.)
  smooth_length: 4.0

mesh:
  target_faces: 40000

experiment: indoor_marker
