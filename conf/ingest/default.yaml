# Decode and validate every image once (one cached task per image).
# ingest.max_size=1600 downscales large photos (intrinsics are scaled to match).
# ingest.max_pixels (default 250 Mpx) skips larger images unread (decompression bombs).
defaults: [default_schema, _self_]
impl: tasks.sparse.ingest:plan_ingest
