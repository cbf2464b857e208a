# Held-out views (views.holdout) rendered from their nearest views' colour and depth by
# depth-image-based rendering: depth forward-warped with a z-buffer, colours fetched back
# from the views that see each point, blended by angle and distance, holes filled.
# Pictures synthesize/<view>.png (synthesised | photo | error); synth.* in metrics.json.
# depth: densify (the plane sweep's depth maps) | ground_truth (a built-in scene's renders).
# Every value and its meaning: tasks/synthesis/stage.py, e.g. synthesize.n_sources=2
# Novel cameras (no photo): synthesize.novel_path=[<view>,{view: <view>, offset: [x,y,z]},...]
# and synthesize.novel_frames=N: synthesize/novel.gif, synthesize/novel/frame_<k>.png.
defaults: [dibr_schema, _self_]
impl: tasks.synthesis.stage:plan_dibr
