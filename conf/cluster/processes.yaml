# A local process pool (sidesteps the GIL for pure-Python work).
defaults: [cluster_schema, _self_]
kind: processes
workers: 2
