"""Training samples read from BOP-format scenes (the synthetic generator's output, or any BOP train set).

Layout read (BOP; what ``megapose_core.training.synthetic`` writes)::

    <dataset>/models/obj_XXXXXX.ply (+ .png)   millimetres; models_info.json (optional symmetries)
    <dataset>/<split>/<scene:06d>/scene_camera.json, scene_gt.json, scene_gt_info.json,
                                  rgb/<im:06d>.png|jpg, depth/<im:06d>.png, mask_visib/<im>_<inst>.png

A path given to :class:`BopTrainingData` is a dataset folder (its ``train*`` split folders are used,
e.g. ``train_synt``; never ``holdout_synt`` / ``test`` / ``val``) or one split folder (models in
``../models``). Only complete
scenes (their three JSON files, no ``.partial`` folder) are read, so a dataset can grow while training.

One sample = one visible GT instance of one image, as officially (M ``datasets/pose_dataset.py``:
a random valid object of a random image): the image (augmented, see :mod:`.augmentation`), its K,
the instance's pose TCO (metres), label, box and the object's symmetries (``models_info.json``
``symmetries_discrete`` / ``symmetries_continuous`` with 32 steps per continuous axis, the official
``n_symmetries_batch``; none for the synthetic objects, as the paper trains without symmetries).
Valid: ``visib_fract >= min_visib_fract`` and ``px_count_visib >= min_px_visib`` (official: any
visible pixel; the thresholds avoid crops of a few pixels).

Evaluation datasets (LM-O, YCB-V and their LM / YCB parents) are refused by name: never train on them.
"""
from __future__ import annotations

import dataclasses
import json
import math
import zlib
from pathlib import Path
from typing import Iterator, List, Optional, Sequence, Tuple

import cv2
import numpy as np
import torch

from ..evaluation.symmetries import axis_angle_matrix
from ..meshes import Mesh, MeshDatabase, load_mesh
from .augmentation import AugmentationConfig, ObservationAugmentation

SCENE_FILES = ("scene_camera.json", "scene_gt.json", "scene_gt_info.json")
EVALUATION_DATASET_NAMES = {"lm", "lmo", "lm-o", "lm_o", "linemod", "linemod_occlusion", "ycbv", "ycb-v",
                            "ycb_v", "ycbvideo", "ycb_video", "ycbv_scene50"}
N_SYMMETRIES_CONTINUOUS = 32
HELD_OUT_PREFIXES = ("holdout", "test", "val")


class BopTrainingDataError(ValueError):
    """A training dataset that cannot be used (missing files, evaluation data, no valid sample)."""


# -------------------------------------------------------------------------------------- discovery
def _is_scene_dir(d: Path) -> bool:
    return all((d / f).is_file() for f in SCENE_FILES) and not (d / ".partial").exists()


def _refuse_evaluation_data(path: Path) -> None:
    for part in path.resolve().parts:
        if part.lower() in EVALUATION_DATASET_NAMES:
            raise BopTrainingDataError(
                f"refusing to train on {path}: '{part}' is an evaluation dataset (LM-O / YCB-V objects "
                "are never used for training); use the synthetic generator's scenes")


def discover(path: str | Path, held_out: bool = False) -> Tuple[Path, List[Path]]:
    """(models folder, complete scene folders) of a dataset folder or of one of its split folders.

    ``held_out``: the held-out splits instead (``holdout*``, for validation curves; never trained on).
    """
    path = Path(path)
    _refuse_evaluation_data(path)
    if not path.is_dir():
        raise BopTrainingDataError(f"training data folder not found: {path}")
    prefixes = ("holdout",) if held_out else ("train",)
    if (path / "models").is_dir():
        # A dataset folder: its training splits only (train_synt, train_pbr, ...), never held-out / test scenes.
        models = path / "models"
        splits = [d for d in sorted(path.iterdir()) if d.is_dir() and d.name.lower().startswith(prefixes)]
    elif (path.parent / "models").is_dir():
        if path.name.lower().startswith(HELD_OUT_PREFIXES) != held_out:
            raise BopTrainingDataError(f"refusing to train on {path}: a held-out / test split" if not held_out
                                       else f"{path} is not a held-out split")
        models, splits = path.parent / "models", [path]
    else:
        raise BopTrainingDataError(f"no models/ folder in {path} or {path.parent}")
    scenes = [s for split in splits for s in sorted(split.iterdir()) if s.is_dir() and _is_scene_dir(s)]
    return models, scenes


