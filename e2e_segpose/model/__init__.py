"""The two-stream segmentation-driven pose network."""
