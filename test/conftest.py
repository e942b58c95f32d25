"""Shared fixtures: the real data and golden references live in ../shared (read-only)."""
import os
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("MEGAPOSE_SHARED_DIR", REPO.parent / "shared"))
GOLDEN = SHARED / "golden" / "official_stages"
LMO = SHARED / "data" / "lmo"

torch.set_num_threads(int(os.environ.get("MEGAPOSE_TEST_THREADS", "2")))


def _require(path: Path) -> Path:
    if not path.exists():
        pytest.fail(f"test data missing: {path} (set MEGAPOSE_SHARED_DIR to the shared/ folder)")
    return path


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return _require(SHARED)


@pytest.fixture(scope="session")
def golden_dir() -> Path:
    return _require(GOLDEN)


@pytest.fixture(scope="session")
def lmo_dir() -> Path:
    return _require(LMO)


@pytest.fixture(scope="session")
def golden():
    """golden('crops') -> dict of the arrays of official_stages/crops.npz."""
    cache = {}

    def load(name: str) -> dict:
        if name not in cache:
            with np.load(_require(GOLDEN / f"{name}.npz")) as f:
                cache[name] = {k: f[k] for k in f.files}
        return cache[name]

    return load


@pytest.fixture(scope="session")
def small_runs(tmp_path_factory):
    """(coarse, refiner) run folders of random ResNet-18 networks (official layout), for node and demo tests."""
    from megapose_core.models import random_pose_model, save_run_dir
    root = tmp_path_factory.mktemp("runs")
    save_run_dir(random_pose_model("coarse", seed=1, backbone_str="vanilla_resnet18"), root / "coarse")
    save_run_dir(random_pose_model("refiner", seed=2, backbone_str="vanilla_resnet18"), root / "refiner")
    return root / "coarse", root / "refiner"
