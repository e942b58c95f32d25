"""The MegaPose inference pipeline: network inputs, coarse scoring, refinement, tracking."""
