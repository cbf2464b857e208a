# TSDF fusion of RGB-D frames with poses (open3d VoxelBlockGrid on CPU:0) into a mesh and a
# point cloud (tsdf_mesh.ply, tsdf_points.ply); integrated in chained chunks of frames so that
# appending frames integrates only the new chunks.
#   python -m pipeline dataset=rgbd dataset.path=../shared/data/redwood_rgbd5 '~sfm' +fuse=tsdf
# Every value and its meaning: DEFAULT_PARAMS in tasks/fusion/tsdf.py, e.g.
#   fuse.voxel_size_m=0.005, fuse.depth_max_m=2.5, fuse.chunk_frames=50
defaults: [tsdf_schema, _self_]
impl: tasks.fusion.tsdf:plan_tsdf