# ------------------------------------------------------------------------------------ symmetries
def symmetry_poses(model_info: Optional[dict], n_continuous: int = N_SYMMETRIES_CONTINUOUS) -> np.ndarray:
    """[S, 4, 4] float32 symmetry transforms (metres) from a models_info entry, identity first.

    Official ``make_symmetries_poses``: every discrete symmetry (identity included) composed with
    ``n_continuous`` rotations by 2πk/n about each continuous axis (through its offset).
    """
    out_R, out_t = [np.eye(3)], [np.zeros(3)]
    info = model_info or {}
    for sym in info.get("symmetries_discrete", []) or []:
        m = np.asarray(sym, dtype=np.float64).reshape(4, 4)
        out_R.append(m[:3, :3])
        out_t.append(m[:3, 3] / 1000.0)
    cont = info.get("symmetries_continuous", []) or []
    if cont:
        disc = list(zip(out_R, out_t))
        out_R, out_t = [], []
        for sym in cont:
            offset = np.asarray(sym.get("offset", [0, 0, 0]), dtype=np.float64).reshape(3) / 1000.0
            for k in range(n_continuous):
                Rc = axis_angle_matrix(sym["axis"], 2 * math.pi * k / n_continuous)
                tc = offset - Rc @ offset
                for Rd, td in disc:
                    out_R.append(Rc @ Rd)
                    out_t.append(Rc @ td + tc)
    T = np.tile(np.eye(4), (len(out_R), 1, 1))
    T[:, :3, :3] = np.stack(out_R)
    T[:, :3, 3] = np.stack(out_t)
    return T.astype(np.float32)


# ---------------------------------------------------------------------------------------- samples
@dataclasses.dataclass
class TrainingSample:
    """One observed object instance (arrays, before batching)."""

    rgb: np.ndarray            # [H, W, 3] float32 in [0, 1] (augmented)
    depth: Optional[np.ndarray]  # [H, W] float32 metres (0 = none), or None
    K: np.ndarray              # [3, 3] float32
    TCO: np.ndarray            # [4, 4] float32 metres
    label: str
    box: np.ndarray            # [4] float32 (x1, y1, x2, y2) visible box
    key: Tuple[str, int, int]  # (scene folder, im_id, gt index)


@dataclasses.dataclass
class TrainingBatch:
    """A collated batch: images [B, 3|4, H, W] (RGB [0, 1], depth metres), K [B, 3, 3], TCO [B, 4, 4]."""

    images: torch.Tensor
    K: torch.Tensor
    TCO: torch.Tensor
    labels: List[str]
    boxes: torch.Tensor
    keys: List[Tuple[str, int, int]]

    def __len__(self) -> int:
        return len(self.labels)


def _read_json(path: Path):
    with open(path) as f:
        return json.load(f)


def _find_image(folder: Path, im_id: int, exts: Sequence[str]) -> Optional[Path]:
    for ext in exts:
        p = folder / f"{im_id:06d}{ext}"
        if p.is_file():
            return p
    return None


def resize_observation(rgb: np.ndarray, depth: Optional[np.ndarray], mask: Optional[np.ndarray], K: np.ndarray,
                       box: np.ndarray, hw: Tuple[int, int]):
    """Official ``CropResizeToAspectTransform``: centre-crop to the aspect of ``hw`` then resize (:func:`cut_region`
    of that centre box); K and box follow."""
    H, W = rgb.shape[:2]
    th, tw = hw
    if (H, W) == (th, tw):
        return rgb, depth, mask, K, box
    aspect = tw / th
    if not np.isclose(W / H, aspect):
        ch, cw = (H, H * aspect) if W / H > aspect else (W / aspect, W)
        x0, y0 = (W - cw) / 2, (H - ch) / 2
    else:
        ch, cw, x0, y0 = H, W, 0.0, 0.0
    return cut_region(rgb, depth, mask, K, box, np.array([x0, y0, x0 + cw, y0 + ch]), (th, tw))


OBJECT_REGION_SCALE = 2.0   # the object region spans this many crop boxes of the GT pose


