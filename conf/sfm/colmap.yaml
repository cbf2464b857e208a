# pycolmap SfM on the CPU: SIFT per image, matching with geometric verification, incremental
# mapping; the largest model is kept.  Matching (sfm.method): auto (default) matches all pairs
# up to sfm.exhaustive_max_views (50) views and, above, each view with its
# sfm.retrieval_neighbors (20) most similar views (retrieval: a coarse pass over a vocabulary
# of the photos' own SIFT, in any order), so that matching grows linearly; or exhaustive,
# sequential (sfm.overlap, sfm.loop for a ring), retrieval.
# Every value and its meaning: DEFAULT_PARAMS in tasks/sparse/sfm.py, e.g. sfm.max_ratio=0.7,
# sfm.method=sequential sfm.overlap=10, sfm.max_image_size=1600.
defaults: [colmap_schema, _self_]
impl: tasks.sparse.sfm:plan_colmap
