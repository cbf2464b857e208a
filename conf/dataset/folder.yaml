# Your photos: python -m pipeline dataset=folder dataset.path=/path/to/photos
# Beside the photos, a K.txt (3x3 intrinsics) and a Middlebury *_par.txt or a COLMAP text
# model (sparse/0/) are picked up automatically; set calibration/poses to null to ignore them.
defaults: [folder_schema, _self_]
impl: tasks.datasets.folder:plan_folder
path: ???