def object_region_box(K: np.ndarray, TCO: np.ndarray, box_obj: np.ndarray, region_hw: Tuple[int, int],
                      scale: float = OBJECT_REGION_SCALE) -> np.ndarray:
    """(x1, y1, x2, y2) image region around an object: ``scale`` × the official crop box of its GT pose.

    The crop box rule is the official one (centred on the projected object origin, margin 1.4, the aspect
    of ``region_hw``), so every render-and-compare crop of a pose near the GT lies inside the region.

    Args:
        K: [3, 3]; TCO: [4, 4] metres; box_obj: (x1, y1, x2, y2) of the whole projected object.
    """
    from ..geometry.crops import crop_boxes
    t = TCO[:3, 3].astype(np.float64)
    z = max(float(t[2]), 1e-3)
    centre = np.array([K[0, 0] * t[0] / z + K[0, 2], K[1, 1] * t[1] / z + K[1, 2]])
    box_obj = np.asarray(box_obj, np.float64)   # at least 1 px from the centre (degenerate boxes)
    box_obj = np.concatenate((np.minimum(box_obj[:2], centre - 1), np.maximum(box_obj[2:], centre + 1)))
    box = crop_boxes(torch.from_numpy(centre)[None], torch.from_numpy(box_obj)[None], region_hw)[0].numpy()
    half = scale * (box[2:] - box[:2]) / 2
    return np.concatenate((centre - half, centre + half))


def cut_region(rgb: np.ndarray, depth: Optional[np.ndarray], mask: Optional[np.ndarray], K: np.ndarray,
               box: np.ndarray, region: np.ndarray, hw: Tuple[int, int]):
    """Resample the ``region`` (x1, y1, x2, y2) of an observation to ``hw`` (H, W); K and box follow.

    Pixels outside the image are 0 (as roi_align reads them). Pixel-area convention as in
    :func:`resize_observation`: u' + 0.5 = s (u + 0.5 − x1) with s = W / (x2 − x1). A region much
    larger than ``hw`` is first reduced with area averaging (no aliasing), then warped.

    Args:
        rgb: [H, W, 3] uint8 or float32; depth: [H, W] float32 or None; mask: [H, W] bool or None.

    Returns:
        (rgb [h, w, 3], depth [h, w] or None, mask [h, w] or None, K [3, 3], box [4]).
    """
    th, tw = hw
    x1, y1, x2, y2 = (float(v) for v in region)
    sx, sy = tw / (x2 - x1), th / (y2 - y1)
    src, src_depth, src_mask, f = rgb, depth, mask, 1.0
    if min(sx, sy) < 0.5:   # area-average first: a bilinear warp would alias
        k = int(1.0 / min(sx, sy))
        H, W = rgb.shape[:2]
        sw, sh = max(1, W // k), max(1, H // k)
        f = sw / W      # the small image's u_s + 0.5 = f (u + 0.5) (x and y scales agree to < 1/W)
        src = cv2.resize(rgb, (sw, sh), interpolation=cv2.INTER_AREA)
        if depth is not None:
            src_depth = cv2.resize(depth, (sw, sh), interpolation=cv2.INTER_NEAREST)
        if mask is not None:
            src_mask = cv2.resize(mask.astype(np.uint8), (sw, sh), interpolation=cv2.INTER_NEAREST) > 0
    # u' + 0.5 = s (u + 0.5 − x1) and u_s + 0.5 = f (u + 0.5)  →  u' = (s / f)(u_s + 0.5) − s x1 − 0.5
    M = np.array([[sx / f, 0, sx / f * 0.5 - sx * x1 - 0.5],
                  [0, sy / f, sy / f * 0.5 - sy * y1 - 0.5]], dtype=np.float64)
    out_rgb = cv2.warpAffine(src, M, (tw, th), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=0)
    out_depth = None if src_depth is None else cv2.warpAffine(src_depth, M, (tw, th), flags=cv2.INTER_NEAREST)
    out_mask = None if src_mask is None else cv2.warpAffine(src_mask.astype(np.uint8), M, (tw, th),
                                                            flags=cv2.INTER_NEAREST) > 0
    K = K.astype(np.float32).copy()
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5 - x1) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5 - y1) * sy - 0.5
    box = np.array([(box[0] - x1) * sx, (box[1] - y1) * sy, (box[2] - x1) * sx, (box[3] - y1) * sy], np.float32)
    return out_rgb, out_depth, out_mask, K, box


