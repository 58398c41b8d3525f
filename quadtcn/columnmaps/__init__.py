"""Built-in column maps (TOML files read by ``quadtcn.columns``)."""
