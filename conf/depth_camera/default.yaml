# Depth-camera frames (dataset=rgbd or the built-in scene's simulated depth camera):
# range limits, flying-pixel removal, bilateral smoothing, then registration to the
# reconstruction frame (known poses, or a similarity to the SfM points: RANSAC + ICP) and one
# scale for all frames (scale.model_to_m).  python -m pipeline +depth_camera=default
# Every value and its meaning: DEFAULT_PARAMS in tasks/dense/depth_camera.py, e.g.
#   depth_camera.registration=sfm, depth_camera.depth_max_m=3.0
defaults: [default_schema, _self_]
impl: tasks.dense.depth_camera:plan_depth_camera
