# Objects on the scene mesh: dominant planes by RANSAC (support: table, floor; bounding: walls),
# the rest split into connected parts; each object's surface cut above its support plane,
# its base closed down to the plane, then dimensions (length, width, height in the object's
# own frame, plus axis-aligned extents), area and volume (closed meshes only), with units
# (metres when the scale is known) and uncertainty; measurements.json, measure/objects.png.
#   python -m pipeline +experiment=indoor_hybrid mesh=poisson measure=default
# Without a metric scale: a printed ChArUco board in the photos, found and triangulated with the
# SfM cameras (measure/marker.json; tasks/analysis/marker.py), e.g. a 5 x 7 board of 30 mm
# squares with 22 mm DICT_5X5 markers:
#   measure.marker=true measure.marker_bits=5 measure.marker_squares_x=5
#   measure.marker_squares_y=7 measure.marker_square_m=0.03 measure.marker_length_m=0.022
# (the built-in scene with a board on its table: +experiment=indoor_marker), or a reference:
#   measure.known_distance='{a: [0,0,0], b: [1,0,0], metres: 0.5}' (model coordinates, or
#   marker points: '{a: marker:3, b: marker:7, metres: 0.12}' with measure.marker=true) or
#   measure.known_object='{name_or_index: 0, dimension: length, metres: 0.30}'
# Every value and its meaning: DEFAULT_PARAMS in tasks/analysis/measure.py, e.g.
#   measure.base=vertical, measure.plane_dist_rel=0.003, measure.max_planes=0 (no planes)
defaults: [default_schema, _self_]
impl: tasks.analysis.measure:plan_default
