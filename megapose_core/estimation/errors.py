"""Errors a model request can end with before anything runs (no heavy imports: the node checks its
parameters with them before torch loads)."""


class DepthRequired(ValueError):
    """A model that reads depth was asked to run (or to start) without a depth image."""


class SearchUnavailable(ValueError):
    """The model cannot find objects without detections."""
