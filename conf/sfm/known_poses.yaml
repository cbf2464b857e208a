# Known cameras (the built-in scene's ground truth, a Middlebury *_par.txt, a COLMAP text
# model): SIFT per image, matching, then points triangulated with the poses held fixed.
defaults: [known_poses_schema, _self_]
impl: tasks.sparse.sfm:plan_known_poses