class _RegionCache:
    """Decoded object regions (before augmentation) kept in memory, up to ``max_bytes``; oldest out first."""

    def __init__(self, max_bytes: int):
        self.max_bytes, self.bytes, self.items = int(max_bytes), 0, {}

    def get(self, key):
        return self.items.get(key)

    def put(self, key, value: tuple) -> None:
        size = sum(v.nbytes for v in value if isinstance(v, np.ndarray))
        if self.max_bytes <= 0 or size > self.max_bytes:
            return
        while self.bytes + size > self.max_bytes and self.items:
            old = self.items.pop(next(iter(self.items)))
            self.bytes -= sum(v.nbytes for v in old if isinstance(v, np.ndarray))
        self.items[key] = value
        self.bytes += size


class BopTrainingData:
    """Index of the valid instances of BOP training scenes, and sample loading.

    Args:
        paths: dataset or split folders (see the module doc).
        min_visib_fract, min_px_visib: validity thresholds of an instance.
        load_depth: read depth images (RGB-D refiner).
        augmentation: :class:`AugmentationConfig` of the observed image (None: no augmentation).
        resize: (H, W) every image is brought to (official ``input_resize``); None keeps the native
            size (batches then need one size: the first sample's size is used for the others).
        object_region: (H, W): a sample is not the whole image but the region around its object
            (:func:`object_region_box`, ``region_scale`` crop boxes of the GT pose) resampled to this size,
            K following; render-and-compare crops near the GT then read the same pixels (outside the
            region: 0) for a fraction of the cost. None: whole images.
        cache_mb: decoded object regions kept in memory (each worker its own), so that an image is
            decoded once; augmentation still runs on every draw.
        held_out: read the held-out splits (validation of a run), see :func:`discover`.
    """

    def __init__(self, paths: Sequence[str | Path], min_visib_fract: float = 0.1, min_px_visib: int = 64,
                 load_depth: bool = False, augmentation: Optional[AugmentationConfig] = AugmentationConfig(),
                 resize: Optional[Tuple[int, int]] = None, object_region: Optional[Tuple[int, int]] = None,
                 region_scale: float = OBJECT_REGION_SCALE, cache_mb: float = 0.0, held_out: bool = False):
        if isinstance(paths, (str, Path)):
            paths = [paths]
        self.load_depth = load_depth
        self.augment = ObservationAugmentation(augmentation) if augmentation is not None else None
        self.resize = tuple(resize) if resize is not None else None
        self.object_region = tuple(int(v) for v in object_region) if object_region is not None else None
        if self.object_region is not None and (len(self.object_region) != 2 or min(self.object_region) < 8):
            raise BopTrainingDataError(f"object_region must be (H, W) >= 8 px, got {object_region!r}")
        self.region_scale = float(region_scale)
        self._regions = _RegionCache(cache_mb * 2 ** 20)
        self.images: List[Tuple[Path, int, np.ndarray, List[int], str]] = []   # scene, im, K, valid ids, prefix
        self._gt: dict = {}
        self.models_dirs: List[Path] = []
        self.models_info: dict = {}   # label -> models_info entry
        self.mesh_paths: dict = {}    # label -> ply path
        for path in paths:
            models, scenes = discover(path, held_out=held_out)
            prefix = f"t{zlib.crc32(str(models.resolve()).encode()) & 0xFFFFFF:06x}_"
            self.models_dirs.append(models)
            info = _read_json(models / "models_info.json") if (models / "models_info.json").is_file() else {}
            for scene in scenes:
                self._index_scene(scene, models, prefix, info, min_visib_fract, min_px_visib)
        if not self.images:
            raise BopTrainingDataError(
                f"no valid training instance in {list(paths)} (complete scenes with an instance of "
                f"visib_fract >= {min_visib_fract} and >= {min_px_visib} visible px)")
        self.labels = sorted(self.mesh_paths)

    def _index_scene(self, scene: Path, models: Path, prefix: str, info: dict, min_visib: float, min_px: int):
        gt = _read_json(scene / "scene_gt.json")
        gt_info = _read_json(scene / "scene_gt_info.json")
        cams = _read_json(scene / "scene_camera.json")
        for im_key, insts in gt.items():
            im_id = int(im_key)
            infos = gt_info.get(im_key, [])
            valid = []
            for i, (g, gi) in enumerate(zip(insts, infos)):
                if float(gi.get("visib_fract", 0)) < min_visib or int(gi.get("px_count_visib", 0)) < min_px:
                    continue
                obj_id = int(g["obj_id"])
                label = f"{prefix}obj_{obj_id:06d}"
                if label not in self.mesh_paths:
                    ply = models / f"obj_{obj_id:06d}.ply"
                    if not ply.is_file():
                        continue
                    self.mesh_paths[label] = ply
                    self.models_info[label] = info.get(str(obj_id))
                valid.append(i)
            if valid and im_key in cams:
                K = np.asarray(cams[im_key]["cam_K"], np.float32).reshape(3, 3)
                depth_scale = float(cams[im_key].get("depth_scale", 1.0))
                self.images.append((scene, im_id, K, valid, prefix))
                self._gt[(str(scene), im_id)] = (insts, infos, depth_scale)

    def __len__(self) -> int:
        return len(self.images)

    @property
    def n_instances(self) -> int:
        return sum(len(v) for _, _, _, v, _ in self.images)

    def mesh_database(self) -> MeshDatabase:
        """The meshes of every object with a valid instance (labels prefixed per dataset)."""
        return MeshDatabase(load_mesh(self.mesh_paths[l], label=l, units="mm") for l in self.labels)

    def symmetries(self, label: str) -> np.ndarray:
        return symmetry_poses(self.models_info.get(label))

    def load(self, index: int, rng: np.random.Generator, instance: Optional[int] = None) -> TrainingSample:
        """Sample of image ``index``: a random valid instance (or ``instance``), augmented with ``rng``."""
        scene, im_id, K, valid, prefix = self.images[index]
        insts, infos, depth_scale = self._gt[(str(scene), im_id)]
        gt_id = valid[int(rng.integers(len(valid)))] if instance is None else instance
        g = insts[gt_id]
        TCO = np.eye(4, dtype=np.float32)
        TCO[:3, :3] = np.asarray(g["cam_R_m2c"], np.float32).reshape(3, 3)
        TCO[:3, 3] = np.asarray(g["cam_t_m2c"], np.float32) / 1000.0
        cached = self._regions.get((index, gt_id))
        if cached is None:
            cached = self._read(index, gt_id, TCO)
            if self.object_region is not None:
                self._regions.put((index, gt_id), cached)
        rgb, depth, mask, K, box = cached
        if self.augment is not None:
            rgb, depth = self.augment(rgb, depth, mask, box, rng)
        else:
            rgb = rgb.astype(np.float32) / 255.0 if rgb.dtype == np.uint8 else rgb
        label = f"{prefix}obj_{int(g['obj_id']):06d}"
        return TrainingSample(rgb=np.ascontiguousarray(rgb), depth=depth, K=K.astype(np.float32), TCO=TCO,
                              label=label, box=box, key=(str(scene), im_id, gt_id))

    def _read(self, index: int, gt_id: int, TCO: np.ndarray):
        """(rgb uint8, depth, mask, K, box) of instance ``gt_id`` of image ``index``, before augmentation."""
        scene, im_id, K, valid, prefix = self.images[index]
        insts, infos, depth_scale = self._gt[(str(scene), im_id)]
        gi = infos[gt_id]
        rgb_path = _find_image(scene / "rgb", im_id, (".png", ".jpg", ".jpeg"))
        if rgb_path is None:
            raise BopTrainingDataError(f"no rgb image {im_id} in {scene / 'rgb'}")
        bgr = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise BopTrainingDataError(f"cannot read {rgb_path}")
        rgb = np.ascontiguousarray(bgr[:, :, ::-1])
        depth = None
        if self.load_depth:
            dpath = _find_image(scene / "depth", im_id, (".png", ".tif"))
            if dpath is None:
                raise BopTrainingDataError(f"no depth image {im_id} in {scene / 'depth'} (RGB-D training)")
            depth = cv2.imread(str(dpath), cv2.IMREAD_ANYDEPTH).astype(np.float32) * (depth_scale / 1000.0)
        x, y, w, h = gi.get("bbox_visib", gi.get("bbox_obj", [0, 0, rgb.shape[1], rgb.shape[0]]))
        box = np.array([x, y, x + w, y + h], np.float32)
        mask = None
        if self.augment is not None and (self.augment.config.background_p > 0 or self.augment.config.depth):
            mask = np.zeros(rgb.shape[:2], bool)
            for i in range(len(insts)):
                m = cv2.imread(str(scene / "mask_visib" / f"{im_id:06d}_{i:06d}.png"), cv2.IMREAD_GRAYSCALE)
                if m is not None:
                    mask |= m > 0
        if self.resize is not None:
            rgb, depth, mask, K, box = resize_observation(rgb, depth, mask, K, box, self.resize)
        if self.object_region is not None:
            xo, yo, wo, ho = gi.get("bbox_obj", [x, y, w, h])
            region = object_region_box(K, TCO, np.array([xo, yo, xo + wo, yo + ho], np.float64), self.object_region,
                                       self.region_scale)
            rgb, depth, mask, K, box = cut_region(rgb, depth, mask, K, box, region, self.object_region)
        return rgb, depth, mask, K, box


