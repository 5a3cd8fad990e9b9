"""fmapflow.network."""
