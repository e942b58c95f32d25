"""The training-free ``geometric`` model (RGB-D): MegaPose's pipeline with the networks replaced by depth
geometry on sparse viewpoint models of the meshes (``docs/geometric_model.md``).

Modules, in the order a full estimate uses them: :mod:`.sparse_viewpoints` (the per-mesh point sets),
:mod:`.placement` (hypotheses in a box), :mod:`.sparse_scores` and :mod:`.depth_agreement` (coarse
scores), :mod:`.sparse_icp` (refinement), :mod:`.pose_samples` and :mod:`.verification` (the published
score), :mod:`.kernels` (their compiled loops); :mod:`.estimator` ties them together. Without
detections: :mod:`.segmentation` (regions of the depth image) and :mod:`.search` (the object search)."""
from .estimator import MODEL_NAME, GeometricPoseEstimator, GeometricSettings

__all__ = ["MODEL_NAME", "GeometricPoseEstimator", "GeometricSettings"]
