# Your photos: python -m pipeline dataset=folder dataset.path=/path/to/photos
# Beside the photos, a K.txt (3x3 intrinsics) and a Middlebury *_par.txt or a COLMAP text
# model (sparse/0/) are picked up automatically; set calibration/poses to null to ignore them.
# Cameras (dataset.camera_mode): exif (default; one camera per EXIF make, model, focal length
# and image size, its focal prior from EXIF, as COLMAP groups them) | single | per_image.
defaults: [folder_schema, _self_]
impl: tasks.datasets.folder:plan_folder
path: ???
