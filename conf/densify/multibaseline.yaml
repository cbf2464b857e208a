# Multi-baseline stereo for a rectified camera array (dataset=array), one task per reference
# view (densify.multibaseline[<view>]): window costs of intensity and gradients summed over
# the neighbours along the view's rows and columns in inverse depth (Okutomi-Kanade), the
# lowest half of them per pixel against occlusion, equiangular sub-step fit, a uniqueness
# check; a left-right check per view (densify.lrcheck[<view>]) against the nearest neighbour
# on each side.  Views that are not one rectified array (rotations differ by more than
# densify.max_rotation_deg) stop the run: use densify=planesweep for them.
# Every value and its meaning: DEFAULT_PARAMS in tasks/dense/multibaseline.py, e.g.
#   densify.max_steps=1, densify.occlusion=sides, densify.window=9
defaults: [multibaseline_schema, _self_]
impl: tasks.dense.multibaseline:plan_multibaseline
