# Vertex colours: each vertex takes the weighted mean colour of the views that see it (the
# simple option; exports textured/mesh.ply with vertex colours).
# Every value and its meaning: DEFAULT_PARAMS in tasks/surface/texture.py (VERTEX_KEYS), e.g.
#   texture.max_view_angle_deg=60, texture.outlier_rejection=false
defaults: [vertex_schema, _self_]
impl: tasks.surface.texture:plan_vertex
