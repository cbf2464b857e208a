# Root config of `python -m pipeline`.  Each stage is a config group (conf/<stage>/);
# pick an option with `<stage>=<option>` and change a value with `<stage>.<key>=<value>`.
# Show the composed config without running: `python -m pipeline +experiment=indoor --cfg job`
defaults:
  - base_config          # structured schema (pipeline/config.py): misspelt keys fail early
  - dataset: indoor      # indoor (built-in synthetic room) | folder (your photos)
  - ingest: default      # decode + validate images once, per image
  - sfm: colmap          # colmap (pycolmap incremental SfM) | known_poses (given cameras)
  - stereo: null         # sgbm: depth from the dataset's rectified stereo pairs
  - cluster: threads     # threads | processes | distributed
  - _self_

seed: 0
dry_run: false
cache:
  root: outputs/cache

hydra:
  run:
    dir: outputs/runs/${now:%Y-%m-%d_%H-%M-%S}_${pid:}
  sweep:
    dir: outputs/sweeps/${now:%Y-%m-%d_%H-%M-%S}_${pid:}
    subdir: ${hydra.job.num}
  job:
    chdir: false
