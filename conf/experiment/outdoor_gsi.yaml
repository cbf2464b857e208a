# @package _global_
# The outdoor chain on a real elevation model: the GSI tile in ../shared/data/gsi_dem (256 x
# 256 cells of about 3.9 m, a coastal lowland; the sea, no data, at 0 m) and its orthophoto,
# photographed from 30 m up (a tower) by the built-in renderer, which adds fractal relief,
# trees and buildings; the pipeline gets the tile itself and the poses off by 0.01 rad:
#   python -m pipeline +experiment=outdoor_gsi
defaults:
  - outdoor

experiment: outdoor_gsi
dataset:
  dem_file: ../shared/data/gsi_dem/altitude.png
  ortho_file: ../shared/data/gsi_dem/color.jpg
  dem_spacing_m: 3.9
  eye_height_m: 30.0
  trees: 150
  buildings: 6
