"""Synthetic BOP training data: file schema and units, GT consistency, determinism, resume, object splits.

Two tiny scenes (160x120, 2-4 objects) are generated once per module; everything else reads them.
"""
import dataclasses
import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from megapose_core.cli.train import main as train_main  # noqa: E402
from megapose_core.evaluation.bop_io import BopDataset  # noqa: E402
from megapose_core.meshes import load_mesh  # noqa: E402
from megapose_core.training.synthetic import ObjectCatalog, SyntheticConfig, generate_dataset, split_dir  # noqa: E402
from megapose_core.training.synthetic import generator as generator_module  # noqa: E402
from megapose_core.training.synthetic.cameras import look_at  # noqa: E402
from megapose_core.training.synthetic.catalog import default_urdf_root  # noqa: E402
from megapose_core.training.synthetic.compositing import composite  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("MEGAPOSE_SHARED_DIR", REPO.parent / "shared")).resolve()
CONFIG = SyntheticConfig(seed=7, images_per_scene=2, resolution=(120, 160), min_objects=2, max_objects=4,
                         max_distractors=1, n_floors=2, shadow_map_size=128)
N_SCENES = 2


def _corners(box):
    """BOP [x, y, w, h] → inclusive [x0, y0, x1, y1]."""
    x, y, w, h = box
    return np.array([x, y, x + w - 1, y + h - 1])


_opened: list[str] = []
_recording = [False]


def _audit(event, args):
    if _recording[0] and event == "open" and args and isinstance(args[0], (str, bytes, os.PathLike)):
        _opened.append(os.fsdecode(args[0]))


sys.addaudithook(_audit)


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synt")
    _recording[0] = True
    try:
        stats = generate_dataset(out, N_SCENES, CONFIG, progress=False)
    finally:
        _recording[0] = False
    return out, stats


@pytest.fixture(scope="module")
def catalog():
    return ObjectCatalog(n_procedural=CONFIG.n_procedural, holdout_fraction=CONFIG.holdout_fraction)


def _scenes(out: Path):
    return sorted(p for p in split_dir(out, "train").iterdir() if p.is_dir())


