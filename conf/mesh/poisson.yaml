# Screened Poisson surface (open3d) of the fused cloud, normals oriented towards the cameras
# that saw each point, trimmed where it is far from the points (and optionally by Poisson's
# density), kept inside the region of interest, cleaned with pymeshlab; mesh.ply, mesh.*
# metrics and mesh_views/<view>.png pictures.
#   python -m pipeline +experiment=indoor mesh=poisson
#   python -m pipeline -m +experiment=indoor mesh=poisson mesh.depth=7,8,9,10   # a sweep
# Every value and its meaning: POISSON_PARAMS in tasks/surface/mesh.py, e.g.
#   mesh.depth=10, mesh.max_dist_spacing=2, mesh.density_quantile=0.02, mesh.target_faces=200000,
#   mesh.trim_spacing=local (trim by each point's own spacing, at least the median one)
defaults: [poisson_schema, _self_]
impl: tasks.surface.mesh:plan_poisson