def collate(samples: Sequence[TrainingSample]) -> TrainingBatch:
    """Stack samples (resized to the first one's size when sizes differ)."""
    hw = samples[0].rgb.shape[:2]
    rgbs, depths, Ks, boxes = [], [], [], []
    for s in samples:
        rgb, depth, K, box = s.rgb, s.depth, s.K, s.box
        if rgb.shape[:2] != hw:
            rgb, depth, _, K, box = resize_observation(rgb, depth, None, K, box, hw)
        rgbs.append(rgb)
        depths.append(depth)
        Ks.append(K)
        boxes.append(box)
    images = torch.from_numpy(np.stack(rgbs)).permute(0, 3, 1, 2).contiguous()
    if all(d is not None for d in depths):
        images = torch.cat((images, torch.from_numpy(np.stack(depths))[:, None]), dim=1)
    return TrainingBatch(images=images, K=torch.from_numpy(np.stack(Ks)),
                         TCO=torch.from_numpy(np.stack([s.TCO for s in samples])),
                         labels=[s.label for s in samples], boxes=torch.from_numpy(np.stack(boxes)),
                         keys=[s.key for s in samples])


class SampleStream(torch.utils.data.IterableDataset):
    """Endless random batches (images drawn with replacement, as the official random iterable).

    The stream of rank r, DataLoader worker w, restart k uses ``np.random.default_rng([seed, r, w, k])``.
    """

    def __init__(self, data: BopTrainingData, batch_size: int, seed: int = 0, rank: int = 0, restart: int = 0):
        self.data, self.batch_size, self.seed, self.rank, self.restart = data, batch_size, seed, rank, restart

    def __iter__(self) -> Iterator[TrainingBatch]:
        info = torch.utils.data.get_worker_info()
        worker = info.id if info is not None else 0
        rng = np.random.default_rng([self.seed, self.rank, worker, self.restart])
        while True:
            idx = rng.integers(len(self.data), size=self.batch_size)
            yield collate([self.data.load(int(i), rng) for i in idx])


