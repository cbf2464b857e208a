# Patch-based MVS after Furukawa & Ponce (PMVS) on the CPU: seeds from SfM points and
# epipolar feature matches, patch optimisation by NCC, expansion over 2x2 px image cells and
# filtering (visibility consistency, neighbourhood support), 3 rounds.  One task per reference
# view (densify.patches[<view>]) and one global filter/merge (densify.pmvs -> patches.ply).
# Needs the views stage for source views (falls back to the views defaults when it is not set):
#   python -m pipeline +experiment=indoor sfm=known_poses +views=default +densify=pmvs
# Every value and its meaning: DEFAULT_PARAMS in tasks/dense/pmvs.py, e.g.
#   densify.cell_size=4 (4x fewer points, 2x faster), densify.ncc_threshold=0.7 (stricter),
#   densify.min_views=2 (points seen by 2 views), densify.num_sources=2
defaults: [pmvs_schema, _self_]
impl: tasks.dense.pmvs:plan_pmvs
