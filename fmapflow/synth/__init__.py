"""fmapflow.synth."""
