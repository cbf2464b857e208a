# Depth from rectified stereo pairs (the built-in scene's renders): OpenCV StereoSGBM on a
# padded pair, left-right check against the mirrored match, occlusion / mismatch filling,
# an edge-aware weighted median and sub-pixel smoothing; z = baseline * fx / disparity.
# Writes stereo/<view>_disparity.png and _depth_mm.png for the first views, and stereo.* in
# metrics.json (bad1, coverage, AbsRel against the ground truth).
# Every value and its meaning: DEFAULT_PARAMS in tasks/dense/stereo.py, e.g. stereo.block_size=5,
# stereo.mode=sgbm_3way, stereo.num_disparities=128, stereo.weighted_median=false.
defaults: [sgbm_schema, _self_]
impl: tasks.dense.stereo:plan_sgbm
