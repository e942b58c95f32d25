"""The example bundled with the package (``megapose_core/data/examples/orbit``): a short camera orbit
around held-out synthetic objects, with ground truth. Used by the demo and the benchmarks, so that they
need nothing outside the package."""
from __future__ import annotations

import dataclasses
import json
from importlib import resources
from pathlib import Path

import cv2
import numpy as np


@dataclasses.dataclass
class BundledExample:
    """Attributes: ``root`` folder, ``meshes_dir``, ``K`` [3, 3], ``resolution`` (H, W), ``frames`` (the gt.json
    list: per frame ``objects`` with label, TCO, bbox_obj), and for the first object of frame 0: ``label``,
    ``rgb`` [H, W, 3] uint8, ``box`` and ``TCO`` [4, 4]."""

    root: Path
    meshes_dir: Path
    K: np.ndarray
    resolution: tuple[int, int]
    frames: list
    label: str
    rgb: np.ndarray
    box: tuple
    TCO: np.ndarray

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    def frame_rgb(self, i: int) -> np.ndarray:
        return cv2.imread(str(self.root / "frames" / f"{i:06d}.jpg"))[:, :, ::-1].copy()

    def frame_depth(self, i: int) -> np.ndarray:
        """[H, W] float32 metres."""
        return cv2.imread(str(self.root / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000


def bundled_example(name: str = "orbit", object_index: int | None = None) -> BundledExample:
    """Load a bundled example; the "main" object is the most visible one of frame 0 unless given."""
    root = Path(str(resources.files("megapose_core").joinpath("data", "examples", name)))
    if not (root / "gt.json").is_file():
        raise FileNotFoundError(f"bundled example {name!r} not found in {root}")
    camera = json.loads((root / "camera.json").read_text())
    frames = json.loads((root / "gt.json").read_text())
    objects = frames[0]["objects"]
    if object_index is None:
        object_index = int(np.argmax([o["visib_fract"] for o in objects]))
    main = objects[object_index]
    rgb = cv2.imread(str(root / "frames" / "000000.jpg"))[:, :, ::-1].copy()
    return BundledExample(root=root, meshes_dir=root / "meshes", K=np.asarray(camera["K"], dtype=np.float64),
                          resolution=tuple(camera["resolution"]), frames=frames, label=main["label"], rgb=rgb,
                          box=tuple(main["bbox_obj"]), TCO=np.asarray(main["TCO"], dtype=np.float64))
