# Relative (monocular) depth made metric: per image, a fit d = a r + b or 1/d = a r + b of its
# relative depth r to sparse metric depth (quantile bins of r, the median metric value per
# bin, weighted least squares, trimming; the form with the smaller median relative error at
# the samples), applied to the whole map.  python -m pipeline depth_align=fit ...
#   relative          onnx: a user's model (model=PATH.onnx, run by onnxruntime on the CPU;
#                     nothing is downloaded) | files: relative_dir/<view>.npy or .png |
#                     synthetic: built-in scenes only, an unknown affine map of the true
#                     inverse depth in [0, 1] plus noise (synthetic_noise, drawn from seed)
#   model             onnx: the .onnx file (its content enters the cache key, not its path)
#   input_width/_height  onnx: the model's input size (null: its static input shape)
#   mean, std         onnx: per-channel normalisation of RGB in [0, 1], NCHW float32
#   relative_dir      files: the folder of stored relative maps, one per view
#   synthetic_noise   synthetic: Gaussian noise std in the [0, 1] output's units
#   metric            auto (depth_camera when the dataset has depth frames, else sfm) |
#                     depth_camera (metres) | sfm (the SfM points: model units unless metric)
#   n_samples         at most this many metric samples per view
#   outlier_fraction  that share of the samples made wrong by a factor of 2 (robustness tests)
#   seed              the synthetic map, the samples' choice and the outliers
#   output            auto (try both forms) | inverse_depth (1/d = a r + b) | depth (d = a r + b)
#   bins, trim_k, iterations  the robust fit: quantile bins of r; samples whose log depth
#                     ratio is beyond trim_k robust sigmas set aside, up to `iterations` passes
#   range_margin      relative values farther than this share of the samples' span outside
#                     their range are left unknown (sky, unmeasured extremes); null: keep
#   max_depth_m       aligned depth beyond this is left unknown (null: no limit)
#   export_views      views pictured as depth_align/<view>.png (relative | aligned depth)
# Metrics: depth_align.absrel (after alignment), depth_align.lstsq_absrel (plain least
# squares on the same samples), per view depth_align.<view>.*.  More: tasks/dense/depth_align.py
# e.g. python -m pipeline dataset=indoor '~sfm' depth_align=fit depth_align.relative=synthetic
defaults: [fit_schema, _self_]
impl: tasks.dense.depth_align:plan_fit
