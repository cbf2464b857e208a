# pycolmap SfM on the CPU: SIFT per image, exhaustive (or sequential) matching with
# geometric verification, incremental mapping; the largest model is kept.
# Every value and its meaning: DEFAULT_PARAMS in tasks/sparse/sfm.py, e.g. sfm.max_ratio=0.7,
# sfm.method=sequential sfm.overlap=10, sfm.max_image_size=1600.
defaults: [colmap_schema, _self_]
impl: tasks.sparse.sfm:plan_colmap
