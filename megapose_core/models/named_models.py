"""The published MegaPose models by name (M ``utils/load_model.py:NAMED_MODELS``).

Three checkpoints exist: one RGB coarse network shared by every variant, an RGB refiner and an
RGB-D refiner. They are looked up in a ``models_dir`` laid out like the official
``megapose-models/`` folder: ``<models_dir>/<run_id>/config.yaml`` + ``checkpoint.pth.tar``.
The node never downloads anything (``megapose-download`` fetches the run folders once).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Mapping, NamedTuple, Optional, Tuple, Union

import torch

from .checkpoint import CHECKPOINT_NAME, CONFIG_NAME, load_pose_model
from .pose_network import PoseNetwork

__all__ = [
    "MODEL_MIRRORS",
    "NAMED_MODELS",
    "LoadedNamedModel",
    "ModelsNotFoundError",
    "NamedModel",
    "default_models_dir",
    "get_named_model",
    "load_named_model",
    "resolve_named_model",
]

PathLike = Union[str, os.PathLike]

# Where the official run folders can be fetched (spec §2.1); listed in error messages only.
MODEL_MIRRORS: Tuple[str, ...] = (
    "https://www.paris.inria.fr/archive_ylabbeprojectsdata/megapose/megapose-models/",
    "https://gepettoweb.laas.fr/data/happypose/megapose/megapose-models/",
    "https://visp-doc.inria.fr/download/model-zoo/megapose-models/",
)


class ModelsNotFoundError(FileNotFoundError):
    """The official run folders of a named model are not in ``models_dir``."""


@dataclass(frozen=True)
class NamedModel:
    """One published variant and its inference settings (``run_inference_pipeline`` arguments)."""

    name: str
    coarse_run_id: str
    refiner_run_id: str
    requires_depth: bool
    depth_refiner: Optional[str] = None  # "ICP" for the -icp variant
    n_refiner_iterations: int = 5
    n_pose_hypotheses: int = 1
    run_depth_refiner: bool = False  # official run_inference_pipeline default

    @property
    def run_ids(self) -> Tuple[str, str]:
        return self.coarse_run_id, self.refiner_run_id


_COARSE = "coarse-rgb-906902141"
_REFINER_RGB = "refiner-rgb-653307694"
_REFINER_RGBD = "refiner-rgbd-288182519"

NAMED_MODELS: Mapping[str, NamedModel] = MappingProxyType(
    {
        m.name: m
        for m in (
            NamedModel("megapose-1.0-RGB", _COARSE, _REFINER_RGB, requires_depth=False),
            NamedModel("megapose-1.0-RGBD", _COARSE, _REFINER_RGBD, requires_depth=True),
            NamedModel(
                "megapose-1.0-RGB-multi-hypothesis",
                _COARSE,
                _REFINER_RGB,
                requires_depth=False,
                n_pose_hypotheses=5,
            ),
            NamedModel(
                "megapose-1.0-RGB-multi-hypothesis-icp",
                _COARSE,
                _REFINER_RGB,
                requires_depth=True,
                depth_refiner="ICP",
                n_pose_hypotheses=5,
                run_depth_refiner=True,
            ),
        )
    }
)


def get_named_model(name: str) -> NamedModel:
    """The registry entry for ``name``; ``KeyError`` listing the known names otherwise."""
    try:
        return NAMED_MODELS[name]
    except KeyError:
        raise KeyError(f"unknown MegaPose model {name!r}; known: {', '.join(NAMED_MODELS)}") from None


def default_models_dir() -> Optional[Path]:
    """``$MEGAPOSE_MODELS_DIR``, else ``$MEGAPOSE_DATA_DIR/megapose-models``, else ``None``."""
    if os.environ.get("MEGAPOSE_MODELS_DIR"):
        return Path(os.environ["MEGAPOSE_MODELS_DIR"])
    if os.environ.get("MEGAPOSE_DATA_DIR"):
        return Path(os.environ["MEGAPOSE_DATA_DIR"]) / "megapose-models"
    return None


def _how_to_get(models_dir: Optional[Path], run_ids: Tuple[str, ...]) -> str:
    where = str(models_dir) if models_dir is not None else "<models_dir>"
    files = f"{CONFIG_NAME} and {CHECKPOINT_NAME}"
    return (
        "The node never downloads weights. Get the official MegaPose models with "
        f"`megapose-download --models-dir {where}`, or the official "
        "download script, `python -m megapose.scripts.download --megapose_models` (megapose6d, "
        "writes $MEGAPOSE_DATA_DIR/megapose-models) or `python -m happypose.toolbox.utils.download "
        "--megapose_models` (happypose), or copy the run folders from a mirror: "
        + ", ".join(MODEL_MIRRORS)
        + f". Put each run as {where}/<run_id>/ holding {files} (the *epoch* snapshots are not "
        f"needed), for run ids: {', '.join(run_ids)}; then pass models_dir (or set "
        "MEGAPOSE_MODELS_DIR, or MEGAPOSE_DATA_DIR with a megapose-models/ subfolder)."
    )


def resolve_named_model(
    name: str, models_dir: Optional[PathLike] = None
) -> Tuple[NamedModel, Path, Path]:
    """``(entry, coarse_run_dir, refiner_run_dir)``; :class:`ModelsNotFoundError` when missing."""
    entry = get_named_model(name)
    root = Path(models_dir) if models_dir is not None else default_models_dir()
    if root is None:
        raise ModelsNotFoundError(
            f"no models_dir given for {name!r} and neither MEGAPOSE_MODELS_DIR nor "
            f"MEGAPOSE_DATA_DIR is set. " + _how_to_get(None, entry.run_ids)
        )
    run_dirs = (root / entry.coarse_run_id, root / entry.refiner_run_id)
    missing = [
        str(d / f) for d in run_dirs for f in (CONFIG_NAME, CHECKPOINT_NAME) if not (d / f).is_file()
    ]
    if missing:
        state = "does not exist" if not root.is_dir() else "lacks files"
        raise ModelsNotFoundError(
            f"MegaPose model {name!r}: models_dir {root} {state}; missing {', '.join(missing)}. "
            + _how_to_get(root, entry.run_ids)
        )
    return entry, run_dirs[0], run_dirs[1]


class LoadedNamedModel(NamedTuple):
    spec: NamedModel
    coarse: PoseNetwork
    refiner: PoseNetwork


def load_named_model(
    name: str, models_dir: Optional[PathLike] = None, device: Union[str, torch.device] = "cpu"
) -> LoadedNamedModel:
    """Load the coarse and refiner networks of a published variant (eval mode, on ``device``)."""
    entry, coarse_dir, refiner_dir = resolve_named_model(name, models_dir)
    coarse = load_pose_model(coarse_dir, device=device)
    refiner = load_pose_model(refiner_dir, device=device)
    if coarse.kind != "coarse" or refiner.kind != "refiner":
        raise ValueError(
            f"{name!r}: expected a coarse and a refiner run, got {coarse.kind!r} ({coarse_dir}) "
            f"and {refiner.kind!r} ({refiner_dir})"
        )
    return LoadedNamedModel(entry, coarse, refiner)
