# Texture atlas by MRF view selection: every face takes the view with the largest, sharpest,
# most frontal unoccluded projection, traded against seams (Potts term, alpha-expansion graph
# cuts), photo-inconsistent views rejected per face, patches packed into one atlas; then each
# texel the weighted mean of the views allowed for its face, their exposures levelled, and
# faces no view sees filled from their neighbours.
# Exports textured/mesh.obj + .mtl + .png and textured/mesh.glb.
# Every value and its meaning: DEFAULT_PARAMS in tasks/surface/texture.py, e.g.
#   texture.blend_views=1 (one view per face, seams levelled), texture.smoothness=0,
#   texture.outlier_rejection=false, texture.padding=4, texture.empty_color=[255,0,255]
defaults: [mrf_schema, _self_]
impl: tasks.surface.texture:plan_mrf
