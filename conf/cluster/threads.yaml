# One process, a thread pool (default). workers: null = one thread per core.
defaults: [cluster_schema, _self_]
kind: threads
workers: null