def batch_iterator(data: BopTrainingData, batch_size: int, seed: int = 0, rank: int = 0, restart: int = 0,
                   workers: int = 0) -> Iterator[TrainingBatch]:
    """Batches from :class:`SampleStream`, in ``workers`` background processes (0: in this process)."""
    stream = SampleStream(data, batch_size, seed, rank, restart)
    if workers <= 0:
        return iter(stream)
    # Spawned (not forked) workers: the parent holds an OpenGL context that a fork must not inherit.
    loader = torch.utils.data.DataLoader(stream, batch_size=None, num_workers=workers, persistent_workers=True,
                                         prefetch_factor=2, multiprocessing_context="spawn")
    return iter(loader)


class SurfacePoints:
    """Points sampled uniformly on each mesh surface (paper: "2000 points on the surface"), cached.

    ``sample(labels, n, rng) -> [B, n, 3]`` float32: a random subset (new each call) of a fixed
    per-object pool of ``pool`` area-weighted surface samples.
    """

    def __init__(self, mesh_db: MeshDatabase, pool: int = 8000, seed: int = 0):
        self.mesh_db, self.pool, self.seed = mesh_db, pool, seed
        self._cache: dict = {}

    def _points(self, label: str) -> np.ndarray:
        if label not in self._cache:
            mesh: Mesh = self.mesh_db[label]
            v, f = mesh.vertices, mesh.faces
            tri = v[f]
            area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=-1)
            rng = np.random.default_rng([self.seed, zlib.crc32(label.encode())])
            if not area.sum() > 0:
                self._cache[label] = v[rng.integers(len(v), size=self.pool)].astype(np.float32)
            else:
                face = rng.choice(len(f), size=self.pool, p=area / area.sum())
                r1, r2 = np.sqrt(rng.random(self.pool))[:, None], rng.random(self.pool)[:, None]
                t = tri[face]
                pts = (1 - r1) * t[:, 0] + r1 * (1 - r2) * t[:, 1] + r1 * r2 * t[:, 2]
                self._cache[label] = pts.astype(np.float32)
        return self._cache[label]

    def sample(self, labels: Sequence[str], n: int, rng: np.random.Generator) -> torch.Tensor:
        out = []
        for label in labels:
            pts = self._points(label)
            out.append(pts[rng.choice(len(pts), size=n, replace=n > len(pts))])
        return torch.from_numpy(np.stack(out))


