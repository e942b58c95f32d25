"""Build the example bundled with the package: a short camera orbit around a pile of held-out synthetic
objects (never used for training), with ground-truth poses.

    .venv/bin/python scripts/make_bundled_example.py   # writes megapose_core/data/examples/orbit/

Deterministic. Layout: ``frames/NNNNNN.jpg``, ``depth/NNNNNN.png`` (uint16 mm), ``camera.json``,
``gt.json`` (per frame: label, TCO 4x4 metres, bbox_obj), ``meshes/<label>.ply`` (mm), and frame 0 in
the official single-image layout (``image_rgb.png``, ``image_depth.png``, ``camera_data.json``,
``inputs/object_data.json``) so that ``megapose-infer`` runs on the folder itself.
"""
from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from megapose_core.training.synthetic import cameras, generator  # noqa: E402
from megapose_core.training.synthetic.config import SyntheticConfig  # noqa: E402

N_FRAMES = 16
K_FIXED = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
SEED = 11


def main() -> int:
    out = ROOT / "megapose_core/data/examples/orbit"
    frame = {"i": 0}

    def orbit_camera(rng, center, radius, K, resolution, settings=cameras.CameraSettings()):
        half_fov = np.arctan(min(resolution[1] / (2 * K[0, 0]), resolution[0] / (2 * K[1, 1])))
        distance = float(np.clip(0.85 * radius / np.tan(half_fov), 0.3, 1.0))
        azimuth = np.radians(20.0 + 2.5 * frame["i"])
        elevation = np.radians(50.0 - 0.6 * frame["i"])
        eye = np.asarray(center) + distance * np.array([np.cos(elevation) * np.cos(azimuth),
                                                        np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
        frame["i"] += 1
        return cameras.look_at(eye, center, 0.0)

    cameras.sample_intrinsics = lambda rng, resolution, settings=None: K_FIXED.copy()
    cameras.sample_camera = orbit_camera
    with tempfile.TemporaryDirectory() as tmp:
        config = SyntheticConfig(seed=SEED, split="holdout", images_per_scene=N_FRAMES, min_objects=3, max_objects=3,
                                 min_distractors=1, max_distractors=1, rgb_format="jpg")
        gen = generator.SyntheticGenerator(tmp, config)
        gen.generate_scene(0)
        scene = Path(tmp) / "holdout_synt" / "000000"
        gt = json.loads((scene / "scene_gt.json").read_text())
        info = json.loads((scene / "scene_gt_info.json").read_text())
        if out.exists():
            shutil.rmtree(out)
        (out / "frames").mkdir(parents=True)
        (out / "depth").mkdir()
        (out / "meshes").mkdir()
        (out / "inputs").mkdir()
        labels = {}
        for entry in gt["0"]:
            obj_id = entry["obj_id"]
            label = f"obj_{obj_id:06d}"
            labels[obj_id] = label
            shutil.copy(Path(tmp) / "models" / f"obj_{obj_id:06d}.ply", out / "meshes" / f"{label}.ply")
            for extra in (Path(tmp) / "models").glob(f"obj_{obj_id:06d}*.png"):
                shutil.copy(extra, out / "meshes" / extra.name)
        frames = []
        for im in range(N_FRAMES):
            shutil.copy(scene / "rgb" / f"{im:06d}.jpg", out / "frames" / f"{im:06d}.jpg")
            depth = cv2.imread(str(scene / "depth" / f"{im:06d}.png"), cv2.IMREAD_UNCHANGED).astype(np.float64)
            cv2.imwrite(str(out / "depth" / f"{im:06d}.png"), np.round(depth * 0.1).astype(np.uint16))  # 0.1 mm → mm
            objects = []
            for entry, inf in zip(gt[str(im)], info[str(im)]):
                T = np.eye(4)
                T[:3, :3] = np.asarray(entry["cam_R_m2c"]).reshape(3, 3)
                T[:3, 3] = np.asarray(entry["cam_t_m2c"]) / 1000.0
                x, y, w, h = inf["bbox_obj"]
                objects.append({"label": labels[entry["obj_id"]], "TCO": T.tolist(), "bbox_obj": [x, y, x + w, y + h],
                                "visib_fract": inf["visib_fract"]})
            frames.append({"frame": im, "objects": objects})
        camera = {"K": K_FIXED.tolist(), "resolution": [480, 640]}
        (out / "camera.json").write_text(json.dumps(camera, indent=1))
        (out / "gt.json").write_text(json.dumps(frames, indent=1))
        # Frame 0 in the official megapose example layout.
        rgb0 = cv2.imread(str(out / "frames/000000.jpg"))
        cv2.imwrite(str(out / "image_rgb.png"), rgb0)
        shutil.copy(out / "depth/000000.png", out / "image_depth.png")
        (out / "camera_data.json").write_text(json.dumps(camera))
        (out / "inputs/object_data.json").write_text(json.dumps(
            [{"label": o["label"], "bbox_modal": o["bbox_obj"]} for o in frames[0]["objects"]], indent=1))
        (out / "README.md").write_text(
            "# Bundled example: orbit\n\n"
            f"{N_FRAMES} frames (640x480, K fx = fy = 600) of a camera orbiting a pile of 3 objects (+1 distractor)"
            " from the held-out split of the project's synthetic data (never used for training), rendered by "
            "`scripts/make_bundled_example.py` with the project's renderer and generator.\n"
            "Meshes: pybullet_data random_urdfs (zlib licence) or procedural shapes, in mm.\n"
            "`gt.json`: per frame, each object's label, TCO (object -> camera, metres) and bbox_obj.\n")
    print(f"wrote {out}: {sum(f.stat().st_size for f in out.rglob('*') if f.is_file()) / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
