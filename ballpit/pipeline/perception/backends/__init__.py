"""Segmentation backends of the perception stage: `geometric`, `grounded_sam`, `oracle`."""
