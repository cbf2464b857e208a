# The built-in dynamic scene (tasks/datasets/dynamic.py): an RGB-D sequence of the indoor room
# (tasks/datasets/indoor.py: the same scene at frame 0, the same cached task) with a moving
# camera and moving objects.  Views frame_000, frame_001, ... in time order, each a render
# with ground-truth z-depth, per-pixel object ids, a simulated depth camera and the known pose.
#   sequence: n_frames (14, >= 3) at fps (10); width x height (640x480; fx = fy = 525 px per
#     640 px of width, so dataset.width=160 dataset.height=120 is the same sequence small);
#     depth_scale (0.5: the depth camera's resolution over the colour camera's)
#   camera: an arc around the table at constant speed camera_speed_mps (0.15 m/s, positive
#     counter-clockwise seen from above), camera_radius_m (0.9) from the table centre,
#     camera_height_m (0.45) above the table top, from the azimuth camera_start_deg (-105,
#     from +x towards +y) at frame 0, looking at the point look_at_height_m (0.05) above the
#     table-top centre: 1.5 cm and 0.95 deg per frame at the defaults
#   objects: the box slides at slide_speed_mps (0.10) towards slide_dir_deg (180: -x); the
#     sphere rolls without slipping at roll_speed_mps (0.15) towards roll_dir_deg (0: +x);
#     the cylinder turns about its axis at turn_rate_dps (60, + counter-clockwise from above);
#     the block stays; a speed of 0 keeps that object still.  Motions that leave the table or
#     make two objects collide within the sequence are refused, naming the values.
#   scene (shared with dataset=indoor): seed, texture_size, sphere_segments, cylinder_segments
#   render: supersample, shadows, lod_bias and the depth camera's noise model (as indoor)
# Ground truth per object and frame: tasks.datasets.dynamic.object_pose, gt_objects' motion
# fields and ground_truth/dynamic.json.  E.g. a small sequence without SfM:
#   python -m pipeline dataset=dynamic dataset.width=160 dataset.height=120 '~sfm'
defaults: [dynamic_schema, _self_]
impl: tasks.datasets.dynamic:plan_dynamic
