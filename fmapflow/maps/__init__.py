"""fmapflow.maps."""
