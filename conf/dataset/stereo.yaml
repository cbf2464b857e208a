# A folder of rectified stereo pairs: one sub-folder per Middlebury pair (im2/im6 or im3/im4,
# ground truth disp2.pgm|png / disp3.pgm found automatically) or left/NAME.png + right/NAME.png
# (+ optional disparity/NAME.png|npy), with an optional stereo.json (focal_px, baseline_m,
# cx, cy, disparity_scale, per-pair "pairs": {...}).  SfM has nothing to do on such pairs:
#   python -m pipeline dataset=stereo dataset.path=../shared/data/middlebury_stereo ~sfm stereo=sgbm
# (a single pair: add ingest.min_images=1).  Every value and its meaning: DEFAULT_PARAMS in
# tasks/datasets/stereo.py, e.g. dataset.focal_px=525 dataset.baseline_m=0.1 dataset.pairs=[teddy]
defaults: [stereo_schema, _self_]
impl: tasks.datasets.stereo:plan_stereo
path: ???
