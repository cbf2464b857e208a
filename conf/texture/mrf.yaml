# Texture atlas by MRF view selection: every face takes the view with the largest, sharpest,
# most frontal unoccluded projection, traded against seams (Potts term, alpha-expansion graph
# cuts), photo-inconsistent views rejected per face, patches packed into one atlas, seams
# levelled.  Exports textured/mesh.obj + .mtl + .png and textured/mesh.glb.
# Every value and its meaning: DEFAULT_PARAMS in tasks/surface/texture.py, e.g.
#   texture.smoothness=0 (best view per face), texture.outlier_rejection=false,
#   texture.seam_levelling=false, texture.padding=4, texture.empty_color=[255,0,255]
defaults: [mrf_schema, _self_]
impl: tasks.surface.texture:plan_mrf
