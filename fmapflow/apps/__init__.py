"""fmapflow.apps."""
