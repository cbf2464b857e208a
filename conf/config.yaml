# Root config of `python -m pipeline`.  Each stage is a config group (conf/<stage>/);
# pick an option with `<stage>=<option>` and change a value with `<stage>.<key>=<value>`.
# Show the composed config without running: `python -m pipeline +experiment=indoor --cfg job`
defaults:
  - base_config          # structured schema (pipeline/config.py): misspelt keys fail early
  - dataset: indoor      # indoor (built-in room) | folder (your photos) | rgbd | stereo (pairs)
  - ingest: default      # decode + validate images once, per image
  - sfm: colmap          # colmap (pycolmap incremental SfM) | known_poses (given cameras)
  - views: null          # default: source views per reference view, the run's subset
  - densify: null        # planesweep (per-view depth maps) | pmvs (patches)
  - stereo: null         # sgbm: depth from the dataset's rectified stereo pairs
  - depth_camera: null   # default: filter and register depth-camera frames, metric scale
  - fuse: null           # depth (depth maps) | hybrid (+ depth camera / stereo) | tsdf (RGB-D)
  - mesh: null           # poisson | delaunay | bpa: surface from the fused cloud
  - measure: null        # default: objects, dimensions, area, volume (measurements.json)
  - texture: null        # mrf (texture atlas by MRF view selection) | vertex (vertex colours)
  - evaluate: null       # heldout: render the textured mesh at held-out views, PSNR/SSIM
  - terrain: null        # dem: absolute depth of outdoor photos from an elevation model
  - enhance: null        # all | dehaze | dof | refocus: what depth makes possible on a photo
  - depth_align: null    # fit: relative (monocular) depth made metric by a per-image fit
  - synthesize: null     # dibr | mpi: held-out views rendered from the others' depth maps
  - future: null         # mpi | dibr: next frames of a sequence predicted from earlier ones
  - training_data: null  # mvsnet: generated training scenes for densify=mvsnet
  - cluster: threads     # threads | processes | distributed
  - _self_

dry_run: false
keep_going: false        # true: run every task whose inputs succeeded, report all failures
cache:
  root: outputs/cache    # a folder, or s3://bucket/prefix (pip install -e '.[s3]')

hydra:
  run:
    dir: outputs/runs/${now:%Y-%m-%d_%H-%M-%S}_${pid:}
  sweep:
    dir: outputs/sweeps/${now:%Y-%m-%d_%H-%M-%S}_${pid:}
    subdir: ${hydra.job.num}
  job:
    chdir: false
