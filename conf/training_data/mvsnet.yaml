# Synthetic training scenes for a learned multi-view stereo network (densify=mvsnet), rendered
# by the built-in scene's renderer, one cached task per scene (training_data.scene[<scene>]):
# a closed room with a tiled textured ground, 3-8 random boxes / cylinders / spheres (a
# quarter of them textureless), random procedural textures and lights, and views_per_scene
# cameras on an arc around the objects; images, ground-truth z-depth, K, poses and per-view
# depth ranges (tasks.core.artifacts.MvsTrainingScene), and training_data/preview.png.
# n_scenes enters no key: more scenes later computes only the new ones.
# Every value and its meaning: DEFAULT_PARAMS in tasks/datasets/mvs_scenes.py, e.g.
#   training_data.n_scenes=100, training_data.views_per_scene=7, training_data.seed=1
defaults: [mvsnet_schema, _self_]
impl: tasks.datasets.mvs_scenes:plan_mvs_scenes