def _load(scene: Path):
    return [json.loads((scene / f).read_text()) for f in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json")]


def _mask(path: Path) -> np.ndarray:
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert m is not None and m.dtype == np.uint8 and set(np.unique(m)) <= {0, 255}, path
    return m > 0


def test_throughput_reported(dataset):
    _, stats = dataset
    assert stats["scenes_generated"] == N_SCENES and stats["scenes_skipped"] == 0
    assert stats["images_generated"] == N_SCENES * CONFIG.images_per_scene
    assert stats["images_per_s"] > 0 and stats["scenes_per_s"] > 0
    json.dumps(stats)


def test_bop_files_schema_and_units(dataset, catalog):
    out, _ = dataset
    H, W = CONFIG.resolution
    scenes = _scenes(out)
    assert [p.name for p in scenes] == ["000000", "000001"]
    info = json.loads((out / "models" / "models_info.json").read_text())
    for scene in scenes:
        cams, gts, infos = _load(scene)
        assert sorted(cams) == sorted(gts) == sorted(infos) == ["0", "1"]
        assert not (scene / ".partial").exists()
        for im, cam in cams.items():
            K = np.array(cam["cam_K"], float).reshape(3, 3)
            assert 500 * W / 640 <= K[0, 0] <= 650 * W / 640 and abs(K[0, 2] - W / 2) <= 15 * W / 640 + 1e-9
            assert cam["depth_scale"] == CONFIG.depth_scale
            R_w2c = np.array(cam["cam_R_w2c"]).reshape(3, 3)
            assert np.allclose(R_w2c @ R_w2c.T, np.eye(3), atol=1e-6)
            rgb = cv2.imread(str(scene / "rgb" / f"{int(im):06d}.png"), cv2.IMREAD_UNCHANGED)
            assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
            depth = cv2.imread(str(scene / "depth" / f"{int(im):06d}.png"), cv2.IMREAD_UNCHANGED)
            assert depth.shape == (H, W) and depth.dtype == np.uint16
            assert len(gts[im]) == len(infos[im]) >= CONFIG.min_objects
            for inst, (gt, gi) in enumerate(zip(gts[im], infos[im])):
                R = np.array(gt["cam_R_m2c"], float).reshape(3, 3)
                assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0
                t = np.array(gt["cam_t_m2c"], float)
                assert t.shape == (3,) and 100 < t[2] < 5000  # millimetres
                assert isinstance(gt["obj_id"], int) and catalog.split_of(gt["obj_id"]) == "train"
                assert str(gt["obj_id"]) in info
                assert set(gi) == {"bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib",
                                   "visib_fract"}
                assert all(isinstance(v, int) for v in gi["bbox_obj"] + gi["bbox_visib"])
                assert isinstance(gi["visib_fract"], float)
                for folder in ("mask", "mask_visib"):
                    assert (scene / folder / f"{int(im):06d}_{inst:06d}.png").is_file()
    for obj_id, entry in info.items():
        assert set(entry) == {"diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z"}
        assert 45 <= entry["diameter"] <= 360  # mm: 5-35 cm objects
        mesh = load_mesh(out / "models" / f"obj_{int(obj_id):06d}.ply", units="mm")
        assert mesh.vertex_colors is not None or mesh.texture is not None
        assert mesh.diameter * 1000 == pytest.approx(entry["diameter"], rel=1e-3)
        assert np.allclose(mesh.extents * 1000, [entry["size_x"], entry["size_y"], entry["size_z"]], rtol=1e-4)


def test_gt_poses_reproject_onto_masks(dataset):
    out, _ = dataset
    H, W = CONFIG.resolution
    checked = 0
    for scene in _scenes(out):
        cams, gts, infos = _load(scene)
        for im in cams:
            K = np.array(cams[im]["cam_K"]).reshape(3, 3)
            depth = cv2.imread(str(scene / "depth" / f"{int(im):06d}.png"), cv2.IMREAD_UNCHANGED)
            depth_mm = depth * cams[im]["depth_scale"]
            for inst, (gt, gi) in enumerate(zip(gts[im], infos[im])):
                mesh = load_mesh(out / "models" / f"obj_{gt['obj_id']:06d}.ply", units="mm")
                R = np.array(gt["cam_R_m2c"]).reshape(3, 3)
                t = np.array(gt["cam_t_m2c"]) / 1000.0
                pc = mesh.vertices @ R.T + t
                uv = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
                x0, y0 = np.ceil(uv.min(0) - 0.5)
                x1, y1 = np.floor(uv.max(0) - 0.5)
                # bbox_obj = the projection's pixel box (within a pixel or two at sharp tips).
                assert np.abs(np.array([x0, y0, x1, y1]) - _corners(gi["bbox_obj"])).max() <= 2
                mask = _mask(scene / "mask" / f"{int(im):06d}_{inst:06d}.png")
                visib = _mask(scene / "mask_visib" / f"{int(im):06d}_{inst:06d}.png")
                assert not (visib & ~mask).any()
                if gi["px_count_all"] < 30:
                    continue
                # Vertices inside the image fall on the full silhouette (1 px tolerance at its border).
                px = np.floor(uv).astype(int)
                inside = (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
                grown = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
                assert grown[px[inside, 1], px[inside, 0]].mean() > 0.97
                # The silhouette lies inside bbox_obj, and fills it when the box is inside the image.
                ys, xs = np.nonzero(mask)
                bx, by, bw, bh = gi["bbox_obj"]
                assert xs.min() >= bx and ys.min() >= by and xs.max() <= bx + bw - 1 and ys.max() <= by + bh - 1
                if bx > 0 and by > 0 and bx + bw < W and by + bh < H:
                    assert [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1] == gi["bbox_obj"]
                # Depth of visible pixels = the mesh's depth there (within the object's extent, mm).
                if visib.sum() > 0:
                    d = depth_mm[visib]
                    assert (d > 0).all()
                    assert pc[:, 2].min() * 1000 - 2 <= np.median(d) <= pc[:, 2].max() * 1000 + 2
                checked += 1
    assert checked >= 3


def test_visibility_counts_match_masks(dataset):
    out, _ = dataset
    for scene in _scenes(out):
        cams, gts, infos = _load(scene)
        for im in cams:
            union = None
            for inst, gi in enumerate(infos[im]):
                mask = _mask(scene / "mask" / f"{int(im):06d}_{inst:06d}.png")
                visib = _mask(scene / "mask_visib" / f"{int(im):06d}_{inst:06d}.png")
                assert gi["px_count_all"] == int(mask.sum())
                assert gi["px_count_visib"] == int(visib.sum())
                assert gi["px_count_valid"] <= gi["px_count_all"]
                expected = visib.sum() / mask.sum() if mask.sum() else 0.0
                assert gi["visib_fract"] == pytest.approx(expected, abs=1e-9)
                ys, xs = np.nonzero(visib)
                box = ([int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]
                       if len(xs) else [-1, -1, -1, -1])
                assert gi["bbox_visib"] == box
                union = visib.astype(int) if union is None else union + visib
            assert union.max() <= 1  # visible masks are disjoint (one winner per pixel)


def test_regenerating_one_scene_alone_is_identical(dataset, tmp_path):
    out, _ = dataset
    stats = generate_dataset(tmp_path, 1, CONFIG, first_scene=1, progress=False)
    assert stats["scenes_generated"] == 1
    assert _files(tmp_path / "train_synt" / "000001") == _files(out / "train_synt" / "000001")
    again, ref = _files(tmp_path / "models"), _files(out / "models")
    assert again and all(ref[name] == data for name, data in again.items() if not name.endswith(".json"))


def test_other_seed_differs(dataset, tmp_path):
    out, _ = dataset
    generate_dataset(tmp_path, 1, dataclasses.replace(CONFIG, seed=8), progress=False)
    assert (_files(tmp_path / "train_synt" / "000000")["rgb/000000.png"]
            != _files(out / "train_synt" / "000000")["rgb/000000.png"])


def test_resume_skips_complete_scenes_and_images(dataset, tmp_path, monkeypatch):
    out, _ = dataset
    before = {p: p.stat().st_mtime_ns for p in split_dir(out, "train").rglob("*") if p.is_file()}
    stats = generate_dataset(out, N_SCENES, CONFIG, progress=False)
    assert stats["scenes_skipped"] == N_SCENES and stats["images_generated"] == 0
    assert {p: p.stat().st_mtime_ns for p in split_dir(out, "train").rglob("*") if p.is_file()} == before

    # A run interrupted after image 0 of scene 0: the next run renders only image 1, same files.
    original = generator_module.SyntheticGenerator._render_image

    def crash_on_image_1(self, scene, scene_id, im_id):
        if im_id == 1:
            raise KeyboardInterrupt
        return original(self, scene, scene_id, im_id)

    monkeypatch.setattr(generator_module.SyntheticGenerator, "_render_image", crash_on_image_1)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(tmp_path, 1, CONFIG, progress=False)
    scene = tmp_path / "train_synt" / "000000"
    assert not (scene / "scene_gt.json").exists() and (scene / ".partial" / "000000.json").is_file()
    first = (scene / "rgb" / "000000.png").stat().st_mtime_ns
    monkeypatch.setattr(generator_module.SyntheticGenerator, "_render_image", original)
    stats = generate_dataset(tmp_path, 1, CONFIG, progress=False)
    assert stats["images_generated"] == 1
    assert (scene / "rgb" / "000000.png").stat().st_mtime_ns == first
    assert _files(scene) == _files(out / "train_synt" / "000000")

    with pytest.raises(ValueError, match="other options"):
        generate_dataset(out, 1, dataclasses.replace(CONFIG, images_per_scene=3), progress=False)


def test_objects_never_come_from_evaluation_data(dataset):
    out, _ = dataset
    root = default_urdf_root()
    assert root is not None
    assert not any(Path(p).resolve().is_relative_to(SHARED) for p in _opened if p)
    assert any(Path(p).resolve().is_relative_to(root.resolve()) for p in _opened if p)
    sources = json.loads((out / "models" / "models_source.json").read_text())
    assert sources
    for entry in sources.values():
        assert entry["source"] in ("pybullet_data", "procedural")
        if entry["source"] == "pybullet_data":
            assert (root.parent / entry["path"]).is_file() and entry["path"].startswith("random_urdfs/")


def test_holdout_objects_stay_out_of_training(dataset, catalog, tmp_path):
    out, _ = dataset
    train, holdout = set(catalog.ids("train")), set(catalog.ids("holdout"))
    assert train and holdout and not train & holdout
    assert 0.05 < len(holdout) / (len(train) + len(holdout)) < 0.15
    assert catalog.ids("holdout") == ObjectCatalog().ids("holdout")  # fixed by the keys alone

    def scene_ids(folder):
        ids = set()
        for scene in (p for p in folder.iterdir() if p.is_dir()):
            for name in ("scene_gt.json", "scene_distractors.json"):
                for entries in json.loads((scene / name).read_text()).values():
                    ids |= {e["obj_id"] for e in entries}
        return ids

    assert scene_ids(split_dir(out, "train")) <= train
    generate_dataset(tmp_path, 1, dataclasses.replace(CONFIG, split="holdout", images_per_scene=1), progress=False)
    used = scene_ids(split_dir(tmp_path, "holdout"))
    assert used and used <= holdout
    # The held-out split loads with the evaluation reader (targets file written for it).
    dataset = BopDataset(tmp_path, split="holdout_synt", targets_filename="holdout_synt_targets_bop19.json",
                         models_dirname="models")
    assert dataset.targets and {t.obj_id for t in dataset.targets} <= used
    t = dataset.targets[0]
    gt, visib, K = dataset.image_gt(t.scene_id, t.im_id)
    assert K.shape == (3, 3) and len(gt) == len(visib)
    assert dataset.model_points(t.obj_id).shape[1] == 3 and dataset.diameter(t.obj_id) > 40
    assert dataset.load_depth_mm(t.scene_id, t.im_id).max() > 100


def test_cli_data_prints_throughput(tmp_path, capsys):
    rc = train_main(["data", "--out", str(tmp_path), "--n-scenes", "1", "--images-per-scene", "1", "--seed", "3",
                     "--resolution", "96", "128", "--min-objects", "1", "--max-objects", "2",
                     "--max-distractors", "0", "--no-progress"])
    assert rc == 0
    stats = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert stats["images_generated"] == 1 and stats["resolution"] == [96, 128]
    assert (tmp_path / "train_synt" / "000000" / "scene_gt.json").is_file()
    assert train_main(["data", "--out", str(tmp_path), "--n-scenes", "1", "--max-objects", "0"]) == 2


def test_camera_and_composite_conventions():
    T = look_at(np.array([1.0, 0.5, 0.8]), np.array([0.1, -0.2, 0.05]), roll=0.4)
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3)) and np.linalg.det(T[:3, :3]) > 0
    target = T[:3, :3] @ [0.1, -0.2, 0.05] + T[:3, 3]
    assert np.allclose(target[:2], 0, atol=1e-12) and target[2] > 0   # on the optical axis, in front
    depths = np.array([[[0.0, 2.0, 1.0]], [[3.0, 1.0, 1.0]]], np.float32)  # 2 layers, 1 x 3 pixels
    label, z = composite(depths)
    assert label.tolist() == [[1, 1, 0]] and z.tolist() == [[3.0, 1.0, 1.0]]
    label, z = composite(np.zeros((2, 1, 2), np.float32))
    assert label.tolist() == [[-1, -1]] and z.tolist() == [[0.0, 0.0]]