def possible_gt(TCO: torch.Tensor, symmetries: Sequence[np.ndarray]) -> torch.Tensor:
    """[B, S, 4, 4] = TCO_b · S_b,s, padded with identities to the batch's largest S (official)."""
    S = max(len(s) for s in symmetries)
    padded = np.tile(np.eye(4, dtype=np.float32), (len(symmetries), S, 1, 1))
    for b, s in enumerate(symmetries):
        padded[b, :len(s)] = s
    return TCO[:, None] @ torch.from_numpy(padded).to(TCO)


# ------------------------------------------------------------------------ tiny demo / test dataset
def procedural_meshes(n: int = 3, seed: int = 0, label_prefix: str = "demo_obj_") -> List[Mesh]:
    """Small asymmetric, vertex-coloured meshes (box, capsule-like, cone) for tests and benchmarks."""
    import trimesh

    rng = np.random.default_rng(seed)
    makers = (lambda: trimesh.creation.box(extents=rng.uniform(0.04, 0.12, 3)),
              lambda: trimesh.creation.capsule(height=rng.uniform(0.04, 0.1), radius=rng.uniform(0.015, 0.03)),
              lambda: trimesh.creation.cone(radius=rng.uniform(0.02, 0.05), height=rng.uniform(0.05, 0.12)),
              lambda: trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(0.02, 0.05)))
    meshes = []
    for i in range(n):
        tm = makers[i % len(makers)]()
        tm.vertices *= rng.uniform(0.7, 1.3, 3)                 # break rotational symmetry
        while len(tm.vertices) < 600:
            tm = tm.subdivide()
        v = np.asarray(tm.vertices, np.float64)
        span = v.max(0) - v.min(0)
        phase = rng.uniform(0, 2 * np.pi, 3)
        col = 0.5 + 0.5 * np.sin((v - v.min(0)) / np.maximum(span, 1e-6) * np.array([2.0, 3.0, 5.0]) + phase)
        colors = np.concatenate([(col * 255).astype(np.uint8), np.full((len(v), 1), 255, np.uint8)], 1)
        meshes.append(Mesh(label=f"{label_prefix}{i + 1:06d}", path=None, vertices=v,
                           faces=np.asarray(tm.faces, np.int64), vertex_colors=colors, uv=None, texture=None,
                           vertex_normals=np.asarray(tm.vertex_normals, np.float64)))
    return meshes


def _write_ply_mm(path: Path, mesh: Mesh) -> None:
    import trimesh

    tm = trimesh.Trimesh(vertices=mesh.vertices * 1000.0, faces=mesh.faces, vertex_colors=mesh.vertex_colors,
                         process=False)
    path.write_bytes(trimesh.exchange.ply.export_ply(tm, encoding="binary", vertex_normal=False))


