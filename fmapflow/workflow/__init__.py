"""fmapflow.workflow."""
