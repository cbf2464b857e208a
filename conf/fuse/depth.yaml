# Fusion of the filtered depth maps into one point cloud with normals and colours (dense.ply),
# keeping points that fuse.min_views depth maps agree on (and, with fuse.min_share, that share of
# the maps that see them: 0.5 in +experiment=array), merged per voxel; then dense.*
# metrics where the dataset has ground truth (the built-in scene).
# Every value and its meaning: DEFAULT_PARAMS in tasks/fusion/depth.py, e.g.
#   fuse.method=colmap (pycolmap stereo_fusion), fuse.min_views=2, fuse.voxel_px=2
defaults: [depth_schema, _self_]
impl: tasks.fusion.depth:plan_depth