def write_demo_bop_dataset(root: str | Path, renderer, meshes: Sequence[Mesh], n_scenes: int = 2,
                           images_per_scene: int = 4, objects_per_image: int = 2, hw: Tuple[int, int] = (240, 320),
                           seed: int = 0, split: str = "train_synt") -> Path:
    """Write a tiny BOP dataset of ``meshes`` composited with ``renderer`` (test / benchmark data).

    Objects are placed in front of the camera at 0.35–0.6 m with random rotations, rendered one by one
    (RGB + depth), z-composited over a procedural background. ``meshes`` get their file names
    ``obj_000001...`` in order (``renderer`` must know their labels). Returns ``root``.
    """
    from ..geometry.rotations import quat_to_rotmat
    from .augmentation import procedural_background

    root = Path(root)
    models = root / "models"
    models.mkdir(parents=True, exist_ok=True)
    info = {}
    for i, mesh in enumerate(meshes):
        _write_ply_mm(models / f"obj_{i + 1:06d}.ply", mesh)
        lo, hi = mesh.aabb * 1000
        info[str(i + 1)] = {"diameter": mesh.diameter * 1000, "min_x": lo[0], "min_y": lo[1], "min_z": lo[2],
                            "size_x": hi[0] - lo[0], "size_y": hi[1] - lo[1], "size_z": hi[2] - lo[2]}
    (models / "models_info.json").write_text(json.dumps(info, indent=1))
    rng = np.random.default_rng(seed)
    H, W = hw
    for s in range(n_scenes):
        sd = root / split / f"{s:06d}"
        for sub in ("rgb", "depth", "mask_visib"):
            (sd / sub).mkdir(parents=True, exist_ok=True)
        cams, gts, infos = {}, {}, {}
        for im in range(images_per_scene):
            f = rng.uniform(0.9, 1.2) * W
            K = np.array([[f, 0, W / 2 + rng.uniform(-5, 5)], [0, f, H / 2 + rng.uniform(-5, 5)], [0, 0, 1]])
            ids = rng.choice(len(meshes), size=min(objects_per_image, len(meshes)), replace=False)
            TCOs = []
            for _ in ids:
                q = rng.normal(size=4)
                T = np.eye(4)
                T[:3, :3] = quat_to_rotmat(torch.from_numpy(q / np.linalg.norm(q))).numpy()
                z = rng.uniform(0.35, 0.6)
                T[:3, 3] = [rng.uniform(-0.25, 0.25) * z * W / f, rng.uniform(-0.25, 0.25) * z * H / f, z]
                TCOs.append(T)
            TCO_t = torch.from_numpy(np.stack(TCOs)).float()
            out = renderer.render([meshes[i].label for i in ids], TCO_t,
                                  torch.from_numpy(K).float()[None].repeat(len(ids), 1, 1), resolution=hw,
                                  outputs=("rgb", "depth"))
            depth = out.depth[:, 0].numpy()
            d = np.where(depth > 0, depth, np.inf)
            winner = np.argmin(d, axis=0)
            any_obj = np.isfinite(d.min(0))
            image = procedural_background(rng, hw)
            rgb_r = out.rgb.permute(0, 2, 3, 1).numpy()
            for j in range(len(ids)):
                sel = any_obj & (winner == j)
                image[sel] = rgb_r[j][sel]
            zbuf = np.where(any_obj, d.min(0), 0.0)
            cv2.imwrite(str(sd / "rgb" / f"{im:06d}.png"), (image[:, :, ::-1] * 255).round().astype(np.uint8))
            cv2.imwrite(str(sd / "depth" / f"{im:06d}.png"), np.round(zbuf * 1000).astype(np.uint16))
            gts[str(im)], infos[str(im)] = [], []
            for j, i in enumerate(ids):
                full = depth[j] > 0
                visib = any_obj & (winner == j)
                cv2.imwrite(str(sd / "mask_visib" / f"{im:06d}_{j:06d}.png"), visib.astype(np.uint8) * 255)
                T = TCOs[j]
                gts[str(im)].append({"cam_R_m2c": T[:3, :3].reshape(-1).tolist(),
                                     "cam_t_m2c": (T[:3, 3] * 1000).tolist(), "obj_id": int(i + 1)})
                infos[str(im)].append({"bbox_obj": _bbox(full), "bbox_visib": _bbox(visib),
                                       "px_count_all": int(full.sum()), "px_count_valid": int(full.sum()),
                                       "px_count_visib": int(visib.sum()),
                                       "visib_fract": float(visib.sum() / max(full.sum(), 1))})
            cams[str(im)] = {"cam_K": K.reshape(-1).tolist(), "depth_scale": 1.0}
        (sd / "scene_gt.json").write_text(json.dumps(gts))
        (sd / "scene_gt_info.json").write_text(json.dumps(infos))
        (sd / "scene_camera.json").write_text(json.dumps(cams))
    return root


def _bbox(mask: np.ndarray) -> List[int]:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]
