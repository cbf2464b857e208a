# @package _global_
# A folder of your own photos through the whole pipeline, settings chosen from the data:
#   python -m pipeline +experiment=photos dataset.path=/my/photos
#   python -m pipeline +experiment=photos dataset.path=/my/photos views.holdout=3   # + scores
# Cameras as COLMAP groups them (EXIF make, model, focal, size; EXIF focal priors), SfM
# (moved onto the poses beside the photos when the folder gives them, a *_par.txt or a
# COLMAP model: their frame and units, sfm.given_poses=align), view selection with a region
# of interest found from the cameras and the SfM points (views.roi=auto), plane-sweep depth
# maps in each view's depth range, fusion, screened
# Poisson at the octree depth the fused cloud resolves (mesh.depth=auto) decimated to a
# quarter (mesh.target_faces=auto), measurement (metres with a marker, known poses or a
# known distance; else model units and how to give a scale), MRF texture blended over the
# views, the report.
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
  given_poses: align    # poses beside the photos (a *_par.txt, a COLMAP model): their frame, units
views:
  roi: auto
fuse:
  # a point is kept where 4 depth maps agree within 0.5 % of its depth (COLMAP's fusion asks
  # 5 within 1 %): on the temple (+experiment=temple, 42 views) the held-out PSNR over the
  # mesh's pixels rose from 22.1 dB (2 maps within 1 %) to 23.0 dB, less of the surface
  # noise that Poisson carries as bumps
  min_views: 4
  max_rel_depth: 0.005
mesh:
  depth: auto
  target_faces: auto
evaluate:
  without_holdout: skip # views.holdout=k adds the held-out evaluation
