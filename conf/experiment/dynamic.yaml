# @package _global_
# A moving scene (dataset=dynamic: the room seen by a moving camera while a box slides and a
# ball rolls across the table): each next frame predicted from two earlier ones and the next
# camera pose, as frame-rate upsampling for teleoperation does (future=mpi), scored against
# the real frame and against repeating the last frame or warping it without motion:
#   python -m pipeline +experiment=dynamic
#   python -m pipeline +experiment=dynamic future.depth=depth_camera
defaults:
  - override /dataset: dynamic
  - override /sfm: null
  - override /future: mpi

experiment: dynamic
# 20 frames per second (the dataset's default is 10): the rate a teleoperation link would
# upsample to; per frame the camera moves 7.5 mm, the box 5 mm, the ball 7.5 mm (5.4 deg).
# At 10 fps the same motions in half the frames: benchmarks/future.py prints both.
dataset:
  fps: 20
