"""The engine: Hydra config -> Dask graph of content-cached tasks stored in Zarr."""
