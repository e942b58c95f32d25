"""Writing one BOP scene folder, atomically and resumably.

Layout of ``<dataset>/<split>_synt/<scene_id:06d>/``::

    rgb/<im:06d>.png|jpg          uint8 RGB
    depth/<im:06d>.png            uint16, depth_mm = value * depth_scale (0 = no depth)
    mask/<im:06d>_<inst:06d>.png  uint8 0/255 full silhouette of GT instance inst
    mask_visib/...                uint8 0/255 visible part (pixels where the instance wins the z-test)
    scene_camera.json             {im: {cam_K (row-major), depth_scale, cam_R_w2c, cam_t_w2c (mm)}}
    scene_gt.json                 {im: [{cam_R_m2c (row-major), cam_t_m2c (mm), obj_id}]}
    scene_gt_info.json            {im: [{bbox_obj, bbox_visib, px_count_all, px_count_valid,
                                         px_count_visib, visib_fract}]} (see :func:`bbox_obj`;
                                   px counts inside the image, visib_fract = visib / all)
    scene_distractors.json        {im: [{cam_R_m2c, cam_t_m2c, obj_id}]} (not BOP: objects in the image
                                   without GT, listed for reference)

Resumability: an image is done when ``.partial/<im:06d>.json`` exists (written atomically after its
images); the scene JSON files are written (each atomically, ``scene_camera.json`` last) once all
images are done, then ``.partial`` is removed. A scene is complete when its three BOP JSON files exist
and ``.partial`` does not.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np

SCENE_FILES = ("scene_gt_info.json", "scene_gt.json", "scene_distractors.json", "scene_camera.json")
BOP_SCENE_FILES = ("scene_camera.json", "scene_gt.json", "scene_gt_info.json")
PARTIAL = ".partial"
EMPTY_BOX = [-1, -1, -1, -1]


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary file of the same folder, then rename over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path: Path, obj, indent: int | None = 2) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=indent, sort_keys=False) + "\n").encode("utf-8"))


def encode_image(image: np.ndarray, ext: str) -> bytes:
    """PNG (lossless; uint8 or uint16) or JPEG (quality 95) bytes; RGB input for colour images."""
    if image.ndim == 3:
        image = image[:, :, ::-1]  # OpenCV writes BGR
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if ext == "jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 1]
    ok, buf = cv2.imencode(f".{ext}", np.ascontiguousarray(image), params)
    if not ok:
        raise RuntimeError(f"could not encode a .{ext} image")
    return buf.tobytes()


def bbox_from_mask(mask: np.ndarray) -> list[int]:
    """BOP box [x, y, w, h] of a boolean mask, [-1, -1, -1, -1] when empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return list(EMPTY_BOX)
    x0, y0 = int(xs.min()), int(ys.min())
    return [x0, y0, int(xs.max()) - x0 + 1, int(ys.max()) - y0 + 1]


def bbox_obj(mask: np.ndarray, projected: tuple[int, int, int, int] | None) -> list[int]:
    """BOP ``bbox_obj`` [x, y, w, h] of the full silhouette, which may extend beyond the image.

    The silhouette's own box when it does not touch the image border (exactly BOP's definition);
    otherwise the box of the pixels covered by the projected convex hull (``projected``, inclusive
    x0, y0, x1, y1: an upper bound that can exceed the silhouette by a pixel at sharp tips).
    """
    h, w = mask.shape
    box = bbox_from_mask(mask)
    inside = box != EMPTY_BOX and box[0] > 0 and box[1] > 0 and box[0] + box[2] < w and box[1] + box[3] < h
    if inside or projected is None:
        return box
    x0, y0, x1, y1 = projected
    return [x0, y0, x1 - x0 + 1, y1 - y0 + 1]


def pose_entry(T_m2c: np.ndarray, obj_id: int) -> dict:
    """BOP GT entry: rotation row-major, translation in millimetres."""
    return {"cam_R_m2c": [float(v) for v in T_m2c[:3, :3].reshape(-1)],
            "cam_t_m2c": [float(v) * 1000.0 for v in T_m2c[:3, 3]], "obj_id": int(obj_id)}


def camera_entry(K: np.ndarray, T_cw: np.ndarray, depth_scale: float) -> dict:
    return {"cam_K": [float(v) for v in K.reshape(-1)], "depth_scale": float(depth_scale),
            "cam_R_w2c": [float(v) for v in T_cw[:3, :3].reshape(-1)],
            "cam_t_w2c": [float(v) * 1000.0 for v in T_cw[:3, 3]]}


