"""Scene generation: objects → physics drop (or stable poses) → per-image camera → layers → composite → BOP files.

One scene (``scene_rng(seed, scene_id)``): pick GT objects and distractors of the split, drop them on
the floor with pybullet, pick a floor of the pool (random in-plane pose and colour gains), a point
light and the objects' materials (specular strength, shininess), and render the shadow map once.
Each image (``image_rng(seed, scene_id, im_id)``): random intrinsics and camera pose, object layers
(crops) + the floor layer, z-test composite, shading with shadows, a procedural background beyond
the floor, sensor effects; then rgb, depth, masks and the image's GT record are written.

Distractors have no GT (not in scene_gt.json) but occlude the GT objects; they are listed in
``scene_distractors.json``. Holdout datasets also get a BOP19 targets file (:func:`targets_path`),
so the evaluation code (``BopDataset``) reads them like a real test split.
"""
from __future__ import annotations

import dataclasses
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from megapose_core.training.synthetic import bop_scene, cameras, compositing, layers, models_io, physics
from megapose_core.training.synthetic.catalog import ObjectCatalog, SyntheticObject
from megapose_core.training.synthetic.config import SyntheticConfig, check_or_write_config
from megapose_core.training.synthetic.floors import FloorPool
from megapose_core.training.synthetic.seeding import image_rng, scene_rng
from megapose_core.training.synthetic.textures import background_image

_RENDERER = None


def shared_renderer():
    """The process's renderer for synthetic data (created on first use; one renderer per process)."""
    global _RENDERER
    if _RENDERER is None:
        from megapose_core.rendering import Renderer
        _RENDERER = Renderer()
    return _RENDERER


def split_dir(out_dir: Path, split: str) -> Path:
    return Path(out_dir) / f"{split}_synt"


def targets_path(out_dir: Path, split: str) -> Path:
    """``out_dir/<split>_synt_targets_bop19.json`` (written for the holdout split)."""
    return Path(out_dir) / f"{split}_synt_targets_bop19.json"


@dataclasses.dataclass
class _Scene:
    """What the images of a scene share."""

    objects: list[SyntheticObject]     # GT objects first, then distractors
    n_targets: int
    T_wo: np.ndarray                   # [N, 4, 4]
    center: np.ndarray
    radius: float
    floor_label: str
    T_wf: np.ndarray
    floor_gain: np.ndarray
    light: cameras.Light
    specular: np.ndarray               # [N + 1]: objects, then the floor
    shininess: np.ndarray
    shadow: compositing.ShadowMap


