# dask.distributed: give `cluster.address=tcp://host:8786` to use a running scheduler whose
# workers can reach cache.root (shared folder or fsspec URL); without it a LocalCluster of
# `workers` processes is started for the run.
defaults: [cluster_schema, _self_]
kind: distributed
address: null
workers: 2
threads_per_worker: 1
