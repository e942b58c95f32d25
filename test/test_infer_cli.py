"""megapose-infer on the official example layout, with named models resolved from a models folder."""
import json
import shutil

import cv2
import numpy as np
import pytest

from megapose_core.cli.infer import main as infer_main
from megapose_core.estimators import create_estimator
from megapose_core.models import NAMED_MODELS, random_pose_model, save_run_dir


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory):
    """A folder laid out like the official megapose-models/, holding runs written by save_run_dir."""
    root = tmp_path_factory.mktemp("megapose-models")
    save_run_dir(random_pose_model("coarse", seed=1, backbone_str="vanilla_resnet18"), root / "coarse-rgb-906902141")
    save_run_dir(random_pose_model("refiner", seed=2, backbone_str="vanilla_resnet18"), root / "refiner-rgb-653307694")
    return root


@pytest.fixture()
def example(tmp_path, lmo_dir):
    ex = tmp_path / "lmo-im3"
    (ex / "inputs").mkdir(parents=True)
    (ex / "meshes" / "obj_000005").mkdir(parents=True)
    shutil.copy(lmo_dir / "test/000002/rgb/000003.png", ex / "image_rgb.png")
    shutil.copy(lmo_dir / "models/obj_000005.ply", ex / "meshes/obj_000005/obj_000005.ply")
    K = json.loads((lmo_dir / "test/000002/scene_camera.json").read_text())["3"]["cam_K"]
    (ex / "camera_data.json").write_text(json.dumps({"K": np.reshape(K, (3, 3)).tolist(), "resolution": [480, 640]}))
    (ex / "inputs/object_data.json").write_text(json.dumps([
        {"label": "obj_000005", "bbox_modal": [376, 226, 436, 317]},
        {"label": "not_a_mesh", "bbox_modal": [10, 10, 60, 60]}]))
    return ex


def test_named_models_resolve_with_official_settings(models_dir, lmo_dir):
    est = create_estimator(lmo_dir / "models", model="megapose-1.0-RGB-multi-hypothesis", models_dir=models_dir,
                           labels=["obj_000005"], dtype="fp32")
    spec = NAMED_MODELS["megapose-1.0-RGB-multi-hypothesis"]
    assert est.settings.n_pose_hypotheses == spec.n_pose_hypotheses == 5
    assert est.settings.n_refiner_iterations == 5 and est.settings.so3_grid_size == 576
    assert est.coarse_model.kind == "coarse" and est.refiner_model.kind == "refiner"
    with pytest.raises(FileNotFoundError, match="never downloads"):
        create_estimator(lmo_dir / "models", model="megapose-1.0-RGBD", models_dir=models_dir,
                         labels=["obj_000005"])


def test_infer_cli_writes_official_outputs(example, models_dir, capsys):
    rc = infer_main([str(example), "--model", "megapose-1.0-RGB", "--models-dir", str(models_dir),
                     "--so3-grid-size", "72", "--n-refiner-iterations", "1", "--dtype", "fp32"])
    assert rc == 0
    records = json.loads((example / "outputs/object_data.json").read_text())
    assert [r["label"] for r in records] == ["obj_000005"]
    (qx, qy, qz, qw), t = records[0]["TWO"]
    assert np.linalg.norm([qx, qy, qz, qw]) == pytest.approx(1, abs=1e-6)
    assert 0.1 < t[2] < 3.0
    err = capsys.readouterr().err
    assert "skipped not_a_mesh" in err
    for name in ("contour_overlay.png", "mesh_overlay.png", "all_results.png"):
        img = cv2.imread(str(example / "visualizations" / name))
        assert img is not None and img.shape[0] == 480
    assert cv2.imread(str(example / "visualizations/all_results.png")).shape[1] == 3 * 640


def test_infer_cli_reports_bad_folders(tmp_path, capsys):
    assert infer_main([str(tmp_path), "--model", "random"]) == 2
    assert "image_rgb.png" in capsys.readouterr().err


def test_infer_cli_runs_training_run_folders(example, models_dir, capsys):
    runs = ["--coarse-run-dir", str(models_dir / "coarse-rgb-906902141"),
            "--refiner-run-dir", str(models_dir / "refiner-rgb-653307694")]
    assert infer_main([str(example), runs[0], runs[1]]) == 2           # both or neither
    assert "give both" in capsys.readouterr().err
    rc = infer_main([str(example), *runs, "--so3-grid-size", "72", "--n-refiner-iterations", "1", "--dtype", "fp32"])
    assert rc == 0
    assert "coarse-rgb-906902141+refiner-rgb-653307694" in capsys.readouterr().err
    assert [r["label"] for r in json.loads((example / "outputs/object_data.json").read_text())] == ["obj_000005"]


def test_infer_cli_finds_the_meshes_without_detections(tmp_path, lmo_dir, capsys):
    """--detections none: no inputs/object_data.json, the geometric model searches LM-O image 3 (its Kinect
    depth, mm) for the can; without --depth the CLI says what is missing."""
    ex = tmp_path / "lmo-im3"
    (ex / "meshes").mkdir(parents=True)
    shutil.copy(lmo_dir / "test/000002/rgb/000003.png", ex / "image_rgb.png")
    shutil.copy(lmo_dir / "test/000002/depth/000003.png", ex / "image_depth.png")     # depth_scale 1: mm
    shutil.copy(lmo_dir / "models/obj_000005.ply", ex / "meshes/obj_000005.ply")
    K = json.loads((lmo_dir / "test/000002/scene_camera.json").read_text())["3"]["cam_K"]
    (ex / "camera_data.json").write_text(json.dumps({"K": np.reshape(K, (3, 3)).tolist(), "resolution": [480, 640]}))
    assert infer_main([str(ex), "--detections", "none", "--model", "geometric"]) == 2
    assert "give --depth" in capsys.readouterr().err
    assert infer_main([str(ex), "--detections", "none", "--model", "geometric", "--depth"]) == 0
    records = json.loads((ex / "outputs/object_data.json").read_text())
    assert [r["label"] for r in records] == ["obj_000005"] and records[0]["score"] >= 0.3
    gt = next(g for g in json.loads((lmo_dir / "test/000002/scene_gt.json").read_text())["3"] if g["obj_id"] == 5)
    assert np.linalg.norm(np.asarray(records[0]["TWO"][1]) - np.asarray(gt["cam_t_m2c"]) / 1000) < 0.01
    assert (ex / "visualizations/all_results.png").is_file()
