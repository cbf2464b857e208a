# Ball pivoting (open3d) over the fused cloud (thinned on a voxel grid to mesh.max_points),
# normals oriented towards the cameras, cropped to the region of interest, cleaned with
# pymeshlab; mesh.ply and mesh.* metrics.
#   python -m pipeline +experiment=indoor mesh=bpa
# Every value and its meaning: BPA_PARAMS in tasks/surface/mesh.py, e.g.
#   mesh.radii=[1,2,4], mesh.max_points=400000
defaults: [bpa_schema, _self_]
impl: tasks.surface.mesh:plan_bpa
