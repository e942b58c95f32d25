"""The default model embedded in the package: a coarse and a refiner run trained by this project's own
pipeline (``megapose-train``), shipped as package data in the official run-folder format."""
from __future__ import annotations

from importlib import resources
from pathlib import Path

import torch

from .checkpoint import load_pose_model

EMBEDDED_NAME = "default"
# The embedded model's architecture and input: WideResNet18 at a quarter width on 120 x 160 crops
# (a quarter of the official 240 x 320 pixels), small enough to train and run on a CPU.
EMBEDDED_BACKBONE = "resnet18_width=0.25"
EMBEDDED_RENDER_SIZE = (120, 160)


class EmbeddedModelMissing(FileNotFoundError):
    """This build of the package carries no embedded default model."""


def embedded_run_dirs() -> tuple[Path, Path]:
    """(coarse_run_dir, refiner_run_dir) of the embedded model inside the installed package."""
    root = Path(str(resources.files("megapose_core").joinpath("data", "models")))
    return root / f"{EMBEDDED_NAME}-coarse", root / f"{EMBEDDED_NAME}-refiner"


def embedded_model_installed() -> bool:
    """True when both run folders of the embedded default model are in this installation."""
    return all((d / "checkpoint.pth.tar").is_file() for d in embedded_run_dirs())


def load_default_model(device: str | torch.device = "cpu"):
    """Load the embedded (coarse, refiner) networks in eval mode.

    Raises:
        EmbeddedModelMissing: the run folders are not in this installation; train them with
            ``megapose-train`` or use ``model="random"`` (smoke mode) or an official model.
    """
    coarse_dir, refiner_dir = embedded_run_dirs()
    missing = [str(d) for d in (coarse_dir, refiner_dir) if not (d / "checkpoint.pth.tar").is_file()]
    if missing:
        raise EmbeddedModelMissing(
            f"the embedded default model is not in this installation (missing {', '.join(missing)}). "
            "With a depth camera use model='geometric' (training-free, RGB-D); otherwise an official "
            "megapose-1.0-* model with models_dir, your own megapose-train runs, or model='random' for a "
            "smoke test.")
    return load_pose_model(coarse_dir, device=device), load_pose_model(refiner_dir, device=device)
