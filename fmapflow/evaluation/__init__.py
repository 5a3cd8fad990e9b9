"""fmapflow.evaluation."""