def depth_to_png(depth_m: np.ndarray, depth_scale: float) -> np.ndarray:
    """Metric depth [H, W] → uint16 in units of ``depth_scale`` mm (0 where empty or out of range)."""
    value = np.round(depth_m * (1000.0 / depth_scale))
    value[(depth_m <= 0) | (value > 65535)] = 0
    return value.astype(np.uint16)


def is_scene_complete(scene_dir: Path) -> bool:
    scene_dir = Path(scene_dir)
    return all((scene_dir / f).is_file() for f in BOP_SCENE_FILES) and not (scene_dir / PARTIAL).exists()


class SceneWriter:
    """Writes the images of one scene and, at the end, its JSON files (see module doc)."""

    def __init__(self, scene_dir: Path, rgb_ext: str = "png"):
        if rgb_ext not in ("png", "jpg"):
            raise ValueError(f"rgb format must be png or jpg, got {rgb_ext!r}")
        self.dir = Path(scene_dir)
        self.rgb_ext = rgb_ext

    def _partial(self, im_id: int) -> Path:
        return self.dir / PARTIAL / f"{im_id:06d}.json"

    def image_done(self, im_id: int) -> bool:
        return self._partial(im_id).is_file()

    def write_image(self, im_id: int, rgb: np.ndarray, depth_png: np.ndarray, masks: list[np.ndarray],
                    masks_visib: list[np.ndarray], record: dict) -> None:
        """Image files first, then the image's record (which marks it done)."""
        atomic_write_bytes(self.dir / "rgb" / f"{im_id:06d}.{self.rgb_ext}", encode_image(rgb, self.rgb_ext))
        atomic_write_bytes(self.dir / "depth" / f"{im_id:06d}.png", encode_image(depth_png, "png"))
        for inst, (mask, visib) in enumerate(zip(masks, masks_visib)):
            name = f"{im_id:06d}_{inst:06d}.png"
            atomic_write_bytes(self.dir / "mask" / name, encode_image(mask.astype(np.uint8) * 255, "png"))
            atomic_write_bytes(self.dir / "mask_visib" / name, encode_image(visib.astype(np.uint8) * 255, "png"))
        atomic_write_json(self._partial(im_id), record, indent=None)

    def finalize(self, im_ids: list[int]) -> None:
        """Merge the image records into the scene JSON files and drop ``.partial``."""
        records = {}
        for im_id in im_ids:
            with open(self._partial(im_id)) as f:
                records[im_id] = json.load(f)
        for name, key in zip(SCENE_FILES, ("gt_info", "gt", "distractors", "camera")):
            atomic_write_json(self.dir / name, {str(i): records[i][key] for i in im_ids})
        shutil.rmtree(self.dir / PARTIAL, ignore_errors=True)


def write_targets(split_dir: Path, path: Path, min_visib_fract: float = 0.1) -> int:
    """BOP19 targets file of the complete scenes of a split folder: every GT instance with
    ``visib_fract >= min_visib_fract`` (the BOP19 rule), as ``[{scene_id, im_id, obj_id, inst_count}]``.

    With it a held-out synthetic split loads with the evaluation code, e.g.
    ``BopDataset(root, split="holdout_synt", targets_filename="holdout_synt_targets_bop19.json",
    models_dirname="models")``. Returns the number of targets.
    """
    targets = []
    for scene in sorted(p for p in Path(split_dir).iterdir() if p.is_dir() and p.name.isdigit()):
        if not is_scene_complete(scene):
            continue
        with open(scene / "scene_gt.json") as f:
            gts = json.load(f)
        with open(scene / "scene_gt_info.json") as f:
            infos = json.load(f)
        for im in sorted(gts, key=int):
            counts: dict[int, int] = {}
            for gt, info in zip(gts[im], infos[im]):
                if info["visib_fract"] >= min_visib_fract:
                    counts[gt["obj_id"]] = counts.get(gt["obj_id"], 0) + 1
            targets += [{"im_id": int(im), "inst_count": n, "obj_id": obj_id, "scene_id": int(scene.name)}
                        for obj_id, n in sorted(counts.items())]
    atomic_write_json(path, targets, indent=None)
    return len(targets)
