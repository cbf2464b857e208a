# MVS points where MVS is confident, depth-camera / stereo points where MVS has none: the MVS
# cloud of fuse=depth (same task, shared cache), then the auxiliary maps' consistent points
# that have no MVS point nearby and do not lie in the free space of an MVS depth map; each
# point records its source (dense.ply property `source`: 0 MVS, 1 depth camera, 2 stereo).
# Needs depth_camera=default and/or stereo=sgbm:
#   python -m pipeline +experiment=indoor_hybrid
#   python -m pipeline +experiment=indoor fuse=hybrid stereo=sgbm
# Every value and its meaning: DEFAULT_PARAMS in tasks/fusion/hybrid.py, e.g.
#   fuse.use_stereo=false, fuse.aux_min_views=3, fuse.support_voxels=2, fuse.free_space_min_views=2,
#   fuse.mvs_contradict_min_views=0 (keep every MVS point, even where the depth camera sees through)
# Only the auxiliary maps of the views in use are fused (held-out views' frames are left out).
defaults: [hybrid_schema, _self_]
impl: tasks.fusion.hybrid:plan_hybrid
