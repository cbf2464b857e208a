# One generated scene of the MVS training distribution (tasks/datasets/mvs_scenes.py's
# generator, as training_data=mvsnet makes them) as a dataset, for benchmarking densify=mvsnet
# on a scene training never saw: scene_index 100000 (training uses 0 .. n_scenes-1), a closed
# room with a tiled ground, 3-8 boxes / cylinders / spheres (some textureless), 12 views at
# 640x480 on the training arc (8-20 degree spacing), known metric poses, ground-truth mesh
# and depth; the region of interest is the objects plus a strip of ground.
# All values are in tasks/datasets/generated.py (GeneratedDatasetConfig), e.g.
#   dataset.scene_index=100001 dataset.n_views=16
defaults: [generated_schema, _self_]
impl: tasks.datasets.generated:plan_generated
