# Fast preview: per-view 2.5D Delaunay triangulation of the depth maps' pixels lifted by their
# depth, merged by keeping each triangle only in the view that samples it most finely (the
# camera-array method of METHODS.md); cleaned with pymeshlab; mesh.ply and mesh.* metrics.
#   python -m pipeline +experiment=indoor mesh=delaunay
# Every value and its meaning: DELAUNAY_PARAMS in tasks/surface/mesh.py, e.g.
#   mesh.stride_px=2, mesh.max_depth_jump=0.02, mesh.source=depth_camera
defaults: [delaunay_schema, _self_]
impl: tasks.surface.mesh:plan_delaunay
