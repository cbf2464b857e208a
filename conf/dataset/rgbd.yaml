# An RGB-D sequence: colour images (color/ or image/) and 16-bit depth PNGs (depth/, same
# file stems), Open3D intrinsic JSON (camera*.json) and trajectory (trajectory*.log) found
# automatically.  python -m pipeline dataset=rgbd dataset.path=../shared/data/redwood_rgbd5
# Every value and its meaning: DEFAULT_PARAMS in tasks/datasets/rgbd.py, e.g.
#   dataset.depth_scale=5000 (TUM), dataset.trajectory=groundtruth.txt, dataset.stride=2
defaults: [rgbd_schema, _self_]
impl: tasks.datasets.rgbd:plan_rgbd
path: ???
