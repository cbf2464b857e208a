# The next frame of an RGB-D sequence predicted before it arrives (teleoperation frame-rate
# upsampling): from f(n - gap) and f(n) with depth and poses and the next pose T(n + 1), the
# moving segments and their rigid motions (depth + optical flow), extrapolated at constant
# velocity; f(n)'s static pixels and each moving segment warped to T(n + 1) by multi-plane
# images (n_planes per layer), f(n - gap) filling what f(n) does not see and mixed into
# f(n)'s colour where both see one surface and agree (blend).  Baselines in the
# same run: hold (repeat f(n)) and static (warp f(n) without motion).  future.* in
# metrics.json; pictures future/<frame>.png and future/psnr.png.
# Every value and its meaning: DEFAULT_PARAMS in tasks/synthesis/future.py, e.g.
#   future.depth=depth_camera future.n_planes=64 future.motion=false
defaults: [mpi_schema, _self_]
impl: tasks.synthesis.future:plan_mpi