class SyntheticGenerator:
    """Generates scenes of one dataset folder (``out_dir``) for one :class:`SyntheticConfig`.

    Args:
        out_dir: dataset root; scenes go to ``out_dir/<split>_synt/<scene_id:06d>``, meshes to ``out_dir/models``.
        renderer: a :class:`~megapose_core.rendering.Renderer` to use (default: :func:`shared_renderer`).
        catalog: the object catalogue (default: built from the config).
    """

    def __init__(self, out_dir: Path | str, config: SyntheticConfig, renderer=None,
                 catalog: ObjectCatalog | None = None):
        self.config = config
        self.out_dir = Path(out_dir)
        self.split_dir = split_dir(self.out_dir, config.split)
        self.models_dir = self.out_dir / "models"
        self.catalog = catalog or ObjectCatalog(n_procedural=config.n_procedural,
                                                holdout_fraction=config.holdout_fraction)
        self.object_ids = self.catalog.ids(config.split)
        if len(self.object_ids) < config.max_objects + config.max_distractors:
            raise ValueError(f"the {config.split} split has {len(self.object_ids)} objects, fewer than "
                             f"max_objects + max_distractors = {config.max_objects + config.max_distractors}")
        self.renderer = renderer or shared_renderer()
        self.floors = FloorPool(config.seed, config.n_floors)
        self._uploaded: set[str] = set(self.renderer.labels)
        self._upload([m for m in self.floors.meshes])
        check_or_write_config(self.split_dir, config)

    # ------------------------------------------------------------------ helpers
    def _upload(self, meshes) -> None:
        new = [m for m in meshes if m.label not in self._uploaded]
        if new:
            self.renderer.add_meshes(new)
            self._uploaded.update(m.label for m in new)

    def scene_dir(self, scene_id: int) -> Path:
        return self.split_dir / f"{scene_id:06d}"

    def is_complete(self, scene_id: int) -> bool:
        return bop_scene.is_scene_complete(self.scene_dir(scene_id))

    # ------------------------------------------------------------------ scene
    def _setup_scene(self, scene_id: int) -> _Scene:
        cfg = self.config
        rng = scene_rng(cfg.seed, scene_id)
        n_targets = int(rng.integers(cfg.min_objects, cfg.max_objects + 1))
        n_distractors = int(rng.integers(cfg.min_distractors, cfg.max_distractors + 1))
        ids = rng.choice(np.asarray(self.object_ids), n_targets + n_distractors, replace=False)
        objects = [self.catalog.build(int(i)) for i in ids]
        radii = [float(np.linalg.norm(o.hull, axis=1).max()) for o in objects]
        if cfg.placement == "physics":
            T_wo, _ = physics.drop_objects([o.collision for o in objects], radii, rng)
        else:
            T_wo, _ = physics.place_stable([o.hull for o in objects], rng)

        xy = T_wo[:, :2, 3]
        center_xy = np.median(xy[:n_targets], axis=0)
        reach = np.linalg.norm(xy[:n_targets] - center_xy, axis=1) + np.asarray(radii[:n_targets])
        radius = float(np.clip(np.quantile(reach, 0.8), 0.08, 0.6))
        center = np.array([center_xy[0], center_xy[1], 0.5 * float(np.median(T_wo[:n_targets, 2, 3]))])

        floor_label = self.floors.labels[int(rng.integers(len(self.floors)))]
        angle = rng.uniform(0, 2 * np.pi)
        T_wf = np.eye(4)
        T_wf[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
        T_wf[:2, 3] = center_xy + rng.uniform(-0.5, 0.5, 2)
        floor_gain = rng.uniform(0.6, 1.2) * (1.0 + rng.uniform(-0.25, 0.25, 3))

        light = cameras.sample_light(rng, center, radius)
        glossy = rng.random(len(objects) + 1) < 0.5
        specular = np.where(glossy, rng.uniform(0.1, 0.6, len(objects) + 1), rng.uniform(0.0, 0.08, len(objects) + 1))
        specular[-1] *= 0.4  # the floor is rarely shiny
        shininess = np.exp(rng.uniform(np.log(5.0), np.log(200.0), len(objects) + 1))

        self._upload([o.mesh for o in objects])
        shadow = self._shadow_map(objects, T_wo, light, center, radius)
        return _Scene(objects, n_targets, T_wo, center, radius, floor_label, T_wf, floor_gain, light,
                      specular.astype(np.float32), shininess.astype(np.float32), shadow)

    def _shadow_map(self, objects, T_wo, light: cameras.Light, center, radius) -> compositing.ShadowMap:
        size = self.config.shadow_map_size
        T_lw = cameras.look_at(light.position, center)
        distance = float(np.linalg.norm(light.position - center))
        cover = 1.5 * radius + 0.1
        f = (size / 2) / (cover / distance)
        K = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
        TCO = T_lw[None] @ T_wo
        out = self.renderer.render([o.mesh.label for o in objects], torch.as_tensor(TCO, dtype=torch.float32),
                                   torch.as_tensor(np.repeat(K[None], len(objects), 0), dtype=torch.float32),
                                   resolution=(size, size), outputs=("depth",))
        _, depth = compositing.composite(out.depth[:, 0].numpy())
        return compositing.ShadowMap(T_lw=T_lw, K=K, depth=depth)

    # ------------------------------------------------------------------ image
    def _render_image(self, scene: _Scene, scene_id: int, im_id: int) -> tuple:
        cfg = self.config
        height, width = cfg.resolution
        rng = image_rng(cfg.seed, scene_id, im_id)
        K = cameras.sample_intrinsics(rng, cfg.resolution)
        T_cw = cameras.sample_camera(rng, scene.center, scene.radius, K, cfg.resolution)
        TCO = T_cw[None] @ scene.T_wo
        labels = [o.mesh.label for o in scene.objects]
        depth_o, crops = layers.render_layers(self.renderer, labels, [o.hull for o in scene.objects], TCO, K,
                                              cfg.resolution)
        T_floor = torch.as_tensor((T_cw @ scene.T_wf)[None], dtype=torch.float32)
        floor = self.renderer.render([scene.floor_label], T_floor, torch.as_tensor(K[None], dtype=torch.float32),
                                     resolution=cfg.resolution)
        depth_f = floor.depth[0, 0].numpy()
        label, z = compositing.composite(np.concatenate([depth_o, depth_f[None]], axis=0))
        valid = label >= 0
        albedo = np.clip(floor.rgb[0].permute(1, 2, 0).numpy() * scene.floor_gain.astype(np.float32), 0, 1)
        for crop in crops:  # object colours where the object wins the z-test
            h, w = crop.rgb.shape[:2]
            window = albedo[crop.y:crop.y + h, crop.x:crop.x + w]
            won = label[crop.y:crop.y + h, crop.x:crop.x + w] == crop.index
            window[won] = crop.rgb[won]

        normals, points = compositing.normals_from_depth(z, label, K)
        T_wc = np.linalg.inv(T_cw).astype(np.float32)
        visible = np.ones((height, width), np.float32)
        pw = points[valid] @ T_wc[:3, :3].T + T_wc[:3, 3]
        nw = normals[valid] @ T_wc[:3, :3].T
        visible[valid] = compositing.shadow_visibility(pw, nw, scene.shadow)
        light_cam = T_cw[:3, :3] @ scene.light.position + T_cw[:3, 3]
        lab = np.maximum(label, 0)
        shaded = compositing.shade(albedo, points, normals, scene.light, light_cam, visible,
                                   scene.specular[lab], scene.shininess[lab])
        background = background_image(rng, height, width)
        image = np.where(valid[..., None], shaded, background)
        rgb8, _ = compositing.sensor_effects(rng, image)
        depth_png = bop_scene.depth_to_png(z, cfg.depth_scale)

        masks, visibs, gt, gt_info = [], [], [], []
        for i in range(scene.n_targets):
            obj = scene.objects[i]
            mask = depth_o[i] > 0
            visib = label == i
            bbox_obj = bop_scene.bbox_obj(mask, layers.projected_bbox(obj.hull, TCO[i], K))
            n_all, n_visib = int(mask.sum()), int(visib.sum())
            gt.append(bop_scene.pose_entry(TCO[i], obj.obj_id))
            gt_info.append({"bbox_obj": bbox_obj, "bbox_visib": bop_scene.bbox_from_mask(visib),
                            "px_count_all": n_all, "px_count_valid": int((mask & (depth_png > 0)).sum()),
                            "px_count_visib": n_visib,
                            "visib_fract": float(n_visib / n_all) if n_all > 0 else 0.0})
            masks.append(mask)
            visibs.append(visib)
        distractors = [bop_scene.pose_entry(TCO[i], scene.objects[i].obj_id)
                       for i in range(scene.n_targets, len(scene.objects))]
        record = {"camera": bop_scene.camera_entry(K, T_cw, cfg.depth_scale), "gt": gt, "gt_info": gt_info,
                  "distractors": distractors}
        return rgb8, depth_png, masks, visibs, record

    def generate_scene(self, scene_id: int) -> dict:
        """Generate (or finish) scene ``scene_id``; returns ``{"images": generated, "skipped": bool}``."""
        if self.is_complete(scene_id):
            return {"images": 0, "skipped": True}
        writer = bop_scene.SceneWriter(self.scene_dir(scene_id), self.config.rgb_format)
        im_ids = list(range(self.config.images_per_scene))
        todo = [i for i in im_ids if not writer.image_done(i)]
        if todo:
            scene = self._setup_scene(scene_id)
            for obj in scene.objects:
                models_io.write_model(self.models_dir, obj)
            models_io.update_models_json(self.models_dir, scene.objects)
            for im_id in todo:
                writer.write_image(im_id, *self._render_image(scene, scene_id, im_id))
        writer.finalize(im_ids)
        return {"images": len(todo), "skipped": False}


def generate_dataset(out_dir: Path | str, n_scenes: int, config: SyntheticConfig = SyntheticConfig(),
                     first_scene: int = 0, progress: bool = True, renderer=None,
                     max_seconds: float | None = None) -> dict:
    """Generate scenes ``first_scene .. first_scene + n_scenes - 1`` (complete ones are skipped).

    ``max_seconds``: start no new scene after this long (the scenes done are complete; a later call
    with the same arguments goes on where this one stopped).

    Returns the throughput: ``{"scenes_generated", "scenes_skipped", "images_generated", "seconds",
    "setup_seconds", "scenes_per_s", "images_per_s", "resolution", "split", "seed", "out"}``; rates
    count generated (not skipped) work over the scene loop's wall time.
    """
    from tqdm import tqdm

    t0 = time.perf_counter()
    generator = SyntheticGenerator(out_dir, config, renderer=renderer)
    t1 = time.perf_counter()
    done = skipped = images = 0
    bar = tqdm(range(first_scene, first_scene + n_scenes), unit="scene", disable=not progress,
               desc=f"synthetic {config.split}")
    for scene_id in bar:
        if max_seconds is not None and time.perf_counter() - t0 >= max_seconds and done + skipped > 0:
            break
        result = generator.generate_scene(scene_id)
        skipped += result["skipped"]
        done += not result["skipped"]
        images += result["images"]
        elapsed = time.perf_counter() - t1
        bar.set_postfix(img_s=f"{images / max(elapsed, 1e-9):.2f}", skipped=skipped)
    seconds = time.perf_counter() - t1
    if config.split == "holdout":  # evaluation data: the BOP19 targets file of the split
        bop_scene.write_targets(generator.split_dir, targets_path(out_dir, config.split))
    return {"scenes_generated": done, "scenes_skipped": skipped, "images_generated": images,
            "seconds": round(seconds, 3), "setup_seconds": round(t1 - t0, 3),
            "scenes_per_s": round(done / seconds, 4) if seconds > 0 else 0.0,
            "images_per_s": round(images / seconds, 4) if seconds > 0 else 0.0,
            "resolution": list(config.resolution), "split": config.split, "seed": config.seed,
            "out": str(out_dir)}


def measure_throughput(n_scenes: int = 2, images_per_scene: int = 4, resolution=(480, 640), seed: int = 0,
                       max_objects: int = 10, out_dir: Path | str | None = None, renderer=None) -> dict:
    """Benchmark hook (e.g. ``megapose-bench train``): generate into ``out_dir`` (default: a temporary
    folder, deleted afterwards) and return :func:`generate_dataset`'s throughput plus the GL backend."""
    config = SyntheticConfig(seed=seed, images_per_scene=images_per_scene, resolution=tuple(resolution),
                             max_objects=max_objects, min_objects=min(3, max_objects))
    tmp = None
    if out_dir is None:
        tmp = tempfile.mkdtemp(prefix="megapose_synt_bench_")
        out_dir = tmp
    try:
        stats = generate_dataset(out_dir, n_scenes, config, progress=False, renderer=renderer)
        stats["backend"] = (renderer or shared_renderer()).backend
        return stats
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
