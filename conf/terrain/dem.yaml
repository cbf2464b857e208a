# Absolute depth of outdoor photos from the dataset's elevation model: ray cast at each view's
# given pose, the orientation refined by matching the model's skyline and depth edges to the
# photo's edges, then the depth warped to the photo (its sky, objects the model lacks, edges
# by a guided filter).  With ground truth: terrain.* metrics over terrain.trials random pose
# distortions (E_absr absolute and normalised, unaligned and dark-channel baselines).
# Every value and its meaning: DEFAULT_PARAMS in tasks/dense/terrain.py, e.g.
#   terrain.align=false, terrain.trials=100, terrain.trial_sigma_rad=0.02
defaults: [dem_schema, _self_]
impl: tasks.dense.terrain:plan_dem
