# Held-out-view evaluation: render the textured mesh (ray casting + texture lookup, no GPU) at
# the views that views.holdout kept out of densification and texturing, and compare with the
# photos on the pixels the textured mesh covers: heldout.psnr, heldout.ssim, heldout.coverage
# in metrics.json, heldout/<view>.png (render | photo | error).  Needs views.holdout, e.g.
#   python -m pipeline +experiment=indoor mesh=poisson texture=mrf evaluate=heldout views.holdout=4
# Every value and its meaning: DEFAULT_PARAMS in tasks/analysis/heldout.py.
defaults: [heldout_schema, _self_]
impl: tasks.analysis.heldout:plan_heldout
