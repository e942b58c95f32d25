"""The choice of a model by name, above the models: one place that turns a model name (or two training run
folders) into a :class:`~megapose_core.estimation.interface.PoseEstimator`.

Names: ``"default"`` (the embedded model; with depth and no embedded model installed, ``"geometric"``),
``"geometric"`` (training-free RGB-D, :mod:`megapose_core.geometric`), ``"random"`` /
``"random:<backbone_str>[@<H>x<W>]"`` (random network weights, smoke mode), or an official name
(``megapose-1.0-RGB``, ``-RGBD``, ``-RGB-multi-hypothesis``, ``-RGB-multi-hypothesis-icp``) resolved in
``models_dir``; ``coarse_run_dir`` + ``refiner_run_dir`` replace the name.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from .estimation.errors import DepthRequired

if TYPE_CHECKING:   # the models import torch: this module does not, so that the node checks its parameters first
    from .estimation.interface import PoseEstimator

GEOMETRIC_NAME = "geometric"   # the training-free RGB-D model (megapose_core.geometric)
DEFAULT_NAME = "default"       # the embedded networks (megapose_core.models.embedded)


@dataclasses.dataclass(frozen=True)
class ModelChoice:
    """What a model request resolves to: ``name`` of the model that will run (for run folders,
    ``<coarse run>+<refiner run>``), ``geometric`` (the training-free model, else networks), ``note`` why it
    is not the one asked for ("" when it is)."""

    name: str
    geometric: bool
    note: str = ""


def resolve_model(model: str = DEFAULT_NAME, use_depth: bool = False, coarse_run_dir: str | Path | None = None,
                  refiner_run_dir: str | Path | None = None) -> ModelChoice:
    """The :class:`ModelChoice` of a request (module docstring), checked before anything loads.

    Raises:
        ValueError: only one of the two run folders. DepthRequired: the geometric model without depth.
    """
    if coarse_run_dir or refiner_run_dir:
        if not (coarse_run_dir and refiner_run_dir):
            raise ValueError("give both coarse_run_dir and refiner_run_dir, or neither")
        return ModelChoice(f"{Path(coarse_run_dir).name}+{Path(refiner_run_dir).name}", geometric=False)
    note = ""
    if model == DEFAULT_NAME and use_depth:
        from .models.embedded import embedded_model_installed
        if not embedded_model_installed():
            model, note = GEOMETRIC_NAME, ("no trained default model is installed: model 'default' with depth "
                                           "runs the training-free RGB-D model 'geometric' (depth-based scoring "
                                           "+ ICP)")
    if model == GEOMETRIC_NAME and not use_depth:
        raise DepthRequired("model 'geometric' scores poses against the depth image: it needs depth (the node: "
                            "use_depth:=true, with depth remapped to the depth stream registered to the colour "
                            "image; the CLIs: --depth; Python: use_depth=True)")
    return ModelChoice(model, geometric=model == GEOMETRIC_NAME, note=note)


def create_estimator(meshes_dir: str | Path, mesh_units: str = "mm", model: str = DEFAULT_NAME,
                     models_dir: str | Path | None = None, device: str = "cpu", use_depth: bool = False,
                     labels: Sequence[str] | None = None, dtype: str = "auto", num_threads: int | None = None,
                     compile: bool = False, coarse_run_dir: str | Path | None = None,
                     refiner_run_dir: str | Path | None = None, **settings) -> "PoseEstimator":
    """The estimator of a model request over the meshes of a folder.

    Args:
        meshes_dir: folder of meshes (``<label>.ply`` or ``<label>/<mesh>``); ``mesh_units`` of the files.
        model, coarse_run_dir, refiner_run_dir: the model (module docstring).
        models_dir: folder of the official ``megapose-1.0-*`` run folders.
        use_depth: depth images will be given (required by ``geometric``; the ``-icp`` models then run ICP).
        labels: only these meshes of the folder (default all).
        device, dtype, compile: the networks' torch device, precision ("fp32", "bf16", "auto": bf16 where
            the CPU has it natively) and ``torch.compile`` (network models only).
        num_threads: torch intra-op threads (default: ``$MEGAPOSE_NUM_THREADS`` or all cores).
        settings: overrides of the model's settings (:class:`~megapose_core.inference.InferenceSettings`,
            :class:`~megapose_core.geometric.GeometricSettings`; fields of the other model are ignored).

    Raises:
        DepthRequired, ValueError: a request that cannot run (:func:`resolve_model`); a missing mesh folder,
        an unknown official name, missing weights.
    """
    choice = resolve_model(model, use_depth, coarse_run_dir, refiner_run_dir)
    if choice.geometric:
        from .geometric import GeometricPoseEstimator
        estimator = GeometricPoseEstimator.create(meshes_dir, mesh_units=mesh_units, labels=labels,
                                                  num_threads=num_threads, **settings)
    else:
        from .inference import NetworkPoseEstimator
        estimator = NetworkPoseEstimator.create(
            meshes_dir, mesh_units=mesh_units, model=choice.name, models_dir=models_dir, device=device,
            use_depth=use_depth, labels=labels, dtype=dtype, num_threads=num_threads, compile=compile,
            coarse_run_dir=coarse_run_dir, refiner_run_dir=refiner_run_dir, **settings)
    estimator.model_note = choice.note
    return estimator
