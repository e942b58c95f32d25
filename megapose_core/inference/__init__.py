"""The MegaPose network pipeline: network inputs, coarse scoring, refinement, tracking, the official ICP
refiner of the ``-icp`` models."""
from .estimator import InferenceSettings, NetworkPoseEstimator, parse_random_model

__all__ = ["InferenceSettings", "NetworkPoseEstimator", "parse_random_model"]
