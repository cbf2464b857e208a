# As future=mpi, each layer warped by depth-image-based rendering instead (its depth
# forward-warped with a z-buffer, its colours fetched backwards): sharper than the planes.
# Every value and its meaning: DEFAULT_PARAMS in tasks/synthesis/future.py.
defaults: [dibr_schema, _self_]
impl: tasks.synthesis.future:plan_dibr
