"""LM-O image 3 of scene 2 (real Kinect RGB-D, in the shared data folder) for the benchmarks: where the
shared folder is, the frame with the boxes of its objects, and their ground-truth poses."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np


def shared_dir_candidates(data: str | None) -> list:
    """Where a shared/ data folder may be: ``--data``, ``$MEGAPOSE_SHARED_DIR``, ``shared`` beside the source
    checkout, and ``../shared`` of the working directory (the installed copy of this module is not in the
    checkout)."""
    return [data, os.environ.get("MEGAPOSE_SHARED_DIR"), Path(__file__).resolve().parents[2].parent / "shared",
            Path.cwd().parent / "shared"]


def lmo_image3_poses(meshes_dir: Path, labels) -> dict:
    """label -> GT pose TCO [4, 4] (metres) in LM-O image 3 of scene 2 of the objects ``labels``, read from
    the scene_gt.json beside ``meshes_dir`` (the folder :func:`lmo_frame` returns)."""
    poses = {}
    for g in json.loads((Path(meshes_dir).parent / "test/000002/scene_gt.json").read_text())["3"]:
        label = f"obj_{g['obj_id']:06d}"
        if label in labels:
            T = np.eye(4)
            T[:3, :3] = np.asarray(g["cam_R_m2c"]).reshape(3, 3)
            T[:3, 3] = np.asarray(g["cam_t_m2c"]) / 1000
            poses[label] = T
    return poses


def lmo_frame(data: str | None):
    """(meshes_dir, rgb, depth metres, K, [(label, box)] of the objects at least 30 % visible) of LM-O image 3
    of scene 2, or None without the data."""
    import cv2
    candidates = shared_dir_candidates(data)
    for c in candidates:
        scene = Path(c) / "data/lmo/test/000002" if c else None
        if scene is None or not (scene / "rgb/000003.png").is_file():
            continue
        cam = json.loads((scene / "scene_camera.json").read_text())["3"]
        gts = json.loads((scene / "scene_gt.json").read_text())["3"]
        infos = json.loads((scene / "scene_gt_info.json").read_text())["3"]
        rgb = cv2.imread(str(scene / "rgb/000003.png"))[:, :, ::-1].copy()
        depth = (cv2.imread(str(scene / "depth/000003.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)
                 * float(cam.get("depth_scale", 1.0)) / 1000)
        boxes = []
        for g, info in zip(gts, infos):
            x, y, w, h = info["bbox_visib"]
            if info["visib_fract"] >= 0.3 and w > 0 and h > 0:
                boxes.append((f"obj_{g['obj_id']:06d}", (float(x), float(y), float(x + w), float(y + h))))
        return Path(c) / "data/lmo/models", rgb, depth, np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3), boxes
    return None


def lmo_image3_box(meshes_dir: Path, label: str, kind: str = "obj") -> tuple[float, float, float, float]:
    """(x1, y1, x2, y2) GT box of ``label`` in LM-O image 3 of scene 2: ``kind`` "obj" (amodal) or "visib"."""
    scene = Path(meshes_dir).parent / "test/000002"
    gts = json.loads((scene / "scene_gt.json").read_text())["3"]
    infos = json.loads((scene / "scene_gt_info.json").read_text())["3"]
    info = next(i for g, i in zip(gts, infos) if f"obj_{g['obj_id']:06d}" == label)
    x, y, w, h = info[f"bbox_{kind}"]
    return float(x), float(y), float(x + w), float(y + h)
