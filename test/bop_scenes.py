"""The real scenes of ../shared that the tests read, and the error they judge poses with: LM-O image 3 of
scene 2 and YCB-V image 629 of scene 50 (RGB, depth in metres, K, ground truth), and ADD-S over the object's
diameter, read and computed by megapose_core.evaluation (bop_io's reader, the toolkit's ``adi``)."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np

from megapose_core.evaluation.bop_io import BopDataset
from megapose_core.evaluation.pose_errors import adi

LMO_SCENE, LMO_IMAGE = 2, 3


@dataclasses.dataclass(frozen=True)
class GtObject:
    """One ground-truth instance: ``TCO`` [4, 4] metres, ``box_visib`` (x1, y1, x2, y2) of its visible part."""
    label: str
    obj_id: int
    TCO: np.ndarray
    box_visib: tuple[float, float, float, float]
    visib_fract: float


def _T(R, t_mm) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.reshape(R, (3, 3))
    T[:3, 3] = np.asarray(t_mm, dtype=np.float64).reshape(3) / 1000.0
    return T


def lmo_image3(lmo_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[GtObject]]:
    """(rgb [H, W, 3] uint8, depth [H, W] float32 metres, K [3, 3], its GT objects in file order)."""
    data = BopDataset(lmo_dir)
    gts, visib, K = data.image_gt(LMO_SCENE, LMO_IMAGE)
    infos = json.loads((data.scene_dir(LMO_SCENE) / "scene_gt_info.json").read_text())[str(LMO_IMAGE)]
    rgb = cv2.imread(str(data.scene_dir(LMO_SCENE) / "rgb" / f"{LMO_IMAGE:06d}.png"))[:, :, ::-1].copy()
    depth = data.load_depth_mm(LMO_SCENE, LMO_IMAGE) / np.float32(1000.0)
    objects = []
    for (obj_id, R, t), fract, info in zip(gts, visib, infos):
        x, y, w, h = info["bbox_visib"]
        objects.append(GtObject(f"obj_{obj_id:06d}", obj_id, _T(R, t), (x, y, x + w, y + h), float(fract)))
    return rgb, depth, K, objects


def adds_over_diameter(lmo_dir: Path, obj_id: int, T: np.ndarray, T_gt: np.ndarray) -> float:
    """ADD-S (the toolkit's ``adi``, on the models_eval points) of pose ``T`` against ``T_gt`` (metres), over
    the object's diameter."""
    data = BopDataset(lmo_dir)
    err_mm = adi(T[:3, :3], 1000.0 * T[:3, 3], T_gt[:3, :3], 1000.0 * T_gt[:3, 3], data.model_points(obj_id))[0]
    return float(err_mm / data.diameter(obj_id))


def ycbv_image629(shared_dir: Path, obj_id: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(rgb, depth metres, K, TCO_gt [4, 4] metres of ``obj_id``) of YCB-V image 629 (its transcribed camera
    and partial GT files, not a full BOP scene)."""
    scene = shared_dir / "data" / "ycbv_scene50" / "test" / "000050"
    cam = json.loads((scene / "scene_camera_transcribed.json").read_text())["629"]
    rgb = cv2.imread(str(scene / "rgb" / "000629.png"))[:, :, ::-1].copy()
    depth = cv2.imread(str(scene / "depth" / "000629.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)
    depth *= cam["depth_scale"] / 1000.0
    g = next(g for g in json.loads((scene / "scene_gt_629_partial_transcribed.json").read_text())["629"]
             if g["obj_id"] == obj_id)
    return rgb, depth, np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3), _T(g["cam_R_m2c"], g["cam_t_m2c"])
