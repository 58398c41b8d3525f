"""Built-in column maps (TOML files read by ``quadtcn.data.columns``)."""
