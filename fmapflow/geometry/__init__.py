"""fmapflow.geometry."""
