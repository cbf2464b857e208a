# @package _global_
# A folder of your own photos through the whole pipeline, settings chosen from the data:
#   python -m pipeline +experiment=photos dataset.path=/my/photos
#   python -m pipeline +experiment=photos dataset.path=/my/photos views.holdout=3   # + scores
# Cameras as COLMAP groups them (EXIF make, model, focal, size; EXIF focal priors), SfM,
# view selection with a region of interest found from the cameras and the SfM points
# (views.roi=auto), plane-sweep depth maps in each view's depth range, fusion, screened
# Poisson at the octree depth the fused cloud resolves (mesh.depth=auto) decimated to a
# quarter (mesh.target_faces=auto), measurement (metres with a marker, known poses or a
# known distance; else model units and how to give a scale), MRF texture, the report.
# With views.holdout=k the k held-out photos are compared with renders of the textured mesh.
# Every automatic choice is logged with the figures it came from; a value you give wins.
defaults:
  - override /dataset: folder
  - override /sfm: colmap
  - override /views: default
  - override /densify: planesweep
  - override /fuse: depth
  - override /mesh: poisson
  - override /measure: default
  - override /texture: mrf
  - override /evaluate: heldout

experiment: photos
ingest:
  max_size: 1600        # images above 1600 px on the long side are downscaled once, at ingest
sfm:
  max_image_size: 1600
views:
  roi: auto
mesh:
  depth: auto
  target_faces: auto
evaluate:
  without_holdout: skip # views.holdout=k adds the held-out evaluation
