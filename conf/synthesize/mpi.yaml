# Held-out views (views.holdout) rendered from their nearest views by multi-plane images:
# n_planes planes uniform in inverse depth per view, each warped by its homography and
# composited back to front with "over"; the views blended as in dibr, holes filled.
# Pictures synthesize/<view>.png (synthesised | photo | error); synth.* in metrics.json.
# Every value and its meaning: tasks/synthesis/stage.py, e.g. synthesize.n_planes=64
# Novel cameras (no photo): synthesize.novel_path=[<view>,{view: <view>, offset: [x,y,z]},...]
# and synthesize.novel_frames=N: synthesize/novel.gif, synthesize/novel/frame_<k>.png.
defaults: [mpi_schema, _self_]
impl: tasks.synthesis.stage:plan_mpi
